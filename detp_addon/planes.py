# SPDX-License-Identifier: GPL-3.0-or-later
"""Plane groups and the plane gather: an estimate whose cost follows the crossings for every disc that
shares its plane with others.

Most discs of a bake lie in a few planes: the texels of a lightmap on its walls, the vertices of a room's
walls and a box's faces. A segment meets a plane once, so the discs of one plane that it crosses are among
those whose circle holds the point where its line meets the plane, which a 2D grid over the plane finds by
looking up one cell. That holds whether the disc is flush with its surface, hangs over an open edge or a
convex one, is clipped or carries a reach: unlike the end-point gather (``crossings.py``), nothing about
the surface is assumed, so no classification of the surface is needed. The predicate
(``predicate.crossing_mask``) is then tested on those candidates only: the sum is the brute force's.

``plane_groups(c, n, r)`` labels the discs: discs whose normals agree within NORMAL_Q and whose planes'
offsets within OFFSET_Q of the discs' size fall in one group, groups of at least MIN_GROUP discs are kept
(the largest MAX_GROUPS: each costs a test per segment), the rest are labelled -1 (left to the end-point
gather or the walk).

``PlaneIndex`` builds, per group g, its plane (n_g, o_g) and:

- delta_g: how far any point of a member disc lies from the plane (centre offset plus r |n_j - n_g|,
  plus float rounding);
- cos_g = delta_g / (RIM_SLACK r_median), at least COS_FLOOR: a segment with d.n_g <= -cos_g meets the
  plane at most delta_g / cos_g (RIM_SLACK of a radius) from where it meets any member's own plane;
- a 2D grid in the plane, cells CELL median radii wide (CELL_LARGE past LARGE discs), listing each member
  in every cell its circle of radius R_j = r_j + delta_g / cos_g touches (an exact circle-square test: on
  the demo's Cornell box 1.49 candidates per true crossing at 0.35, 1.71 at 0.5, against about 2 for the
  boxes of the end-point gather's 3D grid).

The candidates of a segment (o, d, L) in group g, with a = n_g.o - o_g, b = d.n_g:

- b <= -cos_g (the crossing steep enough): one *query*, the cell of the point p = o + t d, t = -a / b,
  where -delta_g / |b| < t <= L (1 + end_tolerance) + reach_max / max(|b|, REACH_MIN_COS) + delta_g / |b|
  (a crossing x of member j, |x - c_j| <= r_j, lies within delta_g / |b| of p along the line, so p's
  projection is within R_j of c_j's and the cell of p lists j);
- |b| < cos_g (grazing): the part of the segment within delta_g of the plane, projected, crosses a run
  of cells; every member listed in a cell within half a cell diagonal of that 2D piece is a candidate
  (each pair once). These are few (b within about 1e-4 of 0), and are tested on the CPU in both backends;
- b >= cos_g: from behind every member (d.n_j > 0): none.

With the segments' end faces (predicate.crossing_mask), a pair past its end takes the end-face test, but
``_face_hint`` lists, per group of one normal, the faces in every member's plane: those pairs pass at a
lookup (on the Cornell box all but 2 of 259,236 in a batch), only the others are tested.

So the plane gather is exact against brute force for every disc of a group: there is no grazing or rim
case left to rounding, beyond the float32 rim decisions of the GPU, as with the walk.
"""
from __future__ import annotations


import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .cache_keys import arrays_key
from .memo import MEMO
from .grid import REACH_MIN_COS, stable_order
from .lattice import is_flat, lattice_gather, plane_holds
from .predicate import crossing_mask, kept_for_faces

MIN_GROUP = 8          # discs: a plane with fewer is not a group
MAX_GROUPS = 64        # the largest groups kept (each costs one test per segment)
NORMAL_Q = 1e-5        # normals within this (per component) share a group
OFFSET_Q = 1e-5        # of the discs' size: plane offsets within this share a group
CELL = 0.35            # the 2D cell side, in the group's median radii (about 1.5 candidates per crossing)
CELL_LARGE = 0.5       # ... past LARGE discs (1.7 candidates, 1.8x fewer cell entries: host memory)
MAX_ENTRIES = 256      # (disc, cell) entries per disc past which a group's cells are made coarser
FLAT_CELL = 1.0        # ... in a flat group, whose sure rows the lattice gather sums in dense batches (2.6
                       # candidates a crossing in sparse ones, 2.7x fewer cell entries than 0.5)
