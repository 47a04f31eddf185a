# SPDX-License-Identifier: GPL-3.0-or-later
"""Discs on coincident surfaces: where two faces lie in one plane over the same place (issue 23).

The disc clipping (clipping.py) probes in the disc's plane, just above its surface, so it sees what meets or
crosses the disc, never what lies *in* it: a box standing exactly on a floor (its bottom face on the floor),
roof slabs that overlap in one plane, a face duplicated. There a photon that ends on the other face is
counted as if it ended on the disc's own, and which surface's light such a point should take is not defined
(Cycles' own bake of the floor under the box reads 0, the occluding face at distance 0). The bake's expected
error covers none of that, so ``bake()`` warns, naming the objects, with the count of such discs.

A disc is *coincident* when one of six points near its centre (1e-3 r along six in-plane directions
60 degrees apart, at an angle no mesh is built on) lies inside two or more triangles of the scene that lie
in the disc's plane (within ``PLANE_TOL`` r, normals within ``COS_TOL``). A point near a vertex lies inside
exactly one of its own surface's triangles, which tile the surface around it, so a count of two needs
another face there. Only the discs whose centre lies where a pair's two triangles' boxes meet are tested at
all (``_near_overlaps``); their points meet the pairs' triangles in a uniform grid over the triangles
(``_BoxGrid``, cells a quarter of the median triangle): each point is tested against the triangles listed in
its own cell, in chunks. Both sets are exact whatever the cell size; the cells only set the cost.

The pairs are found once a bake (the tracer's cover table keeps them: ``PhotonTracer.coincident_pairs``), and
cheaply where there are none: candidates must share a plane (an offset chain, not just a normal: a floor's
triangles never meet the ceiling's over it), and a pair whose 2D boxes only touch (a mesh's neighbours, nearly
all candidates) is dropped before the exact overlap test where both triangles are sound (``_sound``), so the
test's answer there is known. The Cornell box's 15,016 triangles: 0.07-0.08 s of CPU against 0.25-0.33 s,
and 0.04-0.06 s of wall time since the keys and box tests went per column (2026-12-25), the same 3,008 pairs
in the same order (tests/test_coincident_pairs.py checks the pairs against every pair
tested).
"""
from __future__ import annotations

import numpy as np

from .cache_keys import arrays_key
from .grid import stable_order
from .memo import MEMO, cached
from .sampling import orthonormal_basis

NUDGE = 1e-3  # x r: the test points' distance from the centre
NPOINTS = 6  # test points per disc, 60 degrees apart (so one falls inside any corner of the surface over 60)
PLANE_TOL = 1e-3  # x r: a face this close to the disc's plane lies in it
COS_TOL = 1e-4  # 1 - |n_face . n_disc| below this: the same plane
MAX_PAIRS = 1 << 22  # (triangle, point) candidate pairs per chunk
SCENE_TOL = 1e-6  # x the scene's size: two triangles this close to one plane share it
INSIDE_EPS = 1e-9  # barycentric (and relative orientation) margin: shared edges and vertices do not overlap


def _extent(tri):
    """The largest side of the triangles' (T, 3, 3) bounding box (np.ptp over axis 0 of their vertices, a
    coordinate at a time: the same value, several times faster)."""
    v = tri.reshape(-1, 3)
    return max(float(v[:, k].max()) - float(v[:, k].min()) for k in range(3))


def _unit_normals(tri):
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fl = np.linalg.norm(fn, axis=1)
    return np.divide(fn, fl[:, None], out=np.zeros_like(fn), where=fl[:, None] > 0), fl > 0


def _strictly_inside(p, a, b, c):
    """(K,) bool: 2D points p (K, 2) strictly inside triangles (a, b, c) (K, 2) each, by INSIDE_EPS."""
    e1, e2, w = b - a, c - a, p - a
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    u = (w[:, 0] * e2[:, 1] - w[:, 1] * e2[:, 0]) / den
    v = (e1[:, 0] * w[:, 1] - e1[:, 1] * w[:, 0]) / den
    return (u > INSIDE_EPS) & (v > INSIDE_EPS) & (u + v < 1 - INSIDE_EPS)


