# SPDX-License-Identifier: GPL-3.0-or-later
"""Estimation discs from mesh arrays: one per vertex, or per corner group.

A vertex whose faces share one normal (smooth shading) gets one disc with that
normal. Where its faces disagree (sharp edges, flat shading, custom normals)
it gets one disc per group of corners with the same normal, and the object's
result goes to the CORNER domain.

Automatic radius (``radius == 0``): r_v = ``radius_scale`` x the mean length of
the edges at the vertex, in world space. The disc then reaches about its
neighbours, so each surface point is covered by a few discs; bias grows as
(r/h)^2 against the distance h to the light (docs/reference.md) and noise falls as
1/r, so a finer mesh gives a sharper, noisier bake at equal photons.

Curvature cap (automatic radius only): r <= R sqrt(b / 0.75), R the local
radius of curvature from the smooth neighbours (1/R = max 2|h|/s^2), b the
``curvature_bias`` target (default 1%): the tangent disc's bias on a curved
surface is about -0.75 (r/R)^2 (measured on the inside and the outside of a
sphere). Flat regions are not affected.

Concave reach: on a concave surface (the inside of a sphere of radius R) the
tangent disc's rim lies about r^2/(2R) behind the surface, and segments that
end on the surface never reach the disc. Each disc gets ``reach`` = 1.5 x the
largest such gap estimated from its smooth neighbours (edge neighbours whose
normal is within 30 degrees): a neighbour at in-plane distance s standing h in
front of the plane gives a gap h (r/s)^2 at the rim, or h (r/s) for r < s,
where the faceted mesh between the two vertices is flat. The estimator carries
segments on by that much (see estimate.py). Flat and convex surfaces get 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DetpError


class DiscError(DetpError):
    """The mesh cannot give discs; the message says why."""


@dataclass
class MeshArrays:
    """World-space mesh data of one baked object."""

    name: str
    positions: np.ndarray  # (V, 3)
    edges: np.ndarray  # (E, 2) int
    corner_verts: np.ndarray  # (C,) int
    corner_faces: np.ndarray  # (C,) int, the polygon of each corner
    corner_normals: np.ndarray  # (C, 3) unit
    face_albedo: np.ndarray  # (F, 3)
    corner_albedo: np.ndarray | None = None  # (C, 3) albedo at each corner (textures), else face_albedo's


@dataclass
class DiscSet:
    name: str
    centers: np.ndarray
    normals: np.ndarray
    radii: np.ndarray
    albedo: np.ndarray  # (M, 3) mean albedo of the disc's corners (Cycles' vertex bake averages its corners)
    domain: str  # 'POINT' or 'CORNER'
    element_to_disc: np.ndarray  # (V,) or (C,), -1 where no disc (loose vertices)
    n_degenerate: int = 0  # discs with no usable normal (radius set to 0)
    reach: np.ndarray | None = None  # (M,) concave carry-on distance, see the module doc
    inward: np.ndarray | None = None  # (M, 3) in-plane direction towards the disc's own faces (0 inside a surface)
    radius_cap: np.ndarray | None = None  # (M,) the curvature cap of an automatic radius (inf: none)
    neighbours: np.ndarray | None = None  # (K, 2) disc pairs across mesh edges with agreeing normals
    # Lightmap texels (texels.py): each texel's UV island (height x width,), -1 empty, and the image's width;
    # the denoise filter's texel grid (denoise.texel_filter). None / 0 for vertex discs.
    texel_island: np.ndarray | None = None
    texel_width: int = 0
    # (M, 2, 4) chords u.xyz + D (D = STRIP_NONE: none) that cut a disc on a cylinder-like surface to a strip
    # along its flat direction (``strip_chords``); None: no disc has one.
    strip: np.ndarray | None = None

    def __len__(self):
        return len(self.radii)


def check_radius(radius):
    """Refuse a disc radius setting that is not a finite number >= 0 (0: automatic)."""
    if radius < 0 or not np.isfinite(radius):
        raise DiscError("the disc radius must be >= 0 (0 = automatic)")


def own_side(inward, scale, rel=1e-6):
    """(M, 3) unit in-plane directions into each disc's own faces (from ``DiscSet.inward``), 0 where
    ``inward`` is shorter than ``rel`` x ``scale`` (a vertex inside its surface, where the faces around it
    cancel, or no data). Shadow rays (direct.py) and disc clipping (clipping.py) take a point on a contact
    line from this side."""
    if inward is None:
        return None
    w = np.asarray(inward, dtype=np.float64)
    ln = np.linalg.norm(w, axis=1)
    ok = ln > rel * np.maximum(np.asarray(scale, dtype=np.float64), 1e-300)
    return np.where(ok[:, None], w / np.where(ok, ln, 1.0)[:, None], 0.0)


def vertex_spacing(positions, edges):
    """Mean length of the edges at each vertex (NaN for vertices with none)."""
    V = len(positions)
    if len(edges) == 0:
        return np.full(V, np.nan)
    ln = np.linalg.norm(positions[edges[:, 0]] - positions[edges[:, 1]], axis=1)
    s = np.bincount(edges[:, 0], ln, V) + np.bincount(edges[:, 1], ln, V)
    k = np.bincount(edges[:, 0], minlength=V) + np.bincount(edges[:, 1], minlength=V)
    with np.errstate(invalid="ignore", divide="ignore"):
        return s / k


REACH_SAFETY = 1.5
SMOOTH_COS = float(np.cos(np.radians(30.0)))


def _smooth_neighbours(positions, edges, vertex_normals, disc_vertex, disc_normals, directions=False):
    """(disc index, height h above the disc's plane, squared in-plane distance s2) per smooth edge neighbour;
    with ``directions``, also the unit in-plane direction to each."""
    M = len(disc_vertex)
    a = np.concatenate([edges[:, 0], edges[:, 1]])
    b = np.concatenate([edges[:, 1], edges[:, 0]])
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    start = np.searchsorted(a, np.arange(len(positions) + 1))
    cnt = (start[1:] - start[:-1])[disc_vertex]
    disc = np.repeat(np.arange(M), cnt)
    k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    nb = b[start[disc_vertex][disc] + k]
    rel = positions[nb] - positions[disc_vertex][disc]
    n = disc_normals[disc]
    h = np.einsum("ij,ij->i", rel, n)
    s2 = np.einsum("ij,ij->i", rel, rel) - h * h
    smooth = np.einsum("ij,ij->i", vertex_normals[nb], n) > SMOOTH_COS
    keep = smooth & (s2 > 1e-24)
    if directions:
        t = rel - h[:, None] * n
        t /= np.sqrt(np.maximum(s2, 1e-300))[:, None]
        return disc[keep], h[keep], s2[keep], t[keep]
    return disc[keep], h[keep], s2[keep]


STRIP_NONE = 1e30  # clipping.NO_CLIP
STRIP_RATIO = 16.0  # a disc is cut to a strip where the curvature across is this many times that along
STRIP_PERP = 0.5  # neighbours within 60 degrees of the across direction's normal (|t.t1| < this) are "along"


def strip_chords(positions, edges, vertex_normals, disc_vertex, disc_normals, radii, bias):
    """Discs on a cylinder-like surface (a smooth column, a pipe: curved across, flat along) as strips.

    The curvature cap (``build_discs``) shrinks a disc to R sqrt(bias / 0.75) in every direction, R the
    radius of curvature across: on a low-poly column of 0.12 m radius and 0.46 m tall faces, 1.3 cm discs
    against 0.26 m of spacing, a 20th of the faces' extent along it, so a vertex sees a few crossings (the
    column read +13% with vertices 8x Cycles at 1 M photons, 4.6x at 8 M: bench/user_scenes.py ``through``).
    Where the curvature along (k2, over the neighbours within 30 degrees of the perpendicular to the most
    curved direction t1) is under 1/STRIP_RATIO of that across (k1), the disc keeps its spacing's radius
    (capped by k2) and two chords at +-R1 sqrt(bias / 0.75) across cut it to a strip, so the curvature bias
    across stays what the cap held it to while the area grows by about the ratio of the two. Returns
    (radii, chords (M, 2, 4) or None)."""
    M = len(disc_vertex)
    if len(edges) == 0 or M == 0:
        return radii, None
    disc, h, s2, t = _smooth_neighbours(positions, edges, vertex_normals, disc_vertex, disc_normals, True)
    if len(disc) == 0:
        return radii, None
    k = 2.0 * np.abs(h) / s2
    order = np.lexsort((k, disc))  # per disc, the most curved neighbour last
    last = np.r_[disc[order][1:] != disc[order][:-1], True]
    k1, t1 = np.zeros(M), np.zeros((M, 3))
    k1[disc[order][last]] = k[order][last]
    t1[disc[order][last]] = t[order][last]
    perp = np.abs(np.einsum("ij,ij->i", t, t1[disc])) < STRIP_PERP
    k2 = np.full(M, -1.0)  # -1: no neighbour along (no strip)
    np.maximum.at(k2, disc[perp], k[perp])
    scale = np.sqrt(bias / CURVATURE_BIAS_COEFF)
    w = scale / np.maximum(k1, 1e-300)
    along = np.where(k2 > 0, scale / np.maximum(k2, 1e-300), np.inf)
    r = np.minimum(radii, along)
    use = (k1 > 0) & (k2 >= 0) & (k2 * STRIP_RATIO <= k1) & (r > 2.0 * w)
    if not use.any():
        return radii, None
    chords = np.zeros((M, 2, 4))
    chords[..., 3] = STRIP_NONE
    chords[use, 0, :3], chords[use, 1, :3] = t1[use], -t1[use]
    chords[use, :, 3] = w[use, None]
    return np.where(use, r, radii), chords


def curvature(positions, edges, vertex_normals, disc_vertex, disc_normals):
    """Largest normal curvature 1/R per disc, 2|h|/s^2 over its smooth neighbours (0 on flat surfaces)."""
    M = len(disc_vertex)
    out = np.zeros(M)
    if len(edges) == 0 or M == 0:
        return out
    disc, h, s2 = _smooth_neighbours(positions, edges, vertex_normals, disc_vertex, disc_normals)
    np.maximum.at(out, disc, 2.0 * np.abs(h) / s2)
    return out


def concave_reach(positions, edges, vertex_normals, disc_vertex, disc_normals, radii):
    """Per-disc gap between a concave surface and the disc's rim (see the module doc)."""
    M = len(disc_vertex)
    if len(edges) == 0 or M == 0:
        return np.zeros(M)
    disc, h, s2 = _smooth_neighbours(positions, edges, vertex_normals, disc_vertex, disc_normals)
    ok = h > 0
    gap = np.zeros(len(h))
    # Between a vertex and its neighbours the mesh is flat (the gap grows
    # linearly); past them it follows the curvature (quadratically).
    q = radii[disc[ok]] / np.sqrt(s2[ok])
    gap[ok] = h[ok] * np.maximum(q, q * q)
    out = np.zeros(M)
    np.maximum.at(out, disc, gap)
    return REACH_SAFETY * out


