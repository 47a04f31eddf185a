# SPDX-License-Identifier: GPL-3.0-or-later
"""``bpy.ops.detp.bake()``: bake the selected meshes.

- ``execute`` (scripts, ``--background``, the command line) is synchronous and
  prints progress lines.
- ``invoke`` (the Bake button, F3) prepares the job on the main thread, then
  runs the engine in a worker process (``bake_runner.BakeRunner``) and polls
  it from a modal timer: Blender stays responsive, the progress shows in the
  status bar and the window's progress cursor, and Esc cancels (nothing is
  written). With the preference "Worker Processes" at 0, or in background
  mode, ``invoke`` runs ``execute``.
"""
import time
import traceback

import bpy

from ..detp_addon.errors import DetpError, internal_error_message
from ..detp_addon.photons import Cancelled
from . import bake_job
from .bake_runner import BakeRunner
from .extract import ExtractError
from .preferences import get_prefs

# User errors: a DetpError's message is the reason the user reads ("Bake failed: <reason>"). Anything else
# is a bug: its traceback goes to the console, and the user is told so (internal_error_message).
USER_ERRORS = (DetpError,)
# How the last operator bake that did not finish ended: None, "user" (a DetpError) or "internal" (a bug),
# for scripts that run bpy.ops.detp.bake (the command line does not read it: cli.py maps bake_now's
# exceptions to its exit codes itself).
last_failure: str | None = None

# The bake running in a worker now (one at a time), for the panel and to refuse a second one.
_active: BakeRunner | None = None


def active_runner() -> BakeRunner | None:
    return _active


def run_synchronously(context) -> bool:
    """Whether ``invoke`` runs the bake in Blender's process: background mode, no window, or the preferences."""
    return bpy.app.background or context.window is None or get_prefs(context).workers < 1


def log_line(msg):
    print(f"detp_bake: {msg}", flush=True)


def user_error(op, exc):
    """Report a DetpError: its message is the reason."""
    global last_failure
    last_failure = "user"
    op.report({"ERROR"}, f"Bake failed: {exc}")


def internal_error(op, exc):
    """Report a bug: its traceback to the console, one line saying so to the user."""
    global last_failure
    last_failure = "internal"
    traceback.print_exception(type(exc), exc, exc.__traceback__)
    op.report({"ERROR"}, internal_error_message(exc))


def bake_now(context, log=log_line, on_prepared=None, cluster=None):
    """Prepare, run and write a bake in this process: (job, report, lines written, seconds). ``execute`` and the
    command line (which prints each refusal once itself, and lets Ctrl-C through as KeyboardInterrupt) share
    it. Whatever it raises, the file is as it was (``bake_job.discard``); ``on_prepared()`` is called once the
    scene is read; ``cluster``: the command line's distributed bake (bake_job.settings_from)."""
    t0 = time.perf_counter()
    job = None
    try:
        job = bake_job.prepare(context, cluster=cluster, log=log)
        if on_prepared is not None:
            on_prepared()
        for note in sorted(job.notes):
            log(f"note: {note}")
        report = bake_job.run(job, log=log)
        lines = bake_job.write(job, report)
    except BaseException:
        if job is not None:
            bake_job.discard(job)
        raise
    total = time.perf_counter() - t0
    _set_last_bake(context.scene.detp, job, report, total)
    return job, report, lines, total


def _set_last_bake(props, job, report, total):
    props.last_bake = bake_job.summary_line(report, total)
    props.last_bake_json = bake_job.summary_json(job, report, total)


def _tag_redraw(context):
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type in ("PROPERTIES", "STATUSBAR"):
            area.tag_redraw()


