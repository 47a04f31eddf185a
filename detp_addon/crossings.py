# SPDX-License-Identifier: GPL-3.0-or-later
"""Flush discs and the end-point gather: an estimate whose cost follows the crossings.

A photon segment stops at the first surface it meets. So a disc that lies *in* an opaque surface (the
surface covers the whole disc, or the part of it its clip chords keep, in the disc's own plane) can only
be crossed where a segment ends: a segment that crossed it in the middle would have passed through the
surface. For such a *flush* disc the crossing predicate of ``estimate.py`` needs testing only against the
segments whose end point lies on it, which a grid over the discs finds by looking up one cell per segment
(``end_gather``), instead of walking the grid from the segment's start to its end. Every other disc (open
and convex edges, curved surfaces, discs on transparent faces, discs off their surface) stays on the
walk. The predicate itself is unchanged, so the sum is the same: exact against brute force, as long as
the classification is right.

``flush_discs`` classifies, from the scene's triangles and a closest-hit query. A disc (c, n, r, clip
chords) is flush when all of these hold:

- r > 0 and a probe ray down its normal at c (or at one of four points PROBE_OFFSET r around it, for a ray
  that slips between triangles at a vertex) hits an opaque triangle of a *flat patch*: the triangles joined
  across edges that exactly two opaque triangles share, with normals within about 0.08 degrees
  (|n1.n2| >= JOIN_COS); with chords, the probe point is on their kept side;
- the patch is flat and the disc lies in it: the patch's vertices off its fitted plane, plus the disc
  centre off that plane, plus r sin(angle between the disc's and the patch's normals), plus the float32
  rounding of the tracer's copy of the vertices, is at most ``plane_tolerance`` (PLANE_TOL times the
  size of the discs' box);
- no *border edge* of the patch (an edge of one of its triangles that is not such a joined pair: an open
  edge, a convex or concave fold, a crease, a seam to a transparent face, a non-manifold edge, an edge
  between unwelded vertices) comes within r (1 + 1e-6) + the probe offset + the tolerance of c, counting
  only the part of each edge on the kept side of the chords. The kept part of the disc is convex, holds a
  point of the patch and meets none of its border, so it lies inside the patch.
  A chord along the patch's own border (a floor cut at the foot of the wall standing on its edge, as at
  every concave corner of a room) leaves that border on the chord line within rounding, so edge pieces
  are cut CHORD_SLACK tolerances inside the chords: such a border does not count.

A reach (concave carry-on) does not stop a disc being flush: the gather grows the disc's box by its reach
/ REACH_MIN_COS and tests the full predicate, reach included, as the walk does.

What is left to rounding: a segment that crosses a flush disc at p ends at q = p + (L - t) d. The tracer
puts q on the surface within float32 rounding, the surface is within the tolerance of the disc's plane, so
|L - t| <= tolerance / |d.n| + rounding; on the other side the predicate allows t up to L (1 +
end_tolerance). The gather therefore grows every flush disc's box by ``gather_pad`` = plane_tolerance /
GATHER_MIN_COS + end_tolerance max(L), L over the segments that end near the discs at all
(``segments_pad``): exact for every crossing steeper than GATHER_MIN_COS (1e-2) to the surface. A
crossing more grazing than that *and* within the rounding of the rim, or one through the CHORD_SLACK
sliver along a chord, could in principle be missed; a tracer that lets a ray through a shared
edge (Embree is not watertight) would make a mid-disc crossing of a flush disc. None was seen on the
recorded bakes (tests/test_crossings.py), which would show them.
"""
from __future__ import annotations


import numpy as np

from .cache_keys import arrays_key
from .memo import MEMO
from .grid import REACH_MIN_COS, GridIndex, disc_box
from .predicate import crossing_mask

PLANE_TOL = 1e-6        # of the discs' box size: how far a flush disc's surface may lie from its plane
GATHER_MIN_COS = 1e-2   # the gather's slack covers that tolerance for crossings at least this steep
JOIN_COS = 1.0 - 1e-6   # faces sharing an edge join one flat patch when |n1.n2| is at least this
PROBE_OFFSET = 1e-4     # of r: the extra probes around the centre (a ray exactly at a vertex may slip)
CHORD_SLACK = 2.0       # plane tolerances: a patch border this close inside a clip chord does not count
F32_EPS = 2.0 ** -23