LARGE = 1 << 18
RIM_SLACK = 1e-2       # of the median radius: how far a steep crossing may lie from the plane's
COS_FLOOR = 1e-7       # the smallest grazing bound (a group lying exactly in its plane)
COS_CAP = 0.05         # a group whose delta needs a grazing bound above this is dropped (too thick)
QUERY_THREADS = 8      # the queries' chunks run at once, at most (and at most one a core)
F64_SLACK = 1e-12      # of the discs' size: rounding of the plane fits in float64

__all__ = ["plane_groups", "PlaneIndex", "plane_index", "plane_gather", "queries", "grazing_pairs"]


def _scale(c):
    return float(max(np.ptp(c, axis=0).max(), 1e-9)) if len(c) else 1.0


def _unique_rows(key):
    """(inverse, counts) of the distinct rows of an int64 (M, K) array, in lexicographic order, as
    ``np.unique(axis=0)`` gives them (which sorts structured rows, ten times slower at a million rows):
    the columns' codes are merged two at a time, each merge a 1D unique of code_a * n_b + code_b."""
    _, code = np.unique(key[:, 0], return_inverse=True)
    code = code.reshape(-1)
    for k in range(1, key.shape[1]):
        u, cb = np.unique(key[:, k], return_inverse=True)
        _, code = np.unique(code * len(u) + cb.reshape(-1), return_inverse=True)
        code = code.reshape(-1)
    cnt = np.bincount(code)
    return code, cnt


def plane_groups(c, n, r, *, min_size=MIN_GROUP, max_groups=MAX_GROUPS):
    """(M,) int32: the plane group of each disc, -1 for none (see the module doc)."""
    c = np.asarray(c, np.float64)
    n = np.asarray(n, np.float64)
    M = len(c)
    out = np.full(M, -1, np.int32)
    if M == 0 or max_groups <= 0:
        return out
    scale = _scale(c)
    off = np.einsum("ij,ij->i", c, n)
    key = np.column_stack([np.round(n / NORMAL_Q), np.round(off / (OFFSET_Q * scale))]).astype(np.int64)
    inv, cnt = _unique_rows(key)
    big = np.nonzero(cnt >= min_size)[0]
    big = big[np.argsort(-cnt[big], kind="stable")]
    r = np.asarray(r, np.float64)
    order = np.argsort(inv, kind="stable")
    start = np.concatenate([[0], np.cumsum(cnt)])
    thin = []
    for g in big:  # a group too thick for a small grazing bound is no plane (a curved patch, say)
        m = order[start[g]:start[g + 1]]
        if _plane_of(c[m], n[m], r[m], scale)[3] <= COS_CAP:
            thin.append(g)
            if len(thin) == max_groups:
                break
    big = np.asarray(thin, np.int64)
    label = np.full(len(cnt), -1, np.int64)
    label[big] = np.arange(len(big))
    out[:] = label[inv]
    return out


SNAP_TOL = 1e-6  # a group whose normals all lie within this (per component) of their mean gets the mean


def snap_normals(labels, n, tol=SNAP_TOL):
    """(M, 3) normals: in each plane group whose members' normals all lie within ``tol`` (per component) of
    the group's mean normal, every member gets that mean, bit for bit; other discs keep theirs. A planar face
    made of several triangles (a rotated block's side, a Smart UV island) gives its texels and vertices
    normals that differ by float rounding (1e-7); with one normal the group is flat, and the lattice gather
    (lattice.is_flat) sums its rows. The tilt this gives a disc is at most ~tol radians: a grazing ray's
    crossing can change, nothing a bake can show. Returns ``n`` itself where nothing changes."""
    labels = np.asarray(labels)
    if not len(labels) or labels.max() < 0:
        return n
    n = np.asarray(n, np.float64)
    order = np.argsort(labels, kind="stable")
    cnt = np.bincount(labels[labels >= 0], minlength=int(labels.max()) + 1)
    start = int((labels < 0).sum())
    out = None
    for g, k in enumerate(cnt):
        m = order[start:start + k]
        start += k
        if k < 2:
            continue
        nm = n[m]
        if bool(np.all(nm == nm[0])):
            continue
        ng = nm.sum(axis=0)
        ng = ng / np.linalg.norm(ng)
        if float(np.abs(nm - ng).max()) <= tol:
            if out is None:
                out = n.copy()
            out[m] = ng
    return n if out is None else out