def _cross2(o, a, b):
    return (a[:, 0] - o[:, 0]) * (b[:, 1] - o[:, 1]) - (a[:, 1] - o[:, 1]) * (b[:, 0] - o[:, 0])


def _overlap_2d(A, B):
    """(K,) bool: 2D triangles A, B (K, 3, 2) overlap with positive area (a vertex or the centroid of one
    strictly inside the other, or two edges crossing properly); edge- or vertex-sharing neighbours do not."""
    hit = np.zeros(len(A), bool)
    for X, Y in ((A, B), (B, A)):
        for q in (X[:, 0], X[:, 1], X[:, 2], X.mean(axis=1)):
            hit |= _strictly_inside(q, Y[:, 0], Y[:, 1], Y[:, 2])
    # The pair's extent (np.ptp over its six vertices, as a chain of elementwise max/min: the same values).
    hi = np.maximum(np.maximum(np.maximum(A[:, 0], A[:, 1]), np.maximum(A[:, 2], B[:, 0])),
                    np.maximum(B[:, 1], B[:, 2]))
    lo = np.minimum(np.minimum(np.minimum(A[:, 0], A[:, 1]), np.minimum(A[:, 2], B[:, 0])),
                    np.minimum(B[:, 1], B[:, 2]))
    scale = np.maximum(np.maximum(hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1]), 1e-300) ** 2
    for i in range(3):
        p1, p2 = A[:, i], A[:, (i + 1) % 3]
        for j in range(3):
            q1, q2 = B[:, j], B[:, (j + 1) % 3]
            d1, d2 = _cross2(p1, p2, q1), _cross2(p1, p2, q2)
            d3, d4 = _cross2(q1, q2, p1), _cross2(q1, q2, p2)
            tol = INSIDE_EPS * scale
            hit |= (((d1 > tol) & (d2 < -tol)) | ((d1 < -tol) & (d2 > tol))) & \
                   (((d3 > tol) & (d4 < -tol)) | ((d3 < -tol) & (d4 > tol)))
    return hit


SOUND_SHAPE = 1e-2  # twice the area over the longest edge squared, at least: a triangle not a sliver
SOUND_REACH = 1e3  # its farthest coordinate from the origin over its longest edge, at most


def _sound(tri, fn):
    """(T,) bool: triangles on which _overlap_2d's barycentric tests err by far less than INSIDE_EPS (about
    1e-16 x SOUND_REACH / SOUND_SHAPE): not slivers, not tiny far from the origin."""
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
    l2 = (e * e).sum(axis=2).max(axis=1)
    area2 = np.abs((np.cross(e[:, 0], -e[:, 2]) * fn).sum(axis=1))
    reach = np.abs(tri).max(axis=(1, 2))
    return (area2 >= SOUND_SHAPE * l2) & (reach * reach <= SOUND_REACH ** 2 * l2) & (l2 > 0)


_PAIRS = MEMO.space("coincident.pairs")  # a scene's pairs, kept for its next bake (memo.cached)


def coincident_pairs(triangles, tol=None):
    """(I, J) int arrays, I < J: the pairs of ``triangles`` (T, 3, 3) that lie in one plane (their vertices
    within ``tol``, default SCENE_TOL x the scene's size, of each other's plane; normals parallel or opposite
    within 1e-4) and overlap there with positive area. Candidates share a cell of a 2D grid per normal
    (cells of about the median triangle's size, coarser where a few large triangles would fill too many).

    Kept (memo.cached, keyed by the triangles' bytes and ``tol``) for the scene's next bake: they read only the
    triangles, and a bake of 15,016 triangles (the Cornell box) spent 0.12 s of CPU finding them each time."""
    tri = np.ascontiguousarray(np.asarray(triangles, np.float64).reshape(-1, 3, 3))
    key = arrays_key(tri, prefix=repr(None if tol is None else float(tol)).encode())
    return cached(_PAIRS, key, lambda: _coincident_pairs(tri, tol))


