# SPDX-License-Identifier: GPL-3.0-or-later
"""The lattice gather: for the flat plane groups, a cost that follows the discs, not the pairs.

The plane gather (``planes.py``) tests every disc listed in the cell of a segment's plane crossing: about
1.5 tests a true crossing. A lightmap's texel discs overlap a lot (about 170 discs hold each crossing at
512²), so there the tests are the bake. But in a *flat* group (members that share one normal, bit for bit:
the texels of a wall, the vertices of a flat wall), where a segment crosses the members' planes is known to
within a tiny delta from where it crosses the group's mean plane, and most of a disc's crossings are deep inside
it. So, per flat group and photon batch:

- a steep row (segment s, plane crossing) is *sure* when, for every member's offset a in [a0, a1], the
  predicate's t = (a - o.n) / (d.n) lies in (0, L (1 + end_tolerance)] with a margin, d.n <= -FRONT, and
  the crossing moves at most delta_s <= DELTA_CAP r_median in the plane over [a0, a1]. Its point p_s (the
  crossing of the mid offset) goes in a 2D lattice of bins (BIN_X by BIN_Y r_median), sorted bin by bin, with a
  running sum of the power;
- disc j: in each bin row it overlaps, the bins whose every point lies within r_j - DELTA_CAP r_median - EPS
  of its centre are added whole (one difference of the running sum: the row's bins are contiguous; these
  runs do not depend on the batch, so they are tabled once); the points of the bins that straddle the rim
  (within r_j + DELTA_CAP r_median + EPS) are decided one by one in 2D, circle and chords, with the batch's
  delta_max, and the few that 2D cannot decide go to the unchanged predicate (``predicate.crossing_mask``);
- the rows that are not sure stay with the plane gather's pair tests, as do every group that is not flat.

The margins are far above float64 rounding of the 2D projection (EPS of the scene's size), so the sum is
the brute force's up to summation order; tests/test_lattice.py pins it, and that a rim rule a little too
generous is caught. At 512² the rim points are about a sixth of the pair tests' candidates
(bench/results/crossings.md). It runs on the host with numpy in both backends (like the grazing pairs).
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .cache_keys import arrays_key
from .predicate import FACE_COS_TOL, FACE_PLANE_TOL, crossing_mask, kept_for_faces

BIN_Y = 1.0 / 6.0      # the bin rows' height, in the group's median radii (rows per disc: 2 / BIN_Y + 1)
BIN_X = 1.0 / 24.0     # the bins' width: narrower, so the rim bins at a row's ends hold fewer points
MIN_FLAT = 256         # members: a smaller flat group stays with the pair tests (the bins would not pay)
MIN_FLAT_GL = 4096     # ... on the GPU backend: below it the host's fixed costs per group and batch lose to the
                       # shader (Cornell walls of 1,225 vertex discs: 0.16 s of lattice for 0.14 s of shader)
DELTA_CAP = 1e-3       # of the median radius: a row whose crossing moves more over [a0, a1] is not sure
FRONT = 1e-6           # d.n at most -FRONT for a sure row
EPS = 1e-10            # of the scene's size: the 2D decisions' margin over float64 rounding
MAX_BINS = 1 << 23     # bins per group at most (coarser bins past it)
PAIR_CHUNK = 1 << 21   # rim (disc, point) pairs decided at once
DISC_CHUNK = 1 << 16   # members whose bin rows are listed at once
THREADS = 8            # flat groups summed at once, at most (and at most one a core)
TABLE_BYTES = 1 << 29  # a flat group's bin rows are kept across batches up to this (20 bytes a row)
# A group takes the lattice in a batch when its expected candidate pairs (sure points x the discs over a
# point) are at least this many times its discs' bin rows: the lattice's cost is a fixed part per batch (the
# rows) plus a sixth of the pairs, the pair tests' the pairs. Measured on this 2-core machine at 512²
# (bench/results/crossings.md): with 8 batches (ratio ~1.5) the lattice still took the bake from 54 s (pair
# tests on llvmpipe) to 22 s, so on the CPU and on a software GL renderer the lattice is taken from a ratio
# of 1. A hardware GPU's pair tests are far cheaper (not measured here: no GPU), so there the lattice waits
# for much denser batches.
MIN_RATIO_CPU = 1.0
MIN_RATIO_SOFTWARE_GL = 1.0
MIN_RATIO_HARDWARE_GL = 64.0

__all__ = ["FlatGroup", "is_flat", "flat_groups", "faces_in_plane", "plane_holds", "lattice_gather", "min_ratio_for"]


class FlatGroup:
    """One flat plane group's lattice: its exact normal, 2D frame, offsets and bins, and its members' 2D
    centres (members: indices into the plane index's discs)."""

    def __init__(self, m, c, n, r, clip, scale):
        self.m = m
        nn = n[m[0]].astype(np.float64)
        self.n = nn
        a = np.cross(nn, [1.0, 0.0, 0.0] if abs(nn[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(nn, a)
        b /= np.linalg.norm(b)
        self.u, self.v = a, b
        off = c[m] @ nn
        self.a0, self.a1 = float(off.min()), float(off.max())
        self.cu, self.cv = c[m] @ a, c[m] @ b
        self.r = r[m]
        self.rmed = float(np.median(self.r))
        self.eps = EPS * scale
        self.cmax = float(np.abs(c[m]).max())
        h = np.array([BIN_X, BIN_Y]) * max(self.rmed, 1e-9 * scale)
        lo = np.array([(self.cu - self.r).min(), (self.cv - self.r).min()]) - 2.0 * h
        hi = np.array([(self.cu + self.r).max(), (self.cv + self.r).max()]) + 2.0 * h
        res = np.maximum(1, np.ceil((hi - lo) / h)).astype(np.int64)
        while res.prod() > MAX_BINS:
            h *= 2.0
            res = np.maximum(1, np.ceil((hi - lo) / h)).astype(np.int64)
        self.h, self.lo, self.res = h, lo, res
        # The members' bin rows (without delta) and the discs over a point of the group's box, on average.
        self.rows = int((np.floor((self.cv + self.r - lo[1]) / h[1]) - np.floor((self.cv - self.r - lo[1]) / h[1])
                         + 1).sum())
        box = float(np.prod(np.maximum(hi - lo - 4.0 * h, 1e-30)))
        self.overlap = float(np.pi * np.sum(self.r ** 2) / box)
        self._tables = None
        if clip is None:
            self.cut = np.zeros(len(m), bool)
        else:
            cl = np.asarray(clip)[m]
            cl = cl.reshape(len(m), -1, 4)
            act = cl[..., 3] < 1e29
            self.cut = act.any(axis=1)
            # The chords in the 2D frame: (u.a, u.b) and D, inactive ones never binding.
            self.cw = np.stack([cl[..., :3] @ a, cl[..., :3] @ b], axis=-1)
            self.cd = np.where(act, cl[..., 3], np.inf)

    def _table(self, js):
        """The bin rows of members js (local indices): (member of each row - js[0], then the row's flat bin
        ids K0o <= B0 <= B1 <= K1o): bins [B0, B1) lie wholly within r - dm of the centre, bins outside
        [K0o, K1o) farther than r + dm from it, dm = DELTA_CAP r_median + EPS (the most any sure row's
        crossing moves, plus rounding); B0 = B1 = K1o where no bin is whole (a chord, or a short row)."""
        h, lo, (nx, ny) = self.h, self.lo, self.res
        dm = DELTA_CAP * self.rmed + self.eps
        cu, cv, rr = self.cu[js], self.cv[js], self.r[js]
        y0 = np.clip(np.floor((cv - rr - dm - lo[1]) / h[1]), 0, ny - 1).astype(np.int64)
        y1 = np.clip(np.floor((cv + rr + dm - lo[1]) / h[1]), 0, ny - 1).astype(np.int64)
        rows, jk = _expand(y0, y1 - y0 + 1)
        cu, cv, rr = cu[jk], cv[jk], rr[jk]
        yb0 = lo[1] + rows * h[1] - cv
        yb1 = yb0 + h[1]
        yfar = np.maximum(np.abs(yb0), np.abs(yb1))
        ynear = np.where((yb0 <= 0) & (yb1 >= 0), 0.0, np.minimum(np.abs(yb0), np.abs(yb1)))
        rin = rr - dm
        win2 = np.where(self.cut[js][jk] | (rin <= 0), -1.0, rin * rin - yfar * yfar)
        win = np.sqrt(np.maximum(win2, 0.0))
        k0i = np.clip(np.ceil((cu - win - lo[0]) / h[0]), 0, nx).astype(np.int64)
        k1i = np.clip(np.floor((cu + win - lo[0]) / h[0]), 0, nx).astype(np.int64)
        has_in = (win2 > 0) & (k1i > k0i)
        wout2 = (rr + dm) ** 2 - ynear * ynear
        wout = np.sqrt(np.maximum(wout2, 0.0))
        k0o = np.clip(np.floor((cu - wout - lo[0]) / h[0]), 0, nx).astype(np.int64)
        k1o = np.clip(np.floor((cu + wout - lo[0]) / h[0]) + 1, 0, nx).astype(np.int64)
        k1o = np.where(wout2 >= 0, np.maximum(k1o, k0o), k0o)
        base = rows * nx
        K1o = base + k1o
        B0 = np.where(has_in, base + k0i, K1o)
        B1 = np.where(has_in, base + k1i, K1o)
        i32 = np.int32
        return jk.astype(i32), (base + k0o).astype(i32), B0.astype(i32), B1.astype(i32), K1o.astype(i32)

    def tables(self):
        """(first member, members, _table) chunk by chunk; kept after the first batch when they fit in
        TABLE_BYTES (the rows do not depend on the batch)."""
        M = len(self.m)
        if self._tables is not None:
            yield from self._tables
            return
        keep = self.rows * 20 <= TABLE_BYTES
        kept = []
        for j0 in range(0, M, DISC_CHUNK):
            nj = min(DISC_CHUNK, M - j0)
            t = (j0, nj, self._table(np.arange(j0, j0 + nj)))
            if keep:
                kept.append(t)
            yield t
        if keep:
            self._tables = kept


def is_flat(m, n, reach=None, min_size=None):
    """Whether the discs m make a flat group: at least MIN_FLAT of them, one normal bit for bit. A reach
    does not matter: it only lets t pass L (1 + end_tolerance), and a sure row's t is within that for every
    member; the rows it does matter for are not sure, and go to the pair tests with the whole predicate."""
    return len(m) >= (MIN_FLAT if min_size is None else min_size) and bool(np.all(n[m] == n[m[0]]))


def flat_groups(index, targets):
    """The flat groups of the plane index of the discs ``targets`` (``FlatGroup``; at least the index's
    ``flat_min`` members, the groups it gave coarse cells), built once per index and chords (cached on it)."""
    c, n, r, reach, clip = targets.arrays()
    key = "-" if clip is None else arrays_key(clip)
    cache = getattr(index, "_flat", None)
    if cache is not None and cache[0] == key:
        return cache[1]
    c = np.asarray(c, np.float64)
    n = np.asarray(n, np.float64)
    out = {}
    for g, m in enumerate(index.members):
        if is_flat(m, n, reach, index.flat_min):
            out[g] = FlatGroup(m, c, n, r, clip, index.scale)
    index._flat = (key, out)
    return out


def min_ratio_for(renderer: str) -> float:
    """The GPU backend's MIN_RATIO for a GL renderer string (a software rasteriser runs on the CPU)."""
    soft = any(k in str(renderer).lower() for k in ("llvmpipe", "softpipe", "swrast", "lavapipe"))
    return MIN_RATIO_SOFTWARE_GL if soft else MIN_RATIO_HARDWARE_GL


def plane_holds(faces, nn, a0, a1, rmin, cmax):
    """(T + 1,) bool: the faces (``predicate.face_table``) that lie in the plane of every disc of normal nn
    (bit for bit), centre offset c.nn in [a0, a1], radius at least rmin and |c| at most cmax: predicate.on_face
    for each such disc, with a margin for its rounding (the NaN row: False)."""
    fn, fv = faces[:, :3], faces[:, 3:]
    cos = np.abs(fn @ nn)
    x = fv @ nn
    rnd = 64.0 * np.finfo(np.float64).eps * (cmax + np.abs(fv).sum(axis=1))
    with np.errstate(invalid="ignore"):
        return ((cos >= 1.0 - FACE_COS_TOL + 1e-12)
                & (np.maximum(np.abs(x - a0), np.abs(x - a1)) + rnd <= FACE_PLANE_TOL * rmin))


def faces_in_plane(fg, faces):
    """``plane_holds`` of flat group fg's members, cached on fg for this face table."""
    return kept_for_faces(fg, "_in_plane", faces,
                          lambda: plane_holds(faces, fg.n, fg.a0, fg.a1, float(fg.r.min()), fg.cmax))


def _sure_points(fg, rays, s):
    """Of the rows' segments s of ``rays``: (sure mask, u, v of p_s, delta_s)."""
    o, d, L, end_tolerance = rays.origins, rays.directions, rays.lengths, rays.end_tolerance
    nn = fg.n
    o, d = np.take(o, s, axis=0), np.take(d, s, axis=0)  # once, and not by fancy rows (several times slower)
    Ls = L[s]
    on = o @ nn
    dn = d @ nn
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (fg.a0 - on) / dn
        tb = (fg.a1 - on) / dn
    tl, th = np.minimum(ta, tb), np.maximum(ta, tb)
    # The predicate computes (c - o).n / d.n: a rounding of at most a few ulps of |c| + |o| in the numerator.
    mA = 64.0 * np.finfo(np.float64).eps * (fg.cmax + np.abs(o).sum(axis=1))
    mt = mA / np.maximum(-dn, FRONT) + 1e-12 * (np.abs(th) + Ls)
    tcap = Ls * (1.0 + end_tolerance)
    if rays.end_face is not None and rays.faces is not None:
        # Past its end (t > L) a crossing counts only where the segment ended on a face in the disc's plane
        # (predicate.on_face): a row is sure with the end tolerance where its end face lies in every
        # member's plane, with a margin for the predicate's rounding; else only where t <= L for all.
        tcap = np.where(faces_in_plane(fg, rays.faces)[rays.end_face[s]], tcap, Ls)
    sure = (dn <= -FRONT) & (tl - mt > 0.0) & (th + mt <= tcap)
    tm = 0.5 * (tl + th)
    p = o + np.where(sure, tm, 0.0)[:, None] * d
    du, dv = d @ fg.u, d @ fg.v
    delta = (0.5 * (th - tl) + mt) * np.hypot(du, dv)
    sure &= delta <= DELTA_CAP * fg.rmed
    return sure, p @ fg.u, p @ fg.v, np.where(sure, delta, 0.0)


def _expand(starts, counts):
    """Flat indices of the ranges [starts[k], starts[k] + counts[k]) and the range k of each."""
    return _expand_flat(starts, counts), np.repeat(np.arange(len(counts)), counts)


def _expand_flat(starts, counts):
    """The first array of ``_expand(starts, counts)``: the flat indices, without the range of each."""
    return np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))


def _add(acc, j0, nj, k, w):
    """acc[j0 + k] += w.T, by bincount (np.add.at is several times slower); w: C arrays of n weights, a
    channel each (1D gathers from the (C, points) rows below: (C, n) fancy indexing costs more)."""
    for ch in range(len(w)):
        acc[j0:j0 + nj, ch] += np.bincount(k, weights=w[ch], minlength=nj)


def _group_flux(fg, rays, targets, seg, pu, pv, dl, stats):
    """(members, C) flux of group fg's members from its sure points (segments seg of ``rays``, 2D points pu,
    pv, deltas dl); adds its counts to stats."""
    o, d, L, P = rays.arrays()
    end_tolerance = rays.end_tolerance
    c, n, r, _, clip = targets.arrays()
    h, lo, (nx, ny) = fg.h, fg.lo, fg.res
    ix = np.floor((pu - lo[0]) / h[0]).astype(np.int64)
    iy = np.floor((pv - lo[1]) / h[1]).astype(np.int64)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)  # outside: no member's circle is near
    key = iy[inside] * nx + ix[inside]
    order = np.argsort(key, kind="stable")
    key = key[order]
    seg, pu, pv, dl = (a[inside][order] for a in (seg, pu, pv, dl))
    start = np.searchsorted(key, np.arange(nx * ny + 1))
    C = P.shape[1]
    # The running sum of the points' power, a channel per row (contiguous, for the gathers below).
    Ps = np.ascontiguousarray(np.take(P, seg, axis=0).T)  # (C, points): the sure points' power, a channel per row
    run = np.zeros((C, len(seg) + 1))
    np.cumsum(Ps, axis=1, out=run[:, 1:])
    dmax = float(dl.max()) if len(dl) else 0.0
    e = fg.eps
    m = fg.m
    M = len(m)
    lo_ = fg.r - dmax - e
    rlo2 = np.where(lo_ > 0, lo_ * lo_, -1.0)  # rho^2 at most this: inside, wherever the point's plane
    rhi2 = (fg.r + dmax + e) ** 2              # above this: outside
    acc = np.zeros((M, C))
    t_rows = t_rim = 0.0
    for j0, js_n, (jk, K0o, B0, B1, K1o) in fg.tables():
        t0 = time.perf_counter()
        s0, s1 = start[B0], start[B1]
        nz = np.nonzero(s1 > s0)[0]
        a_, b_ = s1[nz], s0[nz]
        _add(acc, j0, js_n, jk[nz], [row[a_] - row[b_] for row in run])
        stats["bin_rows"] += len(jk)
        # Rim pieces: [K0o, B0) and [B1, K1o) (B0 = B1 = K1o where no bin is whole).
        a1, b2 = start[K0o], start[K1o]
        pa = np.concatenate([a1, s1])
        cnt = np.concatenate([s0 - a1, b2 - s1])
        keep = np.nonzero(cnt > 0)[0]
        pa, cnt = pa[keep], cnt[keep]
        pj = np.concatenate([jk, jk])[keep].astype(np.int64) + j0
        t_rows += time.perf_counter() - t0
        t0 = time.perf_counter()
        cum = np.cumsum(cnt)
        s = 0
        while s < len(cnt):
            e_ = max(int(np.searchsorted(cum, (cum[s - 1] if s else 0) + PAIR_CHUNK, "right")), s + 1)
            pc = cnt[s:e_]
            pt = _expand_flat(pa[s:e_], pc)
            jl = np.repeat(pj[s:e_], pc)
            # Each pair's member data gathered by jl (two repeats in all: np.repeat costs several gathers).
            du = pu[pt] - fg.cu[jl]
            dv = pv[pt] - fg.cv[jl]
            rho2 = du * du + dv * dv
            yes = rho2 <= rlo2[jl]
            no = rho2 > rhi2[jl]
            cj = np.nonzero(fg.cut[jl] & ~no)[0]
            if len(cj):  # chords in 2D: p.u <= D for every chord, decided with the same margin
                sk = (du[cj, None] * fg.cw[jl[cj], :, 0] + dv[cj, None] * fg.cw[jl[cj], :, 1]
                      - fg.cd[jl[cj]])
                yes[cj] &= np.all(sk <= -(dmax + e), axis=1)
                no[cj] |= np.any(sk > dmax + e, axis=1)
            stats["rim_pairs"] += len(pt)
            if yes.any():
                q = pt[yes]
                _add(acc, j0, js_n, jl[yes] - j0, [row[q] for row in Ps])
            maybe = np.nonzero(~yes & ~no)[0]
            if len(maybe):
                pm, jm = pt[maybe], jl[maybe]
                dj = m[jm]
                sg = seg[pm]
                ok = crossing_mask(o[sg], d[sg], L[sg], c[dj], n[dj], r[dj], end_tolerance, None,
                                   None if clip is None else np.asarray(clip)[dj], **rays.ends(sg))
                stats["predicate_pairs"] += len(pm)
                if ok.any():
                    q = pm[ok]
                    _add(acc, j0, js_n, jm[ok] - j0, [row[q] for row in Ps])
            s = e_
        t_rim += time.perf_counter() - t0
    stats["rows_s"] += t_rows
    stats["rim_s"] += t_rim
    return acc


def lattice_gather(index, out, rays, targets, si, cid, min_ratio=MIN_RATIO_CPU):
    """Add the sure rows' power of ``rays`` at the flat groups of ``targets`` (the index's discs) to out
    (M, C); returns the mask of the rows (si, cid: ``planes.queries``' steep rows) left to the pair tests,
    and a dict of counts. A group whose batch is too
    sparse for the lattice to pay (expected pairs under ``min_ratio`` x its bin rows) keeps its rows."""
    stats = {"flat_groups": 0, "sparse_groups": 0, "sure_rows": 0, "bin_rows": 0, "rim_pairs": 0,
             "predicate_pairs": 0, "rows_s": 0.0, "rim_s": 0.0}
    keep = np.ones(len(si), bool)
    if len(si) == 0:
        return keep, stats
    flat = flat_groups(index, targets)
    stats["flat_groups"] = len(flat)
    if not flat:
        return keep, stats
    gof = np.searchsorted(index.base, cid, "right") - 1
    tasks = []
    for g, fg in flat.items():
        rows = np.nonzero(gof == g)[0]
        if len(rows) == 0:
            continue
        s = si[rows]
        sure, pu, pv, dl = _sure_points(fg, rays, s)
        if not sure.any():
            continue
        if sure.sum() * fg.overlap < min_ratio * fg.rows:
            stats["sparse_groups"] += 1
            continue
        keep[rows[sure]] = False
        stats["sure_rows"] += int(sure.sum())
        tasks.append((fg, s[sure], pu[sure], pv[sure], dl[sure]))

    def one(t):
        st = dict.fromkeys(("bin_rows", "rim_pairs", "predicate_pairs", "rows_s", "rim_s"), 0)
        return _group_flux(t[0], rays, targets, *t[1:], st), st

    # The groups are independent and numpy lets go of the GIL in its array loops: one thread a core.
    workers = max(1, min(len(tasks), os.cpu_count() or 1, THREADS))
    if workers > 1:
        with ThreadPoolExecutor(workers) as ex:
            done = list(ex.map(one, tasks))
    else:
        done = [one(t) for t in tasks]
    for t, (acc, st) in zip(tasks, done):
        out[t[0].m] += acc
        for k, v in st.items():
            stats[k] += v
    return keep, stats
