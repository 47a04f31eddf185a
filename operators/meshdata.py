# SPDX-License-Identifier: GPL-3.0-or-later
"""Reading Blender mesh data into numpy arrays (``foreach_get``), shared by the extractors.

What is read is checked before it is used (``check_index``, ``world_positions``): a corrupt .blend can hold
indices past the end of their arrays or non-finite coordinates, which would otherwise surface as an
IndexError deep in the bake, or crash Blender in ``calc_loop_triangles`` (issue 24). Such a file is refused
with a CorruptInputError.
"""
from __future__ import annotations

import numpy as np

from ..detp_addon.errors import CorruptInputError

CORRUPT = "the .blend is unreadable or corrupt"


def read(collection, attr, width=1, dtype=np.float32):
    """``collection.foreach_get(attr)`` as an (n, width) array (or (n,) for width 1)."""
    n = len(collection)
    buf = np.empty(n * width, dtype=dtype)
    collection.foreach_get(attr, buf)
    return buf if width == 1 else buf.reshape(n, width)


def check_index(mesh, what, idx, n, of):
    """Refuse ``idx`` unless every entry lies in [0, n) (``what``: which indices; ``of``: of what)."""
    idx = np.asarray(idx)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        bad = int(idx.max()) if idx.max() >= n else int(idx.min())
        raise CorruptInputError(f"mesh '{mesh.name}': {what} index {bad:,} outside its {n:,} {of}: {CORRUPT}")


def check_faces(mesh):
    """The face -> corner -> vertex topology in range (what ``calc_loop_triangles`` trusts)."""
    V, C = len(mesh.vertices), len(mesh.loops)
    ls = read(mesh.polygons, "loop_start", 1, np.int64)
    lt = read(mesh.polygons, "loop_total", 1, np.int64)
    if lt.size and (lt.min() < 3 or ls.min() < 0 or (ls + lt).max() > C):
        raise CorruptInputError(f"mesh '{mesh.name}': faces whose corners run outside its {C:,} corners: "
                                f"{CORRUPT}")
    check_index(mesh, "corner vertex", read(mesh.loops, "vertex_index", 1, np.int64), V, "vertices")
    return ls, lt


def world_positions(mesh, M):
    """Vertex positions in world space, float64 (finite, else a CorruptInputError)."""
    co = read(mesh.vertices, "co", 3).astype(np.float64)
    if not np.isfinite(co).all():
        raise CorruptInputError(f"mesh '{mesh.name}': vertex positions that are not finite numbers: {CORRUPT}")
    return co @ M[:3, :3].T + M[:3, 3]


def normal_matrix(M):
    """The matrix that takes local normals to world normals (up to length): the cofactor matrix of M's 3x3
    part, det(A) A^-T, whose columns are a1 x a2, a2 x a0, a0 x a1, times the sign of det(A). It is the
    inverse transpose wherever that exists, so a mirrored object (a negative scale) keeps its outside, and it
    is defined where A is singular: a zero scale component. A flat grid at scale z = 0 keeps its normal
    (a0 x a1 is the scaled-up z); a face collapsed to a line or a point gets a zero normal, which the discs
    take as degenerate (written as 0, with a warning naming the object). With det(A) = 0 there is no
    orientation to keep, and the normal is the one the world triangles' own winding gives (cof(A)(a x b) =
    (A a) x (A b))."""
    A = np.asarray(M, dtype=np.float64)[:3, :3]
    a0, a1, a2 = A[:, 0], A[:, 1], A[:, 2]
    cof = np.column_stack([np.cross(a1, a2), np.cross(a2, a0), np.cross(a0, a1)])
    return -cof if float(np.dot(a0, cof[:, 0])) < 0 else cof


def world_corner_normals(mesh, M):
    """Corner (loop) normals in world space, unit (zero where the object's scale collapses the face),
    float64."""
    cn = read(mesh.corner_normals, "vector", 3).astype(np.float64) @ normal_matrix(M).T
    ln = np.linalg.norm(cn, axis=1, keepdims=True)
    return np.divide(cn, ln, out=np.zeros_like(cn), where=ln > 1e-30)


def loop_triangles(mesh):
    """(corner indices (T, 3), vertex indices (T, 3), material index (T,)) of the mesh's loop triangles;
    the topology is checked first, and what comes back too."""
    check_faces(mesh)
    mesh.calc_loop_triangles()
    tris = mesh.loop_triangles
    tl, tv = read(tris, "loops", 3, np.int32), read(tris, "vertices", 3, np.int32)
    check_index(mesh, "triangle corner", tl, len(mesh.loops), "corners")
    check_index(mesh, "triangle vertex", tv, len(mesh.vertices), "vertices")
    return tl, tv, read(tris, "material_index", 1, np.int32)
