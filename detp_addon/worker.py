# SPDX-License-Identifier: GPL-3.0-or-later
"""The bake in a process of its own (no bpy): ``python -m detp_bake.detp_addon.worker JOB.npz RESULT.npz``.

Blender's modal bake starts this with Blender's own Python, so tracing and
estimating never block Blender's UI, and the OpenGL context of the GPU
backend never lives inside Blender's process (a standalone GL context there
is known to crash Blender with some drivers).

It runs under the engine's fixed name, ``detp_bake``: an installed extension's folder is named by its id,
and ``operators/worker_process.worker_env`` puts the folder holding it first on the worker's path (inside
Blender the add-on is ``bl_ext.<repo>.detp_bake``, a name no other process can import); a checkout is
``pip install -e``'d under that name (pyproject.toml).

Protocol, one line each on stdout:
  ``PROGRESS <fraction 0..1> <message>``, ``LOG <message>``,
  ``ERROR <message>`` (the bake was refused: bad input, a DetpError; exit code 1),
  ``INTERNAL <type: message>`` (a bug: its traceback is on stderr before it; exit code 3),
  ``DONE <result path>`` (exit code 0).
Anything else on stdout/stderr is a crash report or a traceback.
``worker.py --probe`` prints ``PROBE <json>`` (GL renderer, embreex version)
and exits 0: the preferences' "Check GPU" button runs it.
"""
from __future__ import annotations

import sys

import json
import time
import traceback


def _log(msg):
    for line in str(msg).splitlines() or [""]:  # a traceback in a message: one LOG line per line
        _say("LOG", line)


def _say(kind, text=""):
    sys.stdout.write(f"{kind} {text}".rstrip().replace("\r", " ").replace("\n", " ") + "\n")
    sys.stdout.flush()


def probe() -> dict:
    """What the GPU backend would run on, from this process; never raises."""
    out = {"python": sys.version.split()[0], "executable": sys.executable}
    try:
        import embreex

        out["embreex"] = getattr(embreex, "__version__", None) or _dist_version("embreex")
        out["embreex_path"] = embreex.__file__
    except Exception as exc:  # noqa: BLE001
        out["embreex_error"] = f"{type(exc).__name__}: {exc}"
    try:
        import moderngl

        out["moderngl"] = moderngl.__version__
        out["moderngl_path"] = moderngl.__file__
    except Exception as exc:  # noqa: BLE001
        out["gl_error"] = f"{type(exc).__name__}: {exc}"
        return out
    from .backends import gpu_probe

    out.update(gpu_probe())  # the context and mode a bake in this process gets (gpu/opener.py)
    return out


def _dist_version(name):
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # noqa: BLE001
        return "?"


def run(job_path, result_path) -> int:
    from . import jobio
    from .bake import bake
    from .errors import DetpError
    from .photons import Cancelled

    t0 = time.perf_counter()
    try:
        scene, meshes, settings = jobio.load_job(job_path)
        sources, piece_texels = jobio.load_pieces(job_path)
    except Exception as exc:  # noqa: BLE001
        _say("ERROR", f"cannot read the job file: {exc}")
        return 1
    _say("LOG", f"job loaded in {time.perf_counter() - t0:.3f} s")
    _say("PROGRESS", "0 tracing photons")
    try:
        kw = dict(progress=lambda f, msg: _say("PROGRESS", f"{float(f):.6f} {msg}"), log=_log)
        if sources:  # lightmaps made and baked in pieces (pieces.py)
            from .pieces import bake_lightmaps

            report = bake_lightmaps(scene, sources, settings, piece_texels=piece_texels, **kw)[0]
        else:
            report = bake(scene, meshes, settings, **kw)
    except Cancelled:
        _say("ERROR", "cancelled")
        return 1
    except DetpError as exc:  # the user's input: the message is the reason
        _say("ERROR", str(exc))
        return 1
    except Exception as exc:  # a bug: the traceback for the console, then what it was
        traceback.print_exc(file=sys.stderr)
        sys.stderr.flush()
        _say("INTERNAL", f"{type(exc).__name__}: {exc}")
        return 3
    report.timings["worker_total"] = time.perf_counter() - t0
    jobio.save_report(result_path, report)
    _say("DONE", result_path)
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--probe"]:
        _say("PROBE", json.dumps(probe()))
        return 0
    if len(argv) != 2:
        sys.stderr.write("usage: python -m detp_bake.detp_addon.worker JOB.npz RESULT.npz | --probe\n")
        return 2
    return run(*argv)


if __name__ == "__main__":
    sys.exit(main())
