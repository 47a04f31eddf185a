# SPDX-License-Identifier: GPL-3.0-or-later
"""The grid pieces the estimator's backends share (no GPU import here, so ``gpu/`` can import it while
``estimate.py`` imports ``gpu/`` to dispatch).

- ``disc_extent``: the half-size of a disc's axis-aligned box, the one formula every grid and bounding box
  of the discs uses;
- ``segment_box_window``: the parameter window of segments inside a box;
- ``GridIndex``: the uniform grid of disc cell lists (CPU walk, compute mode, end-point gather).
"""
from __future__ import annotations

import numpy as np

# The reach carry-on divides by max(-d.n, REACH_MIN_COS) (see estimate.py).
REACH_MIN_COS = 0.1


def disc_extent(n, r):
    """(M, 3) half-extents of the axis-aligned boxes of the discs (unit normals n (M, 3), radii r (M,)):
    along axis k a disc of radius r reaches r sqrt(1 - n_k^2) from its centre."""
    n = np.asarray(n, dtype=np.float64)
    return np.asarray(r, dtype=np.float64)[:, None] * np.sqrt(np.clip(1.0 - n * n, 0.0, 1.0))


def disc_box(c, n, r):
    """(lo, hi) (3,) of the discs' bounding box (unpadded)."""
    ext = disc_extent(n, r)
    return (c - ext).min(axis=0), (c + ext).max(axis=0)


def segment_box_window(o, d, t_end, lo, hi):
    """The parameter window [t0, t1] of each segment o + t d, 0 <= t <= t_end, inside the box [lo, hi].

    Empty where t0 > t1. Rays parallel to a slab are inside it for all t or for none.
    """
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    t0 = np.zeros(len(o))
    t1 = np.array(np.broadcast_to(np.asarray(t_end, np.float64), (len(o),)))
    # A component at a time (the (n, 3) temporaries cost twice as much), the same values.
    for k in range(3):
        ok, dk = o[:, k], d[:, k]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dk
            t_a = (lo[k] - ok) * inv
            t_b = (hi[k] - ok) * inv
        t_lo = np.minimum(t_a, t_b)
        t_hi = np.maximum(t_a, t_b, out=t_a)
        par = np.flatnonzero(dk == 0)
        if len(par):
            inside = (ok[par] >= lo[k]) & (ok[par] <= hi[k])
            t_lo[par] = np.where(inside, -np.inf, np.inf)
            t_hi[par] = np.where(inside, np.inf, -np.inf)
        np.maximum(t0, t_lo, out=t0)
        np.minimum(t1, t_hi, out=t1)
    return t0, t1