def discs_scale(c, n, r):
    """The size of the discs' bounding box (its longest side), the scale of the tolerances."""
    if len(c) == 0:
        return 1.0
    lo, hi = disc_box(np.asarray(c, np.float64), np.asarray(n, np.float64), np.asarray(r, np.float64))
    return float(max((hi - lo).max(), 1e-9))


def plane_tolerance(c, n, r):
    return PLANE_TOL * discs_scale(c, n, r)


def gather_pad(c, n, r, L_max, end_tolerance):
    """The slack of the end-point gather (see the module doc)."""
    return plane_tolerance(c, n, r) / GATHER_MIN_COS + float(end_tolerance) * float(L_max)


def segments_pad(rays, targets):
    """``gather_pad`` for these segments (``inputs.Rays``) at these discs (``inputs.Targets``): only those
    that end within the slack of the discs' box can meet a flush disc at their end, so the longest of those
    sets it (not an escaping photon's long last segment, which would grow every disc's box, and change from
    batch to batch)."""
    o, d, L, end_tolerance = rays.origins, rays.directions, rays.lengths, rays.end_tolerance
    c, n, r, reach = targets.centers, targets.normals, targets.radii, targets.reach
    if len(L) == 0:
        return gather_pad(c, n, r, 0.0, end_tolerance)
    pad0 = gather_pad(c, n, r, L.max(), end_tolerance)
    grow = pad0 + (0.0 if reach is None or len(reach) == 0 else float(np.max(reach)) / REACH_MIN_COS)
    lo, hi = disc_box(c, n, r)
    q = o + L[:, None] * d
    near = np.all((q >= lo - grow) & (q <= hi + grow), axis=1)
    return gather_pad(c, n, r, float(L[near].max()) if near.any() else 0.0, end_tolerance)


# -- flat patches of the scene -------------------------------------------------------------------------

