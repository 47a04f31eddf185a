# SPDX-License-Identifier: GPL-3.0-or-later
"""Flux through tangent-plane discs: the DETP estimator core.

``disc_flux`` sums, for every disc, the power of the ray segments that cross it
from its front side. The crossing predicate is the same for every backend:

    ray i adds power_i to disc j  iff
        dot(d_i, n_j) < 0                              (arrives from the front)
        t = dot(c_j - o_i, n_j) / dot(d_i, n_j)
        0 < t <= L_i * (1 + end_tolerance)             (within the segment)
                 + reach_j / max(-dot(d_i, n_j), 0.1)
        |o_i + t d_i - c_j|^2 <= r_j^2                 (inside the disc)
        dot(o_i + t d_i - c_j, u_jk) <= D_jk  for all k (on this side of every clip chord)

``reach`` (per disc, default 0) is for discs on concave surfaces: there the
tangent disc lies up to r^2/(2R) *behind* the surface, so a segment that ends
on the surface near the disc never gets to its plane. With ``reach_j`` set to
that gap, a segment ending within the disc's footprint is carried on to the
plane. The cosine is clamped at 0.1 so grazing rays are not carried far.

``clip`` (per disc K chords (u_jk, D_jk), default none) cuts the disc by a
chord for every wall that meets or crosses it (see clipping.py); D_jk = 1e30
is no chord.

``end_tolerance`` (relative, default 1e-4) exists for the common case of a
photon segment that *ends* on the surface the disc lies on: rounding puts the
plane crossing a few ulps before or after ``L_i``, and the tolerance makes it
count exactly once. The next segment of that photon starts at the same point
going away from the surface (dot(d, n) > 0 for a disc on the side it
reflects to), so it is never counted again. Grazing rays (dot(d, n) -> 0-)
give a huge t that fails the length test; dot(d, n) == 0 is rejected before
any division.

Backends:
- ``"cpu"``: a uniform grid over the discs, rays walked through it with a
  vectorised 3D-DDA, each (ray, disc) pair tested exactly once (see
  ``GridIndex``). float64 throughout.
- ``"brute"``: every pair, in chunks. The reference for tests.
- the GPU backend (moderngl, ``gpu/``) is not dispatched from here: it is
  ``backends.GPUBackend`` (and ``backends.gpu_disc_flux``), above the engine.
"""
from __future__ import annotations

import numpy as np

from .errors import DetpError

DEFAULT_END_TOLERANCE = 1e-4

BACKENDS = ("cpu", "brute")


class EstimatorError(DetpError):
    """Bad input to the estimator, with the reason."""


def _as2d(name, a, cols, dtype=np.float64):
    a = np.asarray(a, dtype=dtype)
    if a.ndim == 1 and cols == 1:
        a = a[:, None]
    if a.ndim != 2 or (cols is not None and a.shape[1] != cols):
        want = f"(N, {cols})" if cols is not None else "(N, C)"
        raise EstimatorError(f"{name} must have shape {want}, got {a.shape}")
    return a


def validate_reach(reach, M):
    """None, or a float64 (M,) array of per-disc reach >= 0."""
    if reach is None:
        return None
    a = np.asarray(reach, dtype=np.float64).reshape(-1)
    if len(a) != M:
        raise EstimatorError(f"reach has {len(a)} values but there are {M} discs")
    if a.size and (not np.all(np.isfinite(a)) or a.min() < 0):
        raise EstimatorError("reach must be finite and >= 0")
    return a if a.size and a.max() > 0 else None


