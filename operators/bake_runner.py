# SPDX-License-Identifier: GPL-3.0-or-later
"""The logic of the non-blocking bake: start / poll / cancel / finish.

``BakeRunner`` runs the engine of a prepared ``BakeJob`` in a worker process
(``detp_addon/worker.py``, started with Blender's own Python) and is polled
from the main thread. The modal operator is a thin shell around it, and the
tests drive it directly (modal operators cannot run headless).

- ``start()`` writes the job to a temporary .npz and starts the worker; a
  reader thread moves the worker's stdout lines into a queue, so ``poll()``
  never blocks.
- ``poll()`` drains the queue, updates ``fraction``/``message`` and returns
  the state: RUNNING, DONE (the result is ready), FAILED (``error`` says why;
  ``internal`` is True for a bug or a crash in the worker, whose traceback
  went to the log) or CANCELLED.
- ``cancel()`` kills the worker. Nothing has been written at that point:
  only ``finish()`` writes.
- ``finish()`` loads the result and writes it with ``bake_job.write`` (all or
  nothing), after checking that the objects still exist, are not in Edit
  Mode and have the topology they had when the bake started.

Every ending but a successful ``finish()`` (``cancel()``, a worker that fails,
a worker that cannot be started, a ``finish()`` that raises) calls
``bake_job.discard``, which removes what ``prepare`` added to the file (the
lightmap target's ``DETP_Lightmap`` UV maps), so the file is as it was.

Reading Blender data (``bake_job.prepare``) and writing it happen on the main
thread; only arrays cross the process boundary. The OpenGL context of the GPU
backend is created in the worker, never in Blender's process.
"""
from __future__ import annotations

import dataclasses
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time

from ..detp_addon import jobio, pieces
from ..detp_addon.errors import INTERNAL_ERROR
from . import bake_job
from .worker_process import popen_kwargs, worker_command, worker_env

# Share of the progress bar: extraction before the worker starts, writing after it ends.
EXTRACT_SHARE = 0.05
WRITE_SHARE = 0.05


def _reader(stream, q):
    try:
        for line in iter(stream.readline, ""):
            q.put(line.rstrip("\n"))
    finally:
        q.put(None)


