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

from ..detp_addon import textures as tx
from ..detp_addon.discs import MeshArrays
from ..detp_addon.errors import DetpError
from ..detp_addon.scene import AreaLight, PointLight, Portal, Scene, SpotLight, SunLight
from . import meshdata
from .materials import MaterialInfo, Registry, cycles_diffuse_colors, material_colors, material_info, world_radiance

GEOMETRY_TYPES = {"MESH", "CURVE", "SURFACE", "FONT", "META"}


class ExtractError(DetpError):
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
    """Flat (albedo, emission) per material slot: image lookups replaced by their images' means."""
    slots = [s.material for s in obj.material_slots] or [None]
    alb, emi = [], []
    for m in slots:
        a, e, notes = material_colors(m)
        for n in notes:
            notes_out.add(f"material '{m.name if m else '(none)'}': {n}")
        alb.append(a)
        emi.append(e)
    return np.array(alb), np.array(emi)


MATERIAL_MODES = ("FULL", "TEXTURES", "FLAT")


class SceneMaterials:
    """The materials of one extraction: expressions over one registry of images and UV maps.

    ``mode``: 'FULL' (image textures at each point, and a Cycles colour bake for node graphs not evaluated
    here), 'TEXTURES' (the same, but such a graph's linked socket reads its own value), 'FLAT' (one mean
    colour per material: the fastest).
    """

    def __init__(self, mode="FULL", notes=None, context=None):
        if mode not in MATERIAL_MODES:
            raise ExtractError(f"materials must be one of {', '.join(MATERIAL_MODES)}, not {mode!r}")
        self.mode = mode
        self.notes = notes if notes is not None else set()
        self.context = context
        self.reg = Registry(self.notes)
        # Without a context there is no Cycles to ask: such graphs read their sockets' own values.
        self.unsupported = "CYCLES" if mode == "FULL" and context is not None else "VALUE"
        self._infos: dict = {}
        self.materials: list[tx.SurfaceMaterial] = []
        self._keys: dict = {}
        self.cycles: dict = {}  # original object name -> (C, 3) corner colours from Cycles, or None

    def info(self, mat) -> MaterialInfo:
        key = mat.name_full if mat is not None else None
        if key not in self._infos:
            info = material_info(mat, self.reg, self.unsupported)
            for n in info.notes:
                self.notes.add(f"material '{mat.name if mat else '(none)'}': {n}")
            self._infos[key] = info
        return self._infos[key]

    def needs_cycles(self, obj) -> bool:
        return self.unsupported == "CYCLES" and any(self.info(s.material).needs_cycles for s in obj.material_slots)

    def bake_cycles_colors(self, objects):
        """Cycles' diffuse colour of each object whose material needs it (before the depsgraph is read)."""
        for obj in objects:
            name = obj.original.name_full if hasattr(obj, "original") else obj.name_full
            if name in self.cycles or not self.needs_cycles(obj):
                continue
            orig = getattr(obj, "original", obj)
            self.cycles[name] = cycles_diffuse_colors(self.context, orig, self.notes)

    def slots(self, obj):
        """Per material slot: flat albedo, emission, transparency (S, 3) and material index (S,) (-1: flat)."""
        slots = [s.material for s in obj.material_slots] or [None]
        orig = getattr(obj, "original", obj)
        corners = self.cycles.get(orig.name_full)
        A, E, T, idx = [], [], [], []
        for m in slots:
            info = self.info(m)
            a, e, t = info.flat()
            use_corner = info.needs_cycles and corners is not None
            if self.mode == "FLAT":
                k = -1
            else:
                albedo = tx.lookup(self.reg.lookup("corner", 0)) if use_corner else info.albedo
                sm = tx.SurfaceMaterial(albedo, info.emission, info.transparency)
                if all(tx.is_constant(x) for x in (sm.albedo, sm.emission, sm.transparency)):
                    k = -1
                else:
                    key = (m.name_full if m else None, use_corner)
                    if key not in self._keys:
                        self._keys[key] = len(self.materials)
                        self.materials.append(sm)
                    k = self._keys[key]
            A.append(a)
            E.append(e)
            T.append(t)
            idx.append(k)
        return np.array(A), np.array(E), np.array(T), np.array(idx, dtype=np.int64)

    def uv_names_of(self, mat_indices):
        """UV map indices the given materials read."""
        out = set()
        for k in set(int(i) for i in mat_indices if i >= 0):
            m = self.materials[k]
            for expr in (m.albedo, m.emission, m.transparency):
                for _, f in expr:
                    for j in f:
                        if self.reg.lookups[j].kind == "image":
                            out.add(self.reg.lookups[j].uv)
        return sorted(out)

    def mesh_uvs(self, mesh, obj_name, loops, uv_indices):
        """{uv index: (n, 3, 2)} corner UVs of ``loops`` (n, 3) from the mesh's UV maps."""
        out = {}
        for u in uv_indices:
            name = self.reg.uv_names[u]
            layer = None
            if name:
                layer = mesh.uv_layers.get(name)
                if layer is None:
                    self.notes.add(f"'{obj_name}' has no UV map '{name}' for its textures: it reads (0, 0)")
            else:
                layer = next((l for l in mesh.uv_layers if l.active_render), None) or (
                    mesh.uv_layers[0] if len(mesh.uv_layers) else None)
                if layer is None:
                    self.notes.add(f"'{obj_name}' has no UV map for its textures: they read at (0, 0)")
            if layer is not None:
                out[u] = meshdata.read(layer.data, "uv", 2).astype(np.float64)[loops]
        return out

    def surfaces(self, tri_material, uv_parts, corner_parts):
        """A textures.Surfaces over all triangles, or None if nothing varies (or mode FLAT)."""
        if self.mode == "FLAT" or not self.materials or not (tri_material >= 0).any():
            return None
        T = len(tri_material)
        U = max(1, len(self.reg.uv_names))
        tri_uv = np.zeros((U, T, 3, 2))
        for start, parts in uv_parts:
            for u, arr in parts.items():
                tri_uv[u, start:start + len(arr)] = arr
        corner = None
        if corner_parts or any(lk.kind == "corner" for lk in self.reg.lookups):
            # (Triangles of objects without Cycles colours never read it: their materials name no corner set.)
            corner = np.zeros((1, T, 3, 3))
            for start, arr in corner_parts:
                corner[0, start:start + len(arr)] = arr
        return tx.Surfaces(self.reg.images, self.reg.lookups, self.materials, tri_material, tri_uv, corner)

    def object_surfaces(self, obj, mesh, loops, mat_index):
        """(flat albedo (n, 3), Surfaces over these n triangles or None) of one object's triangles (n, 3)."""
        A, _, _, idx = self.slots(obj)
        mi = np.clip(mat_index, 0, len(A) - 1)
        tri_mat = idx[mi]
        uvs = self.mesh_uvs(mesh, obj.name, loops, self.uv_names_of(tri_mat))
        orig = getattr(obj, "original", obj)
        cc = self.cycles.get(orig.name_full)
        corner = [(0, cc[loops])] if cc is not None else []
        return A[mi], self.surfaces(tri_mat, [(0, uvs)], corner)


