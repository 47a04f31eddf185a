# SPDX-License-Identifier: GPL-3.0-or-later
"""The Blender side of the lightmap target: UV maps, texel mesh arrays, output paths."""
from __future__ import annotations

import contextlib
import io
import math
import os

import bpy
import numpy as np

from . import meshdata
from .extract import ExtractError, _matrix, _slot_colors

LIGHTMAP_UV = "DETP_Lightmap"
ISLAND_GAP_TEXELS = 4  # gap between the islands smart_project packs, in texels of the lightmap


def resolve_uv(obj, requested: str) -> str | None:
    """The UV map to bake through: the requested one, else the active one; None if the mesh has none."""
    uvs = obj.data.uv_layers
    if requested:
        if uvs.get(requested) is None:
            raise ExtractError(f"'{obj.name}' has no UV map named '{requested}' "
                               f"(it has: {', '.join(u.name for u in uvs) or 'none'})")
        return requested
    if len(uvs) == 0:
        return None
    return (uvs.active or uvs[0]).name


# Attributes Edit Mode and the unwrap write that are the user's selection state, not geometry: the vertex, edge
# and face selection, and the UV selection (Blender 4.x: per UV map ".vs."/".es."/".pn." layers).
SELECTION_PREFIXES = (".select_", ".uv_select", ".vs.", ".es.", ".pn.")


def _selection_snapshot(me):
    out = {}
    for a in me.attributes:
        if a.name.startswith(SELECTION_PREFIXES) and a.data_type == "BOOLEAN":
            buf = np.empty(len(a.data), dtype=bool)
            a.data.foreach_get("value", buf)
            out[a.name] = (a.domain, buf)
    return out


def _restore_selection(me, snap):
    """Put the selection attributes back as ``snap`` had them (removing those the unwrap added)."""
    for name in [a.name for a in me.attributes if a.name.startswith(SELECTION_PREFIXES)]:
        if name not in snap:
            a = me.attributes.get(name)
            if a is not None:
                me.attributes.remove(a)
    for name, (domain, buf) in snap.items():
        a = me.attributes.get(name)
        if a is None:
            a = me.attributes.new(name, "BOOLEAN", domain)
        if len(a.data) == len(buf):
            a.data.foreach_set("value", buf)


def create_lightmap_uv(context, obj, resolution: int) -> str:
    """Unwrap ``obj`` with Blender's Smart UV Project into a new UV map; returns its name.

    The existing UV maps are left as they were (and the active one stays active).
    """
    me = obj.data
    old_active = me.uv_layers.active.name if me.uv_layers.active else None
    selection = _selection_snapshot(me)  # the unwrap selects everything in Edit Mode: put it back after
    name = LIGHTMAP_UV
    k = 1
    while me.uv_layers.get(name) is not None:
        name = f"{LIGHTMAP_UV}.{k:03d}"
        k += 1
    layer = me.uv_layers.new(name=name, do_init=False)
    if layer is None:
        raise ExtractError(f"'{obj.name}' cannot take another UV map (Blender allows 8)")
    me.uv_layers.active = layer
    vl = context.view_layer
    prev_active = vl.objects.active
    prev_sel = [o for o in vl.objects if o.select_get()]
    prev_mode = obj.mode
    try:
        for o in prev_sel:
            o.select_set(False)
        obj.select_set(True)
        vl.objects.active = obj
        with contextlib.redirect_stdout(io.StringIO()):
            bpy.ops.object.mode_set(mode="EDIT")
            bpy.ops.mesh.select_all(action="SELECT")
            bpy.ops.uv.smart_project(angle_limit=math.radians(66.0),
                                     island_margin=min(0.1, ISLAND_GAP_TEXELS / max(resolution, 8)),
                                     area_weight=0.0, correct_aspect=True, scale_to_bounds=False)
            bpy.ops.object.mode_set(mode="OBJECT")
        _restore_selection(me, selection)
    except Exception as exc:
        if obj.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        remove_uv(me, name, old_active)
        _restore_selection(me, selection)
        raise ExtractError(f"could not unwrap '{obj.name}' into a lightmap UV map: {exc}") from exc
    finally:
        obj.select_set(False)
        for o in prev_sel:
            o.select_set(True)
        vl.objects.active = prev_active
        if prev_mode != "OBJECT" and obj.mode != prev_mode:
            with contextlib.suppress(Exception):
                bpy.ops.object.mode_set(mode=prev_mode)
    if old_active is not None and me.uv_layers.get(old_active) is not None:
        me.uv_layers.active = me.uv_layers[old_active]
    return name


def remove_uv(me, name, restore_active=None):
    """Remove the UV map ``name`` (one this bake created) from the mesh ``me`` and restore the active one.

    In Edit Mode the edit mesh is changed (the mesh's own layers are rewritten from it when Edit Mode ends).
    """
    if me.is_editmode:
        import bmesh

        bm = bmesh.from_edit_mesh(me)
        layer = bm.loops.layers.uv.get(name)
        if layer is not None:
            bm.loops.layers.uv.remove(layer)
            bmesh.update_edit_mesh(me, loop_triangles=False, destructive=True)
    layer = me.uv_layers.get(name)
    if layer is not None:
        me.uv_layers.remove(layer)
    if restore_active and me.uv_layers.get(restore_active) is not None:
        me.uv_layers.active = me.uv_layers[restore_active]


def texel_mesh_arrays(obj, depsgraph, uv_name):
    """World-space triangles of the evaluated mesh: positions, corner normals, UVs, albedo, vertex indices."""
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    try:
        uv = mesh.uv_layers.get(uv_name)
        if uv is None:
            raise ExtractError(f"'{obj.name}': the UV map '{uv_name}' does not survive its modifiers")
        M = _matrix(ev.matrix_world)
        pos = meshdata.world_positions(mesh, M)
        tl, tv, mi = meshdata.loop_triangles(mesh)
        cn = meshdata.world_corner_normals(mesh, M)
        uvs = meshdata.read(uv.data, "uv", 2).astype(np.float64)
        notes: set[str] = set()
        a, _ = _slot_colors(ev, notes)
        albedo = a[np.clip(mi, 0, len(a) - 1)]
        return pos[tv], cn[tl], uvs[tl], albedo, tv
    finally:
        ev.to_mesh_clear()


def output_dir(path: str) -> str:
    """Absolute folder for the EXRs: '//' is next to the .blend, or the working directory for an unsaved file."""
    path = path or "//detp_bake/"
    if path.startswith("//") and not bpy.data.filepath:
        return os.path.abspath(os.path.join(os.getcwd(), path[2:]))
    return os.path.abspath(bpy.path.abspath(path))


def exr_path(folder: str, obj) -> str:
    return os.path.join(folder, bpy.path.clean_name(obj.name) + ".exr")
