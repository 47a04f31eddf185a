# SPDX-License-Identifier: GPL-3.0-or-later
"""The end-point gather of flush discs on the compute mode (``shaders/entry_gather.comp.glsl``).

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

The rows (segments) are a texel table (``buffers.py``: read at lane-varying addresses, where llvmpipe's
texture fetches beat its storage-buffer loads). Every buffer and table is sized against the context's
limits: rows go in chunks within the texture size, work items within the storage-buffer limit, and flush
discs whose data pass the storage-buffer limit are split into pages (halves at the median centre along the
longest axis, as ``compute.plan_pages`` does).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..detp_addon import crossings as X
from ..detp_addon.grid import stable_order
from ..detp_addon.clock import Clock, add
from ..detp_addon import lattice as LA
from ..detp_addon import planes as PL
from ..detp_addon.inputs import Rays, Targets
from ..detp_addon.predicate import FACE_COS_TOL, FACE_PLANE_TOL, kept_for_faces
from .buffers import StorageBuffers, table_capacity, table_width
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


def _pages(targets, pad, limit, C):
    """(indices, grid) of flush-disc pages whose cell tables and disc data fit ``limit`` bytes."""
    c, n, r, reach, clip = targets.centers, targets.normals, targets.radii, targets.reach, targets.clip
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


def _row_texels(C):
    """Texels a row of the rows' table: reference point and t' low, direction and t' high, the power."""
    return 2 + -(-C // 4)


def _program(gc, C, local_size, discs, limits):
    k = _row_texels(C)
    return gc.compute("entry_gather.comp.glsl", CHANNELS=C, LOCAL=local_size, DISCS=int(discs), ROW_TEXELS=k,
                      TABLE_W=table_width(k, limits.max_texture_size))
DISCS = 8  # listings per work item (entry_gather.comp.glsl's DISCS)


def _disc_rows(targets, idx, shift):
    """(len(idx), 2, 4) float32 rows of the discs idx of ``targets``: centre - shift, r^2; normal, reach."""
    c, n, r, reach = targets.centers[idx], targets.normals[idx], targets.radii[idx], targets.reach
    disc = np.zeros((len(c), 2, 4), np.float32)
    disc[:, 0, :3] = c - shift
    disc[:, 0, 3] = np.asarray(r, np.float32) ** 2
    disc[:, 1, :3] = n
    disc[:, 1, 3] = 0.0 if reach is None else reach[idx]
    return disc


@dataclass(frozen=True, eq=False)
class _Pass:
    """What every dispatch of one gather call shares: the context, program and sizes, the fixed-point power's
    ``scale``, and the timings sink."""

    gc: object
    prog: object
    T: dict
    limits: object
    local_size: int
    budget: int
    C: int
    discs: int  # listings per work item
    reach_min_cos: float
    scale: np.ndarray  # (C,)


@dataclass(frozen=True, eq=False)
class _Page:
    """One page of discs: their rows and chords, and the cell table that lists them (page-local indices)."""

    disc: np.ndarray  # (Mp, 2, 4) float32 (_disc_rows)
    chord_of: np.ndarray  # (Mp,) uint32
    chords: np.ndarray  # (E, 4) float32
    cell_start: np.ndarray
    cell_count: np.ndarray
    cell_discs: np.ndarray


@dataclass(frozen=True, eq=False)
class _Rows:
    """The rows, sorted by cell: their cell ids ``cid`` and their table ``table`` (``_row_table``)."""

    cid: np.ndarray
    table: np.ndarray  # (R, K, 4) uint32


def _row_table(seg, t_lo, t_hi, d, qpow, ref=None, o=None, t=None, shift=None):
    """(R, K, 4) uint32: each row's texels, (reference point, t' low), (direction d[seg], t' high) as float32
    bits, then the fixed-point power qpow[seg] (K = _row_texels(C)). The reference point is ``ref`` (R, 3),
    or the point o[seg] + t d[seg] - shift on the segment's line, made in float64 a column at a time from
    the direction's own column (numpy's (n, 3) row gathers and broadcasts cost several times as much)."""
    R, C = len(seg), qpow.shape[1]
    rt = np.zeros((R, _row_texels(C), 4), np.uint32)
    rf = rt[:, :2].view(np.float32)
    for k in range(3):
        col = np.take(d[:, k], seg)
        rf[:, 1, k] = col
        if ref is None:
            col *= t
            col += np.take(o[:, k], seg)
            col -= shift[k]
            rf[:, 0, k] = col
        else:
            rf[:, 0, k] = ref[:, k]
    rf[:, 0, 3] = t_lo
    rf[:, 1, 3] = t_hi
    rt[:, 2:].reshape(R, -1)[:, :C] = np.take(qpow, seg, axis=0).view(np.uint32)
    return rt


def _sorted_rows(cid, table):
    """_Rows of rows listed in any order, sorted (stably) by cell. The table is made in the rows' own order
    (segment order, or nearly: its gathers from the rays' arrays read memory in step) and then permuted
    once, a row of 3 texels at a time: gathering the rays' columns in cell order instead missed the cache
    at every column (about 0.1 s of a default bake)."""
    order = stable_order(cid)
    R, K = table.shape[:2]
    # The rows as opaque records of K texels: numpy then copies each row whole (half the time of a take
    # along axis 0 of the (R, K, 4) array, which copies element by element).
    rec = np.ascontiguousarray(table).reshape(R, 4 * K).view(np.dtype((np.void, 16 * K))).reshape(R)
    return _Rows(cid[order], np.take(rec, order).view(np.uint32).reshape(R, K, 4))


def _dispatch(ps: _Pass, page: _Page, rows: _Rows):
    """(Mp, C) flux of one page of discs from the rows. One work item per (cell, disc) listing of a cell
    with rows."""
    gc, prog, T, limits, local_size, budget, C, discs = (ps.gc, ps.prog, ps.T, ps.limits, ps.local_size,
                                                          ps.budget, ps.C, ps.discs)
    disc, cell_start, cell_count, cell_discs = page.disc, page.cell_start, page.cell_count, page.cell_discs
    cid, table = rows.cid, rows.table
    Mp = len(disc)
    ctx = gc.ctx
    K = _row_texels(C)
    mts = int(limits.max_texture_size)
    # Rows per chunk: their table within the texture size (and, as a memory bound, the buffer budget).
    seg_chunk = max(1, min(budget // (16 * K), table_capacity(K, mts)))
    work_chunk = max(1, min(budget // (WORK_BYTES + 4 * discs), int(limits.max_work_groups) * local_size))
    bufs = StorageBuffers(ctx)
    buf, release = bufs.bind, bufs.release
    try:
        buf(disc, 4)
        buf(page.chord_of, 6)
        buf(page.chords, 7)
        acc = buf(np.zeros(Mp * C * 2, np.uint32), 8)
        prog["reach_min_cos"].value = float(ps.reach_min_cos)
        for s in range(0, len(cid), seg_chunk):
            tp = time.perf_counter()
            sl = slice(s, s + seg_chunk)
            cc = cid[sl]
            rt = table[sl]
            # The work: the listings of each cell these rows fall in, DISCS a work item, with the cell's
            # row range. (rows come sorted by cell: the runs of equal cells)
            first = np.flatnonzero(np.concatenate([[True], cc[1:] != cc[:-1]]))
            cells = cc[first]
            count = np.diff(np.append(first, len(cc)))
            per = cell_count[cells]
            items = -(-per // discs)
            kk = np.repeat(np.arange(len(cells)), items)
            m = np.arange(int(items.sum())) - np.repeat(np.cumsum(items) - items, items)
            work = np.zeros((len(kk), 4), np.uint32)
            work[:, 1] = first[kk]
            work[:, 2] = count[kk]
            # A cell's listings spread evenly over its items (18 -> 6, 6, 6, not 8, 8, 2): the shader's
            # loop over an item's discs stops at its count, so the lanes of a SIMD batch, which mostly hold
            # one cell's items, run fewer empty slots.
            pk, ik = per[kk], items[kk]
            work[:, 3] = pk // ik + (m < pk % ik)
            # Each item's discs, in item order (the listings of a cell are consecutive).
            e = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
            listing = cell_discs[np.repeat(cell_start[cells], per) + e].astype(np.uint32)
            lstart = np.cumsum(work[:, 3].astype(np.int64)) - work[:, 3]
            add(T, "gather_prep_s", time.perf_counter() - tp)
            rows = [bufs.table(rt, 0, mts, "gather rows")]
            add(T, "gather_row_chunks", 1)
            prog["row_table"].value = 0
            for w0 in range(0, len(work), work_chunk):
                w1 = min(w0 + work_chunk, len(work))
                l0 = int(lstart[w0])
                l1 = int(lstart[w1 - 1] + work[w1 - 1, 3])
                wk = work[w0:w1].copy()
                wk[:, 0] = (lstart[w0:w1] - l0).astype(np.uint32)
                wb = [buf(wk, 3), buf(listing[l0:l1], 5)]
                nw = w1 - w0
                prog["n_work"].value = nw
                prog["work_offset"].value = 0
                tr = time.perf_counter()
                prog.run(group_x=(nw + local_size - 1) // local_size)
                ctx.finish()
                add(T, "gather_run_s", time.perf_counter() - tr)
                release(wb)
            release(rows)
        words = np.frombuffer(acc.read(), dtype=np.uint32)
        return fixed_to_float(words, Mp, C, ps.scale)
    except GPUUnavailable:
        raise
    except Exception as e:
        raise GPUUnavailable(f"gather failed on {gc.renderer}: {e}") from e
    finally:
        bufs.release_all()


def _setup(targets, rays, timings, limits, local_size):
    """(M, C, zero flux, timings dict, storage budget, work-group size) of a gather call."""
    M, C = len(targets), rays.channels
    return (M, C, np.zeros((M, C)), timings if timings is not None else Clock(),
            int(BUDGET * int(limits.max_ssbo_bytes)), int(max(1, min(int(local_size), limits.max_local_size))))


def run(gc, rays: Rays, targets: Targets, *, limits, reach_min_cos=0.1, local_size=64, timings=None,
        gather_discs=DISCS):
    """(M, C) flux of ``rays`` at the flush discs ``targets`` (centres, normals, radii, reach, clip) by the
    end-point gather on the GPU."""
    M, C, out, T, budget, local_size = _setup(targets, rays, timings, limits, local_size)
    if M == 0 or len(rays) == 0:
        return out
    o, d, L, P = rays.arrays()
    end_tolerance = rays.end_tolerance
    t0 = time.perf_counter()
    pad = X.segments_pad(rays, targets)
    b0 = X.BUILDS
    pages = _pages(targets, pad, budget, C)
    add(T, "gather_grid_builds", X.BUILDS - b0)
    q64 = o + L[:, None] * d
    qall, scale = fixed_point(P)
    add(T, "gather_grid_s", time.perf_counter() - t0)
    ps = _Pass(gc=gc, prog=_program(gc, C, local_size, gather_discs, limits), T=T, limits=limits,
               local_size=local_size, budget=budget, C=C, discs=int(gather_discs), reach_min_cos=reach_min_cos,
               scale=scale)
    tested = 0
    for idx, grid in pages:
        t = time.perf_counter()
        cid = X.end_cells(grid, q64)
        seg = np.nonzero(cid >= 0)[0]
        cid = cid[seg]
        nz = grid.cell_count[cid] > 0
        seg, cid = seg[nz], cid[nz]
        tested += int(grid.cell_count[cid].sum())
        shift = 0.5 * (grid.bmin + grid.bmax)
        chord_of, chords = _chord_rows(targets.clip, idx)
        page = _Page(_disc_rows(targets, idx, shift), chord_of, chords, grid.cell_start, grid.cell_count,
                     grid.cell_discs)
        if len(seg) == 0:
            add(T, "gather_prep_s", time.perf_counter() - t)
            continue
        # Rows measured from the end point: t' in (-L, L end_tolerance].
        rows = _sorted_rows(cid, _row_table(seg, -L[seg], L[seg] * end_tolerance, d, qall, ref=q64[seg] - shift))
        add(T, "gather_prep_s", time.perf_counter() - t)
        t = time.perf_counter()
        out[idx] = _dispatch(ps, page, rows)
        add(T, "gather_gpu_s", time.perf_counter() - t)
    T["gather_pages"] = len(pages)
    add(T, "gather_pairs", tested)
    return out


def _per_disc(C, K):
    return DISC_BYTES + C * 8 + 16 * max(K, 1)


def fit_groups(plane, C, clip_shape, limits):
    """The plane labels with every group too large for one page of the plane gather set to -1 (its discs
    go to the end-point gather or the walk, which page discs of any size)."""
    plane = np.asarray(plane, np.int64).copy()
    K = 0 if clip_shape is None else (1 if len(clip_shape) == 2 else int(clip_shape[1]))
    cap = max(1, int(BUDGET * int(limits.max_ssbo_bytes)) // _per_disc(C, K))
    sizes = np.bincount(plane[plane >= 0]) if (plane >= 0).any() else np.zeros(0, np.int64)
    big = np.nonzero(sizes > cap)[0]
    if len(big):
        plane[np.isin(plane, big)] = -1
        # Labels stay 0..G-1 for the rest.
        keep = np.unique(plane[plane >= 0])
        remap = np.full(len(sizes), -1, np.int64)
        remap[keep] = np.arange(len(keep))
        plane[plane >= 0] = remap[plane[plane >= 0]]
    return plane


def plane_pages(labels, M_of_group, C, K, budget):
    """Groups in pages whose discs' data fit ``budget`` bytes (whole groups, in order): [[group, ...]].
    A group that alone does not fit is left out (its discs go to the other gathers)."""
    cap = max(1, budget // _per_disc(C, K))
    pages, cur, size = [], [], 0
    for g, m in enumerate(M_of_group):
        if m > cap:
            continue
        if size + m > cap and cur:
            pages.append(cur)
            cur, size = [], 0
        cur.append(g)
        size += m
    if cur:
        pages.append(cur)
    return pages


def _near_groups(index, rays, targets):
    """(T + 1,) int: per face of ``rays.faces``, the one plane group (of one normal bit for bit, no member
    with a reach past predicate.FACE_PLANE_TOL r) whose plane it may lie in (not surely out of every
    member's: a normal within FACE_COS_TOL and the face's plane within FACE_PLANE_TOL r_max of the members'
    centres, with a margin for the rounding), -1 for none, -2 for two or more; and (G,) bool, the groups so
    decided. Made once per index and face table (cached on the index)."""
    faces = rays.faces

    def make():
        c, n, r, reach = targets.centers, targets.normals, targets.radii, targets.reach
        near = np.full(len(faces), -1, np.int64)
        decided = np.zeros(index.G, bool)
        fn, fv = faces[:, :3], faces[:, 3:]
        afv = np.abs(fv).sum(axis=1)
        for g, m in enumerate(index.members):
            nn = n[m[0]]
            if not np.all(n[m] == nn) or (reach is not None and np.any(reach[m] > FACE_PLANE_TOL * r[m])):
                continue
            decided[g] = True
            off = c[m] @ nn
            x = fv @ nn
            gap = np.maximum(0.0, np.maximum(float(off.min()) - x, x - float(off.max())))
            rnd = 64.0 * np.finfo(np.float64).eps * (float(np.abs(c[m]).max()) + afv)
            with np.errstate(invalid="ignore"):
                may = ((np.abs(fn @ nn) >= 1.0 - FACE_COS_TOL - 1e-12)
                       & (gap - rnd <= FACE_PLANE_TOL * float(r[m].max())))
            near[may & (near >= 0)] = -2
            near[may & (near == -1)] = g
        return near, decided
    return kept_for_faces(index, "_near_groups", faces, make)


def row_past_end(index, rays, targets, si, g):
    """(rows,) bool: whether the rows (segment si, plane group g) keep the end tolerance past the segment's
    end. Without end faces, all. With them (predicate.crossing_mask), a row is cut at L only where the
    segment's end face surely lies in no member's plane (``_near_groups``: no face, or a face near no group or
    near another one only). Undecided rows keep the tolerance, as before (the GPU decides each pair's window
    in float32 anyway)."""
    if rays.end_face is None or rays.faces is None or len(si) == 0:
        return np.ones(len(si), bool)
    near, decided = _near_groups(index, rays, targets)
    ng = near[rays.end_face[si]]
    return (ng == g) | (ng == -2) | ~decided[g]


def run_planes(gc, rays: Rays, targets: Targets, *, limits, reach_min_cos=0.1, local_size=64, timings=None,
               lattice=True, gather_discs=DISCS):
    """(M, C) flux of ``rays`` at discs in plane groups (``targets.plane``, all >= 0) by the plane gather
    (``detp_addon/planes.py``): the steep rows on the GPU, the few grazing pairs with numpy, and the sure
    rows of flat groups by the lattice gather on the host (``detp_addon/lattice.py``) where the batch is
    dense enough for it to pay (``lattice``: True for the renderer's MIN_RATIO, a number for that ratio,
    False: every steep row on the GPU)."""
    M, C, out, T, budget, local_size = _setup(targets, rays, timings, limits, local_size)
    if M == 0 or len(rays) == 0:
        return out
    o, d, L, P = rays.arrays()
    end_tolerance = rays.end_tolerance
    c, n, r, reach, clip, labels = (targets.centers, targets.normals, targets.radii, targets.reach, targets.clip,
                                    targets.plane)
    t0 = time.perf_counter()
    b0 = PL.BUILDS
    index = PL.plane_index(c, n, r, labels, reach, LA.MIN_FLAT_GL if lattice is not False else False)
    add(T, "plane_index_builds", PL.BUILDS - b0)
    si, ts, cid, gz_s, gz_g = PL.queries(index, rays)
    add(T, "plane_queries_s", time.perf_counter() - t0)
    if lattice:
        t = time.perf_counter()
        ratio = LA.min_ratio_for(gc.renderer) if lattice is True else float(lattice)
        keep, st = LA.lattice_gather(index, out, rays, targets, si, cid, ratio)
        si, ts, cid = si[keep], ts[keep], cid[keep]
        add(T, "lattice_s", time.perf_counter() - t)
        for k, v in st.items():
            if k == "flat_groups":
                T["lattice_" + k] = v
            else:
                add(T, "lattice_" + k, v)
    qall, scale = fixed_point(P)
    t = time.perf_counter()
    ri, dj = PL.grazing_pairs(index, rays, gz_s, gz_g)
    PL._add_pairs(out, rays, targets, ri, dj)
    add(T, "plane_grazing_s", time.perf_counter() - t)
    K = 0 if clip is None else (1 if np.ndim(clip) == 2 else np.shape(clip)[1])
    pages = plane_pages(labels, [len(m) for m in index.members], C, K, budget)
    placed = np.zeros(M, bool)
    ps = _Pass(gc=gc, prog=_program(gc, C, local_size, gather_discs, limits), T=T, limits=limits,
               local_size=local_size, budget=budget, C=C, discs=int(gather_discs), reach_min_cos=reach_min_cos,
               scale=scale)
    group_of_cell = np.repeat(np.arange(index.G), np.diff(index.base))
    past = row_past_end(index, rays, targets, si, group_of_cell[cid])
    tested = 0
    for groups in pages:
        t = time.perf_counter()
        idx = np.concatenate([index.members[g] for g in groups])
        placed[idx] = True
        local = np.full(M, -1, np.int64)
        local[idx] = np.arange(len(idx))
        sel = np.isin(group_of_cell[cid], groups) if len(pages) > 1 else np.ones(len(cid), bool)
        if not sel.any():  # every row of these groups summed by the lattice (or none): no pass
            add(T, "gather_prep_s", time.perf_counter() - t)
            continue
        rs, rt, rc_ = si[sel], ts[sel], cid[sel]
        tested += int(index.cell_count[rc_].sum())
        lo = c[idx].min(axis=0)
        hi = c[idx].max(axis=0)
        shift = 0.5 * (lo + hi)
        chord_of, chords = _chord_rows(clip, idx)
        page = _Page(_disc_rows(targets, idx, shift), chord_of, chords, index.cell_start, index.cell_count,
                     local[index.cell_discs])
        if len(rs) == 0:
            add(T, "gather_prep_s", time.perf_counter() - t)
            continue
        # Rows measured from the plane crossing: t' in (-t, L (1 + end_tolerance) - t], or (-t, L - t] where
        # the segment's end face surely lies in no member's plane (row_past_end).
        Ls = np.take(L, rs)
        tcap = np.where(past[sel], Ls * (1.0 + end_tolerance), Ls)
        rows = _sorted_rows(rc_, _row_table(rs, -rt, tcap - rt, d, qall, o=o, t=rt, shift=shift))
        add(T, "gather_prep_s", time.perf_counter() - t)
        t = time.perf_counter()
        out[idx] += _dispatch(ps, page, rows)
        add(T, "plane_gpu_s", time.perf_counter() - t)
    if not placed.all():
        raise GPUUnavailable("plane gather: a plane group's discs pass the storage-buffer limit "
                             "(split the groups: gpu.gather.plane_pages)")
    T["plane_pages"] = len(pages)
    add(T, "plane_pairs", tested + len(ri))
    return out