def is_portal(light_data) -> bool:
    """Cycles' Portal flag of an area light (``Light.cycles.is_portal``; False where Cycles' properties are
    absent)."""
    cyc = getattr(light_data, "cycles", None)
    return bool(getattr(cyc, "is_portal", False)) if cyc is not None else False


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
        return PointLight(pos, rgb, float(L.shadow_soft_size), soft, name=obj.name)
    if L.type == "SPOT":
        return SpotLight(pos, down, rgb, float(L.spot_size), float(L.spot_blend), float(L.shadow_soft_size), soft,
                         name=obj.name)
    if L.type == "SUN":
        return SunLight(down, rgb, float(L.angle), name=obj.name)
    if L.type == "AREA":
        sx = float(L.size)
        sy = float(L.size_y) if L.shape in ("RECTANGLE", "ELLIPSE") else sx
        if is_portal(L):
            # Cycles' light portal: not a light, the opening the sun's and the world's photons start on.
            return Portal(pos, M[:3, 0] * sx / 2, M[:3, 1] * sy / 2, down, L.shape, name=obj.name)
        if getattr(L, "spread", math.pi) < math.pi - 1e-6:
            notes.add(f"area light '{obj.name}': spread below 180 degrees is not modelled (treated as 180)")
        return AreaLight(pos, M[:3, 0] * sx / 2, M[:3, 1] * sy / 2, down, rgb, L.shape,
                         bool(getattr(L, "normalize", True)), name=obj.name)
    notes.add(f"light '{obj.name}' of type {L.type} is not supported and is skipped")
    return None


