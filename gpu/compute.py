# SPDX-License-Identifier: GPL-3.0-or-later
"""``mode="compute"``: a uniform grid over the discs in SSBOs, one compute
invocation per ray walking it (3D-DDA), integer atomics for the flux.

The grid (``grid.UniformGrid``, built with numpy: the CPU backend's cell
lists trimmed to the cells each disc can reach; a crossing counts in the cell
of the walk whose parameter window holds it) is uploaded once: its entries and
cells as texel tables (``buffers.py``), read at lane-varying addresses.
"""
from __future__ import annotations

import time

import numpy as np

from ..detp_addon.cache_keys import arrays_key
from ..detp_addon.clock import Clock, add
from ..detp_addon.inputs import Targets
from ..detp_addon.memo import MEMO
from .buffers import StorageBuffers, table_capacity, table_width
from .context import GPUUnavailable
from .grid import MAX_CELLS, UniformGrid, footprint, volume_cell_size
from .prep import Prepared, fixed_point, fixed_to_float

MAX_RES = 1000  # cells per axis (a cell index is a uint32)


SORT_BLOCK = 4  # cells a side of the blocks the pieces are sorted by (at least; coarser on large grids)


def _pieces(prep, grid, piece_cells, sort=True):
    """(ws, lo, hi, ray) rows: each ray cut into pieces of about `piece_cells` cells of walk; with ``sort``,
    in the order of the block of cells that holds each piece's middle.

    The sort puts pieces that walk the same part of the grid in one SIMD batch: they read the same cells'
    listings (cached) and loop about as long. The flux does not depend on the order (integer sums). On the
    seed's 1e5 x 1e6 table the walk went 3.3 -> 2.3 s with 4-cell blocks and 16-cell pieces (ordering the
    rays by the cell they end in, as before, leaves a ray's pieces side by side in a batch, at different
    places in the grid; 32-cell pieces walked 2.5-2.9 s sorted, 8-cell ones no faster than 16 and cost more
    host time). The key has at most 40 blocks an axis, so it fits 16 bits and numpy sorts it by radix.
    """
    N = prep.N
    # Where the walk may stop: the segment's end (with the reach carry-on) or its exit from the discs' box
    # (the pieces only share the walk out: the last piece walks on to its end whatever this says).
    t_stop = np.maximum(prep.t_out, 0.0)
    step = float(piece_cells) * grid.h
    npc = np.maximum(1, np.ceil(t_stop / step)).astype(np.int64)
    P_ = int(npc.sum())
    ends = np.cumsum(npc)
    firsts = ends - npc  # each ray's first piece (rays in order), and its last at ends - 1
    ray = np.repeat(np.arange(N, dtype=np.int32), npc)
    k = np.arange(P_, dtype=np.int32) - np.repeat(firsts.astype(np.int32), npc)
    ws = (k * step).astype(np.float32)
    lo = ws.copy()
    lo[firsts] = prep.t_lo
    hi = ((k + 1) * step).astype(np.float32)
    hi[ends - 1] = prep.t_end
    out = np.empty((P_, 4), np.float32)
    out[:, 0] = ws
    out[:, 1] = lo
    out[:, 2] = hi
    # Bit 31 of the ray index marks a ray's last piece (where the reach carry-on applies).
    tag = ray.view(np.uint32).copy()
    tag[ends - 1] |= np.uint32(1 << 31)
    out[:, 3] = tag.view(np.float32)
    if not sort or P_ < 2:
        return out
    # The block of each piece's middle (at most 40 blocks an axis).
    blk = max(SORT_BLOCK, int(np.ceil(float(grid.res.max()) / 40.0)))
    nb = -(-grid.res // blk)
    mid = ((k + 0.5) * step).astype(np.float32)
    mid[ends - 1] = 0.5 * ((npc - 1) * step + t_stop)  # the last piece ends at t_stop
    key = np.zeros(P_, np.int32)
    for a in range(3):
        x = np.take(np.ascontiguousarray(prep.o[:, a]), ray)
        x += mid * np.take(np.ascontiguousarray(prep.d[:, a]), ray)
        x -= np.float32(grid.bmin[a])
        x *= np.float32(1.0 / (grid.h * blk))
        b = np.clip(np.floor(x), 0, nb[a] - 1).astype(np.int32)
        key *= int(nb[a])
        key += b
    # np.take along axis 0, not out[perm]: numpy's fancy indexing of (n, 4) rows is ~8x slower here
    # (0.13 against 0.017 s for the seed table's 2 M pieces).
    return np.take(out, np.argsort(key.astype(np.uint16), kind="stable"), axis=0)


ENTRY_BYTES = 32  # one (cell, disc) listing: two texels of the entry table (grid_walk.comp.glsl)
CELL_BYTES = 16   # per cell: its normal cone (vec4) and its listings' range, counted as the cone alone
# The entry and cell tables are textures, so the storage-buffer limit does not bind them; they are held to
# its budget all the same (a memory bound: the grids, and the pages, are the ones they were as buffers),
# and to the context's texture size (``table_capacity``).
TABLE_TEXELS = 2  # texels an entry, and a cell
MARK_BITS = 32  # the walk's hit marks: listings a cell at most for them (grid_walk.comp.glsl DEFER_HITS)
RAY_BYTES = 16    # per ray: vec4 origin, vec4 direction (two buffers)
PIECE_BYTES = 16
BUDGET = 0.9      # of the SSBO limit: room for the float32 grid differing from the float64 plan
_GRIDS = MEMO.space("gpu.compute.grids")  # host copies of page grids kept between photon batches


def _disc_key(c, n, r, reach, clip, *params):
    return (arrays_key(c, n, r, reach, clip),) + tuple(params)


def _fits(limits, entries, cells, M, C, K=1):
    """Whether a grid of these sizes fits, K clip chords per disc (in a buffer of their own)."""
    b = BUDGET * limits.max_ssbo_bytes
    cap = table_capacity(TABLE_TEXELS, limits.max_texture_size)
    return (entries * ENTRY_BYTES <= b and cells * CELL_BYTES <= b and M * C * 8 <= b
            and M * K * 16 <= b and entries <= cap and cells <= cap)


SAMPLE = 1 << 16  # discs whose entries are counted when planning (footprint's stride), past twice this


def fit_cell_size(c, n, r, C, limits, cells_per_disc, max_res, grow=1.25, K=1):
    """The cell side for these discs: the volume rule's, or the smallest coarser one (x1.25 steps, up to
    a disc diameter) whose grid fits the storage-buffer limit; None if none does (page the discs).

    On a 1.3 M texel lightmap a coarser cell walked about as fast as more pages of finer ones (side by
    side, 512^2 Cornell box, one batch: 4 pages at 3.1x the volume rule's cell 19.6 s, 16 pages at 1.5x
    25.2 s, noisy), and needs less memory. Large sets are counted on a sample (every stride-th disc,
    +2%), and exactly where that lands within 5% of the budget either way.
    """
    max_cells = _max_cells(limits)
    M = len(c)
    stride = max(1, M // SAMPLE) if M > 2 * SAMPLE else 1
    h0 = volume_cell_size(c, n, r, cells_per_disc)
    h_max = max(h0, 2.0 * float(np.median(r)))
    b = BUDGET * limits.max_ssbo_bytes

    def fits(h):
        _, entries, cells = footprint(c, n, r, h, max_res, max_cells, stride)
        if stride > 1:
            entries = int(entries * 1.02)
            if abs(entries * ENTRY_BYTES - b) < 0.05 * b:
                _, entries, cells = footprint(c, n, r, h, max_res, max_cells)
        return _fits(limits, entries, cells, M, C, K)

    # The volume rule's cell where it fits (every bake that did fit before keeps its grid); else the
    # coarsest: if that does not fit either, page at once. Then the finest step h0 grow^k that fits, by
    # bisection (entries fall as cells grow).
    if fits(h0):
        return h0
    if not fits(h_max):
        return None
    k_lo, k_hi = 0, max(0, int(np.ceil(np.log(h_max / h0) / np.log(grow))))
    while k_lo < k_hi:
        k = (k_lo + k_hi) // 2
        if fits(min(h0 * grow ** k, h_max)):
            k_hi = k
        else:
            k_lo = k + 1
    return min(h0 * grow ** k_lo, h_max)


def _max_cells(limits):
    return int(max(1, min(MAX_CELLS, BUDGET * limits.max_ssbo_bytes // CELL_BYTES - 1,
                          table_capacity(TABLE_TEXELS, limits.max_texture_size))))


def plan_pages(targets, C, limits, cells_per_disc=4.0, max_res=256):
    """Pages [(indices, cell side)] of the discs ``targets`` (``inputs.Targets``) whose grids each fit the
    limits, with C power channels and the discs' clip chords: all discs in one page where they fit, else
    halves split at the median centre along the longest axis, recursively (so a page covers a compact part
    of the scene and most rays miss its box)."""
    c, n, r, clip = targets.centers, targets.normals, targets.radii, targets.clip
    K = 1 if clip is None or np.ndim(clip) == 2 else int(np.shape(clip)[1])
    max_res = min(int(max_res), MAX_RES)
    pages, stack = [], [np.arange(len(c))]
    while stack:
        idx = stack.pop()
        h = fit_cell_size(c[idx], n[idx], r[idx], C, limits, cells_per_disc, max_res, K=K)
        if h is not None:
            pages.append((idx, h))
            continue
        if len(idx) <= 1:
            raise GPUUnavailable(
                f"one disc's grid needs more than the context's storage-buffer limit "
                f"({limits.max_ssbo_bytes} bytes) and cannot be split")
        cc = c[idx]
        axis = int(np.argmax(np.ptp(cc, axis=0)))
        order = np.argsort(cc[:, axis], kind="stable")
        half = len(idx) // 2
        stack += [idx[order[half:]], idx[order[:half]]]
    pages.sort(key=lambda p: int(p[0][0]) if len(p[0]) else 0)
    return pages


def _grid_and_entries(gc, prep: Prepared, cells_per_disc, max_res, cell_size=None, max_cells=MAX_CELLS,
                      cache_key=None):
    """The grid, its entry table ((entries, 2, 4) words: the disc data inline) and its cell table ((cells,
    2, 4) words: the normal cone, the listings' range) for these discs.

    A bake calls ``disc_flux`` once per photon batch with the same discs, so the grids are kept on the
    process's one cache (``detp_addon.memo.MEMO``: keyed by a hash of the disc data and the grid parameters).
    """
    key = cache_key or _disc_key(prep.c, prep.n, prep.r, prep.reach, prep.clip, float(cells_per_disc),
                                 int(max_res), cell_size, int(max_cells))
    hit = _GRIDS.get(key)
    if hit is not None:
        return hit
    # The grid is built in float64 from the shifted float32 discs (so the grid
    # and the shader see the same geometry).
    c64 = prep.c.astype(np.float64)
    n64 = prep.n.astype(np.float64)
    r64 = prep.r.astype(np.float64)
    grid = UniformGrid(c64, n64, r64, cells_per_disc=cells_per_disc, max_res=max_res, cell_size=cell_size,
                       max_cells=max_cells)
    j = grid.cell_discs
    entries = np.empty((len(j), 8), np.float32)
    entries[:, 0:3] = prep.c[j]
    entries[:, 3] = (prep.r.astype(np.float32) ** 2)[j]
    entries[:, 4:7] = prep.n[j]
    entries[:, 7] = j.astype(np.uint32).view(np.float32)
    ncell = len(grid.cell_start) - 1
    cells = np.zeros((ncell, 2, 4), np.uint32)
    cells[:, 0] = _normal_cones(grid, n64).view(np.uint32)
    cells[:, 1, 0] = grid.cell_start[:-1]
    cells[:, 1, 1] = grid.cell_start[1:]
    val = (grid, entries.view(np.uint32).reshape(-1, 2, 4), cells)
    return _GRIDS.put(key, val, entries.nbytes + val[2].nbytes + grid.cell_start.nbytes + grid.cell_discs.nbytes)


def _chords(prep):
    """The clip chords as float32 (M, K, 4), or None (in their own buffer, K per disc in disc order, read
    only for a crossing inside a disc's rim)."""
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


def run(gc, prep: Prepared, *, limits=None, cell_size=None, cache_key=None, cells_per_disc=4.0, max_res=256,
        local_size=64, piece_cells=16, pieces_per_dispatch=1 << 20, sort_pieces=True, mark_hits=True,
        timings=None):
    """Compute-mode flux of one disc page; ``timings`` (a dict) receives per-phase seconds and sizes.

    ``limits`` (``limits.Limits``, default the context's): no buffer passes ``max_ssbo_bytes`` (rays are
    walked in chunks, pieces uploaded per dispatch; the discs' grid must fit, which ``plan_pages`` sees to:
    a grid that does not is a ``GPUUnavailable``), no dispatch passes ``max_work_groups`` groups and the
    work group is at most ``max_local_size``. ``cell_size`` overrides the volume rule (``plan_pages``).
    """
    M, C, N = prep.M, prep.C, prep.N
    out = np.zeros((M, C))
    if N == 0 or M == 0:
        return out
    limits = limits or gc.limits
    why = limits.why_no_compute()
    if why:
        raise GPUUnavailable(f"compute mode unavailable: {why}")
    T = timings if timings is not None else Clock()
    t = time.perf_counter()
    max_res = min(int(max_res), MAX_RES)
    lim = int(limits.max_ssbo_bytes)
    grid, entries, cells = _grid_and_entries(gc, prep, cells_per_disc, max_res, cell_size, _max_cells(limits),
                                             cache_key)
    chords = _chords(prep)
    # Buffers of at least one element (a zero-size buffer cannot be bound everywhere).
    clip = np.zeros((1, 4), np.float32) if chords is None else np.ascontiguousarray(chords).reshape(-1, 4)
    reach = np.zeros(1, np.float32) if prep.reach is None else np.ascontiguousarray(prep.reach, np.float32)
    for name, nbytes in (("grid entries", entries.nbytes), ("flux accumulators", M * C * 8),
                         ("clip chords", clip.nbytes), ("reaches", reach.nbytes)):
        if nbytes > lim:
            raise GPUUnavailable(f"compute mode: the {name} take {nbytes:,} bytes, past the context's storage "
                                 f"buffer limit of {lim:,} bytes (page the discs: gpu.compute.plan_pages)")
    mts = int(limits.max_texture_size)
    for name, items in (("grid entries", len(entries)), ("grid cells", len(cells))):
        if items > table_capacity(TABLE_TEXELS, mts):
            raise GPUUnavailable(f"compute mode: the {items:,} {name} pass a table within the context's texture "
                                 f"size limit of {mts} (page the discs: gpu.compute.plan_pages)")
    local_size = int(min(int(local_size), limits.max_local_size))
    if local_size < 1:
        raise GPUUnavailable("compute mode: the context allows no compute work group")
    q, scale = fixed_point(prep.P)
    add(T, "grid_build_s", time.perf_counter() - t)
    # Rays per chunk: their origin and direction buffers, and their power (as a buffer before, now a table),
    # each within the limits.
    ray_chunk = max(1, min(lim // RAY_BYTES, lim // (4 * C), table_capacity(-(-C // 4), limits.max_texture_size),
                           N))
    # Pieces per dispatch: within the work-group count and the piece buffer within the limit.
    step = int(max(1, min(int(pieces_per_dispatch), limits.max_work_groups * local_size, lim // PIECE_BYTES)))

    ctx = gc.ctx
    KP = -(-C // 4)  # power texels a ray
    # Hits marked in a 32-bit mask per cell and processed after the cell's tests, where every cell lists at
    # most 32 discs (``mark_hits``; else, and with mark_hits=False, a hit is processed where it is found).
    marks = bool(mark_hits) and int(np.diff(grid.cell_start).max(initial=0)) <= MARK_BITS
    T["walk_marks"] = int(marks)
    prog = gc.compute("grid_walk.comp.glsl", CHANNELS=C, LOCAL=local_size, TABLE_W=table_width(TABLE_TEXELS, mts),
                      POWER_TEXELS=KP, POWER_W=table_width(KP, mts), HAS_REACH=int(prep.reach is not None),
                      CHORDS=0 if chords is None else int(chords.shape[1]),
                      DEFER_HITS=int(marks))
    bufs = StorageBuffers(ctx)
    buf = bufs.bind

    n_pieces = n_disp = 0
    try:
        t = time.perf_counter()
        bufs.table(entries, 0, mts, "grid entries")
        bufs.table(cells, 1, mts, "grid cells")
        prog["entry_table"].value = 0
        prog["cell_table"].value = 1
        buf(clip, 10)
        buf(reach, 4)
        acc = buf(np.zeros(M * C * 2, np.uint32), 8)
        prog["grid_min"].value = tuple(float(x) for x in grid.bmin)
        prog["extra_end"].value = float(prep.extra_end)
        if prep.reach is not None:
            prog["reach_min_cos"].value = float(prep.reach_min_cos)
        prog["inv_h"].value = float(1.0 / grid.h)
        prog["res"].value = tuple(int(x) for x in grid.res)
        add(T, "upload_s", time.perf_counter() - t)
        for r0 in range(0, N, ray_chunk):
            sel = slice(r0, min(N, r0 + ray_chunk))
            t = time.perf_counter()
            sub = prep if ray_chunk >= N else _RayChunk(prep, sel)
            pieces = _pieces(sub, grid, piece_cells if piece_cells else 1e9, sort_pieces)
            add(T, "pieces_s", time.perf_counter() - t)
            n_pieces += len(pieces)
            t = time.perf_counter()
            z = np.zeros((sub.N, 1), np.float32)
            pt = np.zeros((sub.N, KP * 4), np.int32)
            pt[:, :C] = q[sel]
            ray_bufs = [buf(np.concatenate([sub.o, z], axis=1), 0), buf(np.concatenate([sub.d, z], axis=1), 1),
                        bufs.table(pt.view(np.uint32).reshape(sub.N, KP, 4), 2, mts, "ray powers")]
            prog["power_table"].value = 2
            ctx.finish()
            add(T, "upload_s", time.perf_counter() - t)
            t = time.perf_counter()
            P_ = len(pieces)
            for s in range(0, P_, step):
                page = buf(pieces[s:s + step], 3)
                prog["piece_offset"].value = 0
                prog["piece_end"].value = min(step, P_ - s)
                prog.run(group_x=(min(step, P_ - s) + local_size - 1) // local_size)
                n_disp += 1
                ctx.finish()
                bufs.release([page])
            add(T, "walk_s", time.perf_counter() - t)
            bufs.release(ray_bufs)
        t = time.perf_counter()
        words = np.frombuffer(acc.read(), dtype=np.uint32)
        out = fixed_to_float(words, M, C, scale)
        add(T, "readback_s", time.perf_counter() - t)
    except GPUUnavailable:
        raise
    except Exception as e:
        raise GPUUnavailable(f"compute mode failed on {gc.renderer}: {e}") from e
    finally:
        bufs.release_all()
    add(T, "pieces", int(n_pieces))
    add(T, "dispatches", n_disp)
    add(T, "ray_chunks", -(-N // ray_chunk))
    T["grid_res"] = [int(x) for x in grid.res]
    add(T, "cell_entries", int(len(grid.cell_discs)))
    T["max_buffer_bytes"] = max(T.get("max_buffer_bytes", 0), M * C * 8, min(N, ray_chunk) * RAY_BYTES,
                                step * PIECE_BYTES)
    T["max_table_rows"] = max(T.get("max_table_rows", 0),
                              -(-max(len(entries), len(cells)) * TABLE_TEXELS // table_width(TABLE_TEXELS, mts)))
    return out


def run_paged(gc, rays, targets, reach_min_cos, *, limits=None, cells_per_disc=4.0, max_res=256, timings=None,
              **options):
    """Compute-mode flux of ``rays`` (``inputs.Rays``) at all discs of ``targets`` (``inputs.Targets``: its
    discs, reach and clip), page by page (``plan_pages``); the pages' plan is cached like the grids (a bake
    calls this once per photon batch with the same discs)."""
    limits = limits or gc.limits
    why = limits.why_no_compute()
    if why:
        raise GPUUnavailable(f"compute mode unavailable: {why}")
    c, n, r, reach, clip = targets.centers, targets.normals, targets.radii, targets.reach, targets.clip
    M, C = len(c), rays.channels
    T = timings if timings is not None else Clock()
    t = time.perf_counter()
    key = _disc_key(c, n, r, reach, clip, float(cells_per_disc), int(max_res), C, limits)
    plan = getattr(gc, "page_plan", None)
    if plan is None or plan[0] != key:
        plan = gc.page_plan = (key, plan_pages(targets, C, limits, cells_per_disc, max_res))
    pages = plan[1]
    add(T, "plan_s", time.perf_counter() - t)
    T["disc_pages"] = len(pages)
    out = np.zeros((M, C))
    for k, (idx, h) in enumerate(pages):
        whole = len(pages) == 1
        prep = Prepared(rays, targets if whole else _page_of(targets, idx), reach_min_cos)
        res = run(gc, prep, limits=limits, cell_size=h, cache_key=key + (k,), cells_per_disc=cells_per_disc,
                  max_res=max_res, timings=T, **options)
        if whole:
            out = res
        else:
            out[idx] = res
    return out


def _page_of(targets, idx):
    """The discs ``idx`` of ``targets`` (their centres, normals, radii, reach and clip) for one page's walk."""
    return Targets(targets.centers[idx], targets.normals[idx], targets.radii[idx],
                   reach=None if targets.reach is None else targets.reach[idx],
                   clip=None if targets.clip is None else targets.clip[idx])


class _RayChunk:
    """A chunk (a slice) of the prepared rays."""

    def __init__(self, prep, sel):
        self.extra_end = prep.extra_end
        self.o = prep.o[sel]
        self.d = prep.d[sel]
        self.t_lo = prep.t_lo[sel]
        self.t_end = prep.t_end[sel]
        self.t_out = prep.t_out[sel]
        self.N = len(self.o)