def validate_inputs(origins, directions, lengths, power, centers, normals, radii):
    """Check shapes and values; return float64 arrays (o, d, L, P, c, n, r)."""
    o = _as2d("origins", origins, 3)
    d = _as2d("directions", directions, 3)
    L = np.asarray(lengths, dtype=np.float64).reshape(-1)
    P = np.asarray(power, dtype=np.float64)
    if P.ndim == 1:
        P = P[:, None]
    if P.ndim != 2:
        raise EstimatorError(f"power must have shape (N,) or (N, C), got {P.shape}")
    c = _as2d("centers", centers, 3)
    n = _as2d("normals", normals, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    N, M = len(o), len(c)
    for name, a in (("directions", d), ("lengths", L), ("power", P)):
        if len(a) != N:
            raise EstimatorError(f"{name} has {len(a)} rows but origins has {N}")
    for name, a in (("normals", n), ("radii", r)):
        if len(a) != M:
            raise EstimatorError(f"{name} has {len(a)} rows but centers has {M}")
    for name, a in (("origins", o), ("directions", d), ("lengths", L), ("power", P),
                    ("centers", c), ("normals", n), ("radii", r)):
        if a.size and not np.all(np.isfinite(a)):
            raise EstimatorError(f"{name} contains NaN or infinite values")
    if L.size and L.min() < 0:
        raise EstimatorError("lengths must be >= 0")
    if r.size and r.min() < 0:
        raise EstimatorError("radii must be >= 0")
    return o, d, L, P, c, n, r


REACH_MIN_COS = 0.1


def segment_box_window(o, d, t_end, lo, hi):
    """The parameter window [t0, t1] of each segment o + t d, 0 <= t <= t_end, inside the box [lo, hi].

    Empty where t0 > t1. Rays parallel to a slab are inside it for all t or for none.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t_a = (lo - o) * inv
        t_b = (hi - o) * inv
    inside = (o >= lo) & (o <= hi)
    t_lo = np.where(d == 0, np.where(inside, -np.inf, np.inf), np.minimum(t_a, t_b))
    t_hi = np.where(d == 0, np.where(inside, np.inf, -np.inf), np.maximum(t_a, t_b))
    return np.maximum(t_lo.max(axis=1), 0.0), np.minimum(t_hi.min(axis=1), t_end)


def validate_clip(clip, M):
    """None, or a float64 (M, K, 4) array of clip chords (unit u, D), K >= 1; (M, 4) is one chord per disc.

    Chord slots no disc uses (D >= 1e29 everywhere) are dropped.
    """
    if clip is None:
        return None
    a = np.asarray(clip, dtype=np.float64)
    if a.ndim == 2:
        a = a[:, None, :]
    if a.ndim != 3 or a.shape[0] != M or a.shape[2] != 4:
        raise EstimatorError(f"clip must have shape ({M}, 4) or ({M}, K, 4), got {a.shape}")
    if a.size and not np.all(np.isfinite(a)):
        raise EstimatorError("clip must be finite (use a large D for no clip)")
    a = a[:, (a[:, :, 3] < 1e29).any(axis=0)] if a.size else a
    return a if a.size else None


def crossing_mask(o, d, L, c, n, r, end_tolerance=DEFAULT_END_TOLERANCE, reach=None, clip=None):
    """The crossing predicate for paired rows (o[k], d[k], L[k]) x (c[k], n[k], r[k], reach[k], clip[k]).

    All arguments broadcast; returns a boolean array. ``clip[k]`` is one chord (4,) or K chords (K, 4):
    with K chords, give ``clip`` all the dimensions of the broadcast rows (one more than ``o``'s).
    """
    dn = np.einsum("...i,...i->...", d, n)
    front = dn < 0.0
    safe = np.where(front, dn, -1.0)
    t = np.einsum("...i,...i->...", c - o, n) / safe
    tmax = L * (1.0 + end_tolerance)
    if reach is not None:
        tmax = tmax + reach / np.maximum(-safe, REACH_MIN_COS)
    ok = front & (t > 0.0) & (t <= tmax)
    p = o + t[..., None] * d - c
    ok &= np.einsum("...i,...i->...", p, p) <= r * r
    if clip is not None:
        clip = np.asarray(clip)
        if clip.ndim <= p.ndim:  # one chord per disc, (..., 4)
            clip = clip[..., None, :]
        if np.ndim(ok) == 0:
            ok &= bool(np.all(np.einsum("i,ki->k", p, clip[..., :3]) <= clip[..., 3]))
        else:
            # Only the pairs that passed the rest (a few of the candidates) take the chord tests.
            sel = np.nonzero(ok)
            cs = np.broadcast_to(clip, ok.shape + clip.shape[-2:])[sel]
            ps = np.broadcast_to(p, ok.shape + (3,))[sel]
            ok[sel] = np.all(np.einsum("ni,nki->nk", ps, cs[..., :3]) <= cs[..., 3], axis=1)
    return ok


def _brute(o, d, L, P, c, n, r, end_tolerance, reach=None, clip=None, chunk=1 << 22):
    M = len(c)
    out = np.zeros((M, P.shape[1]))
    if len(o) == 0 or M == 0:
        return out
    step = max(1, chunk // max(1, M))
    for s in range(0, len(o), step):
        sl = slice(s, s + step)
        hit = crossing_mask(o[sl, None, :], d[sl, None, :], L[sl, None],
                            c[None], n[None], r[None], end_tolerance, None if reach is None else reach[None],
                            None if clip is None else clip[None])
        out += hit.T.astype(np.float64) @ P[sl]
    return out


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

    def __init__(self, c, n, r, cell_scale=1.0, max_res=256, max_cells=1 << 23, cell_size=None, skip=True):
        """Cell lists of the discs (c, n, r).

        The cell size is ``cell_size`` if given (the GPU's rule), else the CPU rule below scaled by
        ``cell_scale``; either way at least size / ``max_res`` and enough for at most ``max_cells``
        cells. ``skip`` builds the empty-space distance field (the CPU walk uses it).
        """
        M = len(c)
        ext = r[:, None] * np.sqrt(np.clip(1.0 - n * n, 0.0, 1.0))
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


def _grid(o, d, L, P, c, n, r, end_tolerance, reach=None, clip=None, chunk=1 << 21, cell_scale=0.5):
    M = len(c)
    out = np.zeros((M, P.shape[1]))
    if len(o) == 0 or M == 0:
        return out
    grid = GridIndex(c, n, r, cell_scale=cell_scale)
    max_reach = 0.0 if reach is None else float(reach.max())
    pend = []
    pend_n = 0

    def flush(batch):
        ray = np.concatenate([b[0] for b in batch])
        cid = np.concatenate([b[1] for b in batch])
        prev = np.concatenate([b[2] for b in batch])
        cnt = grid.cell_count[cid]
        tot = int(cnt.sum())
        rr = np.repeat(ray, cnt)
        pp = np.repeat(prev, cnt, axis=0)
        k = np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        dd = grid.cell_discs[np.repeat(grid.cell_start[cid], cnt) + k]
        first = ~np.all((pp >= grid.lo[dd]) & (pp <= grid.hi[dd]), axis=1)
        rr, dd = rr[first], dd[first]
        hit = crossing_mask(o[rr], d[rr], L[rr], c[dd], n[dd], r[dd], end_tolerance,
                            None if reach is None else reach[dd], None if clip is None else clip[dd])
        rr, dd = rr[hit], dd[hit]
        for ch in range(P.shape[1]):
            out[:, ch] += np.bincount(dd, weights=P[rr, ch], minlength=M)

    # Walk rays in slices so the candidate lists stay bounded.
    ray_step = 1 << 16
    for s in range(0, len(o), ray_step):
        sl = slice(s, s + ray_step)
        for ray, cid, prev in grid.walk(o[sl], d[sl], L[sl], end_tolerance, max_reach):
            pend.append((ray + s, cid, prev))
            pend_n += int(grid.cell_count[cid].sum())
            if pend_n >= chunk:
                flush(pend)
                pend, pend_n = [], 0
    if pend:
        flush(pend)
    return out


def disc_flux(origins, directions, lengths, power, centers, normals, radii, *,
              backend="cpu", end_tolerance=DEFAULT_END_TOLERANCE, reach=None, clip=None):
    """Power crossing each disc from its front side.

    Parameters
    ----------
    origins, directions : (N, 3) ray segment origins and unit directions.
    lengths : (N,) segment lengths (a photon that leaves the scene has a long one).
    power : (N,) or (N, C) power carried by each segment.
    centers, normals, radii : (M, 3), (M, 3) unit, (M,) discs.
    backend : "cpu" (grid, default) or "brute" (all pairs); the GPU is backends.gpu_disc_flux.
    end_tolerance : relative tolerance at the segment's end, see the module doc.
    reach : optional (M,) per-disc carry-on distance for concave surfaces, see the module doc.
    clip : optional (M, 4) or (M, K, 4) per-disc chords (unit in-plane u, distance D), see the module doc.

    Returns
    -------
    (M, C) float64 array of flux per disc.
    """
    if backend == "gpu":  # the GPU backend is an object above the engine (no gpu/ import here)
        raise EstimatorError("disc_flux runs the CPU estimators; the GPU one is detp_addon.backends.GPUBackend "
                             "(or backends.gpu_disc_flux, with these arguments)")
    if backend not in BACKENDS:
        raise EstimatorError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if not (0.0 <= end_tolerance < 1.0):
        raise EstimatorError("end_tolerance must be in [0, 1)")
    o, d, L, P, c, n, r = validate_inputs(origins, directions, lengths, power, centers, normals, radii)
    reach = validate_reach(reach, len(c))
    clip = validate_clip(clip, len(c))
    if backend == "brute":
        return _brute(o, d, L, P, c, n, r, end_tolerance, reach, clip)
    if backend == "cpu":
        return _grid(o, d, L, P, c, n, r, end_tolerance, reach, clip)
    raise AssertionError(backend)  # unreachable: BACKENDS is checked above