def extract_scene(depsgraph, *, notes: set | None = None, materials: SceneMaterials | None = None) -> Scene:
    """Occluders, emitters, lights and world of the evaluated scene.

    ``materials`` (default: a FULL SceneMaterials without a context, so no Cycles colour bakes) decides how
    material colours are read; with a context and mode FULL, objects whose albedo comes from nodes not
    evaluated here get Cycles' diffuse colour first (the depsgraph is then read again).
    """
    notes = notes if notes is not None else set()
    mats = materials if materials is not None else SceneMaterials("FULL", notes)
    mats.notes = notes
    mats.reg.notes = notes
    if mats.mode == "FULL" and mats.context is not None:
        # The original objects: an instance's evaluated object is valid only while the iteration is on it
        # (a collection instance's copies are freed after; reading them later crashed Blender).
        todo, seen = [], set()
        for inst in depsgraph.object_instances:
            ob = inst.object
            if ob.type == "MESH" and not _hidden_from_render(ob):
                orig = ob.original
                if orig.name_full not in seen:
                    seen.add(orig.name_full)
                    todo.append(orig)
        if any(mats.needs_cycles(o) for o in todo):
            mats.bake_cycles_colors(todo)
            depsgraph = mats.context.evaluated_depsgraph_get()
    tris, alb, emi, trn, tmat, lights, portals = [], [], [], [], [], [], []
    uv_parts, corner_parts = [], []
    n_tri = 0
    for inst in depsgraph.object_instances:
        obj = inst.object
        if _hidden_from_render(obj) or (inst.is_instance and inst.parent is not None
                                          and _hidden_from_render(inst.parent)):
            continue
        M = _matrix(inst.matrix_world)
        if obj.type == "LIGHT":
            light = _light(obj, M, notes)
            if isinstance(light, Portal):
                portals.append(light)
            elif light is not None:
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
            tl, tv, mi = meshdata.loop_triangles(mesh)
            if len(tv) == 0:
                continue
            a, e, t, idx = mats.slots(obj)
            mi = np.clip(mi, 0, len(a) - 1)
            tris.append(meshdata.world_positions(mesh, M)[tv])
            alb.append(a[mi])
            emi.append(e[mi])
            trn.append(t[mi])
            tm = idx[mi]
            tmat.append(tm)
            if (tm >= 0).any():
                uv_parts.append((n_tri, mats.mesh_uvs(mesh, obj.name, tl, mats.uv_names_of(tm))))
                cc = mats.cycles.get(getattr(obj, "original", obj).name_full)
                if cc is not None and len(cc) == len(mesh.loops):
                    corner = cc[tl]
                    corner_parts.append((n_tri, corner))
                    # The flat albedo of Cycles-coloured triangles: the mean of their corners.
                    uses = np.isin(tm, [k for k, m in enumerate(mats.materials)
                                        if any(mats.reg.lookups[j].kind == "corner" for _, f in m.albedo for j in f)])
                    alb[-1][uses] = np.clip(corner[uses].mean(axis=1), 0.0, 1.0)
            n_tri += len(tv)
        finally:
            obj.to_mesh_clear()
    world, wnotes = world_radiance(depsgraph.scene.world)
    notes |= wnotes
    if tris:
        T, A, E, Tr = np.concatenate(tris), np.concatenate(alb), np.concatenate(emi), np.concatenate(trn)
        surfaces = mats.surfaces(np.concatenate(tmat), uv_parts, corner_parts)
    else:
        T, A, E, Tr = np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
        surfaces = None
    if Tr.max(initial=0) > 0 or (surfaces is not None and surfaces.present("transparency").any()):
        notes.add("transparent surfaces (Alpha, Transparent BSDF) let photons and shadow rays through "
                  "with their transparency")
    if portals and not (world.max() > 0 or any(isinstance(L, SunLight) for L in lights)):
        notes.add(f"{len(portals)} portal(s) found, but no sun and no world light: portals only guide the sun's "
                  "and the world's photons, so they change nothing here")
    elif portals:
        notes.add(f"{len(portals)} portal(s): the sun's and the world's photons start on them (an eighth still "
                  "from around the scene, so an opening without a portal gets its light too, more noisily)")
    return Scene(T, A, E, lights=lights, world=world, transparency=Tr, surfaces=surfaces, portals=portals)


