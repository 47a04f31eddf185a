# SPDX-License-Identifier: GPL-3.0-or-later
"""Reading Blender mesh data into numpy arrays (``foreach_get``), shared by the extractors."""
from __future__ import annotations

import numpy as np


def read(collection, attr, width=1, dtype=np.float32):
    """``collection.foreach_get(attr)`` as an (n, width) array (or (n,) for width 1)."""
    n = len(collection)
    buf = np.empty(n * width, dtype=dtype)
    collection.foreach_get(attr, buf)
    return buf if width == 1 else buf.reshape(n, width)


def world_positions(mesh, M):
    """Vertex positions in world space, float64."""
    co = read(mesh.vertices, "co", 3).astype(np.float64)
    return co @ M[:3, :3].T + M[:3, 3]


def world_corner_normals(mesh, M):
    """Corner (loop) normals in world space, unit, float64."""
    cn = read(mesh.corner_normals, "vector", 3).astype(np.float64) @ np.linalg.inv(M[:3, :3])
    return cn / np.maximum(np.linalg.norm(cn, axis=1, keepdims=True), 1e-30)


def loop_triangles(mesh):
    """(corner indices (T, 3), vertex indices (T, 3), material index (T,)) of the mesh's loop triangles."""
    mesh.calc_loop_triangles()
    tris = mesh.loop_triangles
    return (read(tris, "loops", 3, np.int32), read(tris, "vertices", 3, np.int32),
            read(tris, "material_index", 1, np.int32))
