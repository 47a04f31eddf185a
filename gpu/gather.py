# SPDX-License-Identifier: GPL-3.0-or-later
"""The end-point gather of flush discs on the compute mode (``disc_gather.comp.glsl``).

The CPU (numpy) finds each segment's end cell in the flush discs' grid (``crossings._gather_grid``, the
CPU gather's own, cached across photon batches), drops the segments that end in a cell no flush disc
touches and sorts the rest by cell. The work is one item per (cell, flush disc) listing of a cell that
has segment ends: the invocation tests that cell's segments against its disc, sums in registers and adds
the sum to the disc once (``entry_gather.comp.glsl``). Neighbouring invocations share their cell, so they
read the same segments in step.

Two other layouts were tried at 256^2 (five-wall box, 1 M photons, 111 M candidate pairs, under load):
one invocation per segment with an atomic add per crossing took 40.7 s (at 512^2 about 170 texel discs
take each crossing, and neighbouring segments hit the same accumulators); one per disc walking its cells,
21.2 s (the lanes of a SIMD batch read different segments).

Every buffer is sized against the context's limits: segments and work items go in chunks, and flush
discs whose data pass the storage-buffer limit are split into pages (halves at the median centre along the
longest axis, as ``compute.plan_pages`` does).
"""
from __future__ import annotations

import time

import numpy as np

from ..detp_addon import crossings as X
from .buffers import StorageBuffers
from .context import GPUUnavailable
from .prep import fixed_point, fixed_to_float

BUDGET = 0.9
DISC_BYTES = 32 + 4  # centre, r^2, normal, reach; chord index


def _chord_rows(clip, idx):
    """(chord_of (Mp,) uint32, chords (E, 4) float32) of the discs idx: the chords in use, packed."""
    Mp = len(idx)
    if clip is None:
        return np.zeros(Mp, np.uint32), np.zeros((1, 4), np.float32)
    cl = np.asarray(clip)[idx]
    cl = cl[:, None, :] if cl.ndim == 2 else cl
    used = cl[..., 3] < 1e29
    cnt = used.sum(axis=1)
    start = np.cumsum(cnt) - cnt
    rows = cl[used].astype(np.float32)
    return (start.astype(np.uint32) | (cnt.astype(np.uint32) << np.uint32(29)),
            rows if len(rows) else np.zeros((1, 4), np.float32))


def _fits(grid, Mp, C, K, limit):
    return Mp * DISC_BYTES <= limit and Mp * C * 8 <= limit and Mp * K * 16 <= limit


def _pages(c, n, r, reach, clip, pad, limit, C):
    """(indices, grid) of flush-disc pages whose cell tables and disc data fit ``limit`` bytes."""
    out, stack = [], [np.arange(len(c))]
    K = 0 if clip is None else (1 if np.ndim(clip) == 2 else np.shape(clip)[1])
    while stack:
        idx = stack.pop()
        grid = X._gather_grid(c[idx], n[idx], r[idx], pad, None if reach is None else reach[idx])
        if _fits(grid, len(idx), C, K, limit):
            out.append((idx, grid))
            continue
        if len(idx) <= 1:
            raise GPUUnavailable(f"one flush disc's gather grid passes the storage-buffer limit ({limit} bytes)")
        cc = c[idx]
        axis = int(np.argmax(np.ptp(cc, axis=0)))
        order = np.argsort(cc[:, axis], kind="stable")
        h = len(idx) // 2
        stack += [idx[order[h:]], idx[order[:h]]]
    return out


WORK_BYTES = 16


