# SPDX-License-Identifier: GPL-3.0-or-later
"""The crossing predicate (estimate.py's module doc states it), for paired rows: the one test every estimator
(the brute force, the grid walk, the end-point gather) is exact against."""
from __future__ import annotations

import numpy as np

from .grid import REACH_MIN_COS

DEFAULT_END_TOLERANCE = 1e-4

__all__ = ["DEFAULT_END_TOLERANCE", "crossing_mask"]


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
