# SPDX-License-Identifier: GPL-3.0-or-later
"""The bpy side of the preview picture: camera matrix and triangle arrays of a vertex-colour bake.

The rendering itself (``gpu/preview.py``) takes plain arrays. Colours are what the camera sees of a diffuse
surface, radiance = albedo x E/pi: the baked LIGHTING attribute times the face's albedo (COMBINED is used as
is). Area lights are drawn as emitting quads of their radiance, so the light shows on the ceiling.
"""
from __future__ import annotations

import math

import numpy as np

from . import meshdata
from .extract import _matrix, _slot_colors, _to_world


def camera_matrix(scene, depsgraph, width, height):
    """World-to-clip matrix (row-major math) of the scene camera for a width x height picture."""
    cam = scene.camera
    if cam is None:
        raise ValueError("the scene has no camera")
    view = np.array(cam.matrix_world.inverted(), dtype=np.float64)
    proj = np.array(cam.calc_matrix_camera(depsgraph, x=int(width), y=int(height)), dtype=np.float64)
    return proj @ view


def _attr_corner_colors(mesh, name):
    attr = mesh.color_attributes.get(name)
    if attr is None:
        return None
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    vals = buf.reshape(-1, 4)[:, :3].astype(np.float64)
    if attr.domain == "POINT":
        cv = np.empty(len(mesh.loops), dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", cv)
        return vals[cv]
    return vals


def baked_triangles(objects, depsgraph, attribute, quantity="LIGHTING"):
    """(N, 3) world corners and (N, 3) radiance of the baked objects' triangles."""
    pos, col = [], []
    for obj in objects:
        ev = obj.evaluated_get(depsgraph)
        mesh = ev.to_mesh()
        try:
            cc = _attr_corner_colors(mesh, attribute)
            if cc is None:
                continue
            M = _matrix(ev.matrix_world)
            P = meshdata.world_positions(mesh, M)
            tl, tv, mi = meshdata.loop_triangles(mesh)
            T = len(tl)
            c = cc[tl].reshape(T, 3, 3)
            if quantity == "LIGHTING":
                a, _ = _slot_colors(ev, set())
                c = c * a[np.clip(mi, 0, len(a) - 1)][:, None, :]
            elif quantity == "IRRADIANCE":
                a, _ = _slot_colors(ev, set())
                c = c * a[np.clip(mi, 0, len(a) - 1)][:, None, :] / math.pi
            pos.append(P[tv].reshape(-1, 3))
            col.append(c.reshape(-1, 3))
        finally:
            ev.to_mesh_clear()
    return (np.concatenate(pos) if pos else np.zeros((0, 3)), np.concatenate(col) if col else np.zeros((0, 3)))


def light_quads(depsgraph):
    """Triangles of the area lights (rectangles and squares), coloured with their radiance, slightly clipped."""
    pos, col = [], []
    for inst in depsgraph.object_instances:
        obj = inst.object
        if obj.type != "LIGHT" or obj.data.type != "AREA":
            continue
        L = obj.data
        M = _matrix(inst.matrix_world)
        sx = float(L.size) / 2
        sy = (float(L.size_y) if L.shape in ("RECTANGLE", "ELLIPSE") else float(L.size)) / 2
        q = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], dtype=np.float64)
        w = _to_world(M, q)
        area = max(4 * sx * sy * float(np.linalg.det(M[:3, :3])) ** (2 / 3), 1e-12)
        radiance = np.array(L.color[:3]) * float(L.energy) / (math.pi * area)
        pos.append(w[[0, 1, 2, 0, 2, 3]])
        col.append(np.tile(radiance, (6, 1)))
    return (np.concatenate(pos) if pos else np.zeros((0, 3)), np.concatenate(col) if col else np.zeros((0, 3)))


def write_preview(context, objects, attribute, path, width=640, height=480, quantity="LIGHTING"):
    """Render the scene camera's view of the vertex-colour bake to a PNG; raises PreviewUnavailable without GL."""
    from ..gpu import preview

    depsgraph = context.evaluated_depsgraph_get()
    mvp = camera_matrix(context.scene, depsgraph, width, height)
    P, C = baked_triangles(objects, depsgraph, attribute, quantity)
    exposure = preview.auto_exposure(C)  # from the surfaces, not the light
    LP, LC = light_quads(depsgraph)
    img = preview.render(np.concatenate([P, LP]), np.concatenate([C, LC]), mvp, width, height, exposure=exposure)
    preview.write_png(path, img)
    return img