def run(gc, o, d, L, P, c, n, r, end_tolerance, reach=None, clip=None, *, limits, reach_min_cos=0.1,
        local_size=64, timings=None, **_):
    """(M, C) flux of the flush discs (c, n, r, reach, clip) by the end-point gather on the GPU."""
    M, C = len(c), P.shape[1]
    out = np.zeros((M, C))
    if M == 0 or len(o) == 0:
        return out
    T = timings if timings is not None else {}
    budget = int(BUDGET * int(limits.max_ssbo_bytes))
    local_size = int(max(1, min(int(local_size), limits.max_local_size)))
    t0 = time.perf_counter()
    pad = X.segments_pad(o, d, L, c, n, r, end_tolerance, reach)
    b0 = X.BUILDS
    pages = _pages(c, n, r, reach, clip, pad, budget, C)
    T["gather_grid_builds"] = T.get("gather_grid_builds", 0) + X.BUILDS - b0
    q64 = o + L[:, None] * d
    qall, scale = fixed_point(P)
    T["gather_grid_s"] = T.get("gather_grid_s", 0.0) + time.perf_counter() - t0
    prog = gc.compute("entry_gather.comp.glsl", CHANNELS=C, LOCAL=local_size)
    ctx = gc.ctx
    tested = 0
    seg_chunk = max(1, min(budget // 16, budget // (4 * C)))
    work_chunk = max(1, min(budget // WORK_BYTES, int(limits.max_work_groups) * local_size))
    for idx, grid in pages:
        t = time.perf_counter()
        Mp = len(idx)
        cid = X.end_cells(grid, q64)
        rays = np.nonzero(cid >= 0)[0]
        cid = cid[rays]
        nz = grid.cell_count[cid] > 0
        rays, cid = rays[nz], cid[nz]
        order = np.argsort(cid, kind="stable")
        rays, cid = rays[order], cid[order]
        tested += int(grid.cell_count[cid].sum())
        shift = 0.5 * (grid.bmin + grid.bmax)
        disc = np.zeros((Mp, 2, 4), np.float32)
        disc[:, 0, :3] = c[idx] - shift
        disc[:, 0, 3] = r[idx].astype(np.float32) ** 2
        disc[:, 1, :3] = n[idx]
        disc[:, 1, 3] = 0.0 if reach is None else reach[idx]
        chord_of, chords = _chord_rows(clip, idx)
        T["gather_prep_s"] = T.get("gather_prep_s", 0.0) + time.perf_counter() - t
        if len(rays) == 0:
            continue
        t = time.perf_counter()
        bufs = StorageBuffers(ctx)
        buf, release = bufs.bind, bufs.release
        try:
            buf(disc, 4)
            buf(chord_of, 6)
            buf(chords, 7)
            acc = buf(np.zeros(Mp * C * 2, np.uint32), 8)
            prog["reach_min_cos"].value = float(reach_min_cos)
            for s in range(0, len(rays), seg_chunk):
                tp = time.perf_counter()
                rr, cc = rays[s:s + seg_chunk], cid[s:s + seg_chunk]
                sq = np.empty((len(rr), 4), np.float32)
                sq[:, :3] = q64[rr] - shift
                sq[:, 3] = -L[rr]
                sd = np.empty((len(rr), 4), np.float32)
                sd[:, :3] = d[rr]
                sd[:, 3] = L[rr] * end_tolerance
                # The work: every listing of a cell these segments end in, with the cell's segment range.
                cells, first, count = np.unique(cc, return_index=True, return_counts=True)
                per = grid.cell_count[cells]
                kk = np.repeat(np.arange(len(cells)), per)
                e = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
                work = np.zeros((len(kk), 4), np.uint32)
                work[:, 0] = grid.cell_discs[np.repeat(grid.cell_start[cells], per) + e]
                work[:, 1] = first[kk]
                work[:, 2] = count[kk]
                T["gather_prep_s"] = T.get("gather_prep_s", 0.0) + time.perf_counter() - tp
                seg = [buf(sq, 0), buf(sd, 1), buf(qall[rr], 2)]
                for w0 in range(0, len(work), work_chunk):
                    wb = buf(work[w0:w0 + work_chunk], 3)
                    nw = min(work_chunk, len(work) - w0)
                    prog["n_work"].value = nw
                    prog["work_offset"].value = 0
                    prog.run(group_x=(nw + local_size - 1) // local_size)
                    ctx.finish()
                    release([wb])
                release(seg)
            words = np.frombuffer(acc.read(), dtype=np.uint32)
            out[idx] = fixed_to_float(words, Mp, C, scale)
        except GPUUnavailable:
            raise
        except Exception as e:
            raise GPUUnavailable(f"end-point gather failed on {gc.renderer}: {e}") from e
        finally:
            bufs.release_all()
        T["gather_gpu_s"] = T.get("gather_gpu_s", 0.0) + time.perf_counter() - t
    T["gather_pages"] = len(pages)
    T["gather_pairs"] = T.get("gather_pairs", 0) + tested
    return out
