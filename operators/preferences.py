# SPDX-License-Identifier: GPL-3.0-or-later
"""The add-on's preferences, and the "Check GPU" button.

``get_prefs()`` returns the preferences when the add-on is enabled through
Blender's add-on/extension system, and an object with the same defaults
when it was registered by calling ``detp_bake.register()`` (tests, the
command line), where ``context.preferences.addons`` has no entry for it.
"""
from __future__ import annotations

import json
import subprocess
from types import SimpleNamespace

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from ..detp_addon.bake import EXTENSION_DEFAULTS
from .worker_process import popen_kwargs, worker_command, worker_env

# The root package: 'detp_bake' from a checkout, 'bl_ext.user_default.detp_bake' when installed.
ROOT_PACKAGE = __package__.rpartition(".")[0] or __package__

# Memory of one ray segment through the estimator: the segment itself (origin, direction, length,
# RGB power, bounce: 88 bytes) plus the power column the estimator adds, rounded to 100 bytes.
BYTES_PER_SEGMENT = 100
# Segments a photon leaves on average: the emitted one plus a few bounces (Russian roulette on albedo).
SEGMENTS_PER_PHOTON = 4
MIN_BATCH = 1024

# The preferences' defaults. 200 MB of ray memory is the engine's batch of 524,288 photons (BakeSettings.batch_size).
DEFAULTS = {"default_backend": EXTENSION_DEFAULTS["backend"], "memory_mb": 200, "workers": 1, "gpu_info": "",
            "cluster_workers": 0, "scheduler": "", "bake_memory_mb": 0}


def batch_size_for(memory_mb) -> int:
    """Photons per batch for a ray memory budget in MB (200 MB -> 524,288, the engine's default)."""
    segments = float(memory_mb) * 2 ** 20 / BYTES_PER_SEGMENT
    return max(MIN_BATCH, int(segments / SEGMENTS_PER_PHOTON))


def get_prefs(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ROOT_PACKAGE) if context.preferences else None
    if addon is not None and addon.preferences is not None:
        return addon.preferences
    return SimpleNamespace(**DEFAULTS)


class DETPPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    default_backend: EnumProperty(name="Default Backend", default=DEFAULTS["default_backend"], items=[
        ("GPU", "GPU", "Estimate on the GPU through OpenGL 4.3 (in the worker process; CPU if none)"),
        ("CPU", "CPU", "Estimate on the CPU with numpy"),
    ], description="Backend of scenes whose Backend is set to 'Preferences'")
    memory_mb: IntProperty(name="Ray Memory", default=DEFAULTS["memory_mb"], min=8, soft_max=8192,
                           subtype="NONE",
                           description="Memory budget in MB for one batch of ray segments; larger batches "
                                       "are a little faster. The batch size changes the random streams, "
                                       "so the same seed gives the same bake only at the same budget")
    bake_memory_mb: IntProperty(name="Bake Memory", default=DEFAULTS["bake_memory_mb"], min=0,
                                    soft_max=65536, subtype="NONE",
                                    description="Memory budget in MB for a bake's texels or vertices, "
                                                "estimated before the bake: past it the bake is refused, naming "
                                                "the largest resolution that fits; it also caps (at 2 GB) "
                                                "what the bake keeps between photon batches. 0 = 3/4 of this "
                                                "machine's memory")
    workers: IntProperty(name="Worker Processes", default=DEFAULTS["workers"], min=0, max=1,
                         description="1: bakes started from the UI run in a worker process, Blender stays "
                                     "responsive and Esc cancels; 0: they run inside Blender and block it")
    cluster_workers: IntProperty(name="Cluster Workers", default=DEFAULTS["cluster_workers"], min=0, soft_max=64,
                                 description="Trace the photon batches on a local Dask cluster of this many worker "
                                             "processes (0: in the bake's own process). Needs dask and "
                                             "distributed; the bake is the same, bit for bit")
    scheduler: StringProperty(name="Dask Scheduler", default=DEFAULTS["scheduler"],
                              description="Address of a running Dask scheduler (tcp://HOST:8786) whose workers "
                                          "trace the photon batches; wins over Cluster Workers. Empty: none")
    gpu_info: StringProperty(name="GPU", default="", options={"SKIP_SAVE"},
                             description="What the last GPU check found")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column()
        col.prop(self, "default_backend")
        col.prop(self, "memory_mb")
        sub = col.row()
        sub.enabled = False
        sub.label(text=f"{batch_size_for(self.memory_mb):,} photons per batch")
        col.prop(self, "bake_memory_mb")
        col.prop(self, "workers")
        col.prop(self, "cluster_workers")
        col.prop(self, "scheduler")
        row = layout.row()
        row.operator(DETP_OT_check_gpu.bl_idname, icon="SHADING_RENDERED")
        if self.gpu_info:
            for line in self.gpu_info.split("\n"):
                layout.label(text=line)


def check_gpu(timeout=60.0) -> tuple[bool, list[str]]:
    """Probe OpenGL and embreex in a worker process; return (ok, lines). Never raises."""
    try:
        r = subprocess.run(worker_command(["--probe"]), env=worker_env(), capture_output=True, text=True,
                           timeout=timeout, **popen_kwargs())
    except Exception as exc:  # noqa: BLE001
        return False, [f"could not start the worker: {exc}"]
    info = None
    for line in r.stdout.splitlines():
        if line.startswith("PROBE "):
            try:
                info = json.loads(line[6:])
            except ValueError:
                pass
    if info is None:
        tail = (r.stdout + r.stderr).strip().splitlines()[-3:]
        return False, [f"the probe failed (exit code {r.returncode})", *tail]
    lines = []
    ok = "gl_renderer" in info
    if ok:
        lines.append(f"OpenGL: {info['gl_renderer']} ({info.get('gl_version', '?')}) through "
                     f"{info.get('gl_context', '?')}, {info.get('gpu_mode', '?')} mode")
        if info.get("gl_context_why", "").count(" after "):  # an earlier route failed: say which and why
            lines.append(f"  {info['gl_context_why']}")
    else:
        lines.append(f"OpenGL: not available ({info.get('gl_error', 'unknown error')}); bakes use the CPU")
    if "embreex" in info:
        lines.append(f"embreex {info['embreex']}, moderngl {info.get('moderngl', 'missing')}, "
                     f"Python {info['python']}")
    else:
        ok = False
        lines.append(f"embreex: not available ({info.get('embreex_error')}): no bake can run")
    return ok, lines


class DETP_OT_check_gpu(bpy.types.Operator):
    """Print and report the OpenGL renderer the GPU backend would use, and the embreex version"""

    bl_idname = "detp.check_gpu"
    bl_label = "Check GPU"
    bl_options = {"REGISTER"}

    def execute(self, context):
        ok, lines = check_gpu()
        for line in lines:
            print(f"detp_bake: {line}", flush=True)
        addon = context.preferences.addons.get(ROOT_PACKAGE)
        if addon is not None and addon.preferences is not None:
            addon.preferences.gpu_info = "\n".join(lines)
        self.report({"INFO"} if ok else {"WARNING"}, "; ".join(lines))
        return {"FINISHED"}


classes = (DETPPreferences, DETP_OT_check_gpu)
register, unregister = bpy.utils.register_classes_factory(classes)
