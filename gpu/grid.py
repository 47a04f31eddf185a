# SPDX-License-Identifier: GPL-3.0-or-later
"""The uniform grid of the compute mode: the CPU backend's ``GridIndex`` with the GPU's cell size.

Same cell lists and dedupe rule as the CPU backend (each disc listed in every cell its padded box touches;
a pair is tested only in the first cell of the walk's contiguous run through the disc's box). The GPU walk
does not skip empty space, so it sizes cells by volume: about ``cells_per_disc`` cells per disc for discs
spread through a volume (fewer non-empty ones on surfaces).
"""
from __future__ import annotations

import numpy as np

from ..detp_addon.estimate import GridIndex


def UniformGrid(c, n, r, cells_per_disc=4.0, max_res=256):
    """A ``GridIndex`` of the discs with cubic cells of volume (box volume / (M cells_per_disc))."""
    ext = r[:, None] * np.sqrt(np.clip(1.0 - n * n, 0.0, 1.0))
    size = (c + ext).max(axis=0) - (c - ext).min(axis=0)
    scale = float(max(size.max(), 1e-9))
    vol = float(np.prod(np.maximum(size, scale * 1e-3)))
    h = (vol / max(1.0, len(c) * float(cells_per_disc))) ** (1.0 / 3.0)
    return GridIndex(c, n, r, max_res=max_res, cell_size=h, skip=False)
