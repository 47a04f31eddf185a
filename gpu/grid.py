# SPDX-License-Identifier: GPL-3.0-or-later
"""The uniform grid of the compute mode: the CPU backend's ``GridIndex`` with the GPU's cell size.

Same cell lists and dedupe rule as the CPU backend (each disc listed in every cell its padded box touches;
a pair is tested only in the first cell of the walk's contiguous run through the disc's box). The GPU walk
does not skip empty space, so it sizes cells by volume: about ``cells_per_disc`` cells per disc for discs
spread through a volume (fewer non-empty ones on surfaces).

Dense discs on surfaces (lightmap texels: 1.3 M discs on five 2 m walls) make that rule's cells much
smaller than the discs, and each disc is then listed in dozens of cells (36.7 M entries, 2.2 GiB, at 512^2
per wall). ``footprint`` counts a grid's entries and cells without building it, so the compute mode can
pick a coarser cell that fits the context's storage buffers (``fit_cell_size``) before it pages the discs.
"""
from __future__ import annotations

import numpy as np

from ..detp_addon.grid import GridIndex, disc_box, disc_extent

MAX_CELLS = 1 << 23  # GridIndex's default


def volume_cell_size(c, n, r, cells_per_disc=4.0):
    """The volume rule: cubic cells of volume (box volume / (M cells_per_disc))."""
    lo, hi = disc_box(c, n, r)
    size = hi - lo
    scale = float(max(size.max(), 1e-9))
    vol = float(np.prod(np.maximum(size, scale * 1e-3)))
    return (vol / max(1.0, len(c) * float(cells_per_disc))) ** (1.0 / 3.0)


def UniformGrid(c, n, r, cells_per_disc=4.0, max_res=256, cell_size=None, max_cells=MAX_CELLS):
    """A ``GridIndex`` of the discs with cubic cells of side ``cell_size`` (default: the volume rule)."""
    h = volume_cell_size(c, n, r, cells_per_disc) if cell_size is None else float(cell_size)
    return GridIndex(c, n, r, max_res=max_res, cell_size=h, skip=False, max_cells=int(max_cells))


def footprint(c, n, r, h, max_res=256, max_cells=MAX_CELLS, stride=1):
    """(cell side, cell entries, cells) of ``UniformGrid(c, n, r, cell_size=h, ...)``, without building it.

    The same arithmetic as ``GridIndex.__init__`` (float64); the compute mode still checks the built
    grid's sizes against the limits before it makes a buffer. ``stride`` > 1 counts the entries of every
    stride-th disc only and scales the sum (the grid's box still from all discs): an estimate.
    """
    M = len(c)
    if M == 0:
        return float(h), 0, 1
    ext = disc_extent(n, r)
    lo_w, hi_w = c - ext, c + ext
    bmin, bmax = lo_w.min(axis=0), hi_w.max(axis=0)
    size = bmax - bmin
    scale = float(max(size.max(), 1e-9))
    pad = 1e-6 * scale
    bmin = bmin - 4 * pad
    size = bmax + 4 * pad - bmin
    h = max(float(h), size.max() / max_res, (float(np.prod(size)) / max_cells) ** (1.0 / 3.0), 1e-12)
    res = np.maximum(1, np.ceil(size / h)).astype(np.int64)
    if stride > 1:
        lo_w, hi_w = lo_w[::stride], hi_w[::stride]
    lo = np.clip(np.floor((lo_w - pad - bmin) / h), 0, res - 1).astype(np.int64)
    hi = np.clip(np.floor((hi_w + pad - bmin) / h), 0, res - 1).astype(np.int64)
    entries = float((hi - lo + 1).prod(axis=1).sum()) * (M / len(lo_w))
    return h, int(np.ceil(entries)), int(res.prod())
