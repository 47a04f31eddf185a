# SPDX-License-Identifier: GPL-3.0-or-later
"""``python -m detp_bake bake`` runs in a child process, so a crash in Blender's loader is an exit code.

A corrupt .blend can crash Blender while it is read (in ``open_mainfile``, in ``calc_loop_triangles``):
a segfault in the process that reads it. So the command runs the whole bake in a child (the same command
line, ``PHASE_ENV`` set), and this parent, which never imports bpy, waits for it and turns its end into
the README's exit code:

- the child's own exit code, when it exits;
- 2, "unreadable or corrupt .blend", when it is killed by a signal while reading the file (the child
  writes its phase into the file named by ``PHASE_ENV``: "reading" and the file's name while Blender opens
  it, "extracting" until the scene and meshes are read, then
  "baking", then "writing" with the temporary files it is writing, which are removed here);
- 3 (an internal error) when it is killed by a signal later, unless it had already finished ("exiting"
  and its exit code: its message is out and its files are in place; a crash in Blender's teardown after
  that leaves its exit code);
- 130 with one line "cancelled" on Ctrl-C (SIGINT reaches both: the terminal's process group).

The cost is one more Python interpreter start, which imports only the standard library and this module
(no bpy, no numpy); the child does the same work the command did in one process.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile

PHASE_ENV = "DETP_BAKE_PHASE_FILE"
CANCELLED = "cancelled: nothing was written"


def mark(phase: str, *paths: str):
    """In the child: record the phase reached (and any temporary files being written); a no-op elsewhere."""
    path = os.environ.get(PHASE_ENV)
    if path:
        with open(path, "w") as f:
            f.write("\n".join((phase, *paths)))


def _read_phase(path):
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except OSError:
        lines = []
    return (lines[0] if lines else "starting"), lines[1:]


def supervise(package: str, argv: list[str]) -> int:
    """Run ``python -m package *argv`` in a child and return the exit code its end stands for."""
    fd, phase_file = tempfile.mkstemp(prefix="detp_bake_phase_")
    os.close(fd)
    env = dict(os.environ, **{PHASE_ENV: phase_file})
    interrupted = False
    try:
        proc = subprocess.Popen([sys.executable, "-m", package, *argv], env=env)
        while True:
            try:
                rc = proc.wait()
                break
            except KeyboardInterrupt:
                # A Ctrl-C at a terminal reaches the child too: give it time to end by itself (a second SIGINT
                # could cut its clean-up short); a SIGINT sent to this process alone is passed on.
                interrupted = True
                try:
                    rc = proc.wait(timeout=2.0)
                    break
                except (subprocess.TimeoutExpired, KeyboardInterrupt):
                    pass
                try:
                    proc.send_signal(signal.SIGINT)
                except OSError:
                    pass
        phase, temps = _read_phase(phase_file)
    finally:
        try:
            os.unlink(phase_file)
        except OSError:
            pass
    # A crash: killed by a signal (POSIX), or an NTSTATUS error code as the exit code (Windows: 0xC0000005).
    crashed = rc < 0 or (os.name == "nt" and (rc & 0xC0000000) == 0xC0000000)
    if not crashed or phase == "cancelled":  # (the child has said so itself)
        return rc if not crashed else 130
    if phase == "exiting" and temps and temps[0].lstrip("-").isdigit():
        return int(temps[0])  # it had finished and said why (a crash in Blender's teardown after that)
    for p in (temps if phase == "writing" else ()):  # a crash while saving: its temporary files only
        try:
            os.unlink(p)
        except OSError:
            pass
    sig = -rc
    if sig == signal.SIGINT or interrupted:
        print(CANCELLED, file=sys.stderr, flush=True)
        return 130
    try:
        name = signal.Signals(sig).name if rc < 0 else f"exit code 0x{rc:08X}"
    except ValueError:
        name = f"signal {sig}"
    if phase in ("reading", "extracting"):
        src = temps[0] if temps else "the input"
        how = "reading it" if phase == "reading" else "reading its meshes"
        print(f"error: {src}: unreadable or corrupt .blend (Blender crashed {how}: {name}); "
              "nothing was written", file=sys.stderr, flush=True)
        return 2
    print(f"error: Internal error in the bake: its process crashed ({name}) while {phase}; nothing was written; "
          "please report it", file=sys.stderr, flush=True)
    return 3