def _coincident_pairs(tri, tol=None):
    """coincident_pairs, computed."""
    T = len(tri)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if T < 2:
        return empty
    fn, ok = _unit_normals(tri)
    if tol is None:
        tol = SCENE_TOL * float(max(_extent(tri), 1e-300))
    big = np.argmax(np.abs(fn), axis=1)
    nc = fn * np.where(fn[np.arange(T), big] < 0, -1.0, 1.0)[:, None]  # one sign per plane
    nkey = np.round(nc / 1e-4).astype(np.int64)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        return empty
    sound = _sound(tri, fn)
    # The normals' keys as one integer each, in the rows' lexicographic order (np.unique over rows, axis=0,
    # cost 13 ms of the Cornell box's 15,016 triangles): components in [-1e4, 1e4], mixed radix 20,001.
    kq = nkey[idx] + 10_000
    _, g = np.unique((kq[:, 0] * 20_001 + kq[:, 1]) * 20_001 + kq[:, 2], return_inverse=True)
    g = g.reshape(-1)
    out_i, out_j = [], []
    for gi in np.flatnonzero(np.bincount(g) >= 2):
        m = idx[g == gi]
        nm = nc[m].mean(axis=0)
        nm /= np.linalg.norm(nm)
        a = np.cross(nm, [1.0, 0.0, 0.0] if abs(nm[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(nm, a)
        uv = np.stack([tri[m] @ a, tri[m] @ b], axis=-1)  # (k, 3, 2)
        off = (tri[m] @ nm).mean(axis=1)
        # The planes (offsets chained by gaps of at most tol): two triangles within tol of each other's offset
        # are in one (every gap between them is at most their difference), so candidates need only meet
        # within a plane (a floor's triangles never meet the ceiling's over it).
        so = np.argsort(off, kind="stable")
        plane = np.empty(len(m), np.int64)
        plane[so] = np.concatenate([[0], np.cumsum(np.diff(off[so]) > tol)])
        if plane[so[-1]] == len(m) - 1:  # every triangle alone in its plane: no pair
            continue
        # (elementwise over the three vertices: the same values as min/max(axis=1), in a fifth of the time)
        lo2 = np.minimum(np.minimum(uv[:, 0], uv[:, 1]), uv[:, 2])
        hi2 = np.maximum(np.maximum(uv[:, 0], uv[:, 1]), uv[:, 2])
        h = float(max(np.median((hi2 - lo2).max(axis=1)), 1e-300))
        base = lo2.min(axis=0)
        while True:
            c0 = np.floor((lo2 - base) / h).astype(np.int64)
            c1 = np.floor((hi2 - base) / h).astype(np.int64)
            span = c1 - c0 + 1
            per = span.prod(axis=1)
            if per.sum() <= 16 * len(m) + (1 << 16):
                break
            h *= 2.0
        res_y = int(c1[:, 1].max()) + 1
        n_cells = (int(c1[:, 0].max()) + 1) * res_y
        of = np.repeat(np.arange(len(m)), per)
        k = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
        cell = plane[of] * n_cells + (c0[of, 0] + k // span[of, 1]) * res_y + c0[of, 1] + k % span[of, 1]
        order = np.lexsort((of, cell))
        cell, of = cell[order], of[order]
        start = np.searchsorted(cell, cell, side="left")
        end = np.searchsorted(cell, cell, side="right")
        pos = np.arange(len(cell))
        cnt = end - pos - 1  # the later entries of the same cell
        pi = np.repeat(of, cnt)
        pj = of[np.repeat(pos + 1, cnt) + np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)]
        # Pairs whose boxes only touch (a mesh's neighbours) cannot overlap, and _overlap_2d says so where
        # both triangles are well shaped and well conditioned (its barycentric tests then err by far less
        # than INSIDE_EPS); only the others are tested (dropped before the pairs are made unique: the same set).
        snd = sound[m]
        sep = np.zeros(len(pi), bool)
        for k in range(2):  # (per column: an (n, 2) comparison and any(axis=1) cost 3x as much)
            lo_k, hi_k = lo2[:, k], hi2[:, k]
            sep |= np.take(lo_k, pj) >= np.take(hi_k, pi)
            sep |= np.take(lo_k, pi) >= np.take(hi_k, pj)
        keep = ~(sep & snd[pi] & snd[pj])
        pi, pj = pi[keep], pj[keep]
        if not len(pi):
            continue
        lo_ij, hi_ij = np.minimum(pi, pj), np.maximum(pi, pj)
        key = np.unique(lo_ij * len(m) + hi_ij)
        pi, pj = key // len(m), key % len(m)
        pi, pj = pi[pi != pj], pj[pi != pj]
        near = np.abs(off[pi] - off[pj]) <= tol
        # Every vertex of each within tol of the other's plane (normals within 1e-4 and a common offset).
        near &= (np.abs((tri[m][pj] - tri[m][pi][:, :1]) @ nm) <= tol + 1e-4 * h * 4).all(axis=1)
        pi, pj = pi[near], pj[near]
        if not len(pi):
            continue
        ov = _overlap_2d(uv[pi], uv[pj])
        out_i.append(m[pi[ov]])
        out_j.append(m[pj[ov]])
    if not out_i:
        return empty
    I, J = np.concatenate(out_i), np.concatenate(out_j)
    return np.minimum(I, J), np.maximum(I, J)


class _BoxGrid:
    """A uniform 3D grid over boxes (B, 3) ``lo`` .. ``hi``: cells of side ``h`` (at least the boxes' reach
    over 2^20, so the cell keys fit int64; doubled while the (cell, box) entries pass 16 B + 65,536), each box
    listed in every cell it covers, the entries sorted by cell. A point inside a box lies in one of its cells
    (floor is monotone), so ``lookup`` gives every box that can hold it."""

    def __init__(self, lo, hi, h):
        self.g0 = lo.min(axis=0)
        top = hi.max(axis=0)
        h = float(max(h, float((top - self.g0).max()) * 2.0 ** -20, 1e-300))
        while True:
            res = np.floor((top - self.g0) / h).astype(np.int64) + 1
            blo = np.floor((lo - self.g0) / h).astype(np.int64)
            span = np.floor((hi - self.g0) / h).astype(np.int64) - blo + 1
            per = span.prod(axis=1)
            if per.sum() <= 16 * len(lo) + (1 << 16):
                break
            h *= 2.0
        self.h, self.res = h, res
        bi = np.repeat(np.arange(len(lo)), per)
        k = np.arange(len(bi)) - np.repeat(np.cumsum(per) - per, per)
        sy, sz = span[bi, 1], span[bi, 2]
        key = ((blo[bi, 0] + k // (sy * sz)) * res[1] + blo[bi, 1] + (k // sz) % sy) * res[2] + blo[bi, 2] + k % sz
        order = stable_order(key)
        self.key, self.box = key[order], bi[order]

    def lookup(self, p):
        """(first, count): each point's run of entries (``self.box[first:first + count]``), count 0 for the
        points outside the grid."""
        ip = np.floor((np.asarray(p, np.float64) - self.g0) / self.h)
        inside = ((ip >= 0) & (ip < self.res)).all(axis=1)
        ip = np.where(inside[:, None], ip, 0.0).astype(np.int64)
        key = (ip[:, 0] * self.res[1] + ip[:, 1]) * self.res[2] + ip[:, 2]
        first = np.searchsorted(self.key, key, side="left")
        return first, np.where(inside, np.searchsorted(self.key, key, side="right") - first, 0)

    def pairs(self, p, chunk):
        """(point, box) index arrays: each of the points p with every box listed in its cell, point by point,
        at most ``chunk`` pairs at a time (a point's own boxes never split; bounded memory)."""
        first, cnt = self.lookup(p)
        rows = np.flatnonzero(cnt > 0)
        first, cnt = first[rows], cnt[rows]
        cum = np.cumsum(cnt)
        start = 0
        while start < len(rows):
            base = cum[start - 1] if start else 0
            stop = max(start + 1, int(np.searchsorted(cum, base + chunk, side="right")))
            c = cnt[start:stop]
            yield (np.repeat(rows[start:stop], c),
                   self.box[np.repeat(first[start:stop], c) + np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)])
            start = stop


def _points_in_two(centers, normals, radii, triangles):
    """((M, NPOINTS) bool, (M, NPOINTS, 3)): which of each disc's test points lie inside two or more of
    ``triangles`` (T, 3, 3) that lie in its plane, and the unit in-plane directions to them.

    The triangles are listed in a uniform grid of cells about their median size (coarser where a few large
    ones would fill too many); each point is tested against the triangles of its own cell, in chunks of
    points. (A grid over the points instead costs every empty cell a large triangle covers: a minute on a
    lightmap's texels under a box.)"""
    c = np.asarray(centers, np.float64)
    n = np.asarray(normals, np.float64)
    r = np.asarray(radii, np.float64)
    tri = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    M = len(c)
    t1, t2 = orthonormal_basis(n)
    ang = 0.3 + np.arange(NPOINTS) * 2.0 * np.pi / NPOINTS
    dirs = np.cos(ang)[None, :, None] * t1[:, None, :] + np.sin(ang)[None, :, None] * t2[:, None, :]
    cov = np.zeros((M, NPOINTS), bool)
    ok = np.isfinite(r) & (r > 0)
    if not ok.any() or len(tri) == 0:
        return cov, dirs
    pts, owner = [], []
    for k in range(NPOINTS):
        pts.append(c + (NUDGE * r)[:, None] * dirs[:, k])
        owner.append(np.arange(M) * NPOINTS + k)
    P = np.concatenate(pts)[np.tile(ok, NPOINTS)]
    own = np.concatenate(owner)[np.tile(ok, NPOINTS)]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    fn = np.cross(e1, e2)
    fl = np.linalg.norm(fn, axis=1)
    keep = fl > 0
    tri, e1, e2, fn = tri[keep], e1[keep], e2[keep], fn[keep] / fl[keep, None]
    if len(tri) == 0:
        return cov, dirs
    tol = PLANE_TOL * float(r[ok].max())
    tlo, thi = tri.min(axis=1) - tol, tri.max(axis=1) + tol
    # Cells a quarter of the median triangle: a point's cell then lists about a third of the triangles a
    # median-sized cell does (where a mesh's triangles tile a surface, each box spans 2 x 2 such cells; 18
    # candidates a point on a lightmap's texels under a box, 6 at a quarter), at 25 entries a triangle.
    grid = _BoxGrid(tlo, thi, float(np.median((thi - tlo).max(axis=1))) / 4.0)
    d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    den = d00 * d11 - d01 * d01
    nd = n[own // NPOINTS]
    rr = r[own // NPOINTS]
    count = np.zeros(len(P), np.int64)
    Pc, v0c, fnc, ndc = (np.ascontiguousarray(x.T) for x in (P, tri[:, 0], fn, nd))
    e1c, e2c = np.ascontiguousarray(e1.T), np.ascontiguousarray(e2.T)
    for j, pt in grid.pairs(P, MAX_PAIRS):  # (test point, triangle) candidates
        # A column at a time (the same sums, in the same order, as over (n, 3) rows, at a third of the cost).
        w = [np.take(Pc[k], j) - np.take(v0c[k], pt) for k in range(3)]
        fk = [np.take(fnc[k], pt) for k in range(3)]
        dist = np.abs(w[0] * fk[0] + w[1] * fk[1] + w[2] * fk[2])
        ndj = [np.take(ndc[k], j) for k in range(3)]
        same = (dist <= PLANE_TOL * np.take(rr, j)) & (
            1.0 - np.abs(fk[0] * ndj[0] + fk[1] * ndj[1] + fk[2] * ndj[2]) <= COS_TOL)
        n_same = int(np.count_nonzero(same))
        if not n_same:
            continue
        if n_same < len(j) // 2:  # compacted only where few pass (on coincident faces nearly all do)
            keep = np.flatnonzero(same)
            j, pt, w, same = j[keep], pt[keep], [x[keep] for x in w], None
        a1 = [np.take(e1c[k], pt) for k in range(3)]
        a2 = [np.take(e2c[k], pt) for k in range(3)]
        d20 = w[0] * a1[0] + w[1] * a1[1] + w[2] * a1[2]
        d21 = w[0] * a2[0] + w[1] * a2[1] + w[2] * a2[2]
        v = (d11[pt] * d20 - d01[pt] * d21) / den[pt]
        u = (d00[pt] * d21 - d01[pt] * d20) / den[pt]
        inside = (v > 0) & (u > 0) & (u + v < 1)
        if same is not None:
            inside &= same
        count += np.bincount(j[inside], minlength=len(P))
    cov.reshape(-1)[own[count >= 2]] = True
    return cov, dirs


def _near_overlaps(centers, radii, tri, I, J):
    """(M,) bool: the discs whose centre lies in the box where a pair's two triangles' boxes meet, grown by
    the test points' reach and the plane tolerances: only these can have a test point inside both of a
    pair (any two triangles a point lies strictly inside, coplanar, overlap, so they are a pair)."""
    c = np.asarray(centers, np.float64)
    r = np.asarray(radii, np.float64)
    ok = np.isfinite(r)
    rmax = float(r[ok].max()) if ok.any() else 0.0
    size = _extent(tri) if len(tri) else 0.0
    grow = 4.0 * (NUDGE + PLANE_TOL) * rmax + 4.0 * SCENE_TOL * size
    lo = np.maximum(tri[I].min(axis=1), tri[J].min(axis=1)) - grow
    hi = np.minimum(tri[I].max(axis=1), tri[J].max(axis=1)) + grow
    near = np.zeros(len(c), bool)
    valid = (lo <= hi).all(axis=1)  # boxes where the two triangles' boxes do not meet hold nothing
    lo, hi = lo[valid], hi[valid]
    if not len(lo) or not len(c):
        return near
    # Each centre looks up its own cell of a grid over the boxes (cells about the median box), and only the
    # centres in a listed cell are tested, against that cell's boxes: exactly the boxes' union. (Sorting the
    # centres by x and testing each box's x range cost 1.2 s of a 512^2 lightmap's 1.6 M texels.)
    grid = _BoxGrid(lo, hi, float(np.median((hi - lo).max(axis=1))))
    for di, box in grid.pairs(c, NEAR_CHUNK):  # (centre, box) candidates
        hit = np.ones(len(di), bool)
        for ax in range(3):
            ca = np.take(c[:, ax], di)
            hit &= (ca >= np.take(lo[:, ax], box)) & (ca <= np.take(hi[:, ax], box))
        near[di[hit]] = True
    return near


NEAR_CHUNK = 1 << 20  # (box, disc) candidates tested at once by _near_overlaps


def coverage(centers, normals, radii, triangles, pairs=None, intersect=None, side=None):
    """(uncovered (M,), side (M, 3)): the fraction of each disc's test points that no coincident face covers
    (1: none covered; 0: the disc's centre lies under one), and for the discs partly covered the unit
    in-plane direction towards the uncovered points (0 elsewhere). The test points lie inside two or more
    triangles of the overlapping pairs (``coincident_pairs``, or ``pairs`` when known). With ``intersect``
    (a closest-hit query, as EmbreeTracer's) the fraction counts only the test points that lie on a surface
    (a short probe down the normal meets one): a vertex at an open edge of a covered strip is covered
    wholly, as its faces are. With ``side`` (M, 3: ``discs.own_side``, unit towards the disc's own faces, 0
    inside a surface) only the test points on that side count, so a vertex at its surface's open edge
    lying on another face counts its own faces only. A scene without coincident faces costs one pass over
    its triangles."""
    M = len(np.asarray(radii))
    I, J = coincident_pairs(triangles) if pairs is None else pairs
    if not len(I):
        return np.ones(M), np.zeros((M, 3))
    tri = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    # Only the discs near an overlap are tested (a lightmap's million texels, a few under a box on a floor):
    # the others are uncovered, with no side.
    near = _near_overlaps(centers, radii, tri, np.asarray(I), np.asarray(J))
    uncovered, out_side = np.ones(M), np.zeros((M, 3))
    if not near.any():
        return uncovered, out_side
    sub = (lambda a: None if a is None else np.asarray(a)[near])
    u, s = _coverage_of(sub(centers), sub(normals), sub(radii), tri[np.unique(np.concatenate([I, J]))],
                        intersect, sub(side))
    uncovered[near], out_side[near] = u, s
    return uncovered, out_side


def _coverage_of(centers, normals, radii, tri, intersect, side):
    """``coverage`` of these discs against the pairs' triangles ``tri``."""
    cov, dirs = _points_in_two(centers, normals, radii, tri)
    on = np.ones_like(cov)
    rows = np.flatnonzero(cov.any(axis=1))
    if intersect is not None and len(rows):
        c = np.asarray(centers, np.float64)[rows]
        n = np.asarray(normals, np.float64)[rows]
        r = np.asarray(radii, np.float64)[rows]
        lift = NUDGE * r
        o = (c[:, None] + (NUDGE * r)[:, None, None] * dirs[rows] + lift[:, None, None] * n[:, None]).reshape(-1, 3)
        t, prim = intersect(o, np.repeat(-n, NPOINTS, axis=0))
        on[rows] = ((prim >= 0) & (t <= 2.0 * np.repeat(lift, NPOINTS))).reshape(-1, NPOINTS) | cov[rows]
    if side is not None:
        sd = np.asarray(side, np.float64)
        toward = np.einsum("mki,mi->mk", dirs, sd) > 0
        has = np.linalg.norm(sd, axis=1) > 0
        on &= np.where(has[:, None], toward, True)
    free = ~cov & on
    uncovered = free.sum(axis=1) / np.maximum(on.sum(axis=1), 1)
    uncovered = np.where(on.any(axis=1), uncovered, 1.0)
    side = (dirs * free[..., None]).sum(axis=1)
    ln = np.linalg.norm(side, axis=1)
    part = (uncovered > 0) & (uncovered < 1) & (ln > 1e-9)
    side = np.where(part[:, None], side / np.where(part, ln, 1.0)[:, None], 0.0)
    return uncovered, side


def coincident_discs(centers, normals, radii, triangles, pairs=None) -> np.ndarray:
    """(M,) bool: the discs that lie where two or more of ``triangles`` (T, 3, 3) overlap in their plane
    (some test point covered: ``coverage``)."""
    return coverage(centers, normals, radii, triangles, pairs)[0] < 1


def coincident_warning(discs, flagged) -> str | None:
    """The warning for the discs ``flagged`` (concatenated over ``discs``, a list of DiscSet), naming the
    objects, or None."""
    flagged = np.asarray(flagged, bool)
    if not flagged.any():
        return None
    parts, start = [], 0
    for ds in discs:
        k = int(flagged[start:start + len(ds)].sum())
        start += len(ds)
        if k:
            parts.append(f"{ds.name} ({k:,})")
    return (f"{int(flagged.sum()):,} discs lie where another face coincides with their surface (a face on the "
            f"same plane over the same place: an object standing flush on a surface, overlapping coplanar "
            f"slabs, duplicated faces): {', '.join(parts)}. The clipping cannot see such faces and which "
            "surface's light those points take is not defined (Cycles reads the floor under a box standing "
            "on it as 0); the expected error does not cover it. Leave a small gap or remove the hidden face")
