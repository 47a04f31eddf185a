# SPDX-License-Identifier: GPL-3.0-or-later
"""``bpy.ops.detp.bake()``: bake the selected meshes (synchronous ``execute``)."""
import time

import bpy

from ..detp_addon.discs import DiscError
from ..detp_addon.estimate import EstimatorError
from ..detp_addon.photons import Cancelled
from ..detp_addon.scene import SceneError
from . import bake_job
from .extract import ExtractError

USER_ERRORS = (ExtractError, SceneError, DiscError, EstimatorError, ValueError, OSError)


def log_line(msg):
    print(f"detp_bake: {msg}", flush=True)


class DETP_OT_bake(bpy.types.Operator):
    """Bake lighting into the selected meshes by density estimation on the tangent plane"""

    bl_idname = "detp.bake"
    bl_label = "Bake Lighting (DETP)"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if context.scene is None or not hasattr(context.scene, "detp"):
            cls.poll_message_set("No scene to bake")
            return False
        if context.mode != "OBJECT":
            cls.poll_message_set("Baking needs Object Mode")
            return False
        return True

    def execute(self, context):
        t0 = time.perf_counter()
        props = context.scene.detp
        job = None
        try:
            job = bake_job.prepare(context)
            for note in sorted(job.notes):
                log_line(f"note: {note}")
            report = bake_job.run(job, log=log_line)
            lines = bake_job.write(job, report)
        except Cancelled:
            if job is not None:
                bake_job.discard(job)
            self.report({"WARNING"}, "Bake cancelled: nothing was written")
            return {"CANCELLED"}
        except USER_ERRORS as exc:
            if job is not None:
                bake_job.discard(job)
            self.report({"ERROR"}, f"Bake failed: {exc}")
            return {"CANCELLED"}
        except BaseException:
            if job is not None:
                bake_job.discard(job)
            raise
        total = time.perf_counter() - t0
        for w in report.warnings:
            self.report({"WARNING"}, w)
        for line in lines:
            log_line(line)
        props.last_bake = bake_job.summary_line(report, total)
        props.last_bake_json = bake_job.summary_json(job, report, total)
        self.report({"INFO"}, f"Baked {len(job.objects)} object(s): {props.last_bake}")
        return {"FINISHED"}


classes = (DETP_OT_bake,)
register, unregister = bpy.utils.register_classes_factory(classes)
