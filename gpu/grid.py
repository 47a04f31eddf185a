# SPDX-License-Identifier: GPL-3.0-or-later
"""The uniform grid of the compute mode, built with numpy.

The same construction and dedupe rule as the CPU backend's ``_GridIndex``
(each disc listed in every cell its padded box touches; a pair is tested only
in the first cell of the walk's contiguous run through the disc's box), kept
here so the GPU backend does not depend on that private class's signature.
"""
from __future__ import annotations

import numpy as np


class UniformGrid:
    def __init__(self, c, n, r, cells_per_disc=4.0, max_res=256, pad_rel=1e-6):
        M = len(c)
        ext = r[:, None] * np.sqrt(np.clip(1.0 - n * n, 0.0, 1.0))
        lo_w = c - ext
        hi_w = c + ext
        bmin = lo_w.min(axis=0)
        bmax = hi_w.max(axis=0)
        size = bmax - bmin
        scale = float(max(size.max(), 1e-9))
        pad = pad_rel * scale
        bmin = bmin - 4 * pad
        bmax = bmax + 4 * pad
        size = bmax - bmin
        # Cubic cells, about `cells_per_disc` cells per disc for discs spread
        # through a volume (fewer non-empty ones on surfaces).
        target = max(1.0, M * float(cells_per_disc))
        vol = float(np.prod(np.maximum(size, scale * 1e-3)))
        h = (vol / target) ** (1.0 / 3.0)
        h = max(h, size.max() / max_res, 1e-12)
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
        counts = np.bincount(cid, minlength=int(res.prod()))
        self.cell_start = np.concatenate([[0], np.cumsum(counts)])