class DETP_OT_bake(bpy.types.Operator):
    """Bake lighting into the selected meshes by density estimation on the tangent plane"""

    bl_idname = "detp.bake"
    bl_label = "Bake Lighting (DETP)"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if context.scene is None or not hasattr(context.scene, "detp"):
            cls.poll_message_set("No scene to bake")
            return False
        # Edit Mode is not refused here but by the bake itself, with a report the user sees in the status bar
        # (a greyed-out button would say nothing until hovered).
        if _active is not None and _active.state in (_active.RUNNING, _active.DONE):
            cls.poll_message_set("A bake is running: wait for it or press Esc")
            return False
        return True

    # -- synchronous ---------------------------------------------------------
    def execute(self, context):
        try:
            job, report, lines, _total = bake_now(context)
        except Cancelled:
            self.report({"WARNING"}, "Bake cancelled: nothing was written")
            return {"CANCELLED"}
        except USER_ERRORS as exc:
            user_error(self, exc)
            return {"CANCELLED"}
        except Exception as exc:
            internal_error(self, exc)
            return {"CANCELLED"}
        for w in report.warnings:
            self.report({"WARNING"}, w)
        for line in lines:
            log_line(line)
        self.report({"INFO"}, f"Baked {len(job.objects)} object(s): {context.scene.detp.last_bake}")
        return {"FINISHED"}

    # -- in a worker process -------------------------------------------------
    def invoke(self, context, event):
        global _active
        if run_synchronously(context):
            return self.execute(context)
        self._t0 = time.perf_counter()
        try:
            job = bake_job.prepare(context)
        except USER_ERRORS as exc:
            user_error(self, exc)
            return {"CANCELLED"}
        except Exception as exc:
            internal_error(self, exc)
            return {"CANCELLED"}
        for note in sorted(job.notes):
            log_line(f"note: {note}")
        try:
            self._runner = BakeRunner(job, log=log_line).start()
        except OSError as exc:  # (start() has put the file back)
            self.report({"ERROR"}, f"Bake failed: cannot start the worker process: {exc}; nothing was written")
            return {"CANCELLED"}
        _active = self._runner
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        self._show(context)
        return {"RUNNING_MODAL"}

    def _show(self, context):
        r = self._runner
        context.window_manager.progress_update(r.fraction)
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(f"DETP bake {r.fraction:.0%}: {r.message}  (Esc to cancel)")
        _tag_redraw(context)

    def _end(self, context):
        global _active
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(None)
        if _active is self._runner:
            _active = None
        _tag_redraw(context)

    def modal(self, context, event):
        try:
            return self._modal(context, event)
        except Exception as exc:  # a bug: never leave a worker running and the UI in "baking" state
            self._runner.cancel()
            self._end(context)
            internal_error(self, exc)
            return {"CANCELLED"}

    def _modal(self, context, event):
        global last_failure
        r = self._runner
        if event.type == "ESC" and event.value == "PRESS":
            r.cancel()
            self._end(context)
            self.report({"WARNING"}, "Bake cancelled: nothing was written")
            return {"CANCELLED"}
        if event.type != "TIMER":  # (events carry no timer: any timer's tick polls, which is harmless)
            return {"PASS_THROUGH"}
        state = r.poll()
        if state == r.RUNNING:
            self._show(context)
            return {"PASS_THROUGH"}
        if state != r.DONE:
            self._end(context)
            if r.internal:  # a bug in the worker (its traceback went to the console), or a crash
                last_failure = "internal"
                self.report({"ERROR"}, r.error)
            else:
                last_failure = "user"
                self.report({"ERROR"}, f"Bake failed: {r.error}; nothing was written")
            return {"CANCELLED"}
        try:
            if context.mode != "OBJECT":
                raise ExtractError("Blender left Object Mode during the bake; nothing was written")
            lines = r.finish()
        except USER_ERRORS as exc:
            r.cancel()  # (finish() has already put the file back if it raised; this covers the mode check)
            self._end(context)
            user_error(self, exc)
            return {"CANCELLED"}
        self._end(context)
        total = time.perf_counter() - self._t0
        for w in r.report.warnings:
            self.report({"WARNING"}, w)
        for line in lines:
            log_line(line)
        _set_last_bake(context.scene.detp, r.job, r.report, total)
        self.report({"INFO"}, f"Baked {len(r.job.objects)} object(s): {context.scene.detp.last_bake}")
        return {"FINISHED"}

    def cancel(self, context):
        # Blender ends the modal (a file is loaded, the window closes): stop the worker, write nothing.
        self._runner.cancel()
        self._end(context)


classes = (DETP_OT_bake,)
register, _unregister = bpy.utils.register_classes_factory(classes)


def unregister():
    # Disabling the add-on mid-bake: stop the worker (Blender drops the modal handler with the class).
    global _active
    if _active is not None:
        _active.cancel()
        _active = None
    _unregister()
