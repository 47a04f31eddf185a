# SPDX-License-Identifier: GPL-3.0-or-later
"""How a worker process (``detp_addon/worker.py``) is started: its command line and its environment.

One home for what the modal bake (bake_runner) and the preferences' "Check GPU" button (preferences) both
need, so neither imports the other.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

# The engine's fixed import name: the extension's folder is named by its id (blender_manifest.toml), and a
# checkout is installed under it (pip install -e, pyproject.toml). The worker runs ``-m ENGINE...worker``.
ENGINE = "detp_bake"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Modules the worker imports that may live outside Blender's own site-packages (extension wheels). The
# worker's PYTHONPATH lists the folders this process found them in, in this order, so the worker imports
# the same copies Blender does (the extension's wheels first, numpy wherever Blender has it).
WORKER_DEPS = ("embreex", "moderngl", "glcontext", "OpenEXR", "numpy")


def worker_command(args) -> list[str]:
    """The command line of a worker: Blender's Python (or the venv's under bpy-as-a-module) running the
    engine's worker module by its fixed name (``worker_env`` makes the name this add-on)."""
    return [sys.executable, "-m", f"{ENGINE}.detp_addon.worker", *args]


def name_root() -> str | None:
    """The folder to put first on the worker's path so that ``import detp_bake`` is this add-on: the
    folder holding it where the add-on's folder is named ``detp_bake`` (an installed extension:
    extensions/<repo>/detp_bake), else None: the name is already an installed package (a checkout's
    ``pip install -e``), which ``EngineNotFound`` checks."""
    if os.path.basename(os.path.normpath(ROOT)) == ENGINE:
        return os.path.dirname(os.path.normpath(ROOT))
    return None


class EngineNotFound(RuntimeError):
    """The worker could not import this add-on as ``detp_bake``: the message says how to install it."""


def _check_engine_name():
    spec = importlib.util.find_spec(ENGINE)
    where = None if spec is None or not spec.submodule_search_locations else list(spec.submodule_search_locations)
    if not where or os.path.realpath(where[0]) != os.path.realpath(ROOT):
        raise EngineNotFound(f"this add-on's folder {ROOT} is not named {ENGINE} and no '{ENGINE}' package "
                             f"installed here is it ({where or 'none'}): install the extension from its zip, "
                             "or `pip install -e` the checkout")


def _dep_paths() -> list[str]:
    out = []
    for name in WORKER_DEPS:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is None or not spec.origin or spec.origin in ("built-in", "frozen"):
            continue
        # A package's origin is <dir>/<name>/__init__.py; a module's (OpenEXR.so) is <dir>/<file>.
        d = os.path.dirname(spec.origin)
        if spec.submodule_search_locations:
            d = os.path.dirname(d)
        out.append(d)
    try:
        import bpy

        ext = bpy.utils.user_resource("EXTENSIONS", path=os.path.join(".local", "lib",
                                      f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages"))
        if ext and os.path.isdir(ext):
            out.append(ext)
    except Exception:  # noqa: BLE001  (no bpy: the paths above are enough)
        pass
    return out


def worker_env() -> dict:
    """The worker's environment: PYTHONPATH with the folders the add-on's dependencies were found in."""
    env = dict(os.environ)
    root = name_root()
    if root is None:
        _check_engine_name()
    paths = []
    for p in [root, *_dep_paths(), *env.get("PYTHONPATH", "").split(os.pathsep)]:
        if p and p not in paths:
            paths.append(p)
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"  # object names in messages; Windows would default to the ANSI code page
    return env


def popen_kwargs() -> dict:
    return {"creationflags": subprocess.CREATE_NO_WINDOW} if sys.platform == "win32" else {}