def _plane_of(c, n, r, scale):
    """(normal, offset, delta, cos bound, median radius) of one group's discs (see the module doc)."""
    ng = n.sum(axis=0)
    ng /= max(np.linalg.norm(ng), 1e-300)
    og = float(np.mean(c @ ng))
    delta = float(np.max(np.abs(c @ ng - og) + r * np.linalg.norm(n - ng, axis=1)))
    delta += 4.0 * F64_SLACK * scale + 4.0 * np.finfo(np.float64).eps * float(np.abs(c).max())
    rmed = float(np.median(r))
    return ng, og, delta, max(COS_FLOOR, delta / (RIM_SLACK * max(rmed, 1e-30))), rmed


class PlaneIndex:
    """The planes, bounds and 2D cell lists of the grouped discs (``labels`` >= 0), in one cell table."""

    def __init__(self, c, n, r, labels, reach=None, flat_cell=None, flat_min=None):
        c = np.asarray(c, np.float64)
        n = np.asarray(n, np.float64)
        r = np.asarray(r, np.float64)
        labels = np.asarray(labels, np.int64)
        scale = _scale(c)
        G = int(labels.max()) + 1 if len(labels) and labels.max() >= 0 else 0
        self.G = G
        self.scale = scale  # the discs' size (the lattice's margins are relative to it)
        self.flat_min = flat_min  # the lattice's flat groups: at least this many members (lattice.py)
        self.normal = np.zeros((G, 3))
        self.offset = np.zeros(G)
        self.delta = np.zeros(G)
        self.cos = np.zeros(G)
        self.u = np.zeros((G, 3))
        self.v = np.zeros((G, 3))
        self.lo = np.zeros((G, 2))
        self.h = np.ones(G)
        self.res = np.ones((G, 2), np.int64)
        self.base = np.zeros(G + 1, np.int64)
        self.max_reach = np.zeros(G)
        self.members = []
        lists = []
        for g in range(G):
            m = np.nonzero(labels == g)[0]
            ng, og, delta, cos, rmed = _plane_of(c[m], n[m], r[m], scale)
            a = np.cross(ng, [1.0, 0.0, 0.0] if abs(ng[0]) < 0.9 else [0.0, 1.0, 0.0])
            a /= np.linalg.norm(a)
            b = np.cross(ng, a)
            uv = np.column_stack([c[m] @ a, c[m] @ b])
            R = (r[m] + delta / cos) * (1.0 + 1e-9) + F64_SLACK * scale
            cell = CELL if len(c) <= LARGE else CELL_LARGE
            if flat_cell is not None and is_flat(m, n, reach, flat_min):  # the lattice sums most rows
                cell = flat_cell
            h = cell * max(rmed, 1e-9 * scale)
            lo = (uv - R[:, None]).min(axis=0) - h
            hi = (uv + R[:, None]).max(axis=0) + h
            res = np.maximum(1, np.ceil((hi - lo) / h)).astype(np.int64)
            # Too many cells for a sparse group (a few discs far apart): coarser cells.
            while res.prod() > max(4 * len(m) * (2.0 * float(R.max()) / h + 1) ** 2, 1 << 16) and h < (hi - lo).max():
                h *= 2.0
                res = np.maximum(1, np.ceil((hi - lo) / h)).astype(np.int64)
            while True:
                ci0 = np.clip(np.floor((uv - R[:, None] - lo) / h), 0, res - 1).astype(np.int64)
                ci1 = np.clip(np.floor((uv + R[:, None] - lo) / h), 0, res - 1).astype(np.int64)
                span = ci1 - ci0 + 1
                per = span.prod(axis=1)
                # Too many (disc, cell) entries: radii spread over orders of magnitude (most discs cut tiny
                # and a few whole ones), so cells sized by the median radius are far smaller than the
                # large discs. Coarser cells: the index is sized by the discs' extent, not their median.
                if int(per.sum()) <= MAX_ENTRIES * len(m) + (1 << 16) or h >= (hi - lo).max():
                    break
                h *= 2.0
                res = np.maximum(1, np.ceil((hi - lo) / h)).astype(np.int64)
            of = np.repeat(np.arange(len(m)), per)
            k = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
            # Each (disc, cell) pair's data gathered from 1D columns (cheaper than (n, 2) fancy rows).
            sy = span[:, 1][of]
            ix = ci0[:, 0][of] + k // sy
            iy = ci0[:, 1][of] + k % sy
            # The circle of radius R_j against the cell square, exactly (in float64, with R's slack).
            x0 = lo[0] + ix * h
            y0 = lo[1] + iy * h
            ux, uy = uv[:, 0][of], uv[:, 1][of]
            dx = np.maximum(0.0, np.maximum(x0 - ux, ux - (x0 + h)))
            dy = np.maximum(0.0, np.maximum(y0 - uy, uy - (y0 + h)))
            keep = dx * dx + dy * dy <= (R * R)[of]
            cid = self.base[g] + ix[keep] * res[1] + iy[keep]
            lists.append((cid, m[of[keep]]))
            self.base[g + 1] = self.base[g] + int(res.prod())
            self.normal[g], self.offset[g], self.delta[g], self.cos[g] = ng, og, delta, cos
            self.u[g], self.v[g], self.lo[g], self.h[g], self.res[g] = a, b, lo, h, res
            self.max_reach[g] = 0.0 if reach is None else float(np.max(reach[m]))
            self.members.append(m)
        cid = np.concatenate([x[0] for x in lists]) if lists else np.zeros(0, np.int64)
        disc = np.concatenate([x[1] for x in lists]) if lists else np.zeros(0, np.int64)
        # (the radix passes of grid.stable_order: the same permutation as a stable argsort, in about 0.4x the
        # time of the 15 M entries of a 512² lightmap set; the discs cast before the gather, half its bytes)
        order = stable_order(cid)
        self.cell_discs = disc.astype(np.int32)[order]
        self.cell_count = np.bincount(cid, minlength=int(self.base[-1]))
        self.cell_start = np.concatenate([[0], np.cumsum(self.cell_count)])

    @property
    def nbytes(self):
        return self.cell_discs.nbytes + self.cell_count.nbytes + self.cell_start.nbytes

    def cells_of(self, g, p):
        """(global cell id, inside) of points p (K, 3) in group g's grid."""
        ix = np.floor((p @ self.u[g] - self.lo[g, 0]) / self.h[g]).astype(np.int64)
        iy = np.floor((p @ self.v[g] - self.lo[g, 1]) / self.h[g]).astype(np.int64)
        inside = (ix >= 0) & (ix < self.res[g, 0]) & (iy >= 0) & (iy < self.res[g, 1])
        return self.base[g] + ix * self.res[g, 1] + iy, inside


