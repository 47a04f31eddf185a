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
reflects to), so it is never counted again. Given the face each segment ended on
(``end_face``, ``faces``: the bake's ``Segments.end_face``), a crossing past the end (t > L) counts only
for a disc whose plane holds that face: a photon that ends on a wall of no thickness just above a floor
is not carried on through the wall onto the floor beyond it (docs/leaks.md). Grazing rays (dot(d, n) -> 0-)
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
from .crossings import by_kind, end_gather
from .planes import plane_gather
from .inputs import Rays, Targets
from .grid import REACH_MIN_COS, GridIndex, disc_extent, segment_box_window  # noqa: F401 (re-exported)
from .predicate import DEFAULT_END_TOLERANCE, crossing_mask  # noqa: F401 (re-exported)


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


def _all_finite(a) -> bool:
    """Whether every value of a (non-empty) float array is finite: its min and max are (a NaN anywhere makes
    both NaN, an infinity is one of them), two reductions without np.isfinite's array of the same size (the
    clip chords of a 512² lightmap set are 26 M values a photon batch)."""
    return bool(np.isfinite(a.min()) and np.isfinite(a.max()))


def validate_reach(reach, M):
    """None, or a float64 (M,) array of per-disc reach >= 0."""
    if reach is None:
        return None
    a = np.asarray(reach, dtype=np.float64).reshape(-1)
    if len(a) != M:
        raise EstimatorError(f"reach has {len(a)} values but there are {M} discs")
    if a.size and (not _all_finite(a) or a.min() < 0):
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
        if a.size and not _all_finite(a):
            raise EstimatorError(f"{name} contains NaN or infinite values")
    if L.size and L.min() < 0:
        raise EstimatorError("lengths must be >= 0")
    if r.size and r.min() < 0:
        raise EstimatorError("radii must be >= 0")
    return o, d, L, P, c, n, r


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
    if a.size and not _all_finite(a):
        raise EstimatorError("clip must be finite (use a large D for no clip)")
    if a.size:
        used = np.array([bool((a[:, k, 3] < 1e29).any()) for k in range(a.shape[1])])
        if not used.all():  # (no copy where every slot is in use)
            a = a[:, used]
    return a if a.size else None


def _brute(rays, targets, chunk=1 << 22):
    """(M, C) flux by every (segment, disc) pair, in chunks: the reference."""
    o, d, L, P = rays.arrays()
    end_tolerance = rays.end_tolerance
    c, n, r, reach, clip = targets.arrays()
    M = len(c)
    out = np.zeros((M, P.shape[1]))
    if len(o) == 0 or M == 0:
        return out
    step = max(1, chunk // max(1, M))
    for s in range(0, len(o), step):
        sl = slice(s, s + step)
        ends = rays.ends(sl)
        hit = crossing_mask(o[sl, None, :], d[sl, None, :], L[sl, None],
                            c[None], n[None], r[None], end_tolerance, None if reach is None else reach[None],
                            None if clip is None else clip[None], **ends)
        out += hit.T.astype(np.float64) @ P[sl]
    return out


def _grid(rays, targets, chunk=1 << 21, cell_scale=0.5):
    """(M, C) flux by the grid walk (``GridIndex``): each (segment, disc) pair of a shared cell tested once."""
    o, d, L, P = rays.arrays()
    end_tolerance = rays.end_tolerance
    c, n, r, reach, clip = targets.arrays()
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
                            None if reach is None else reach[dd], None if clip is None else clip[dd],
                            **rays.ends(rr))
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



def validate_flush(flush, M):
    """None, or a bool (M,) array of flush discs."""
    if flush is None:
        return None
    f = np.asarray(flush)
    if f.shape != (M,) or f.dtype != bool:
        raise EstimatorError(f"flush must be a bool array of shape ({M},), got {f.dtype} {f.shape}")
    return f if f.any() else None


def validate_plane(plane, M):
    """None, or an int (M,) array of plane-group labels (-1: none; planes.plane_groups)."""
    if plane is None:
        return None
    p = np.asarray(plane)
    if p.shape != (M,) or p.dtype.kind not in "iu":
        raise EstimatorError(f"plane must be an int array of shape ({M},), got {p.dtype} {p.shape}")
    return p.astype(np.int64) if (p >= 0).any() else None


def validate_ends(end_face, faces, N):
    """(end_face int64 (N,), faces float64 (T + 1, 6)), or (None, None) where either is None."""
    if end_face is None or faces is None:
        return None, None
    f = np.asarray(end_face)
    F = np.asarray(faces, np.float64)
    if F.ndim != 2 or F.shape[1] != 6 or len(F) < 1:
        raise EstimatorError(f"faces must have shape (T + 1, 6) (predicate.face_table), got {F.shape}")
    if f.shape != (N,) or f.dtype.kind not in "iu":
        raise EstimatorError(f"end_face must be an int array of shape ({N},), got {f.dtype} {f.shape}")
    if f.size and (f.min() < -1 or f.max() > len(F) - 2):
        raise EstimatorError(f"end_face must be in [-1, {len(F) - 2}] (-1: no face)")
    return f, F  # (int32 as the tracer records them: 4 bytes a segment, no copy)


def disc_flux(origins, directions, lengths, power, centers, normals, radii, *,
              backend="cpu", end_tolerance=DEFAULT_END_TOLERANCE, reach=None, clip=None, flush=None, plane=None,
              end_face=None, faces=None):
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
    flush : optional (M,) bool, the discs that lie in an opaque flat surface (``crossings.flush_discs``):
        their crossings are found by the end-point gather (``crossings.end_gather``) instead of the walk.
        Ignored by ``"brute"``. A disc wrongly marked flush loses the crossings in the middle of segments.
    plane : optional (M,) int, the discs' plane groups (``planes.plane_groups`` of these discs, -1 for
        none): a grouped disc's crossings are found by the plane gather (``planes.plane_gather``), flush or
        not. Ignored by ``"brute"``. Labels that are not the discs' own planes lose crossings.
    end_face, faces : optional (N,) int, the triangle each segment ended on (-1: none), and the scene's
        ``predicate.face_table``: a crossing past a segment's end (t in (L, L (1 + end_tolerance)]) then
        counts only for the discs whose plane holds that face (predicate.crossing_mask). Every CPU path.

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
    end_face, faces = validate_ends(end_face, faces, len(o))
    rays = Rays(o, d, L, P, end_tolerance, end_face, faces)
    if backend == "brute":
        return _brute(rays, Targets(c, n, r, reach=reach, clip=clip))
    flush = validate_flush(flush, len(c))
    plane = validate_plane(plane, len(c))
    targets = Targets(c, n, r, reach=reach, clip=clip, flush=flush, plane=plane)
    if backend == "cpu":
        if flush is None and plane is None:
            return _grid(rays, targets)
        return by_kind(targets, P.shape[1], lambda t: plane_gather(rays, t), lambda t: end_gather(rays, t),
                       lambda t: _grid(rays, t))
    raise AssertionError(backend)  # unreachable: BACKENDS is checked above