class GridIndex:
    """A uniform grid over the discs' bounding boxes, with empty-space skipping.

    Each disc is listed in every cell its (slightly padded) axis-aligned box
    touches, so it is tested by every ray that passes through one of them. A
    ray walks its cells in order (3D-DDA); the cells of one disc form an index
    box, and a walk that is monotone in every coordinate meets an index box in
    one contiguous run, so the pair is tested only in the first cell of that
    run: the walk's previous cell lies outside the disc's box. That makes each
    pair tested once without sorting, and it holds under rounding because only
    the walk's own cell sequence is consulted.

    Empty space is skipped: ``dist`` holds, per cell, the Chebyshev distance
    (in cells, capped) to the nearest non-empty cell, so a ray in a cell at
    distance k >= 2 jumps to the far side of the (2k-1)^3 block of empty cells
    around it. Skipped cells are empty, hence in no disc's box, so neither the
    run rule nor completeness changes; landing cells are clamped inside the
    empty block, which keeps the walk monotone.
    """

    MAX_SKIP = 24

    def __init__(self, c, n, r, cell_scale=1.0, max_res=256, max_cells=1 << 23, cell_size=None, skip=True,
                 box_pad=0.0):
        """Cell lists of the discs (c, n, r).

        ``box_pad`` (absolute, a scalar or one per disc) grows the discs' boxes on all sides (the end-point
        gather's slack).

        The cell size is ``cell_size`` if given (the GPU's rule), else the CPU rule below scaled by
        ``cell_scale``; either way at least size / ``max_res`` and enough for at most ``max_cells``
        cells. ``skip`` builds the empty-space distance field (the CPU walk uses it).
        """
        M = len(c)
        ext = disc_extent(n, r) + np.asarray(box_pad, dtype=np.float64).reshape(-1, 1)
        lo_w = c - ext
        hi_w = c + ext
        bmin = lo_w.min(axis=0)
        bmax = hi_w.max(axis=0)
        size = bmax - bmin
        scale = float(max(size.max(), 1e-9))
        pad = 1e-6 * scale
        bmin = bmin - 4 * pad
        bmax = bmax + 4 * pad
        size = bmax - bmin
        # Cubic cells about a disc diameter wide, but no finer than one disc
        # per cell for discs spread through a volume.
        vol = float(np.prod(np.maximum(size, scale * 1e-3)))
        if cell_size is not None:
            h = float(cell_size)
        else:
            h_vol = (vol / max(1.0, M)) ** (1.0 / 3.0)
            h_disc = 2.0 * float(np.median(r)) if M else scale
            h = cell_scale * max(min(h_disc, h_vol * 4.0), h_vol * 0.5)
        h = max(h, size.max() / max_res, (float(np.prod(size)) / max_cells) ** (1.0 / 3.0), 1e-12)
        res = np.maximum(1, np.ceil(size / h)).astype(np.int64)
        self.bmin, self.h, self.res = bmin, h, res
        self.bmax = bmin + res * h
        lo = np.clip(np.floor((lo_w - pad - bmin) / h), 0, res - 1).astype(np.int64)
        hi = np.clip(np.floor((hi_w + pad - bmin) / h), 0, res - 1).astype(np.int64)
        self.lo, self.hi = lo, hi
        span = hi - lo + 1
        per = span.prod(axis=1)
        disc_of = np.repeat(np.arange(M), per)
        k = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
        sy, sz = span[disc_of, 1], span[disc_of, 2]
        iz = k % sz
        iy = (k // sz) % sy
        ix = k // (sz * sy)
        cid = ((lo[disc_of, 0] + ix) * res[1] + (lo[disc_of, 1] + iy)) * res[2] + (lo[disc_of, 2] + iz)
        order = np.argsort(cid, kind="stable")
        self.cell_discs = disc_of[order]
        ncell = int(res.prod())
        counts = np.bincount(cid, minlength=ncell)
        self.cell_count = counts
        self.cell_start = np.concatenate([[0], np.cumsum(counts)])
        self.dist = self._distance(counts.reshape(tuple(res)) > 0).ravel() if skip else None

    @classmethod
    def _distance(cls, occ):
        """Chebyshev distance to the nearest occupied cell, capped at MAX_SKIP (cells outside count as empty)."""
        dist = np.full(occ.shape, cls.MAX_SKIP, dtype=np.int16)
        cur = occ.copy()
        dist[cur] = 0
        for k in range(1, cls.MAX_SKIP):
            grown = cur.copy()
            for ax in range(3):
                g = grown.copy()
                sl_a = [slice(None)] * 3
                sl_b = [slice(None)] * 3
                sl_a[ax], sl_b[ax] = slice(1, None), slice(None, -1)
                g[tuple(sl_a)] |= grown[tuple(sl_b)]
                g[tuple(sl_b)] |= grown[tuple(sl_a)]
                grown = g
            new = grown & ~cur
            if not new.any():
                break
            dist[new] = k
            cur = grown
        return dist

    def walk(self, o, d, L, end_tolerance, max_reach=0.0):
        """Yield (ray index, cell id, previous cell ijk) for every non-empty cell a ray visits."""
        res, h, bmin, bmax = self.res, self.h, self.bmin, self.bmax
        tmax_seg = L * (1.0 + end_tolerance) + max_reach / REACH_MIN_COS
        t0, t1 = segment_box_window(o, d, tmax_seg, bmin, bmax)
        idx = np.nonzero(t0 <= t1)[0]
        if idx.size == 0:
            return
        o, d, t0, t1 = o[idx], d[idx], t0[idx], t1[idx]
        p0 = o + t0[:, None] * d
        ijk = np.clip(np.floor((p0 - bmin) / h), 0, res - 1).astype(np.int64)
        step = np.where(d > 0, 1, np.where(d < 0, -1, 0)).astype(np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            absinv = np.where(step != 0, 1.0 / np.abs(d), np.inf)
            tdelta = h * absinv

        def t_next(ijk_, o_, d_, step_):
            with np.errstate(divide="ignore", invalid="ignore"):
                nxt = bmin + (ijk_ + (step_ > 0)) * h
                return np.where(step_ != 0, (nxt - o_) / d_, np.inf)

        tmax = t_next(ijk, o, d, step)
        prev = np.full_like(ijk, -2)
        stride = np.array([res[1] * res[2], res[2], 1], dtype=np.int64)
        while idx.size:
            cid = ijk @ stride
            nz = self.cell_count[cid] > 0
            if nz.any():
                yield idx[nz], cid[nz], prev[nz]
            prev = ijk.copy()
            kk = self.dist[cid].astype(np.int64)
            jump = kk >= 2
            alive = np.ones(idx.size, dtype=bool)
            walk = ~jump
            if walk.any():
                w = np.nonzero(walk)[0]
                axis = np.argmin(tmax[w], axis=1)
                tn = tmax[w, axis]
                ijk[w, axis] += step[w, axis]
                tmax[w, axis] += tdelta[w, axis]
                alive[w] = tn <= t1[w]
            if jump.any():
                j = np.nonzero(jump)[0]
                kj = kk[j, None]
                face = np.where(step[j] > 0, ijk[j] + kj, ijk[j] - kj + 1)
                with np.errstate(divide="ignore", invalid="ignore"):
                    tf = np.where(step[j] != 0, (bmin + face * h - o[j]) / d[j], np.inf)
                te = tf.min(axis=1)
                pj = o[j] + te[:, None] * d[j]
                land = np.floor((pj - bmin) / h).astype(np.int64)
                land = np.clip(land, ijk[j] - kj + 1, ijk[j] + kj - 1)
                land = np.clip(land, 0, res - 1)
                ijk[j] = land
                tmax[j] = t_next(land, o[j], d[j], step[j])
                alive[j] = te <= t1[j]
            alive &= np.all((ijk >= 0) & (ijk < res), axis=1)
            if not alive.all():
                idx, ijk, prev, tmax, tdelta, step, t1, o, d = (
                    idx[alive], ijk[alive], prev[alive], tmax[alive], tdelta[alive], step[alive], t1[alive],
                    o[alive], d[alive])


def stable_order(keys):
    """``np.argsort(keys, kind="stable")`` for non-negative integer keys, by 16-bit radix passes (NumPy's
    stable sort is a radix sort for 16-bit keys only, a merge sort above): the same permutation, in about
    0.4x the time for a million cell ids."""
    keys = np.asarray(keys)
    if len(keys) == 0:
        return np.zeros(0, np.int64)
    top = int(keys.max())
    if int(keys.min()) < 0 or top >= 1 << 32:
        return np.argsort(keys, kind="stable")
    order = np.argsort((keys & 0xFFFF).astype(np.uint16), kind="stable")
    if top >= 1 << 16:
        high = (keys >> 16).astype(np.uint16)
        order = order[np.argsort(high[order], kind="stable")]
    return order