class FlatPatches:
    """The scene's opaque triangles grouped into flat patches, with each patch's plane and boundary edges."""

    def __init__(self, triangles, opaque=None):
        tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
        T = len(tri)
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        cr = np.cross(e1, e2)
        area2 = np.linalg.norm(cr, axis=1)
        fn = np.divide(cr, area2[:, None], out=np.zeros_like(cr), where=area2[:, None] > 0)
        usable = area2 > 0
        if opaque is not None:
            usable &= np.asarray(opaque, dtype=bool).reshape(T)
        self.usable = usable
        # Weld the triangle soup's corners by exact position.
        _, vid = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
        vid = vid.reshape(T, 3).astype(np.int64)
        nv = int(vid.max()) + 1 if T else 0
        ea = vid[:, [0, 1, 2]].reshape(-1)
        eb = vid[:, [1, 2, 0]].reshape(-1)
        face = np.repeat(np.arange(T), 3)
        corner = np.tile(np.arange(3), T)
        keep = usable[face]
        ea, eb, face, corner = ea[keep], eb[keep], face[keep], corner[keep]
        key = np.minimum(ea, eb) * max(nv, 1) + np.maximum(ea, eb)
        order = np.argsort(key, kind="stable")
        ks = key[order]
        first = np.ones(len(ks), dtype=bool)
        first[1:] = ks[1:] != ks[:-1]
        run = np.cumsum(first) - 1
        count = np.bincount(run)[run] if len(ks) else np.zeros(0, np.int64)
        # Joined pairs: an edge of exactly two usable faces whose normals agree.
        pair0 = np.nonzero(first & (count == 2))[0]
        f1, f2 = face[order[pair0]], face[order[pair0 + 1]]
        joined = np.abs(np.einsum("ij,ij->i", fn[f1], fn[f2])) >= JOIN_COS
        f1, f2 = f1[joined], f2[joined]
        lab = np.arange(T)
        while True:
            old = lab.copy()
            np.minimum.at(lab, f1, lab[f2])
            np.minimum.at(lab, f2, lab[f1])
            lab = lab[lab]
            if np.array_equal(lab, old):
                break
        _, patch = np.unique(np.where(usable, lab, -1), return_inverse=True)
        patch = patch.astype(np.int64)
        has_unusable = not usable.all()
        if has_unusable:  # label -1 (unusable faces) is patch 0: shift so it becomes -1
            patch = np.where(usable, patch - 1, -1)
        self.patch = patch
        G = int(patch.max()) + 1 if T and usable.any() else 0
        self.G = G
        # Each patch's plane: area-weighted normal, signs aligned to the patch's root face.
        pf = np.nonzero(usable)[0]
        g = patch[pf]
        root = np.zeros(G, np.int64)
        root[g[::-1]] = pf[::-1]  # the first face of each patch
        sgn = np.sign(np.einsum("ij,ij->i", fn[pf], fn[root[g]]))
        sgn[sgn == 0] = 1.0
        nsum = np.zeros((G, 3))
        np.add.at(nsum, g, (sgn * area2[pf])[:, None] * fn[pf])
        ln = np.linalg.norm(nsum, axis=1)
        self.normal = np.divide(nsum, ln[:, None], out=np.zeros_like(nsum), where=ln[:, None] > 0)
        wsum = np.zeros(G)
        np.add.at(wsum, g, area2[pf])
        psum = np.zeros((G, 3))
        np.add.at(psum, g, area2[pf][:, None] * tri[pf].mean(axis=1))
        self.point = psum / np.maximum(wsum, 1e-300)[:, None]
        off = np.abs(np.einsum("fkj,fj->fk", tri[pf] - self.point[g][:, None, :], self.normal[g])).max(axis=1)
        self.flatness = np.zeros(G)
        np.maximum.at(self.flatness, g, off)
        # float32 rounding of the tracer's copy of the vertices.
        amax = np.zeros(G)
        np.maximum.at(amax, g, np.abs(tri[pf]).reshape(len(pf), -1).max(axis=1))
        self.flatness += 2.0 * F32_EPS * amax
        # Boundary edges: every usable edge occurrence that is not a joined pair.
        inner = np.zeros(len(ks), dtype=bool)
        jp = pair0[joined]
        inner[jp] = True
        inner[jp + 1] = True
        bo = order[~inner]
        bf, bc = face[bo], corner[bo]
        self.edge_a = tri[bf, bc]
        self.edge_b = tri[bf, (bc + 1) % 3]
        self.edge_patch = patch[bf]


def _point_segment_dist2(p, a, b):
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.divide(np.einsum("ij,ij->i", p - a, ab), den, out=np.zeros(len(p)), where=den > 0), 0.0, 1.0)
    q = a + s[:, None] * ab - p
    return np.einsum("ij,ij->i", q, q)


def _clip_piece(a, b, c, chords, margin):
    """The pieces a-b (K, 3) cut to the half-spaces (p - c).u <= D + margin of their discs' chords
    (K, k, 4): (a', b', nonempty)."""
    s0 = np.zeros(len(a))
    s1 = np.ones(len(a))
    for k in range(chords.shape[1]):
        u, D = chords[:, k, :3], chords[:, k, 3] + margin
        fa = np.einsum("ij,ij->i", a - c, u) - D
        fb = np.einsum("ij,ij->i", b - c, u) - D
        # f(s) = fa + s (fb - fa) <= 0
        den = fb - fa
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = np.where(den != 0, -fa / den, 0.0)
        s0 = np.where((fa > 0) & (fb <= 0), np.maximum(s0, sx), s0)
        s1 = np.where((fa <= 0) & (fb > 0), np.minimum(s1, sx), s1)
        gone = (fa > 0) & (fb > 0)
        s1 = np.where(gone, -1.0, s1)
    ok = s0 <= s1
    ab = b - a
    return a + s0[:, None] * ab, a + s1[:, None] * ab, ok