class BakeRunner:
    RUNNING, DONE, FAILED, CANCELLED = "RUNNING", "DONE", "FAILED", "CANCELLED"

    def __init__(self, job: bake_job.BakeJob, *, log=None):
        self.job = job
        self.log = log or (lambda s: None)
        # Names, not references: the user may delete objects or undo while the bake runs.
        self.object_names = [o.name for o in job.objects]
        self.topology = [(len(o.data.vertices), len(o.data.loops)) for o in job.objects]
        self.state = None
        self.fraction = 0.0
        self.message = ""
        self.error = ""
        self.internal = False  # the worker failed on a bug (INTERNAL) or crashed, not on the user's input
        self.report = None
        self.proc = None
        self.tmp = None
        self.lines: queue.Queue = queue.Queue()
        self.other_output: list[str] = []
        self._eof = False
        self.finished = False  # finish() wrote the result
        self.t_start = self.t_worker_done = None

    # -- start ---------------------------------------------------------------
    def start(self):
        """Start the worker; if that fails (OSError: no temporary folder, no Python to run), the job is
        discarded and the error raised."""
        self.t_start = time.perf_counter()
        try:
            self.tmp = tempfile.mkdtemp(prefix="detp_bake_")
            self.job_path = os.path.join(self.tmp, "job.npz")
            self.result_path = os.path.join(self.tmp, "result.npz")
            jobio.save_job(self.job_path, self.job.scene, self.job.meshes, self.job.settings, self.job.sources,
                           self.job.piece_texels)
            self.proc = subprocess.Popen(worker_command([self.job_path, self.result_path]), env=worker_env(),
                                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=subprocess.STDOUT, text=True, encoding="utf-8", errors="replace",
                                         bufsize=1, **popen_kwargs())
        except BaseException as exc:
            self.state = self.FAILED
            self.error = f"cannot start the worker process: {exc}"
            self._abandon()
            raise
        self.reader = threading.Thread(target=_reader, args=(self.proc.stdout, self.lines), daemon=True)
        self.reader.start()
        self.state = self.RUNNING
        self.fraction = EXTRACT_SHARE
        self.message = "starting the worker"
        return self

    # -- poll ----------------------------------------------------------------
    def _handle(self, line):
        kind, _, rest = line.partition(" ")
        if kind == "PROGRESS":
            f, _, msg = rest.partition(" ")
            try:
                self.fraction = EXTRACT_SHARE + (1 - EXTRACT_SHARE - WRITE_SHARE) * min(1.0, max(0.0, float(f)))
            except ValueError:
                pass
            self.message = msg or self.message
        elif kind == "LOG":
            self.log(rest)
        elif kind == "ERROR":
            self.error = rest
        elif kind == "INTERNAL":  # a bug: the worker printed its traceback (collected in other_output)
            self.internal = True
            self.error = (f"{INTERNAL_ERROR} in the worker process ({rest}); the traceback is in the console; "
                          "nothing was written")
        elif kind == "DONE":
            pass
        elif line.strip():
            self.other_output.append(line)
            del self.other_output[:-40]

    def poll(self) -> str:
        if self.state != self.RUNNING:
            return self.state
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                break
            if line is None:
                self._eof = True
            else:
                self._handle(line)
        if not self._eof or self.proc.poll() is None:
            return self.state
        rc = self.proc.wait()
        self.t_worker_done = time.perf_counter()
        if rc == 0 and os.path.isfile(self.result_path):
            self.state = self.DONE
            self.message = "writing"
        else:
            self.state = self.FAILED
            if not self.error:  # a crash: no ERROR or INTERNAL line
                self.internal = True
                tail = "\n".join(self.other_output[-8:])
                self.error = f"the worker process stopped (exit code {rc})" + (f":\n{tail}" if tail else "")
            if self.internal:
                for line in self.other_output:
                    self.log(line)
            self._abandon()
        return self.state

    def wait(self, timeout=600.0, interval=0.02) -> str:
        """Poll until the worker ends (for tests and scripts)."""
        end = time.perf_counter() + timeout
        while self.poll() == self.RUNNING:
            if time.perf_counter() > end:
                self.cancel()
                raise TimeoutError("the bake worker did not finish in time")
            time.sleep(interval)
        return self.state

    # -- cancel --------------------------------------------------------------
    def cancel(self):
        """Stop the worker; nothing is written, and what ``prepare`` added to the file is removed.

        After a successful ``finish()`` there is nothing left to stop or remove, and the state stays DONE.
        """
        if self.finished:
            return
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        if self.state in (None, self.RUNNING, self.DONE):
            self.state = self.CANCELLED
        self._abandon()

    def _abandon(self):
        """Every ending but success: the temporary files and what ``prepare`` added to the file go."""
        self.cleanup()
        bake_job.discard(self.job)

    # -- finish --------------------------------------------------------------
    def current_objects(self):
        """The baked objects as they are now; raises ExtractError if the scene changed under the bake."""
        import bpy

        from .extract import ExtractError

        objs = []
        for name, (nv, nl) in zip(self.object_names, self.topology):
            obj = bpy.data.objects.get(name)
            if obj is None or obj.type != "MESH":
                raise ExtractError(f"'{name}' was removed or renamed during the bake; nothing was written")
            if obj.data.is_editmode:
                raise ExtractError(f"'{name}' is in Edit Mode: leave it and bake again; nothing was written")
            if (len(obj.data.vertices), len(obj.data.loops)) != (nv, nl):
                raise ExtractError(f"the mesh of '{name}' was edited during the bake; nothing was written")
            objs.append(obj)
        return objs

    def finish(self) -> list[str]:
        """Load the worker's result and write it (all or nothing); returns write's lines."""
        if self.state != self.DONE:
            raise RuntimeError(f"finish() needs a finished bake, not {self.state}")
        try:
            self.report = jobio.load_report(self.result_path)
            self.job = dataclasses.replace(self.job, objects=self.current_objects())
            if self.job.sources:  # (maps baked in pieces: their grids come back with the result)
                self.job.texels = pieces.maps_of(self.report)
            lines = bake_job.write(self.job, self.report)
        except BaseException:
            self.state = self.FAILED
            self._abandon()
            raise
        finally:
            self.cleanup()
        self.finished = True
        self.fraction = 1.0
        self.message = "done"
        return lines

    def cleanup(self):
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
