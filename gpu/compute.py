# SPDX-License-Identifier: GPL-3.0-or-later
"""``mode="compute"``: a uniform grid over the discs in SSBOs, one compute
invocation per ray walking it (3D-DDA), integer atomics for the flux.

The grid (``grid.UniformGrid``, built with numpy: the CPU backend's cell
lists and first-cell-of-the-run dedupe rule) is uploaded once.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np

from .context import GPUUnavailable
from .grid import UniformGrid
from .prep import Prepared, fixed_point, fixed_to_float

MAX_RES = 1000  # cell coordinates are packed in 10 bits


def _pack_cells(a):
    a = a.astype(np.uint32)
    return a[:, 0] | (a[:, 1] << np.uint32(10)) | (a[:, 2] << np.uint32(20))


def _pieces(prep, grid, piece_cells):
    """(ws, lo, hi, ray) rows: each ray cut into pieces of about `piece_cells` cells of walk."""
    N = prep.N
    o = prep.o.astype(np.float64)
    d = prep.d.astype(np.float64)
    # Parameter where the ray leaves the grid box (it starts inside or on it).
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (grid.bmin - o) / d
        tb = (grid.bmax - o) / d
    t_exit = np.where(d == 0, np.inf, np.maximum(ta, tb)).min(axis=1)
    t_stop = np.clip(np.minimum(t_exit, prep.t_end.astype(np.float64) + prep.extra_end), 0.0, None)
    step = float(piece_cells) * grid.h
    npc = np.maximum(1, np.ceil(t_stop / step)).astype(np.int64)
    ray = np.repeat(np.arange(N, dtype=np.int64), npc)
    k = np.arange(len(ray)) - np.repeat(np.cumsum(npc) - npc, npc)
    ws = (k * step).astype(np.float32)
    last = k == npc[ray] - 1
    lo = np.where(k == 0, prep.t_lo[ray], ws)
    hi = np.where(last, prep.t_end[ray], ((k + 1) * step).astype(np.float32))
    out = np.empty((len(ray), 4), np.float32)
    out[:, 0] = ws
    out[:, 1] = lo
    out[:, 2] = hi
    # Bit 31 of the ray index marks a ray's last piece (where the reach carry-on applies).
    out[:, 3] = (ray.astype(np.uint32) | (last.astype(np.uint32) << np.uint32(31))).view(np.float32)
    return out


def _grid_and_entries(gc, prep: Prepared, cells_per_disc, max_res):
    """The grid, its cell entries (disc data inline) and its cells' normal cones for these discs.

    A bake calls ``disc_flux`` once per photon batch with the same discs, so the last grid is kept on the
    context object (one entry, keyed by a hash of the disc data and the grid parameters).
    """
    h = hashlib.blake2b(digest_size=16)
    for a in (prep.c, prep.n, prep.r, prep.reach, prep.clip):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    key = (h.hexdigest(), float(cells_per_disc), int(max_res))
    cached = getattr(gc, "grid_cache", None)
    if cached is not None and cached[0] == key:
        return cached[1], cached[2], cached[3]
    # The grid is built in float64 from the shifted float32 discs (so the grid
    # and the shader see the same geometry).
    c64 = prep.c.astype(np.float64)
    n64 = prep.n.astype(np.float64)
    r64 = prep.r.astype(np.float64)
    grid = UniformGrid(c64, n64, r64, cells_per_disc=cells_per_disc, max_res=max_res)
    j = grid.cell_discs
    entries = np.zeros((len(j), 16), np.float32)
    entries[:, 0:3] = prep.c[j]
    entries[:, 3] = (prep.r.astype(np.float32) ** 2)[j]
    entries[:, 4:7] = prep.n[j]
    lo_p, hi_p = _pack_cells(grid.lo), _pack_cells(grid.hi)
    entries[:, 7] = lo_p[j].view(np.float32)
    entries[:, 8] = hi_p[j].view(np.float32)
    entries[:, 9] = j.astype(np.uint32).view(np.float32)
    entries[:, 10] = 0.0 if prep.reach is None else prep.reach.astype(np.float32)[j]
    chords = _chords(prep)
    if chords is None:
        entries[:, 15] = 1e30
    else:
        entries[:, 12:16] = chords[j, 0]
    gc.grid_cache = (key, grid, entries, _normal_cones(grid, n64))
    return grid, entries, gc.grid_cache[3]


def _chords(prep):
    """The clip chords as float32 (M, K, 4), or None: the first is inline in each cell entry, the others
    (K - 1 per disc, in disc order) in their own buffer, read only for a crossing inside the first."""
    if prep.clip is None:
        return None
    c = np.asarray(prep.clip, np.float32)
    return c[:, None, :] if c.ndim == 2 else c


def _normal_cones(grid, n, margin=1e-4):
    """Per cell (n_c, s_c): every disc listed in the cell has a normal within asin(s_c) of n_c, so a ray
    with d.n_c > s_c meets all of them from behind and can skip the cell's list (d.n_j > 0 for each).

    s_c is sin of the largest angle from n_c (2, never skip, past 90 degrees), plus ``margin`` so that
    float32 rounding of d.n_j near 0 cannot turn a skipped disc into a counted one.
    """
    ncell = len(grid.cell_start) - 1
    out = np.zeros((ncell, 4), np.float32)
    out[:, 3] = 2.0
    cnt = np.diff(grid.cell_start)
    if len(grid.cell_discs) == 0:
        return out
    cell = np.repeat(np.arange(ncell), cnt)
    nj = n[grid.cell_discs]
    nsum = np.zeros((ncell, 3))
    np.add.at(nsum, cell, nj)
    ln = np.linalg.norm(nsum, axis=1)
    nc = np.divide(nsum, ln[:, None], out=np.zeros_like(nsum), where=ln[:, None] > 1e-12)
    cos_min = np.full(ncell, np.inf)
    np.minimum.at(cos_min, cell, np.einsum("ij,ij->i", nj, nc[cell]))
    ok = (cnt > 0) & (ln > 1e-12) & (cos_min > 0.0)
    out[ok, :3] = nc[ok]
    out[ok, 3] = np.sqrt(np.clip(1.0 - cos_min[ok] ** 2, 0.0, 1.0)) + margin
    return out


def run(gc, prep: Prepared, *, cells_per_disc=4.0, max_res=256, local_size=64, piece_cells=32,
        pieces_per_dispatch=1 << 20, sort_rays=True, timings=None):
    """Compute-mode flux; ``timings`` (a dict) receives per-phase seconds and sizes."""
    M, C, N = prep.M, prep.C, prep.N
    out = np.zeros((M, C))
    if N == 0 or M == 0:
        return out
    T = timings if timings is not None else {}
    t = time.perf_counter()
    max_res = min(int(max_res), MAX_RES)
    grid, entries, cones = _grid_and_entries(gc, prep, cells_per_disc, max_res)
    order = np.arange(N)
    if sort_rays:
        # Rays that end in the same cell test the same discs where most of the tests are (near the surface
        # they hit): keep them in one SIMD batch. (On llvmpipe, Cornell box: 10% less walk time than
        # sorting by the start cell.)
        end = prep.o + prep.t_end[:, None] * prep.d
        cell0 = np.clip(np.floor((end - grid.bmin) / grid.h), 0, grid.res - 1).astype(np.int64)
        key = (cell0[:, 0] * grid.res[1] + cell0[:, 1]) * grid.res[2] + cell0[:, 2]
        order = np.argsort(key, kind="stable")
    q, scale = fixed_point(prep.P)
    T["grid_build_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sub = _SortedView(prep, order)
    pieces = _pieces(sub, grid, piece_cells if piece_cells else 1e9)
    T["pieces_s"] = time.perf_counter() - t
    T["pieces"] = int(len(pieces))

    ctx = gc.ctx
    prog = gc.compute("grid_walk.comp.glsl", CHANNELS=C, LOCAL=int(local_size))
    t = time.perf_counter()
    bufs = []

    def buf(a, binding):
        b = ctx.buffer(np.ascontiguousarray(a).tobytes() if a.size else b"\0" * 16)
        b.bind_to_storage_buffer(binding)
        bufs.append(b)
        return b

    try:
        z = np.zeros((N, 1), np.float32)
        buf(np.concatenate([sub.o, z], axis=1), 0)
        buf(np.concatenate([sub.d, z], axis=1), 1)
        buf(q[order], 2)
        buf(pieces, 3)
        buf(grid.cell_start.astype(np.uint32), 6)
        buf(entries, 7)
        buf(cones, 9)
        chords = _chords(prep)
        extra = np.zeros((0, 4), np.float32) if chords is None else chords[:, 1:].reshape(-1, 4)
        buf(extra, 10)
        acc = buf(np.zeros(M * C * 2, np.uint32), 8)
        prog["grid_min"].value = tuple(float(x) for x in grid.bmin)
        prog["extra_end"].value = float(prep.extra_end)
        prog["reach_min_cos"].value = float(prep.reach_min_cos)
        prog["inv_h"].value = float(1.0 / grid.h)
        prog["res"].value = tuple(int(x) for x in grid.res)
        prog["extra_chords"].value = 0 if chords is None else chords.shape[1] - 1
        ctx.finish()
        T["upload_s"] = time.perf_counter() - t
        t = time.perf_counter()
        P_ = len(pieces)
        step = int(pieces_per_dispatch)
        for s in range(0, P_, step):
            prog["piece_offset"].value = s
            prog["piece_end"].value = min(s + step, P_)
            groups = (min(step, P_ - s) + local_size - 1) // local_size
            prog.run(group_x=groups)
        ctx.finish()
        T["walk_s"] = time.perf_counter() - t
        t = time.perf_counter()
        words = np.frombuffer(acc.read(), dtype=np.uint32)
        out = fixed_to_float(words, M, C, scale)
        T["readback_s"] = time.perf_counter() - t
    except GPUUnavailable:
        raise
    except Exception as e:
        raise GPUUnavailable(f"compute mode failed on {gc.renderer}: {e}") from e
    finally:
        for b in bufs:
            b.release()
    T["grid_res"] = [int(x) for x in grid.res]
    T["cell_entries"] = int(len(grid.cell_discs))
    return out


class _SortedView:
    """The prepared rays in walk order."""

    def __init__(self, prep, order):
        self.N = prep.N
        self.extra_end = prep.extra_end
        self.o = prep.o[order]
        self.d = prep.d[order]
        self.t_lo = prep.t_lo[order]
        self.t_end = prep.t_end[order]
