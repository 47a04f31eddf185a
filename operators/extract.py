# SPDX-License-Identifier: GPL-3.0-or-later
"""From Blender's evaluated depsgraph to the engine's arrays.

Everything is read from the evaluated depsgraph (modifiers applied, instances
expanded) in world space. Objects hidden from rendering (their own
``hide_render``, an instancer's, or every collection they are in) are skipped,
as Cycles skips them.
"""
from __future__ import annotations

import math

import numpy as np

from ..detp_addon.discs import MeshArrays
from ..detp_addon.scene import AreaLight, PointLight, Scene, SpotLight, SunLight
from . import meshdata
from .materials import material_colors, world_radiance

GEOMETRY_TYPES = {"MESH", "CURVE", "SURFACE", "FONT", "META"}


class ExtractError(ValueError):
    """The Blender data cannot be baked; the message is for the user."""


def _hidden_from_render(obj) -> bool:
    orig = getattr(obj, "original", obj)
    if orig.hide_render:
        return True
    cols = list(getattr(orig, "users_collection", []))
    return bool(cols) and all(c.hide_render for c in cols)


def _matrix(m):
    return np.array(m, dtype=np.float64).reshape(4, 4)


def _to_world(M, pts):
    return pts @ M[:3, :3].T + M[:3, 3]


def _slot_colors(obj, notes_out):
    slots = [s.material for s in obj.material_slots] or [None]
    alb, emi = [], []
    for m in slots:
        a, e, notes = material_colors(m)
        for n in notes:
            notes_out.add(f"material '{m.name if m else '(none)'}': {n}")
        alb.append(a)
        emi.append(e)
    return np.array(alb), np.array(emi)


def _light(obj, M, notes):
    L = obj.data
    scale = 2.0 ** float(getattr(L, "exposure", 0.0))
    color = np.array(L.color[:3], dtype=np.float64)
    if getattr(L, "use_temperature", False):
        color = color * np.array(L.temperature_color[:3], dtype=np.float64)
    rgb = color * float(L.energy) * scale
    pos = M[:3, 3].copy()
    down = -M[:3, 2]
    down = down / (np.linalg.norm(down) or 1.0)
    soft = bool(getattr(L, "use_soft_falloff", False))
    if L.type == "POINT":
        return PointLight(pos, rgb, float(L.shadow_soft_size), soft)
    if L.type == "SPOT":
        return SpotLight(pos, down, rgb, float(L.spot_size), float(L.spot_blend), float(L.shadow_soft_size), soft)
    if L.type == "SUN":
        return SunLight(down, rgb, float(L.angle))
    if L.type == "AREA":
        sx = float(L.size)
        sy = float(L.size_y) if L.shape in ("RECTANGLE", "ELLIPSE") else sx
        if getattr(L, "spread", math.pi) < math.pi - 1e-6:
            notes.add(f"area light '{obj.name}': spread below 180 degrees is not modelled (treated as 180)")
        return AreaLight(pos, M[:3, 0] * sx / 2, M[:3, 1] * sy / 2, down, rgb, L.shape,
                         bool(getattr(L, "normalize", True)))
    notes.add(f"light '{obj.name}' of type {L.type} is not supported and is skipped")
    return None


def extract_scene(depsgraph, *, notes: set | None = None) -> Scene:
    """Occluders, emitters, lights and world of the evaluated scene."""
    notes = notes if notes is not None else set()
    tris, alb, emi, lights = [], [], [], []
    for inst in depsgraph.object_instances:
        obj = inst.object
        if _hidden_from_render(obj) or (inst.is_instance and inst.parent is not None
                                          and _hidden_from_render(inst.parent)):
            continue
        M = _matrix(inst.matrix_world)
        if obj.type == "LIGHT":
            light = _light(obj, M, notes)
            if light is not None:
                lights.append(light)
            continue
        if obj.type not in GEOMETRY_TYPES:
            continue
        try:
            mesh = obj.to_mesh()
        except RuntimeError:
            mesh = None
        if mesh is None:
            continue
        try:
            _, tv, mi = meshdata.loop_triangles(mesh)
            if len(tv) == 0:
                continue
            a, e = _slot_colors(obj, notes)
            mi = np.clip(mi, 0, len(a) - 1)
            tris.append(meshdata.world_positions(mesh, M)[tv])
            alb.append(a[mi])
            emi.append(e[mi])
        finally:
            obj.to_mesh_clear()
    world, wnotes = world_radiance(depsgraph.scene.world)
    notes |= wnotes
    if tris:
        T, A, E = np.concatenate(tris), np.concatenate(alb), np.concatenate(emi)
    else:
        T, A, E = np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    return Scene(T, A, E, lights=lights, world=world)


def check_bake_objects(objects):
    """Raise ExtractError unless every object is a mesh with faces; shared meshes are refused."""
    if not objects:
        raise ExtractError("nothing selected: select the mesh objects to bake")
    seen = {}
    for obj in objects:
        if obj.type != "MESH":
            raise ExtractError(f"'{obj.name}' is a {obj.type.lower()}, not a mesh: only meshes can be baked")
        if len(obj.data.polygons) == 0:
            raise ExtractError(f"mesh '{obj.name}' has no faces to bake")
        other = seen.get(obj.data.name_full)
        if other is not None:
            raise ExtractError(f"'{obj.name}' and '{other}' share the mesh '{obj.data.name}': "
                               "make it single-user (Object > Relations) to bake both")
        seen[obj.data.name_full] = obj.name


def extract_bake_mesh(obj, depsgraph) -> MeshArrays:
    """World-space arrays of a selected object's evaluated mesh, in its original topology."""
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    try:
        orig = obj.data
        if (len(mesh.vertices), len(mesh.loops), len(mesh.polygons)) != (
                len(orig.vertices), len(orig.loops), len(orig.polygons)):
            raise ExtractError(f"'{obj.name}' has modifiers that change its topology "
                               f"({len(orig.vertices)} vertices before, {len(mesh.vertices)} after): "
                               "apply them first, so the baked colours have vertices to live on")
        M = _matrix(ev.matrix_world)
        C, F = len(mesh.loops), len(mesh.polygons)
        pos = meshdata.world_positions(mesh, M)
        ed = meshdata.read(mesh.edges, "vertices", 2, np.int32)
        cv = meshdata.read(mesh.loops, "vertex_index", 1, np.int32)
        ls = meshdata.read(mesh.polygons, "loop_start", 1, np.int32)
        lt = meshdata.read(mesh.polygons, "loop_total", 1, np.int32)
        mi = meshdata.read(mesh.polygons, "material_index", 1, np.int32)
        cn = meshdata.world_corner_normals(mesh, M)
        notes: set[str] = set()
        a, _ = _slot_colors(ev, notes)
        face_albedo = a[np.clip(mi, 0, len(a) - 1)]
        # Each face owns the corners loop_start .. loop_start + loop_total - 1.
        corner_faces = np.empty(C, dtype=np.int64)
        within = np.arange(C) - np.repeat(np.cumsum(lt) - lt, lt)
        corner_faces[np.repeat(ls, lt) + within] = np.repeat(np.arange(F), lt)
        return MeshArrays(obj.name, pos, ed, cv, corner_faces, cn, face_albedo)
    finally:
        ev.to_mesh_clear()
