# SPDX-License-Identifier: GPL-3.0-or-later
"""The uniform grid of the compute mode: the CPU backend's ``GridIndex`` with the GPU's cell size.

The CPU backend's cell lists (each disc listed in every cell its padded box touches), trimmed to the cells
the disc's plane and rim can reach (``trim_to_discs``): the GPU walk counts a crossing in the cell that holds
it, so it needs no more (the CPU walk's first-cell-of-the-run rule needs the whole box). The GPU walk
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


def UniformGrid(c, n, r, cells_per_disc=4.0, max_res=256, cell_size=None, max_cells=MAX_CELLS, trim=True):
    """A ``GridIndex`` of the discs with cubic cells of side ``cell_size`` (default: the volume rule), each
    disc's listings trimmed to the cells its plane and rim can reach (``trim``, below)."""
    h = volume_cell_size(c, n, r, cells_per_disc) if cell_size is None else float(cell_size)
    grid = GridIndex(c, n, r, max_res=max_res, cell_size=h, skip=False, max_cells=int(max_cells))
    if trim:
        trim_to_discs(grid, c, n, r)
    return grid


def trim_to_discs(grid, c, n, r, chunk=1 << 21):
    """Drop the listings of cells that a disc's box touches but the disc cannot: the cell's box is off the
    disc's plane (|n.(b - c)| > e (|n_x| + |n_y| + |n_z|), b the cell's centre, e its half side) or farther
    from the centre than r. Both tests are padded by the grid's own pad (1e-6 of the scene's size, far above
    the float32 rounding of a crossing point), so every cell holding a point of a disc still lists it.

    Only for a walk that counts a crossing in the cell that holds it (the compute mode's parameter windows);
    the CPU walk's first-cell-of-the-run rule needs the whole box. A tilted disc in a volume keeps about
    half its box's cells; a flat one on an axis plane most of them.
    """
    h = float(grid.h)
    pad = 1e-6 * float((grid.res * h).max())
    e = 0.5 * h
    res = grid.res
    cnt = np.diff(grid.cell_start)
    cells = np.repeat(np.arange(len(cnt), dtype=np.int64), cnt)
    keep = np.empty(len(cells), bool)
    for s in range(0, len(cells), chunk):
        cid = cells[s:s + chunk]
        j = grid.cell_discs[s:s + chunk]
        ijk = np.stack([cid // (res[1] * res[2]), (cid // res[2]) % res[1], cid % res[2]], axis=1)
        b = grid.bmin + (ijk + 0.5) * h
        w = b - c[j]
        nj = n[j]
        slab = np.abs(np.einsum("ij,ij->i", w, nj)) <= e * np.abs(nj).sum(axis=1) + pad
        gap = np.maximum(np.abs(w) - e, 0.0)
        near = np.einsum("ij,ij->i", gap, gap) <= (r[j] + pad) ** 2
        keep[s:s + chunk] = slab & near
    grid.cell_discs = grid.cell_discs[keep]
    counts = np.bincount(cells[keep], minlength=len(cnt))
    grid.cell_count = counts
    grid.cell_start = np.concatenate([[0], np.cumsum(counts)])
    return grid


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