BUILDS = 0  # indexes built (a count for the tests and benchmarks)
_CACHE = MEMO.space("planes.plane_index")  # kept between photon batches, under the bake's one budget


def plane_index(c, n, r, labels, reach=None, lattice=False) -> PlaneIndex:
    """``PlaneIndex`` of these discs, cached (a bake calls once per photon batch with the same discs). With
    ``lattice`` (True: groups of lattice.MIN_FLAT members and more, a number: of that many), the flat groups'
    cells are FLAT_CELL radii wide: the lattice gather sums their sure rows, the cells serve the few others."""
    flat = lattice is not None and lattice is not False
    flat_min = int(lattice) if flat and lattice is not True else None
    key = arrays_key(c, n, r, labels, reach, prefix=f"L{flat_min}".encode() if flat else b"P")
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    global BUILDS
    BUILDS += 1
    idx = PlaneIndex(c, n, r, labels, reach, FLAT_CELL if flat else None, flat_min)
    return _CACHE.put(key, idx, idx.nbytes)


F32_SCREEN = 2.0 ** -20  # the float32 screen's rounding bound, relative to the sizes involved


def _dot3(v, X):
    """v . X[:, k] for a 3-vector v and a (3, K) array (elementwise: BLAS is slow on this shape)."""
    return v[0] * X[0] + v[1] * X[1] + v[2] * X[2]


