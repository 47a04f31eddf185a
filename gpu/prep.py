# SPDX-License-Identifier: GPL-3.0-or-later
"""CPU-side preparation shared by both GPU modes (float64, then float32).

The GPU works in float32, so everything it sees is first moved, in float64,
into a frame whose origin is the centre of the discs' bounding box, and every
ray is clipped to that box: its origin becomes the entry point o + t0 d and
its parameter range becomes (-t0, L (1 + end_tolerance) - t0]. The predicate
is unchanged (t is measured from the new origin), but the float32 values are
all of the size of the scene, so rounding is relative to the scene, not to
how far away a ray started. Rays that miss the box are dropped.
"""
from __future__ import annotations

import sys

import numpy as np

from ..detp_addon.grid import disc_box, segment_box_window


def disc_bounds(c, n, r, pad_rel=1e-5):
    lo, hi = disc_box(c, n, r)
    pad = pad_rel * float(max((hi - lo).max(), 1e-9)) + 1e-30
    return lo - pad, hi + pad


def clip_rays(o, d, L, end_tolerance, lo, hi, extra_end=0.0):
    """Indices of the rays whose segment meets the box [lo, hi], their directions, entry point, t start,
    t end, and where they leave the box (t from the entry point, float64).

    ``extra_end`` lengthens the segments for the box test only (the largest
    per-disc reach carry-on); the returned t end is the predicate's.
    """
    t_pred = L * (1.0 + end_tolerance)
    t0, t1 = segment_box_window(o, d, t_pred + extra_end, lo, hi)
    keep = np.nonzero(t0 <= t1)[0]
    t0 = t0[keep]
    dk = kept_rows(d, keep)
    entry = dk * t0[:, None]
    entry += kept_rows(o, keep)
    return keep, dk, entry, -t0, t_pred[keep] - t0, t1[keep] - t0


def kept_rows(a, keep):
    """a[keep] for an array and sorted indices ``keep``: ``a`` itself (no copy) where every row is kept, else
    np.take along axis 0 (numpy's fancy indexing of (n, 3) float64 rows is ~10x slower)."""
    return a if len(keep) == len(a) else np.take(a, keep, axis=0)


class Prepared:
    """Rays and discs in the GPU's frame, float32, plus the fixed-point power."""

    def __init__(self, rays, targets, reach_min_cos=0.1):
        """``rays`` (``inputs.Rays``) and ``targets`` (``inputs.Targets``: its discs, reach and clip) in float64."""
        o, d, L, P = rays.arrays()
        c, n, r, reach, clip = targets.centers, targets.normals, targets.radii, targets.reach, targets.clip
        self.M = len(c)
        self.C = P.shape[1]
        lo, hi = disc_bounds(c, n, r)
        self.shift = 0.5 * (lo + hi)
        self.lo, self.hi = lo - self.shift, hi - self.shift
        self.reach = reach
        self.clip = clip
        self.reach_min_cos = float(reach_min_cos)
        # A ray may cross a disc up to reach / max(-d.n, reach_min_cos) past its end.
        self.extra_end = 0.0 if reach is None else float(reach.max()) / self.reach_min_cos
        keep, dk, entry, t_lo, t_end, t_out = clip_rays(o, d, L, rays.end_tolerance, lo, hi, self.extra_end)
        self.keep = keep
        self.N = len(keep)
        self.o = (entry - self.shift).astype(np.float32)
        self.d = dk.astype(np.float32)
        self.t_lo = t_lo.astype(np.float32)
        self.t_end = t_end.astype(np.float32)
        self.t_out = t_out  # where the segment (reach carry-on included) leaves the discs' box
        self.P = kept_rows(P, keep)
        self.c = (c - self.shift).astype(np.float32)
        self.n = n.astype(np.float32)
        self.r = r.astype(np.float32)


def fixed_point(P, bits=30):
    """(int32 array, scale per channel): P ~= q / scale, |q| <= 2^bits."""
    # Each channel's largest |P| from its column's max and min (a reduction over axis 0 of an (N, C) array,
    # and np.abs's copy, cost 7x as much: 25 ms a batch of the demo)
    amax = (np.array([max(float(P[:, k].max()), -float(P[:, k].min())) for k in range(P.shape[1])])
            if len(P) else np.zeros(P.shape[1]))
    scale = np.where(amax > 0, (2.0 ** bits) / np.where(amax > 0, amax, 1.0), 1.0)
    q = np.multiply(P, scale)
    np.rint(q, out=q)
    return q.astype(np.int32), scale  # |q| <= 2^bits < 2^31: the cast is exact


def fixed_to_float(words, M, C, scale):
    """Combine (lo, hi) uint32 words into int64 two's complement and divide by the scale."""
    w = np.ascontiguousarray(words, dtype=np.uint32).reshape(M, C, 2)
    if sys.byteorder == "little":  # (lo, hi) in memory is the little-endian int64 itself: no shifts or copies
        v = w.view(np.int64).reshape(M, C)
    else:
        w = w.astype(np.uint64)
        v = ((w[..., 1] << np.uint64(32)) | w[..., 0]).view(np.int64)
    return v.astype(np.float64) / scale[None, :]