def corner_groups(cv, cn):
    """(unit corner normals, (C, 4) keys): corners of one vertex and one normal share a key, and a disc."""
    ln = np.linalg.norm(cn, axis=1)
    bad_n = ~np.isfinite(ln) | (ln < 0.5)
    cn = np.where(bad_n[:, None], 0.0, cn / np.where(bad_n, 1.0, ln)[:, None])
    q = np.round(cn * 2e4).astype(np.int64)
    return cn, np.column_stack([cv, q])


def unique_rows(key):
    """(first, inverse, count) of the distinct rows of an int (C, K) array: ``np.unique(key, axis=0,
    return_index=True, return_inverse=True)``'s index and inverse bit for bit (rows in lexicographic order,
    each one's first occurrence), by a stable lexsort of the columns: np.unique sorts the rows as structured
    values, three times slower on a mesh's corners (3.0 against 1.0 ms on 4,600 corners)."""
    key = np.asarray(key)
    if len(key) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    order = np.lexsort(key.T[::-1])
    s = key[order]
    new = np.empty(len(s), bool)
    new[0] = True
    np.any(s[1:] != s[:-1], axis=1, out=new[1:])
    inv = np.empty(len(s), np.int64)
    inv[order] = np.cumsum(new) - 1
    return order[new], inv, int(new.sum())