def queries(index: PlaneIndex, rays, *, chunk=1 << 17, threads=None):
    """The steep crossings' queries of ``rays`` (``inputs.Rays``): (segment, t of the plane crossing, global
    cell id) arrays, and the grazing (segment, group) pairs (see the module doc).

    Every (segment, group) pair first goes through a float32 screen, widened by a bound on its rounding
    (F32_SCREEN of the sizes), so that every pair the float64 tests below keep passes it; only the pairs
    that pass (about one per segment in a bake) are tested in float64, group by group.

    The segments go in chunks of ``chunk``, independent of each other: numpy lets go of the GIL in its
    array loops, so they run on ``threads`` threads (default: one a core, at most QUERY_THREADS), and the
    chunks' results are joined in their order (the same arrays on any number of threads)."""
    o = rays.origins
    G = index.G
    e = np.zeros(0, np.int64)
    if G == 0 or len(o) == 0:
        return e, np.zeros(0), e, e, e
    # (3, S) columns, made once: contiguous rows for the float32 screen's products and fast column gathers.
    cols = (np.ascontiguousarray(o.T), np.ascontiguousarray(rays.directions.T))
    starts = list(range(0, len(o), chunk))
    workers = max(1, min(len(starts), os.cpu_count() or 1, QUERY_THREADS if threads is None else int(threads)))
    if workers > 1:
        with ThreadPoolExecutor(workers) as ex:
            parts = list(ex.map(lambda s0: _chunk_queries(index, rays, cols, s0, chunk), starts))
    else:
        parts = [_chunk_queries(index, rays, cols, s0, chunk) for s0 in starts]
    cat = np.concatenate
    segs, ts, cells, gz_s, gz_g = ([p[k] for p in parts] for k in range(5))
    return cat(segs), cat(ts), cat(cells), cat(gz_s), cat(gz_g)


def _chunk_queries(index: PlaneIndex, rays, cols, s0, chunk):
    """``queries`` of the segments s0 .. s0 + chunk: (segment, t, cell, grazing segment, grazing group)."""
    L, end_tolerance = rays.lengths, rays.end_tolerance
    G = index.G
    N_, off, delta, cos = index.normal, index.offset, index.delta, index.cos
    N32 = N_.astype(np.float32)
    off32 = off.astype(np.float32)[:, None]
    reach = index.max_reach.any()
    rmax = float(index.max_reach.max()) / REACH_MIN_COS if reach else 0.0
    segs, ts, cells = [], [], []
    oT, dT, LL = cols[0][:, s0:s0 + chunk], cols[1][:, s0:s0 + chunk], L[s0:s0 + chunk]
    # (G, S) screens: |A32 - A| <= eA, |B32 - B| <= eB; the end test uses each segment's largest t_max.
    # 3 max|o_k| bounds every segment's |o|_1 (the bound only widens the screen, never narrows it).
    amax = 3.0 * max(float(oT.max()), -float(oT.min())) + float(np.abs(off).max())
    tcap = LL * (1.0 + end_tolerance) + rmax
    tm = float(tcap.max())
    eA = F32_SCREEN * amax
    eB = F32_SCREEN * 2.0
    eE = eA + (eB + F32_SCREEN) * tm + F32_SCREEN * (amax + tm)
    A = N32 @ oT.astype(np.float32)
    A -= off32
    B = N32 @ dT.astype(np.float32)
    steep = B <= (-cos + eB).astype(np.float32)[:, None]
    zf = np.flatnonzero(np.abs(B) < (cos + eB).astype(np.float32)[:, None])  # grazing, screened
    steep &= A > (-delta - eA).astype(np.float32)[:, None]
    B *= tcap.astype(np.float32)
    B += A
    steep &= B <= (delta + eE).astype(np.float32)[:, None]
    del A, B
    S = oT.shape[1]
    flat = np.flatnonzero(steep)
    del steep
    gi, si = np.divmod(flat, S)
    bounds = np.searchsorted(gi, np.arange(G + 1))
    for g in range(G):
        sg = si[bounds[g]:bounds[g + 1]]
        if len(sg) == 0:
            continue
        # The rows one at a time: a 1-D take runs several times faster than np.take(oT, sg, axis=1).
        og, dg = [np.take(x, sg) for x in oT], [np.take(x, sg) for x in dT]
        a = _dot3(N_[g], og) - off[g]
        b = _dot3(N_[g], dg)
        # A crossing at t in (-delta / |b|, t_max + delta / |b|] from the front: a > -delta and
        # a + b t_max <= delta (b < 0), t_max = L (1 + end_tolerance) + reach_g / max(|b|, REACH_MIN_COS).
        tmax = LL[sg] * (1.0 + end_tolerance)
        if reach:
            tmax = tmax + index.max_reach[g] / np.maximum(-b, REACH_MIN_COS)
        ok = (b <= -cos[g]) & (a > -delta[g]) & (a + b * tmax <= delta[g])
        # Nearly every row the screen passes passes here too, so the rows are not compacted until the end:
        # the others get a finite t (a, over 1) and their cells are dropped with them.
        t = a / np.where(ok, -b, 1.0)
        # In-plane coordinates of p = o + t d.
        p = [og[k] + t * dg[k] for k in range(3)]
        ix = np.floor((_dot3(index.u[g], p) - index.lo[g, 0]) / index.h[g]).astype(np.int64)
        iy = np.floor((_dot3(index.v[g], p) - index.lo[g, 1]) / index.h[g]).astype(np.int64)
        res = index.res[g]
        inside = ok & (ix >= 0) & (ix < res[0]) & (iy >= 0) & (iy < res[1])
        cid = index.base[g] + ix * res[1] + iy
        inside &= index.cell_count[np.where(inside, cid, index.base[g])] > 0
        segs.append(sg[inside] + s0)
        ts.append(t[inside])
        cells.append(cid[inside])
    # Grazing: |b| < cos_g, screened in float32 the same way above.
    zg, zs = zf // S, zf % S
    e = np.zeros(0, np.int64)
    gz_s, gz_g = e, e
    if len(zs):
        keep = np.abs(np.einsum("ij,ij->i", np.take(dT, zs, axis=1).T, N_[zg])) < cos[zg]
        gz_s, gz_g = zs[keep] + s0, zg[keep]
    cat = np.concatenate
    if not segs:
        return e, np.zeros(0), e, gz_s, gz_g
    return cat(segs), cat(ts), cat(cells), gz_s, gz_g


