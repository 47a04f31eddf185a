# SPDX-License-Identifier: GPL-3.0-or-later
"""``mode="compute"``: a uniform grid over the discs in SSBOs, one compute
invocation per ray walking it (3D-DDA), integer atomics for the flux.

The grid is the CPU backend's ``_GridIndex`` (built with numpy, the same
cell lists and the same first-cell-of-the-run dedupe rule), uploaded once.
"""
from __future__ import annotations

import time

import numpy as np

from ..detp_addon.estimate import _GridIndex
from .context import GPUUnavailable
from .prep import Prepared, fixed_point, fixed_to_float

MAX_RES = 1000  # cell coordinates are packed in 10 bits


def _pack_cells(a):
    a = a.astype(np.uint32)
    return a[:, 0] | (a[:, 1] << np.uint32(10)) | (a[:, 2] << np.uint32(20))


def run(gc, prep: Prepared, *, cells_per_disc=2.0, max_res=256, local_size=64,
        rays_per_dispatch=1 << 18, sort_rays=True, timings=None):
    M, C, N = prep.M, prep.C, prep.N
    out = np.zeros((M, C))
    if N == 0 or M == 0:
        return out
    T = timings if timings is not None else {}
    t = time.perf_counter()
    max_res = min(int(max_res), MAX_RES)
    # The grid is built in float64 from the shifted float32 discs (so the grid
    # and the shader see the same geometry).
    c64 = prep.c.astype(np.float64)
    n64 = prep.n.astype(np.float64)
    r64 = prep.r.astype(np.float64)
    grid = _GridIndex(c64, n64, r64, cells_per_disc=cells_per_disc, max_res=max_res)
    order = np.arange(N)
    if sort_rays:
        # Rays that start in the same cell walk similar paths: keep them in one SIMD batch.
        cell0 = np.clip(np.floor((prep.o - grid.bmin) / grid.h), 0, grid.res - 1).astype(np.int64)
        key = (cell0[:, 0] * grid.res[1] + cell0[:, 1]) * grid.res[2] + cell0[:, 2]
        order = np.argsort(key, kind="stable")
    q, scale = fixed_point(prep.P)
    T["grid_build_s"] = time.perf_counter() - t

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
        ro = np.concatenate([prep.o, prep.t_end[:, None]], axis=1)[order]
        rd = np.concatenate([prep.d, prep.t_lo[:, None]], axis=1)[order]
        buf(ro.astype(np.float32), 0)
        buf(rd.astype(np.float32), 1)
        buf(q[order], 2)
        buf(np.concatenate([prep.c, (prep.r.astype(np.float32) ** 2)[:, None]], axis=1).astype(np.float32), 3)
        buf(np.concatenate([prep.n, np.zeros((M, 1), np.float32)], axis=1).astype(np.float32), 4)
        buf(np.stack([_pack_cells(grid.lo), _pack_cells(grid.hi)], axis=1), 5)
        buf(grid.cell_start.astype(np.uint32), 6)
        buf(grid.cell_discs.astype(np.uint32), 7)
        acc = buf(np.zeros(M * C * 2, np.uint32), 8)
        prog["grid_min"].value = tuple(float(x) for x in grid.bmin)
        prog["inv_h"].value = float(1.0 / grid.h)
        prog["res"].value = tuple(int(x) for x in grid.res)
        ctx.finish()
        T["upload_s"] = time.perf_counter() - t
        t = time.perf_counter()
        step = int(rays_per_dispatch)
        for s in range(0, N, step):
            prog["ray_offset"].value = s
            prog["ray_end"].value = min(s + step, N)
            groups = (min(step, N - s) + local_size - 1) // local_size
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
