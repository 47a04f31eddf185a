# SPDX-License-Identifier: GPL-3.0-or-later
"""Properties > Render > DETP Bake: laid out like Cycles' own Bake panel.

The main panel has the Bake button (or the running bake's progress), the
quantity and a line about the last bake; sub-panels hold Sampling, Discs,
Output and Performance. The panels have no engine check: they draw with any
render engine, since the bake does not use the render engine.
"""
import json

import bpy

from . import bake_op
from .preferences import get_prefs


def split_layout(layout):
    """A panel's layout in Blender's property-split style (labels left, values right)."""
    layout.use_property_split = True
    layout.use_property_decorate = False
    return layout


class _DETPPanel:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "detp")

    def split_layout(self):
        """The panel's layout with Blender's property-split style (labels left, values right)."""
        layout = split_layout(self.layout)
        return layout


def last_bake_lines(props) -> list[str]:
    """The last bake as one or two short lines for the panel."""
    if not props.last_bake:
        return []
    try:
        s = json.loads(props.last_bake_json) if props.last_bake_json else None
    except ValueError:
        s = None
    if not s:
        return [props.last_bake]
    total = s.get("timings_s", {}).get("total")
    head = f"{total:.2f} s, " if total is not None else ""
    noise = s.get("median_relative_noise")
    lines = [f"{head}{s.get('photons', 0):,} photons, {s.get('discs', 0):,} discs"
             + (f", noise {noise:.1%}" if noise is not None else ""),
             f"{s.get('backend', '?')}: {s.get('renderer', '?')}"]
    lines.append(denoise_line(s.get("denoise")))
    return lines


def denoise_line(d) -> str:
    """The last bake's denoise mode, and the expected error before and after where it was measured."""
    if not d or d.get("mode", "OFF") == "OFF":
        return "Denoise: off" + (f" ({d['note']})" if d and d.get("note") else "")
    before, after = d.get("expected_relative_rmse_undenoised"), d.get("expected_relative_rmse")
    fig = (f", expected error {before:.1%} -> {after:.1%} (measured)" if before is not None and after is not None
           else ", its noise not measured")
    mode = str(d.get("mode"))
    if "OIDN" in mode:
        inner = mode.replace("OIDN", "").strip("+")
        first = {"MESH": "mesh filter, then ", "TEXEL": "texel filter, then ", "MESH+TEXEL": "filters, then "}
        return f"Denoise: {first.get(inner, '')}Open Image Denoise" + (fig if after is not None else
                                                                       ", its noise not measured")
    what = {"MESH": "mesh filter", "TEXEL": "texel filter"}.get(d.get("mode"), "mesh and texel filters")
    return f"Denoise: {what}, strength {d.get('strength', 1.0):g}{fig}"


class DETP_PT_bake(_DETPPanel, bpy.types.Panel):
    bl_label = "DETP Bake"
    bl_idname = "DETP_PT_bake"

    def draw(self, context):
        layout = split_layout(self.layout)
        props = context.scene.detp
        runner = bake_op.active_runner()
        if runner is not None and runner.state == runner.RUNNING:
            col = layout.column(align=True)
            if hasattr(col, "progress"):
                col.progress(factor=runner.fraction, type="BAR", text=f"{runner.fraction:.0%} {runner.message}")
            else:
                col.label(text=f"{runner.fraction:.0%} {runner.message}")
            col.label(text="Press Esc to cancel", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.3
            row.operator(bake_op.DETP_OT_bake.bl_idname, text="Bake", icon="RENDER_STILL")
        layout.prop(props, "quantity", text="Bake Type")
        layout.prop(props, "materials")
        lines = last_bake_lines(props)
        if lines:
            box = layout.box()
            col = box.column(align=True)
            col.label(text="Last bake: " + lines[0], icon="INFO")
            for line in lines[1:]:
                col.label(text=line)


class DETP_PT_bake_sampling(_DETPPanel, bpy.types.Panel):
    bl_label = "Sampling"
    bl_parent_id = "DETP_PT_bake"

    def draw(self, context):
        layout = split_layout(self.layout)
        props = context.scene.detp
        col = layout.column()
        col.prop(props, "quality", text="Noise Target (0 = Off)")
        col.prop(props, "time_budget", text="Time Budget (0 = Off)")
        sub = col.column()
        sub.prop(props, "photons", text="Max Photons" if props.quality > 0 or props.time_budget > 0 else "Photons")
        col.prop(props, "max_bounces")
        col.prop(props, "sampler")
        col.prop(props, "direct")
        sub = col.column()
        sub.active = props.direct == "SHADOW_RAYS"
        sub.prop(props, "direct_samples")
        col.prop(props, "seed")


class DETP_PT_bake_discs(_DETPPanel, bpy.types.Panel):
    bl_label = "Discs"
    bl_parent_id = "DETP_PT_bake"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = split_layout(self.layout)
        props = context.scene.detp
        layout.prop(props, "radius", text="Radius (0 = Auto)")
        sub = layout.column()
        sub.active = props.radius <= 0
        sub.prop(props, "radius_scale", text="Auto Scale (0 = Auto)")


class DETP_PT_bake_output(_DETPPanel, bpy.types.Panel):
    bl_label = "Output"
    bl_parent_id = "DETP_PT_bake"

    def draw(self, context):
        layout = split_layout(self.layout)
        props = context.scene.detp
        col = layout.column()
        col.prop(props, "target")
        if props.target == "IMAGE_TEXTURES":
            col.prop(props, "resolution")
            col.prop(props, "texels_per_meter", text="Texels/m (0 = Off)")
            col.prop(props, "uv_map", text="UV Map (empty = Active)")
            col.prop(props, "margin")
            col.prop(props, "output_dir")
            col.prop(props, "denoise")
            sub = col.column()
            sub.active = props.denoise == "ON"
            sub.prop(props, "denoise_strength", text="Strength")
        else:
            col.prop(props, "attribute")
            col.prop(props, "write_noise")
            col.prop(props, "denoise")
            sub = col.column()
            sub.active = props.denoise != "OFF"  # (OIDN: color attributes get the mesh filter)
            sub.prop(props, "denoise_strength", text="Strength")


class DETP_PT_bake_performance(_DETPPanel, bpy.types.Panel):
    bl_label = "Performance"
    bl_parent_id = "DETP_PT_bake"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = split_layout(self.layout)
        props = context.scene.detp
        col = layout.column()
        col.prop(props, "backend")
        prefs = get_prefs(context)
        if props.backend == "DEFAULT":
            sub = col.row()
            sub.enabled = False
            sub.label(text=f"Preferences: {prefs.default_backend}")
        sub = col.row()
        sub.enabled = False
        sub.label(text="Worker process" if prefs.workers >= 1 else "In Blender's process (blocking)")


classes = (DETP_PT_bake, DETP_PT_bake_sampling, DETP_PT_bake_discs, DETP_PT_bake_output, DETP_PT_bake_performance)
register, unregister = bpy.utils.register_classes_factory(classes)