def grazing_pairs(index: PlaneIndex, rays, gz_s, gz_g):
    """(segment, disc) candidate pairs, each once, of the grazing (segment, group) pairs of ``rays``."""
    o, d, L, end_tolerance = rays.origins, rays.directions, rays.lengths, rays.end_tolerance
    rs, rd = [], []
    for s, g in zip(gz_s.tolist(), gz_g.tolist()):
        a = float(o[s] @ index.normal[g] - index.offset[g])
        b = float(d[s] @ index.normal[g])
        tmax = L[s] * (1.0 + end_tolerance) + index.max_reach[g] / max(abs(b), REACH_MIN_COS)
        dl = index.delta[g]
        if b == 0.0:
            if abs(a) > dl:
                continue
            t0, t1 = 0.0, tmax
        else:
            ta, tb = sorted(((-dl - a) / b, (dl - a) / b))
            t0, t1 = max(ta, 0.0), min(tb, tmax)
            if t0 > t1:
                continue
        h, lo, res = index.h[g], index.lo[g], index.res[g]
        pa, pb = o[s] + t0 * d[s], o[s] + t1 * d[s]
        ua = np.array([pa @ index.u[g], pa @ index.v[g]]) - lo
        ub = np.array([pb @ index.u[g], pb @ index.v[g]]) - lo
        i0 = np.clip(np.floor(np.minimum(ua, ub) / h), 0, res - 1).astype(np.int64)
        i1 = np.clip(np.floor(np.maximum(ua, ub) / h), 0, res - 1).astype(np.int64)
        if np.any(np.maximum(ua, ub) < 0) or np.any(np.minimum(ua, ub) >= res * h):
            continue
        ix, iy = np.meshgrid(np.arange(i0[0], i1[0] + 1), np.arange(i0[1], i1[1] + 1), indexing="ij")
        ix, iy = ix.ravel(), iy.ravel()
        # Cells the 2D piece passes through have their centre within half a diagonal of it.
        cen = np.column_stack([(ix + 0.5) * h, (iy + 0.5) * h])
        ab = ub - ua
        den = float(ab @ ab)
        w = np.clip(((cen - ua) @ ab) / den, 0.0, 1.0) if den > 0 else np.zeros(len(cen))
        dist2 = ((ua + w[:, None] * ab - cen) ** 2).sum(axis=1)
        near = dist2 <= 0.5 * h * h * (1.0 + 1e-9) + 1e-30
        cid = index.base[g] + ix[near] * res[1] + iy[near]
        cnt = index.cell_count[cid]
        k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        dj = np.unique(index.cell_discs[np.repeat(index.cell_start[cid], cnt) + k])
        rs.append(np.full(len(dj), s, np.int64))
        rd.append(dj)
    if not rs:
        e = np.zeros(0, np.int64)
        return e, e
    return np.concatenate(rs), np.concatenate(rd)