def disc_count(mesh: MeshArrays) -> int:
    """How many discs build_discs makes of ``mesh`` (one per corner group: a vertex per normal of its faces),
    without making them: what a vertex bake holds (memory_budget.check_discs)."""
    cv = np.asarray(mesh.corner_verts, dtype=np.int64)
    if len(cv) == 0:
        return 0
    _, key = corner_groups(cv, np.asarray(mesh.corner_normals, dtype=np.float64))
    return unique_rows(key)[2]


CURVATURE_BIAS_COEFF = 0.75  # relative bias ~ -0.75 (r/R)^2 on a sphere, inside and out (measured, tests)


def build_discs(mesh: MeshArrays, radius: float = 0.0, radius_scale: float = 1.0,
                curvature_bias: float = 0.01, grow_cap: float = np.inf) -> DiscSet:
    """Discs of a mesh. With the automatic radius, ``curvature_bias`` > 0 caps r at R sqrt(bias / 0.75),
    R the local radius of curvature, so that the curvature bias stays under that target. A
    ``radius_scale`` over 1 grows the spacing's radius at most to ``grow_cap`` (never below the spacing)."""
    P = np.asarray(mesh.positions, dtype=np.float64)
    cv = np.asarray(mesh.corner_verts, dtype=np.int64)
    cn = np.asarray(mesh.corner_normals, dtype=np.float64)
    if len(P) == 0 or len(cv) == 0:
        raise DiscError(f"mesh '{mesh.name}' has no faces to bake")
    if not np.all(np.isfinite(P)):
        raise DiscError(f"mesh '{mesh.name}' has NaN or infinite vertex coordinates")
    check_radius(radius)
    cn, key = corner_groups(cv, cn)
    first, inv, _ = unique_rows(key)
    G = len(first)
    gv = cv[first]
    nsum = np.zeros((G, 3))
    np.add.at(nsum, inv, cn)
    nl = np.linalg.norm(nsum, axis=1)
    degenerate = nl < 1e-12
    normals = np.where(degenerate[:, None], np.array([0.0, 0.0, 1.0]), nsum / np.where(degenerate, 1.0, nl)[:, None])
    fa = (np.asarray(mesh.face_albedo, dtype=np.float64)[np.asarray(mesh.corner_faces, dtype=np.int64)]
          if mesh.corner_albedo is None else np.asarray(mesh.corner_albedo, dtype=np.float64).reshape(-1, 3))
    cnt = np.bincount(inv, minlength=G).astype(np.float64)
    albedo = np.stack([np.bincount(inv, fa[:, k], G) for k in range(3)], axis=1) / cnt[:, None]
    if radius > 0:
        radii = np.full(G, float(radius))
    else:
        sp = vertex_spacing(P, np.asarray(mesh.edges, dtype=np.int64).reshape(-1, 2))
        fallback = np.nanmedian(sp) if np.any(np.isfinite(sp)) else 0.0
        sp = np.where(np.isfinite(sp) & (sp > 0), sp, fallback)
        radii = radius_scale * sp[gv]
        if radius_scale > 1:
            radii = np.maximum(sp[gv], np.minimum(radii, grow_cap))
    radii = np.where(degenerate, 0.0, radii)
    vn = np.zeros((len(P), 3))
    np.add.at(vn, cv, cn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    cap = strip = None
    if radius <= 0 and curvature_bias > 0:
        E2 = np.asarray(mesh.edges, dtype=np.int64).reshape(-1, 2)
        k = curvature(P, E2, vn, gv, normals)
        cap = np.sqrt(curvature_bias / CURVATURE_BIAS_COEFF) / np.maximum(k, 1e-300)
        wide, strip = strip_chords(P, E2, vn, gv, normals, radii, curvature_bias)
        radii = np.minimum(radii, cap)
        if strip is not None:
            on = strip[:, 0, 3] < STRIP_NONE
            radii = np.where(on & ~degenerate, wide, radii)
            cap = np.where(on, radii, cap)
    reach = concave_reach(P, np.asarray(mesh.edges, dtype=np.int64).reshape(-1, 2), vn, gv, normals, radii)
    # Towards the disc's own faces: mean of (face centroid - vertex) over the group's corners, in the plane.
    cf = np.asarray(mesh.corner_faces, dtype=np.int64)
    F = int(cf.max()) + 1
    fc = np.stack([np.bincount(cf, P[cv, k], F) for k in range(3)], axis=1) / np.maximum(
        np.bincount(cf, minlength=F), 1)[:, None]
    off = fc[cf] - P[cv]
    inward = np.stack([np.bincount(inv, off[:, k], G) for k in range(3)], axis=1) / cnt[:, None]
    inward -= np.einsum("ij,ij->i", inward, normals)[:, None] * normals
    used = np.unique(cv)
    if G == len(used):
        v2d = np.full(len(P), -1, dtype=np.int64)
        v2d[gv] = np.arange(G)
        domain, e2d = "POINT", v2d
    else:
        domain, e2d = "CORNER", inv.astype(np.int64)
    pairs = disc_neighbours(gv, normals, np.asarray(mesh.edges, dtype=np.int64).reshape(-1, 2))
    return DiscSet(mesh.name, P[gv], normals, radii, albedo, domain, e2d, int(degenerate.sum()), reach, inward,
                   cap, pairs, strip=strip)


def disc_neighbours(gv, normals, edges, min_cos=0.9):
    """(K, 2) pairs of discs on the two ends of a mesh edge whose normals agree (cos > ``min_cos``).

    ``gv`` is each disc's vertex; a vertex with several discs (corner groups at a sharp edge) pairs each
    with those of the neighbour that face the same way.
    """
    if len(edges) == 0 or len(gv) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    V = int(max(gv.max(), edges.max())) + 1
    order = np.argsort(gv, kind="stable")
    cnt = np.bincount(gv, minlength=V)
    start = np.concatenate([[0], np.cumsum(cnt)])
    a, b = edges[:, 0], edges[:, 1]
    na, nb = cnt[a], cnt[b]
    m = na * nb
    e = np.repeat(np.arange(len(edges)), m)
    k = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
    ia = order[start[a[e]] + k // nb[e]]
    ib = order[start[b[e]] + k % nb[e]]
    keep = np.einsum("ij,ij->i", normals[ia], normals[ib]) > min_cos
    return np.stack([ia[keep], ib[keep]], axis=1)


def corner_offsets(mesh: MeshArrays, ds: DiscSet, K: int = 8) -> np.ndarray:
    """(M, K, 3) each disc's corners' face centroids from its vertex, in its plane (0 past a disc's corners;
    at most K per disc, the first by corner order): which side of a surface through the vertex each of
    its faces lies on (clipping.clip_discs' ``offsets``), as Cycles shades each corner a hair inside its face."""
    P = np.asarray(mesh.positions, dtype=np.float64)
    cv = np.asarray(mesh.corner_verts, dtype=np.int64)
    cf = np.asarray(mesh.corner_faces, dtype=np.int64)
    out = np.zeros((len(ds), K, 3))
    if len(cv) == 0 or len(ds) == 0:
        return out
    F = int(cf.max()) + 1
    fc = np.stack([np.bincount(cf, P[cv, k], F) for k in range(3)], axis=1) / np.maximum(
        np.bincount(cf, minlength=F), 1)[:, None]
    off = fc[cf] - P[cv]
    g = ds.element_to_disc[cv] if ds.domain == "POINT" else np.asarray(ds.element_to_disc, dtype=np.int64)
    ok = g >= 0
    g, off = g[ok], off[ok]
    order = np.argsort(g, kind="stable")
    g, off = g[order], off[order]
    start = np.concatenate([[0], np.cumsum(np.bincount(g, minlength=len(ds)))])
    rank = np.arange(len(g)) - start[g]
    keep = rank < K
    n = np.asarray(ds.normals, dtype=np.float64)[g[keep]]
    o = off[keep]
    out[g[keep], rank[keep]] = o - np.einsum("ij,ij->i", o, n)[:, None] * n
    return out
