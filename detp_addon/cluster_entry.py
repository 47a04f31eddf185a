# SPDX-License-Identifier: GPL-3.0-or-later
"""The one function a Dask worker is sent for every task of a distributed bake (standard library only).

A worker must run the client's own code, but the client's package is not always importable by its name on
a worker: it is the fixed ``detp_bake`` from a checkout's install, a farm's ``pip install`` and the bake's
worker process (``worker.py``), but ``bl_ext.<repo>.detp_bake`` when Blender's own process is the client (a
background-mode bake run in Blender's process). So tasks are not
sent as references to functions of the package (which a worker would import by the client's name) but as
``call`` below, pickled by value (``distributed.BY_VALUE``): it finds the package on the worker and runs
the named function of ``detp_addon.distributed`` there. It looks under the client's package name, then
in the client's folder (a LocalCluster, or workers that share the client's file system), then under
``detp_bake`` (a farm's workers with the project installed).

Everything sent to and from a worker is plain (numpy arrays, numbers, strings, tuples, dicts), and an
error on a worker comes back as a RuntimeError naming the worker, with the original's type, message and
the end of its traceback: the client may not be able to import the worker's exception classes.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import traceback
import types

MODULE = ".detp_addon.distributed"


def _import_root(pkg, root):
    """Import the folder ``root`` (the extension's root, with its __init__.py) as the package ``pkg``."""
    parts = pkg.split(".")
    for k in range(1, len(parts)):  # bl_ext.user_default.detp_bake: empty parents
        parent = ".".join(parts[:k])
        if parent not in sys.modules:
            mod = types.ModuleType(parent)
            mod.__path__ = []
            sys.modules[parent] = mod
    spec = importlib.util.spec_from_file_location(pkg, os.path.join(root, "__init__.py"),
                                                  submodule_search_locations=[root])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[pkg] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[pkg]
        raise
    return mod


def engine(pkg, root):
    """The worker's ``detp_addon.distributed`` module; ImportError saying where it looked if none."""
    for name in (pkg, "detp_bake"):
        mod = sys.modules.get(name + MODULE)
        if mod is not None:
            return mod
    errors = []
    try:
        return importlib.import_module(pkg + MODULE)
    except ImportError as exc:
        errors.append(f"{pkg}: {exc}")
    if root and os.path.isfile(os.path.join(root, "__init__.py")):
        try:
            _import_root(pkg, root)
            return importlib.import_module(pkg + MODULE)
        except ImportError as exc:
            errors.append(f"{root}: {exc}")
    if pkg != "detp_bake":
        try:
            return importlib.import_module("detp_bake" + MODULE)
        except ImportError as exc:
            errors.append(f"detp_bake: {exc}")
    raise ImportError("detp_bake is not installed on this worker (tried " + "; ".join(errors) + ")")


def _where():
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # noqa: BLE001
        return f"pid {os.getpid()}"


def call(pkg, root, name, *args):
    """``detp_addon.distributed.<name>(*args)`` on this worker."""
    try:
        return getattr(engine(pkg, root), name)(*args)
    except Exception as exc:  # noqa: BLE001  (see the module's docstring)
        tb = "".join(traceback.format_exception(exc)[-6:])
        raise RuntimeError(f"worker {_where()}: {type(exc).__name__}: {exc}\n{tb}") from None