def _face_hint(index, rays, targets):
    """None, or (row (M,), group (T + 1,)) int: for each group whose members share one normal bit for bit
    (most, after snap_normals), the faces of ``rays.faces`` that lie in every member's plane
    (lattice.plane_holds, which implies predicate.on_face for each) are given its label; a pair past its
    end whose disc's group labels its end face needs no test of its own. Other discs' row is -2 (never a
    face's). Made once per index and face table (cached on the index)."""
    if rays.end_face is None or rays.faces is None:
        return None
    faces = rays.faces

    def make():
        c, n, r = targets.centers, targets.normals, targets.radii
        row = np.full(len(c), -2, np.int64)
        group = np.full(len(faces), -1, np.int64)
        for g, m in enumerate(index.members):
            nn = n[m[0]]
            if not np.all(n[m] == nn):
                continue
            off = c[m] @ nn
            holds = plane_holds(faces, nn, float(off.min()), float(off.max()), float(r[m].min()),
                                float(np.abs(c[m]).max()))
            group[holds & (group < 0)] = g  # (a face in two groups' planes: the first; the other's are tested)
            row[m] = g
        return row, group
    return kept_for_faces(index, "_face_hint", faces, make)


def _add_pairs(out, rays, targets, ri, dj, hint=None):
    """Add the power of the pairs (segment ri of ``rays``, disc dj of ``targets``) that pass the predicate
    to out[dj]. ``hint``: ``_face_hint``'s, for the pairs past their end."""
    o, d, L, P = rays.arrays()
    c, n, r, reach, clip = targets.arrays()
    if len(ri) == 0:
        return
    front = np.einsum("ij,ij->i", d[ri], n[dj]) < 0.0
    ri, dj = ri[front], dj[front]
    ends = rays.ends(ri)
    if ends and hint is not None:
        row, group = hint
        ends["end_sure"] = lambda sel, f: group[f] == row[dj[sel[0]]]
    ok = crossing_mask(o[ri], d[ri], L[ri], c[dj], n[dj], r[dj], rays.end_tolerance,
                       None if reach is None else reach[dj], None if clip is None else clip[dj], **ends)
    ri, dj = ri[ok], dj[ok]
    for ch in range(P.shape[1]):
        out[:, ch] += np.bincount(dj, weights=P[ri, ch], minlength=len(out))


def plane_gather(rays, targets, *, chunk=1 << 22, lattice=True):
    """(M, C) flux of ``rays`` (``inputs.Rays``) at discs ``targets`` (``inputs.Targets``) that all belong
    to plane groups (``targets.plane`` >= 0, from ``plane_groups`` of these discs if None): the predicate
    tested on the plane gather's candidates only, the sure rows of the flat groups summed by the lattice
    gather (``lattice.py``; ``lattice=False``: pair tests for all). Equal to brute force (see the module
    doc)."""
    c, n, r, reach = targets.centers, targets.normals, targets.radii, targets.reach
    M, C = len(c), rays.channels
    out = np.zeros((M, C))
    if M == 0 or len(rays) == 0:
        return out
    labels = targets.plane
    if labels is None:
        labels = plane_groups(c, n, r)
        targets = targets.having(plane=labels)
    index = plane_index(c, n, r, labels, reach, lattice)
    if np.any(labels < 0):
        raise ValueError("plane_gather: every disc must be in a usable plane group")
    si, _, cid, gz_s, gz_g = queries(index, rays)
    hint = _face_hint(index, rays, targets)
    if lattice:
        keep, _ = lattice_gather(index, out, rays, targets, si, cid)
        si, cid = si[keep], cid[keep]
    cnt = index.cell_count[cid]
    cum = np.cumsum(cnt)
    s = 0
    while s < len(si):
        e = max(int(np.searchsorted(cum, (cum[s - 1] if s else 0) + chunk, "right")), s + 1)
        nn_ = cnt[s:e]
        ri = np.repeat(si[s:e], nn_)
        k = np.arange(int(nn_.sum())) - np.repeat(np.cumsum(nn_) - nn_, nn_)
        dj = index.cell_discs[np.repeat(index.cell_start[cid[s:e]], nn_) + k]
        _add_pairs(out, rays, targets, ri, dj, hint)
        s = e
    ri, dj = grazing_pairs(index, rays, gz_s, gz_g)
    _add_pairs(out, rays, targets, ri, dj, hint)
    return out
