# SPDX-License-Identifier: GPL-3.0-or-later
"""The end-point gather of flush discs on the compute mode (``disc_gather.comp.glsl``).

The CPU (numpy) finds each segment's end cell in the flush discs' grid (``crossings._gather_grid``, the
CPU gather's own, cached across photon batches), drops the segments that end in a cell no flush disc
touches and sorts the rest by cell. The GPU runs one invocation per flush disc: it walks the cells of its
grown box, tests the segments that end there and writes its sums once (no atomics: at 512^2 about 170
texel discs take each crossing, and atomics on the same accumulators from neighbouring segments were
the cost of a segment-side gather: 40 s against 27 s for the walk at 256^2, under load).

Every buffer is sized against the context's limits: segments go in chunks (each with its own cell
table), and flush discs whose grid, cell table or data pass the storage-buffer limit are split into pages
(halves at the median centre along the longest axis, as ``compute.plan_pages`` does).
"""
from __future__ import annotations

import time

import numpy as np

from ..detp_addon import crossings as X
from .context import GPUUnavailable
from .prep import fixed_point

BUDGET = 0.9
DISC_BYTES = 32 + 8 + 4  # centre, r^2, normal, reach; cell box; chord index


def _pack_cells(a):
    a = a.astype(np.uint32)
    return a[:, 0] | (a[:, 1] << np.uint32(10)) | (a[:, 2] << np.uint32(20))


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
    return ((int(grid.res.prod()) + 1) * 4 <= limit and Mp * DISC_BYTES <= limit and Mp * C * 8 <= limit
            and Mp * K * 16 <= limit and int(grid.res.max()) <= 1024)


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
    pad = X.gather_pad(c, n, r, L.max(), end_tolerance)
    pages = _pages(c, n, r, reach, clip, pad, budget, C)
    q64 = o + L[:, None] * d
    qall, scale = fixed_point(P)  # one scale for every page and chunk: their integer sums add exactly
    T["gather_grid_s"] = T.get("gather_grid_s", 0.0) + time.perf_counter() - t0
    prog = gc.compute("disc_gather.comp.glsl", CHANNELS=C, LOCAL=local_size)
    ctx = gc.ctx
    tested = 0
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
        ncell = int(grid.res.prod())
        tested += int(grid.cell_count[cid].sum())
        shift = 0.5 * (grid.bmin + grid.bmax)
        disc = np.zeros((Mp, 2, 4), np.float32)
        disc[:, 0, :3] = c[idx] - shift
        disc[:, 0, 3] = r[idx].astype(np.float32) ** 2
        disc[:, 1, :3] = n[idx]
        disc[:, 1, 3] = 0.0 if reach is None else reach[idx]
        box = np.stack([_pack_cells(grid.lo), _pack_cells(grid.hi)], axis=1)
        chord_of, chords = _chord_rows(clip, idx)
        T["gather_prep_s"] = T.get("gather_prep_s", 0.0) + time.perf_counter() - t
        if len(rays) == 0:
            continue
        t = time.perf_counter()
        bufs = []

        def buf(a, binding):
            b = ctx.buffer(np.ascontiguousarray(a).tobytes() if a.size else b"\0" * 16)
            b.bind_to_storage_buffer(binding)
            bufs.append(b)
            return b

        total = np.zeros((Mp, C), np.int64)
        try:
            buf(disc, 4)
            buf(box, 5)
            buf(chord_of, 6)
            buf(chords, 7)
            acc = buf(np.zeros(Mp * C * 2, np.uint32), 8)
            prog["res"].value = tuple(int(x) for x in grid.res)
            prog["reach_min_cos"].value = float(reach_min_cos)
            prog["n_disc"].value = Mp
            chunk = max(1, min(budget // 16, budget // (4 * C)))
            groups = max(1, int(limits.max_work_groups))
            for s in range(0, len(rays), chunk):
                rr, cc = rays[s:s + chunk], cid[s:s + chunk]
                sq = np.empty((len(rr), 4), np.float32)
                sq[:, :3] = q64[rr] - shift
                sq[:, 3] = -L[rr]
                sd = np.empty((len(rr), 4), np.float32)
                sd[:, :3] = d[rr]
                sd[:, 3] = L[rr] * end_tolerance
                cell_seg = np.searchsorted(cc, np.arange(ncell + 1)).astype(np.uint32)
                seg = [buf(sq, 0), buf(sd, 1), buf(qall[rr], 2), buf(cell_seg, 3)]
                for j0 in range(0, Mp, groups * local_size):
                    prog["disc_offset"].value = j0
                    prog.run(group_x=min(groups, (Mp - j0 + local_size - 1) // local_size))
                ctx.finish()
                w = np.frombuffer(acc.read(), dtype=np.uint32).reshape(Mp, C, 2).astype(np.uint64)
                total += ((w[..., 1] << np.uint64(32)) | w[..., 0]).view(np.int64)
                for b in seg:
                    bufs.remove(b)
                    b.release()
            out[idx] = total.astype(np.float64) / scale[None, :]
        except GPUUnavailable:
            raise
        except Exception as e:
            raise GPUUnavailable(f"end-point gather failed on {gc.renderer}: {e}") from e
        finally:
            for b in bufs:
                b.release()
        T["gather_gpu_s"] = T.get("gather_gpu_s", 0.0) + time.perf_counter() - t
    T["gather_pages"] = len(pages)
    T["gather_pairs"] = T.get("gather_pairs", 0) + tested
    return out