def _near_edges(c, lim, gid, edge_a, edge_b, edge_patch, chords=None, margin=0.0):
    """bool (M,): some boundary edge of the disc's own patch comes within lim (M,) of c (within the
    disc's kept side of its chords (M, k, 4), grown by margin, where given)."""
    M = len(c)
    near = np.zeros(M, dtype=bool)
    if M == 0 or len(edge_a) == 0:
        return near
    want = np.isin(edge_patch, np.unique(gid))
    a, b, ep = edge_a[want], edge_b[want], edge_patch[want]
    if len(a) == 0:
        return near
    h = float(lim.max())
    # Edges cut into pieces of length <= h: every point within h of a piece lies within 2 cells (of side h)
    # of its midpoint's cell.
    ln = np.linalg.norm(b - a, axis=1)
    k = np.maximum(1, np.ceil(ln / h)).astype(np.int64)
    e = np.repeat(np.arange(len(a)), k)
    j = np.arange(len(e)) - np.repeat(np.cumsum(k) - k, k)
    s0 = (j / k[e])[:, None]
    s1 = ((j + 1) / k[e])[:, None]
    pa = a[e] + s0 * (b[e] - a[e])
    pb = a[e] + s1 * (b[e] - a[e])
    pg = ep[e]
    base = np.minimum(c.min(axis=0), np.minimum(pa.min(axis=0), pb.min(axis=0))) - 3 * h
    cc = np.floor((c - base) / h).astype(np.int64)
    mc = np.floor((0.5 * (pa + pb) - base) / h).astype(np.int64)
    dim = np.maximum(cc.max(axis=0), mc.max(axis=0)) + 4
    stride = np.array([dim[1] * dim[2], dim[2], 1], dtype=np.int64)
    dkey = cc @ stride
    dorder = np.argsort(dkey, kind="stable")
    dks = dkey[dorder]
    offs = np.stack(np.meshgrid(*[np.arange(-2, 3)] * 3, indexing="ij"), axis=-1).reshape(-1, 3) @ stride
    step = max(1, (1 << 20) // len(offs))
    for s in range(0, len(pa), step):
        sl = slice(s, s + step)
        q = ((mc[sl] @ stride)[:, None] + offs[None, :]).reshape(-1)
        piece = np.repeat(np.arange(s, min(s + step, len(pa))), len(offs))
        lo = np.searchsorted(dks, q, "left")
        hi = np.searchsorted(dks, q, "right")
        cnt = hi - lo
        if cnt.sum() == 0:
            continue
        pr = np.repeat(piece, cnt)
        kk = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        dj = dorder[np.repeat(lo, cnt) + kk]
        same = gid[dj] == pg[pr]
        pr, dj = pr[same], dj[same]
        qa, qb = pa[pr], pb[pr]
        live = np.ones(len(dj), dtype=bool)
        if chords is not None:
            qa, qb, live = _clip_piece(qa, qb, c[dj], chords[dj], margin[dj])
        d2 = _point_segment_dist2(c[dj], qa, qb)
        hit = live & (d2 <= lim[dj] ** 2)
        near[dj[hit]] = True
    return near


def flush_discs(centers, normals, radii, triangles, intersect, *, opaque=None, reach=None, clip=None,
                patches=None):
    """bool (M,): the discs that lie in an opaque flat surface, whose crossings are all at segment ends
    (see the module doc). ``intersect(o, d)`` returns (t, prim) of closest hits, prim indexing
    ``triangles``; ``opaque`` (T,) marks the triangles light cannot pass (default all)."""
    c = np.asarray(centers, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    M = len(c)
    ok = (r > 0) & np.all(np.isfinite(c), axis=1) & (np.abs(np.linalg.norm(n, axis=1) - 1.0) < 1e-6)
    cl = None
    if clip is not None:
        cl = np.asarray(clip, np.float64)
        if cl.ndim == 2:
            cl = cl[:, None, :]
    if M == 0 or not ok.any():
        return ok
    fp = patches if patches is not None else FlatPatches(triangles, opaque)
    tol = plane_tolerance(c, n, r)
    idx = np.nonzero(ok)[0]
    ci, ni, ri = c[idx], n[idx], r[idx]
    lift = 1e-3 * ri + 10.0 * tol
    # Probes: at c, then four points PROBE_OFFSET r around it for the rays that slip through.
    u = np.cross(ni, np.where(np.abs(ni[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(ni, u)
    gid = np.full(len(idx), -1, np.int64)
    probe_at = np.zeros((len(idx), 2))
    for off in ((0, 0), (1, 0), (0, 1), (-1, 0), (0, -1)):
        todo = np.nonzero(gid < 0)[0]
        if len(todo) == 0:
            break
        p = ci[todo] + PROBE_OFFSET * ri[todo, None] * (off[0] * u[todo] + off[1] * v[todo])
        t, prim = intersect(p + lift[todo, None] * ni[todo], -ni[todo])
        t, prim = np.asarray(t, np.float64), np.asarray(prim, np.int64)
        hit = (prim >= 0) & (t <= 2.0 * lift[todo])
        gid[todo[hit]] = fp.patch[prim[hit]]
        probe_at[todo[hit]] = off
    good = gid >= 0
    g = np.maximum(gid, 0)
    if fp.G:
        cosang = np.abs(np.einsum("ij,ij->i", ni, fp.normal[g]))
        dev = (np.abs(np.einsum("ij,ij->i", ci - fp.point[g], fp.normal[g])) + fp.flatness[g]
               + ri * np.sqrt(np.clip(1.0 - cosang * cosang, 0.0, 1.0)))
        good &= dev <= tol
    else:
        good[:] = False
    if cl is not None:
        # A clipped disc: the probe point must be on the kept side of its chords (then the kept part, a
        # convex set, holds a point of the patch), and only edges that reach the kept part count.
        cc = cl[idx]
        cut = (cc[..., 3] < 1e29).any(axis=1)
        pp = ci + PROBE_OFFSET * ri[:, None] * (probe_at[:, :1] * u + probe_at[:, 1:] * v) - ci
        inside = np.all(np.einsum("ij,ikj->ik", pp, cc[..., :3]) <= cc[..., 3] - 2.0 * tol, axis=1)
        good &= ~cut | inside
    sel = np.nonzero(good)[0]
    margin = PROBE_OFFSET * ri[sel] + 2.0 * tol
    lim = ri[sel] * (1.0 + 1e-6) + margin
    chords = None if cl is None else cl[idx][sel]
    # A chord along the patch's own border (a floor cut at the foot of the wall that stands on its edge:
    # the common case at concave corners) leaves that border on the chord line, within rounding: pieces
    # are cut CHORD_SLACK tolerances inside the chord, so such a border does not count (see the module doc).
    inset = np.full(len(sel), -CHORD_SLACK * tol)
    good[sel[_near_edges(ci[sel], lim, gid[sel], fp.edge_a, fp.edge_b, fp.edge_patch, chords, inset)]] = False
    out = np.zeros(M, dtype=bool)
    out[idx[good]] = True
    return out


# -- the end-point gather --------------------------------------------------------------------------------

GATHER_CELL = 0.75   # cell side, in median disc radii
BUILDS = 0  # gather grids built (a count for the benchmarks)
_CACHE = MEMO.space("crossings.gather_grid")  # kept between photon batches, under the bake's one budget


def _gather_grid(c, n, r, pad, reach=None):
    """The flush discs' cell lists with boxes grown by pad (plus reach / REACH_MIN_COS where a disc has a
    reach), cached (a bake calls once per photon batch)."""
    key = arrays_key(c, n, r, reach)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] >= pad:
        return hit[1]
    pad_b = pad * 1.5 if hit is None else max(pad * 1.5, hit[0] * 2)  # room for the next batches' L
    cell = GATHER_CELL * float(np.median(r)) + 2 * pad_b
    grow = pad_b if reach is None else pad_b + reach / REACH_MIN_COS
    grid = GridIndex(c, n, r, cell_size=cell, skip=False, box_pad=grow, max_res=1024, max_cells=1 << 24)
    global BUILDS
    BUILDS += 1
    _CACHE.put(key, (pad_b, grid), grid.cell_discs.nbytes + grid.cell_start.nbytes + grid.cell_count.nbytes)
    return grid


def end_cells(grid, q):
    """The cell id of each point (-1 outside the grid's box)."""
    ijk = np.floor((q - grid.bmin) / grid.h).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < grid.res), axis=1)
    ijk = np.clip(ijk, 0, grid.res - 1)
    cid = (ijk[:, 0] * grid.res[1] + ijk[:, 1]) * grid.res[2] + ijk[:, 2]
    return np.where(inside, cid, -1)


def by_kind(targets, C, planar, gather, walk):
    """(M, C) flux: the discs of plane groups (``targets.plane`` >= 0, planes.py) from ``planar``, the other
    flush discs from ``gather``, the rest from ``walk``. Each is called as ``fn(part)``, ``part`` the
    ``Targets`` of its discs only (``targets`` itself where it has them all), and only where it has discs.
    ``plane`` or ``flush`` may be None (none). The one split of every backend (estimate.py's CPU,
    gpu/estimate.py's compute mode)."""
    M = len(targets)
    plane, flush = targets.plane, targets.flush
    grouped = np.zeros(M, bool) if plane is None else np.asarray(plane) >= 0
    fl = np.zeros(M, bool) if flush is None else np.asarray(flush, bool)
    out = np.zeros((M, C))
    parts = ((planar, grouped), (gather, fl & ~grouped), (walk, ~fl & ~grouped))
    for fn, mask in parts:
        idx = np.nonzero(mask)[0]
        if len(idx) == 0:
            continue
        if len(idx) == M:  # every disc of one kind (a lightmap of flat walls, say): no copies of 1 M rows
            out[:] = fn(targets)
        else:
            out[idx] = fn(targets.take(idx))
    return out


def end_gather(rays, targets, *, chunk=1 << 22, pad=None):
    """(M, C) flux of ``rays`` (``inputs.Rays``) at flush discs ``targets`` (``inputs.Targets``: centres,
    normals, radii, reach, clip): the predicate (``estimate.crossing_mask``) tested only for the segments
    that end in a cell the disc's grown box touches. Equal to brute force for flush discs (see the module
    doc)."""
    o, d, L, P = rays.arrays()
    end_tolerance = rays.end_tolerance
    c, n, r, reach, clip = targets.arrays()
    M, C = len(c), P.shape[1]
    out = np.zeros((M, C))
    if M == 0 or len(o) == 0:
        return out
    if pad is None:
        pad = segments_pad(rays, targets)
    grid = _gather_grid(c, n, r, pad, reach)
    q = o + L[:, None] * d
    cid = end_cells(grid, q)
    ends = rays.ends
    rays = np.nonzero(cid >= 0)[0]
    cid = cid[rays]
    cnt = grid.cell_count[cid]
    nz = cnt > 0
    rays, cid, cnt = rays[nz], cid[nz], cnt[nz]
    cum = np.cumsum(cnt)
    s = 0
    while s < len(rays):
        # A slice of rays with about `chunk` candidate pairs.
        e = max(int(np.searchsorted(cum, (cum[s - 1] if s else 0) + chunk, "right")), s + 1)
        rr_, cc_, nn_ = rays[s:e], cid[s:e], cnt[s:e]
        tot = int(nn_.sum())
        ri = np.repeat(rr_, nn_)
        k = np.arange(tot) - np.repeat(np.cumsum(nn_) - nn_, nn_)
        dj = grid.cell_discs[np.repeat(grid.cell_start[cc_], nn_) + k]
        front = np.einsum("ij,ij->i", d[ri], n[dj]) < 0.0  # the predicate's first test, to thin the pairs
        ri, dj = ri[front], dj[front]
        ok = crossing_mask(o[ri], d[ri], L[ri], c[dj], n[dj], r[dj], end_tolerance,
                           None if reach is None else reach[dj], None if clip is None else clip[dj],
                           **ends(ri))
        ri, dj = ri[ok], dj[ok]
        for ch in range(C):
            out[:, ch] += np.bincount(dj, weights=P[ri, ch], minlength=M)
        s = e
    return out