def check_bake_objects(objects):
    """Raise ExtractError unless every object is a mesh with faces; shared meshes are refused."""
    if not objects:
        raise ExtractError("nothing selected: select the mesh objects to bake")
    seen = {}
    for obj in objects:
        if obj.type != "MESH":
            kind = obj.type.lower().replace("_", " ")
            article = "an" if kind[:1] in "aeiou" else "a"
            raise ExtractError(f"'{obj.name}' is {article} {kind}, not a mesh: only meshes can be baked")
        if len(obj.data.polygons) == 0:
            raise ExtractError(f"mesh '{obj.name}' has no faces to bake")
        other = seen.get(obj.data.name_full)
        if other is not None:
            raise ExtractError(f"'{obj.name}' and '{other}' share the mesh '{obj.data.name}': "
                               "make it single-user (Object > Relations) to bake both")
        seen[obj.data.name_full] = obj.name


def extract_bake_mesh(obj, depsgraph, materials: SceneMaterials | None = None) -> MeshArrays:
    """World-space arrays of a selected object's evaluated mesh, in its original topology (with the
    albedo at each corner where ``materials`` has textures: COMBINED's)."""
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
        meshdata.check_faces(mesh)
        pos = meshdata.world_positions(mesh, M)
        ed = meshdata.read(mesh.edges, "vertices", 2, np.int32)
        meshdata.check_index(mesh, "edge vertex", ed, len(mesh.vertices), "vertices")
        cv = meshdata.read(mesh.loops, "vertex_index", 1, np.int32)
        ls = meshdata.read(mesh.polygons, "loop_start", 1, np.int32)
        lt = meshdata.read(mesh.polygons, "loop_total", 1, np.int32)
        mi = meshdata.read(mesh.polygons, "material_index", 1, np.int32)
        cn = meshdata.world_corner_normals(mesh, M)
        mats = materials if materials is not None else SceneMaterials("FLAT", set())
        a, _, _, idx = mats.slots(ev)
        mi = np.clip(mi, 0, len(a) - 1)
        face_albedo = a[mi]
        # Each face owns the corners loop_start .. loop_start + loop_total - 1.
        corner_faces = np.empty(C, dtype=np.int64)
        within = np.arange(C) - np.repeat(np.cumsum(lt) - lt, lt)
        corner_faces[np.repeat(ls, lt) + within] = np.repeat(np.arange(F), lt)
        corner_albedo = None
        if (idx[mi] >= 0).any():
            # COMBINED: the albedo at each corner's own UV, as Cycles' vertex bake samples each corner.
            loops = np.repeat(np.arange(C)[:, None], 3, axis=1)
            _, surf = mats.object_surfaces(ev, mesh, loops, mi[corner_faces])
            if surf is not None:
                corner_albedo = face_albedo[corner_faces].copy()
                v = surf.varying("albedo")
                bary = np.tile([1.0, 0.0, 0.0], (int(v.sum()), 1))
                corner_albedo[v] = np.clip(surf.evaluate("albedo", np.nonzero(v)[0], bary), 0.0, 1.0)
        return MeshArrays(obj.name, pos, ed, cv, corner_faces, cn, face_albedo, corner_albedo)
    finally:
        ev.to_mesh_clear()
