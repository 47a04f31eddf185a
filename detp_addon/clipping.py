# SPDX-License-Identifier: GPL-3.0-or-later
"""Clipping discs against nearby geometry (concave edges, thin walls, corners).

A disc near a wall that meets its surface (floor meets wall, a thin wall
between two rooms) reaches past the wall: the part behind it gets no rays
(a concave 90 degree edge reads 0.5 E at the wall), or gets the light of the
other side (a wall thinner than r leaks up to 0.5 E). At a corner several
walls do both at once: two walls through a floor's corner vertex, or the side
wall through a vertex and a thin shared wall a few centimetres away.

Each disc is probed with ``PROBES`` rays in its own plane, lifted just above
the surface (by its concave reach plus 1e-3 r, so a curved surface of its own
does not stop them), starting 1e-3 r behind the centre (so a wall through the
vertex is seen). Every blocked probe proposes a chord: the line where the hit
face's plane cuts the disc's plane, through the hit point, with the disc's
side kept (for a wall at the vertex, one whose plane passes within NEAR r of the
centre however far along the probe it was met, the side of the disc's own faces,
``discs.own_side``, or of its corners' shading points a hair inside them (``hair_offsets``,
as Cycles shades a vertex), with the chord on the wall's plane: behind the centre where the
vertex lies just outside its faces' wall; a vertex whose corners' points lie on both sides
is on both, and is not cut). Up to ``MAX_CHORDS`` chords
are kept, nearest first, each also *explaining* the probes that hit the same
wall or stopped beyond it; a blocked probe that no kept chord explains (a
fifth wall, a curved occluder) shrinks the radius to its hit distance.

What is counted: a crossing point p with |p - c| <= r and (p - c).u_k <= D_k
for every chord k, the disc cut by every wall that crosses it (exact for
plane walls, however many: their cell around the centre is convex). A wall
missed by every probe cuts at most r (1 - cos(pi / PROBES)) deep at the rim
(1.9% of r for 16 probes). The area of what is counted, for E = flux / area,
and its centroid are integrated exactly (``region_moments``).

Trade: the bias of the wall is replaced by the assumption that E is uniform
across the disc (the clipped disc's centroid is off the vertex, so a gradient
towards the wall is sampled a little off-centre; ``recentre`` takes most of
that out), and a smaller disc near a wall is noisier (its area is smaller).
"""
from __future__ import annotations

import numpy as np

from .discs import own_side
from .sampling import orthonormal_basis

PROBES = 16
MAX_CHORDS = 4
NO_CLIP = 1e30
NEAR = 0.02  # a hit closer than this (x r) is a wall through or at the vertex
SAME_TOL = 5e-3  # two chords within this (x r), their normals within SAME_COS, are one wall
SAME_COS = float(np.cos(np.radians(10.0)))


def clipped_area(r, D):
    """Area of a disc of radius r cut by a chord at distance D from the centre."""
    r = np.asarray(r, dtype=np.float64)
    q = np.clip(np.divide(D, r, out=np.ones_like(r), where=r > 0), -1.0, 1.0)
    return r * r * (np.pi - np.arccos(q) + q * np.sqrt(1.0 - q * q))


def as_chords(clip):
    """A clip array as (M, K, 4) chords: (M, 4) is one chord per disc."""
    a = np.asarray(clip, dtype=np.float64)
    return a[:, None, :] if a.ndim == 2 else a


def clip_discs(centers, normals, radii, reach, intersect, face_normals, inward=None, through=None, offsets=None,
               through_w=None):
    """Probe each disc's neighbourhood; return (clip (M, MAX_CHORDS, 4) as u.xyz + D per chord, radii, areas).

    ``intersect(origins, directions)`` returns (t, prim) for closest hits (t = inf, prim -1 on a miss);
    ``face_normals[prim]`` is the hit triangle's normal. ``inward`` (M, 3): the in-plane direction towards
    each disc's own faces (``DiscSet.inward``), which says which side of a wall through the vertex to keep.
    Unused chords have D = NO_CLIP. See the module doc.
    """
    M = len(radii)
    clip = np.zeros((M, MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    r = np.asarray(radii, dtype=np.float64).copy()
    if M == 0:
        return clip, r, np.zeros(0)
    area = np.zeros(M)
    for a in range(0, M, CHUNK):  # bounded memory: (chunk, PROBES x LAYERS, 3) arrays
        sl = slice(a, a + CHUNK)
        clip[sl], r[sl], area[sl], th, tw = _clip_chunk(
            np.asarray(centers, dtype=np.float64)[sl], np.asarray(normals, dtype=np.float64)[sl], r[sl],
            None if reach is None else np.asarray(reach, dtype=np.float64)[sl], intersect, face_normals,
            None if inward is None else np.asarray(inward, dtype=np.float64)[sl],
            None if offsets is None else hair_offsets(np.asarray(offsets, dtype=np.float64)[sl],
                                                      np.asarray(centers, dtype=np.float64)[sl]))
        if through is not None:
            through[sl] = th
        if through_w is not None:
            through_w[sl] = tw
    return clip, r, area


CHUNK = 1 << 15
HAIR = 1e-4  # Cycles' bake point offset towards a corner's triangle centre, of max(|P|_max, 1) (below)


def hair_offsets(offsets, centers):
    """(M, K, 3) where Cycles shades each corner of a vertex, from the vertex: a hair towards its face
    (``offsets``, discs.corner_offsets: the corners' face centroids from the vertex, 0 for none), of
    min(|offset|, HAIR max(|P|_max, 1)). Cycles (kernel/integrator/init_from_bake.h) moves a bake point at a
    vertex that far towards its triangle's centre, P in world coordinates; here P is the bake's frame
    (frame.py), which is the world's within the scene's radius of the origin, so a scene far from the origin
    keeps the origin's hair (Cycles' own grows with the distance: 0.1 m at 1 km)."""
    o = np.asarray(offsets, dtype=np.float64)
    ln = np.sqrt((o * o).sum(axis=2))
    h = HAIR * np.maximum(np.abs(np.asarray(centers, dtype=np.float64)).max(axis=1), 1.0)
    f = np.where(ln > 0, np.minimum(ln, h[:, None]) / np.maximum(ln, 1e-300), 0.0)
    return o * f[..., None]


def _clip_chunk(centers, normals, r, reach, intersect, face_normals, inward, offsets=None):
    M = len(r)
    clip = np.zeros((M, MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    lift = (np.zeros(M) if reach is None else reach) + 1e-3 * r
    back = 1e-3 * r  # start a little behind the centre, so a wall through the vertex is seen
    t, b = orthonormal_basis(normals)
    ang = (np.arange(PROBES) + 0.5) * (2 * np.pi / PROBES)
    cs = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (P, 2) in the (t, b) basis
    # (M, P, 3) probe directions and origins, a component at a time (the same values as broadcasting the
    # (M, P, 3) products, at a third of the cost).
    dirs = np.empty((M, PROBES, 3))
    orig = np.empty((M, PROBES, 3))
    base = centers + lift[:, None] * normals
    for k in range(3):
        dk = np.multiply.outer(t[:, k], cs[:, 0]) + np.multiply.outer(b[:, k], cs[:, 1])
        dirs[:, :, k] = dk
        orig[:, :, k] = base[:, k, None] - back[:, None] * dk
    s, prim = _probe(intersect, orig, dirs, back, r)
    # Only the discs something blocks go on (most, away from walls, have nothing to cut).
    rows = np.nonzero(((s < r[:, None, None] * (1 - 1e-9)) & (prim >= 0)).any(axis=(1, 2)))[0]
    through = np.zeros((M, 3))
    tw = np.full(M, 0.5)
    if len(rows) == 0:
        return clip, r, np.pi * r * r, through, tw
    r_out = r.copy()
    sub = _cut(centers[rows], normals[rows], r[rows], lift[rows], t[rows], b[rows], dirs[rows], s[rows],
               prim[rows], intersect, face_normals, None if inward is None else inward[rows],
               None if offsets is None else offsets[rows])
    clip[rows], r_out[rows], through[rows], tw[rows] = sub
    area = np.pi * r_out * r_out
    area[rows] = region_moments(r_out[rows], clip[rows], normals[rows])[0]
    return clip, r_out, area, through, tw


def _cut(centers, normals, r, lift, t, b, dirs, s, prim, intersect, face_normals, inward, offsets=None):
    """(clip, radii) of discs whose probes (s, prim) met something; see clip_discs."""
    M = len(r)
    K = MAX_CHORDS
    clip = np.zeros((M, K, 4))
    clip[..., 3] = NO_CLIP
    side = own_side(inward, r)
    # Layers no probe reached (no wall through any of these vertices) add nothing.
    used = (prim >= 0).any(axis=(0, 1))
    used[0] = True
    s, prim = s[:, :, used], prim[:, :, used]
    cand = _candidates(s, prim, dirs, r[:, None], r, normals, face_normals, side, offsets=offsets)
    through, tw = cand["through"], cand["through_w"]
    nused = np.zeros(M, dtype=np.int64)
    left = _choose(clip, nused, cand, r)
    # Check the corners of what is left: a probe towards each (just inside it) that stops short has met a
    # wall the fan of probes passed between (one whose part facing the centre is narrower than their
    # spacing, such as a wall meeting another at a small angle); its chord is added.
    # The probes start from a point inside the region (half way to its centroid), so that none runs along
    # a wall through the vertex, and each crosses a missed wall well away from the chords already kept.
    area0, mom0 = region_moments(r, clip, normals)
    q0 = 0.5 * mom0 / np.maximum(area0, 1e-300)[:, None]
    vert = _region_vertices(clip, r, t, b, q0) - q0[:, None, :]  # (M, V, 3) from q0, nan where none
    ok = np.isfinite(vert[..., 0])
    length = np.linalg.norm(np.where(ok[..., None], vert, 0.0), axis=2)
    ok &= length > 2 * NEAR * r[:, None]
    if ok.any():
        rows = np.nonzero(ok.any(axis=1))[0]
        # Each disc's corners first, in as many columns as the most any disc has.
        order = np.argsort(~ok[rows], axis=1, kind="stable")[:, :int(ok.sum(axis=1).max())]
        ok_r = np.take_along_axis(ok[rows], order, axis=1)
        length_r = np.take_along_axis(length[rows], order, axis=1)
        vert_r = np.take_along_axis(vert[rows], order[..., None], axis=1)
        vdir = np.where(ok_r[..., None], vert_r, t[rows, None, :]) / np.where(ok_r, length_r, 1.0)[..., None]
        o_v = centers[rows] + lift[rows, None] * normals[rows] + q0[rows]
        vs, vprim = _probe(intersect, np.broadcast_to(o_v[:, None, :], vdir.shape).copy(), vdir,
                           np.zeros(len(rows)), r[rows], 4.0 * r[rows])
        reach_v = np.where(ok_r, length_r * (1 - 1e-3), 0.0)  # 0: no corner in that slot
        reach_v = np.repeat(reach_v[:, :, None], LAYERS, axis=2).reshape(len(rows), -1)
        vc = _candidates(vs, vprim, vdir, reach_v, r[rows], normals[rows], face_normals,
                         None if side is None else side[rows], q0[rows],
                         offsets=None if offsets is None else offsets[rows])
        sub_clip, sub_used = clip[rows], nused[rows]
        left_v = _choose(sub_clip, sub_used, vc, r[rows])
        clip[rows], nused[rows] = sub_clip, sub_used
        left[rows] = np.minimum(left[rows], left_v)
    # Blocked probes no chord explains (more walls than chords, a curved occluder): shrink the radius to them.
    r = np.where(np.isfinite(left), np.minimum(r, np.maximum(left, 1e-3 * r)), r)
    return clip, r, through, tw


def _candidates(s, prim, dirs, reach, r, normals, face_normals, side, start=None, offsets=None):
    """Each probe hit's chord proposal: dict of (M, C) arrays (C = probes x LAYERS) ``blocked`` (a hit
    closer than ``reach``), ``s``, ``u``, ``D``, ``hit`` (the point, from the centre), ``near``,
    ``score`` (the order to take them in). ``start`` (M, 3): where the probes started, from the centre
    (default the centre)."""
    M = len(r)
    L = s.shape[2]
    dirs = np.repeat(dirs[:, :, None, :], L, axis=2).reshape(M, -1, 3)
    s, prim = s.reshape(M, -1), prim.reshape(M, -1)
    rr = r[:, None]
    reach = np.broadcast_to(reach, s.shape)
    blocked = (s < reach * (1 - 1e-9)) & (prim >= 0)
    # Only the blocked ones matter: each disc's first, in as many columns as the most any disc has.
    keep = max(int(blocked.sum(axis=1).max(initial=0)), 1)
    order = np.argsort(~blocked, axis=1, kind="stable")[:, :keep]
    s, prim, reach = (np.take_along_axis(a, order, axis=1) for a in (s, prim, reach))
    dirs = np.take_along_axis(dirs, order[..., None], axis=1)
    blocked = np.take_along_axis(blocked, order, axis=1)
    # The hit face's normal in the disc's plane, towards the occluder along the probe.
    nw = np.asarray(face_normals, dtype=np.float64)[np.maximum(prim, 0)]
    nw = nw - np.einsum("mpj,mj->mp", nw, normals)[..., None] * normals[:, None, :]
    ln = np.linalg.norm(nw, axis=2)
    u = np.where((ln > 1e-6)[..., None], nw / np.maximum(ln, 1e-300)[..., None], dirs)
    u = np.where((np.einsum("mpj,mpj->mp", u, dirs) < 0)[..., None], -u, u)
    hit = np.where(blocked, s, 0.0)[..., None] * dirs
    if start is not None:
        hit = hit + start[:, None, :]
    D = np.einsum("mpj,mpj->mp", hit, u)
    # A wall at the vertex: one whose plane passes within NEAR r of the centre, however far along the probe it
    # was met (an oblique probe meets a wall 0.015 r off the vertex well beyond NEAR r).
    near = blocked & (np.abs(D) < NEAR * rr)
    through = np.zeros((M, 3))
    through_w = np.full(M, 0.5)
    if side is not None:
        # A surface through a point whose faces lie on both of its sides (a floor running on under a wall, a
        # wall's vertex at a floor or a roof it passes through: ``side`` 0) does not cut its disc: the point
        # is on both sides, and its value is both sides' mean, as Cycles' vertex bake averages the corners
        # around it. The wall's in-plane normal is kept (``through``) for the shadow rays of both sides.
        both = ~(np.abs(side) > 0).any(axis=1)
        drop = near & both[:, None]
        npos = None
        if offsets is not None:
            # Cycles shades each corner of the vertex a hair inside its face (``hair_offsets``: the corners'
            # shading points, ``offsets`` (M, K, 3) from the vertex, 0 for none) and averages the corners with
            # equal weights. The vertex is on both sides of the surface when those points are: each side
            # weighs by its corners (``through_w``, the + u side's). Where the surface passes the vertex
            # farther than the hair, its corners are all on the vertex's side (however its faces straddle
            # the surface, ``side`` then leaning to the larger ones), and the chord cuts the disc there.
            valid = (offsets * offsets).sum(axis=2) > 0  # (M, K)
            proj = np.einsum("mkj,mpj->mpk", offsets, u) - D[..., None]
            tol = 1e-6 * rr[..., None]
            pos = (proj > tol) & valid[:, None, :]
            neg = (proj < -tol) & valid[:, None, :]
            npos, nneg = pos.sum(axis=2), neg.sum(axis=2)
            corners = valid.any(axis=1)[:, None]
            drop = np.where(corners, near & (npos > 0) & (nneg > 0), drop)
            hair_side = np.where(corners & (nneg == 0) & (npos > 0), 1,
                                 np.where(corners & (npos == 0) & (nneg > 0), -1, 0))
        blocked = blocked & ~drop
        near = near & ~drop
        first = np.argmax(drop, axis=1)
        has = drop.any(axis=1)
        hr = np.nonzero(has)[0]
        through[has] = u[hr, first[has]]
        if npos is not None:
            p_, n_ = npos[hr, first[has]], nneg[hr, first[has]]
            through_w[has] = np.where(p_ + n_ > 0, p_ / np.maximum(p_ + n_, 1), 0.5)
    if side is not None:
        # Such a wall is met from either side (also by probes that start behind the centre, in the wall or past
        # it): whichever side a probe saw, keep the one the disc's own faces are on, with the chord on the
        # wall's plane (u -> -u, D -> -D: the same line).
        flip = near & (np.einsum("mpj,mj->mp", u, side) > 0)
        if offsets is not None:  # the corners' side, where they all lie on one (beyond the chord: flipped)
            flip = np.where(hair_side != 0, near & (hair_side > 0), flip)
        u = np.where(flip[..., None], -u, u)
        D = np.where(flip, -D, D)
        towards_own = np.einsum("mpj,mj->mp", dirs, side) > 0
    else:
        towards_own = np.zeros_like(near)
    # Nearest first; a near hit seen from behind (a probe pointing into the disc's own faces) after the
    # others, so the wall's chord comes from a probe that met it from the disc's side.
    score = np.where(blocked, s + np.where(near & towards_own, 10.0 * rr, 0.0), np.inf)
    return {"blocked": blocked, "s": s, "u": u, "D": D, "hit": hit, "near": near, "score": score,
            "through": through, "through_w": through_w}


def _explains(c, uj, Dj, r):
    """(M, C): the candidates chord (uj, Dj) explains: those that stopped beyond its line, and those that
    hit its wall (the same line, the same normal up to sign)."""
    rr = r[:, None]
    proj = np.einsum("mpj,mj->mp", c["hit"], uj) - Dj[:, None]
    same = np.abs(np.einsum("mpj,mj->mp", c["u"], uj)) > SAME_COS
    on_line = (np.abs(proj) <= SAME_TOL * rr) | (c["near"] & (Dj < NEAR * r)[:, None])
    return (proj > SAME_TOL * rr) | (same & on_line)


def _choose(clip, nused, c, r):
    """Add chords from the candidates ``c`` to ``clip`` (in place; ``nused`` chords per disc are taken),
    nearest unexplained first, while slots are free; return the distance from the centre of the nearest
    candidate left unexplained per disc (inf: none)."""
    M, K = clip.shape[:2]
    rows = np.arange(M)
    explained = ~c["blocked"]
    for j in range(K):
        have = nused > j
        if have.any():
            explained |= have[:, None] & _explains(c, clip[:, j, :3], clip[:, j, 3], r)
    while True:
        sc = np.where(explained, np.inf, c["score"])
        k = np.argmin(sc, axis=1)
        has = np.isfinite(sc[rows, k]) & (nused < K)
        if not has.any():
            break
        uj, Dj = c["u"][rows, k], c["D"][rows, k]
        slot = np.minimum(nused, K - 1)
        clip[rows[has], slot[has], :3] = uj[has]
        clip[rows[has], slot[has], 3] = Dj[has]
        nused += has
        explained |= has[:, None] & _explains(c, uj, Dj, r)
    return np.where(~explained, np.linalg.norm(c["hit"], axis=2), np.inf).min(axis=1)


def _region_vertices(clip, r, t, b, q0):
    """(M, V, 3): the corners of each clipped disc (chord meets circle, chord meets chord), from the centre,
    moved a thousandth of the way towards the inner point q0 (M, 3); nan where a slot has none."""
    M, K = clip.shape[:2]
    ux = np.einsum("mkj,mj->mk", clip[..., :3], t)
    uy = np.einsum("mkj,mj->mk", clip[..., :3], b)
    D = clip[..., 3]
    act = D < r[:, None]
    pts = []
    half = np.sqrt(np.maximum(r[:, None] ** 2 - np.where(act, D, 0.0) ** 2, 0.0))
    for sgn in (1.0, -1.0):
        x = D * ux - sgn * half * uy
        y = D * uy + sgn * half * ux
        pts.append(np.where(act[..., None], np.stack([x, y], axis=-1), np.nan))
    for i in range(K):
        for j in range(i + 1, K):
            det = ux[:, i] * uy[:, j] - uy[:, i] * ux[:, j]
            good = act[:, i] & act[:, j] & (np.abs(det) > 1e-9)
            sd = np.where(good, det, 1.0)
            x = (D[:, i] * uy[:, j] - uy[:, i] * D[:, j]) / sd
            y = (ux[:, i] * D[:, j] - D[:, i] * ux[:, j]) / sd
            pts.append(np.where(good[:, None], np.stack([x, y], axis=-1), np.nan)[:, None, :])
    P2 = np.concatenate(pts, axis=1)  # (M, V, 2)
    with np.errstate(invalid="ignore"):
        inside = np.all(P2[:, :, None, 0] * ux[:, None, :] + P2[:, :, None, 1] * uy[:, None, :]
                        <= np.where(act, D, np.inf)[:, None, :] + 1e-9 * r[:, None, None], axis=2)
        inside &= (P2 ** 2).sum(axis=2) <= (r[:, None] * (1 + 1e-9)) ** 2
    P2 = np.where(inside[..., None], P2, np.nan)
    q2 = np.stack([np.einsum("mj,mj->m", q0, t), np.einsum("mj,mj->m", q0, b)], axis=1)
    P2 = P2 + 1e-3 * (q2[:, None, :] - P2)
    return P2[..., :1] * t[:, None, :] + P2[..., 1:] * b[:, None, :]


LAYERS = 3  # hits per probe: up to two walls through the vertex, then what lies beyond them


def _probe(intersect, orig, dirs, back, r, cap=None):
    """(s, prim), each (M, P, LAYERS): each probe's hits, as distances from the disc's centre (clipped to
    [0, cap], default r; inf, -1 for none). A hit within NEAR r of the centre (a wall through the vertex, met from
    either side: the probe starts behind the centre) does not end the probe: it goes on from just past it,
    so a probe that starts behind a wall through the vertex still sees what stands in the room beyond."""
    M, P = dirs.shape[:2]
    cap = r if cap is None else cap
    s = np.empty((M * P, LAYERS))
    s[:, 1:] = np.inf
    prim = np.empty((M * P, LAYERS), dtype=np.int64)
    prim[:, 1:] = -1
    o_all, d_all = orig.reshape(-1, 3), dirs.reshape(-1, 3)
    # The first layer: every probe, from its origin, as (M, P) arrays (no index, no repeated per-disc data).
    t_abs, prim[:, 0] = intersect(o_all, d_all)
    # Signed: a hit behind the centre (at most ``back``, a wall just behind the vertex) stays negative, so
    # its chord is placed at the wall's plane, not through the centre.
    sb = t_abs.reshape(M, P) - back[:, None]
    s[:, 0] = np.minimum(sb, cap[:, None]).ravel()
    idx = np.flatnonzero((prim[:, 0] >= 0) & (sb < NEAR * r[:, None]).ravel())
    start = np.zeros(M * P)
    start[idx] = t_abs[idx] + 1e-3 * r[idx // P]
    for layer in range(1, LAYERS):
        if not len(idx):
            break
        m = idx // P
        th, pr = intersect(o_all[idx] + start[idx, None] * d_all[idx], d_all[idx])
        t_abs = start[idx] + th
        s[idx, layer] = np.minimum(t_abs - back[m], cap[m])
        prim[idx, layer] = pr
        again = (pr >= 0) & (t_abs - back[m] < NEAR * r[m])
        idx = idx[again]
        start[idx] = t_abs[again] + 1e-3 * r[idx // P]
    return s.reshape(M, P, LAYERS), prim.reshape(M, P, LAYERS)


def region_moments(radii, clip, normals):
    """(area (M,), first moment (M, 3) about the centre) of each clipped disc {|p| <= r, p.u_k <= D_k}.

    Exact, in polar form about the centre: the boundary's distance rho(theta) is the least of r and
    D_k / cos(theta - theta_k) over the chords facing theta, and between its break points (where a chord
    meets the circle or another chord, or turns away at +-90 degrees) one piece is the least, whose area
    (1/2 integral rho^2) and moment (1/3 integral rho^3 (cos, sin)) have closed forms. With several chords
    D is taken >= 0 (the centre in the region: it is star-shaped about it); one chord behind the centre
    (D < 0, a wall at the vertex just off it) uses the closed forms, which hold for D < 0.
    """
    r = np.asarray(radii, dtype=np.float64)
    M = len(r)
    area = np.pi * r * r
    moment = np.zeros((M, 3))
    if clip is None or M == 0:
        return area, moment
    ch = as_chords(clip)
    active = (ch[..., 3] < r[:, None]) & (r[:, None] > 0)
    nact = active.sum(axis=1)
    one = np.nonzero(nact == 1)[0]
    if len(one):  # one chord: the closed forms (a segment's area, its first moment -(2/3) (r^2 - D^2)^(3/2) u)
        k = np.argmax(active[one], axis=1)
        D1 = np.maximum(ch[one, k, 3], -r[one])  # the closed forms hold for a chord behind the centre too
        u1 = ch[one, k, :3] - np.einsum("ij,ij->i", ch[one, k, :3], normals[one])[:, None] * normals[one]
        u1 /= np.maximum(np.linalg.norm(u1, axis=1), 1e-300)[:, None]
        area[one] = clipped_area(r[one], D1)
        moment[one] = -(2.0 / 3.0) * np.clip(r[one] ** 2 - D1 ** 2, 0.0, None)[:, None] ** 1.5 * u1
    cut = nact > 1
    if not cut.any():
        return area, moment
    # The active chords first, as many columns as the most any disc has.
    order = np.argsort(~active[cut], axis=1, kind="stable")[:, :int(nact.max())]
    ch = np.take_along_axis(ch[cut], order[..., None], axis=1)
    rc, nc = r[cut], normals[cut]
    t1, t2 = orthonormal_basis(nc)
    ux = np.einsum("mkj,mj->mk", ch[..., :3], t1)
    uy = np.einsum("mkj,mj->mk", ch[..., :3], t2)
    lu = np.maximum(np.hypot(ux, uy), 1e-300)
    ux, uy = ux / lu, uy / lu
    Dk = np.maximum(ch[..., 3], 0.0)
    act = Dk < rc[:, None]
    Dk = np.where(act, Dk, rc[:, None])  # inactive chords: outside the circle, never the least
    thk = np.arctan2(uy, ux)
    half = np.arccos(np.clip(Dk / rc[:, None], -1.0, 1.0))
    bps = [thk - half, thk + half, thk - np.pi / 2, thk + np.pi / 2]
    Kc = ch.shape[1]
    for i in range(Kc):
        for j in range(i + 1, Kc):
            det = ux[:, i] * uy[:, j] - uy[:, i] * ux[:, j]
            ok = np.abs(det) > 1e-12
            sd = np.where(ok, det, 1.0)
            px = (Dk[:, i] * uy[:, j] - uy[:, i] * Dk[:, j]) / sd
            py = (ux[:, i] * Dk[:, j] - Dk[:, i] * ux[:, j]) / sd
            bps.append(np.where(ok, np.arctan2(py, px), thk[:, i])[:, None])
    bp = np.mod(np.concatenate(bps, axis=1), 2 * np.pi)
    bp = np.sort(np.concatenate([bp, np.zeros((len(bp), 1))], axis=1), axis=1)
    bp = np.concatenate([bp, np.full((len(bp), 1), 2 * np.pi)], axis=1)
    lo, hi = bp[:, :-1], bp[:, 1:]
    mid = 0.5 * (lo + hi)
    cm = np.cos(mid[:, :, None] - thk[:, None, :])
    rho = np.where(act[:, None, :] & (cm > 1e-12), Dk[:, None, :] / np.maximum(cm, 1e-300), np.inf)
    kk = np.argmin(rho, axis=2)
    circle = rc[:, None] <= np.take_along_axis(rho, kk[..., None], axis=2)[..., 0]
    R = rc[:, None]
    a_c = 0.5 * R * R * (hi - lo)
    mx_c = R ** 3 / 3.0 * (np.sin(hi) - np.sin(lo))
    my_c = R ** 3 / 3.0 * (np.cos(lo) - np.cos(hi))
    th = np.take_along_axis(thk, kk, axis=1)
    Dm = np.take_along_axis(Dk, kk, axis=1)
    fa, fb = lo - th, hi - th
    with np.errstate(over="ignore", invalid="ignore"):
        dtan = np.tan(fb) - np.tan(fa)
        dsec = 0.5 / np.cos(fb) ** 2 - 0.5 / np.cos(fa) ** 2
        a_k = np.where(Dm > 0, 0.5 * Dm * Dm * dtan, 0.0)
        mx_k = np.where(Dm > 0, Dm ** 3 / 3.0 * (np.cos(th) * dtan - np.sin(th) * dsec), 0.0)
        my_k = np.where(Dm > 0, Dm ** 3 / 3.0 * (np.sin(th) * dtan + np.cos(th) * dsec), 0.0)
    ar = np.where(circle, a_c, a_k).sum(axis=1)
    mx = np.where(circle, mx_c, mx_k).sum(axis=1)
    my = np.where(circle, my_c, my_k).sum(axis=1)
    area[cut] = ar
    moment[cut] = mx[:, None] * t1 + my[:, None] * t2
    return area, moment


def centroid_offsets(clip, radii, normals):
    """(M, 3): from each disc's centre to the centroid of what clipping left of it (0 for uncut discs).

    ``clip`` is (M, 4) (one chord) or (M, K, 4); see ``region_moments``.
    """
    M = len(radii)
    off = np.zeros((M, 3))
    if clip is None or M == 0:
        return off
    area, moment = region_moments(radii, clip, normals)
    ok = area > 0
    off[ok] = moment[ok] / area[ok, None]
    return off


EDGE_LOG = True  # recentre: the concave-edge term s ln(s / r) for discs cut by one chord (two at a corner)
EDGE_POOL = 4  # ... its normal equations pooled with the edge discs this many edges away along the edge
EDGE_RINGS = 4  # ... fitted to neighbours up to this many edges away (the term's fit is noisier than a gradient)
# ... and used only where those neighbours reach this many of the disc's radii (EDGE_RINGS times its mean distance
# to its mesh neighbours). The Cornell box at 64 bounces, denoised, against Cycles-4096 (seeds 0 and 1), without the
# terms -> with them: 20 k photons (radius 2.5x the spacing: a reach of 1.6 radii) 5.54% -> 5.77%, 80 k (2.0x)
# 3.72% -> 3.82%, 250 k (1.79x) 3.06% -> 3.13%, 500 k (1.50x, 2.66 radii) 2.37% -> 2.34%, 1 M (1.265x, 3.16)
# 2.02% -> 1.93%; between 250 k and 500 k.
EDGE_MIN_REACH = 2.45
EDGE_MAX_CHANGE = 0.7  # the edge and corner fits' cap on the move (x the value); recentre's max_change elsewhere
ACROSS_TOL = NEAR  # (x r) a neighbour this far past a chord's line is beyond it


def beyond_chords(clip, radii, centers, i, j, tol=ACROSS_TOL):
    """(n,) bool: c_j lies beyond one of disc i's chords (u.(c_j - c_i) > D + tol r_i): a wall stands between
    the two centres."""
    out = np.zeros(len(i), bool)
    if clip is None or len(i) == 0:
        return out
    ch = as_chords(clip)
    some = (ch[i, :, 3] < NO_CLIP / 2).any(axis=1)  # only the cut discs' pairs need the chords
    ii, jj = i[some], j[some]
    c = ch[ii]
    proj = np.einsum("nkc,nc->nk", c[..., :3], centers[jj] - centers[ii])
    out[some] = ((c[..., 3] < NO_CLIP / 2) & (proj > c[..., 3] + tol * radii[ii][:, None])).any(axis=1)
    return out


def recentre(E, centers, normals, offsets, pairs, min_det=1e-3, max_offset=None, max_change=0.3, rings=2,
             clip=None, radii=None, both=None, edge_log=EDGE_LOG, edge_rings=EDGE_RINGS,
             edge_pool=EDGE_POOL, edge_max_change=None):
    """E at the disc centres from E averaged over cut discs (their centroid is off the vertex).

    A cut disc's value is E near its centroid c + o; with the in-plane gradient g fitted by least squares
    to its neighbours' values (each at its own centroid), E(c) = E - g.o. The fitted gradient is noisy, so
    the move adds some noise (Cornell box, 300k photons: 3.2% -> 3.6%) while it removes the centroid's bias
    (3.9% -> 3.4%). Discs with no offset, with one over ``max_offset`` (per disc), or whose neighbours do
    not span the plane (det of the normal equations under ``min_det`` of its scale), are unchanged; the
    move is at most ``max_change`` of the value, and values stay >= 0.

    With ``clip`` (the chords) and ``radii``, a disc's gradient is fitted only to neighbours on its side of
    its chords (``beyond_chords``): where a surface runs on under a wall (a floor under its walls, a wall
    through a roof) the mesh's edges cross the wall, and the other side's light (a sunlit floor outside)
    fitted as a gradient moved the row next to the wall by up to ``max_change`` (+10% on the floor's row
    0.1 m from a wall of bench/user_scenes.py's ``through`` room; docs/user_scenes.md). ``both`` (M,) bool:
    discs that read both sides' mean (a surface through them, their faces on both sides: stage_clip), which
    are no one side's neighbour either.

    ``edge_log`` (with ``clip`` and ``radii``): a disc cut by exactly one chord (a wall at or near it, a
    concave edge) is fitted with one more term, beta s ln(s / r), s the distance from the wall's line
    (``edge_term``), to its neighbours up to ``edge_rings`` edges away, each observation the term's mean over
    the neighbour's disc as cut by that line (``edge_psi_mean``). Next to a concave edge the light on one
    surface has that term whenever the other surface's radiance changes with the distance from the edge:
    from a radiance L0 + a z on the other surface, E / pi = L0 / 2 + (a / 2) (s ln(2 H / s) - s) (H its
    extent), a slope that is log-infinite at the edge, so a gradient fitted 1-2 rows in under-corrects a
    cut disc whose centroid lies 0.42 r in (the Cornell box's ceiling edge read 1.12-1.14x Cycles;
    docs/method.md). Its scale is absorbed by the linear term, so the fit has no free scale. A disc cut by two
    chords (a corner: a floor's vertex where two walls meet, a quarter disc when both pass through the vertex,
    moved however far its centroid, 0.6 r, lies) takes both walls' terms (``_edge_fit``). Their move is capped
    at ``edge_max_change`` (default EDGE_MAX_CHANGE, 0.7: by a concave edge the light can rise fast off a dim
    line, docs/user_scenes.md), the linear fit's at ``max_change``.
    """
    E = np.asarray(E, dtype=np.float64)
    out = E.copy()
    if pairs is None or len(pairs) == 0:
        return out
    olen = np.linalg.norm(offsets, axis=1)
    need = olen > 0
    corner = at_vertex = reach = np.zeros(len(E), bool)
    if edge_log and clip is not None and radii is not None:
        # The edge terms only where their fit's neighbours reach EDGE_MIN_REACH radii (edge_rings times the
        # disc's mean distance to its mesh neighbours): the terms' fit has too little leverage on wider discs.
        ea, eb = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
        n_nb = np.bincount(ea, minlength=len(E))
        spacing = np.bincount(ea, np.linalg.norm(centers[eb] - centers[ea], axis=1), len(E)) / np.maximum(n_nb, 1)
        reach = (n_nb > 0) & (edge_rings * spacing >= EDGE_MIN_REACH * np.asarray(radii, dtype=np.float64))
        # A disc cut by two chords (a corner) is fitted with both walls' edge terms; one with both walls through
        # the vertex (a quarter disc, its centroid 0.6 r off) is moved however far its centroid lies.
        ch0 = as_chords(clip)
        rr = np.asarray(radii, dtype=np.float64)[:, None]
        act0 = ch0[..., 3] < rr
        corner = need & reach & (act0.sum(axis=1) == 2)
        at_vertex = corner & (np.where(act0, np.abs(ch0[..., 3]), 0.0) <= NEAR * rr).all(axis=1)
    if max_offset is not None:
        need &= (olen <= max_offset) | at_vertex
    if not need.any():
        return out
    t1, t2 = orthonormal_basis(normals)
    x = centers + offsets
    M = len(E)
    # Neighbours up to `rings` edges away (the 2-ring's longer baselines make the fit several times less
    # noisy than the 1-ring's), for the discs that need it.
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    start = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=M))])
    if clip is not None:  # the edges that cross a wall carry no neighbour, nor those to a both-sides disc
        walled = beyond_chords(clip, radii, centers, a, b)
        if both is not None:
            walled |= both[b]
        a, b = a[~walled], b[~walled]
        start = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=M))])
    sel = need[a]
    i, j = a[sel], b[sel]
    edge = np.zeros(M, bool)
    if edge_log and clip is not None and radii is not None:
        ch = as_chords(clip)
        act = ch[..., 3] < np.asarray(radii, dtype=np.float64)[:, None]
        edge = need & reach & ((act.sum(axis=1) == 1) | corner)
        if both is not None:
            edge &= ~both
    # Each pair's ring (the first that reaches it): the edge discs' fit goes on to edge_rings.
    ring = np.ones(len(i), np.int64)
    for step in range(max(rings, edge_rings if edge.any() else 0) - 1):
        far = step + 1 >= rings  # past the linear fit's rings: for the edge discs only
        src = edge[i] if far else np.ones(len(i), bool)
        i0, j0 = i[src], j[src]
        deg = start[j0 + 1] - start[j0]
        ii = np.repeat(i0, deg)
        kk = b[np.repeat(start[j0], deg) + (np.arange(int(deg.sum())) - np.repeat(np.cumsum(deg) - deg, deg))]
        i = np.concatenate([i, ii])
        j = np.concatenate([j, kk])
        ring = np.concatenate([ring, np.full(len(ii), step + 2)])
        key = i * M + j
        order2 = np.lexsort((ring, key))
        uk, idx = np.unique(key[order2], return_index=True)
        sel2 = order2[idx]
        i, j, ring = i[sel2], j[sel2], ring[sel2]
        keep = i != j
        if clip is not None:  # a 2-ring neighbour reached round a wall's end
            keep &= ~beyond_chords(clip, radii, centers, i, j)
        i, j, ring = i[keep], j[keep], ring[keep]
    lin = ring <= rings
    if edge.any():
        E = np.asarray(E, dtype=np.float64)
        near = ring <= edge_pool
        _edge_fit(out, E, centers, normals, offsets, clip, radii, i, j, ring <= max(rings, edge_rings), edge,
                  min_det, EDGE_MAX_CHANGE if edge_max_change is None else edge_max_change,
                  (i[near], j[near]) if edge_pool > 0 else None)
        lin &= ~edge[i]
    i, j = i[lin], j[lin]
    dx = x[j] - x[i]
    a1 = np.einsum("ij,ij->i", dx, t1[i])
    a2 = np.einsum("ij,ij->i", dx, t2[i])
    dE = E[j] - E[i]
    s11 = np.bincount(i, a1 * a1, M)
    s12 = np.bincount(i, a1 * a2, M)
    s22 = np.bincount(i, a2 * a2, M)
    det = s11 * s22 - s12 * s12
    scale = (s11 + s22) ** 2
    ok = need & ~edge & (det > min_det * np.maximum(scale, 1e-300)) & (scale > 0)
    o1 = np.einsum("ij,ij->i", offsets, t1)
    o2 = np.einsum("ij,ij->i", offsets, t2)
    for ch in range(E.shape[1]):
        b1 = np.bincount(i, a1 * dE[:, ch], M)
        b2 = np.bincount(i, a2 * dE[:, ch], M)
        with np.errstate(invalid="ignore", divide="ignore"):
            g1 = (s22 * b1 - s12 * b2) / det
            g2 = (s11 * b2 - s12 * b1) / det
        corr = np.clip(g1[ok] * o1[ok] + g2[ok] * o2[ok], -max_change * E[ok, ch], max_change * E[ok, ch])
        out[ok, ch] = np.maximum(E[ok, ch] - corr, 0.0)
    return out


_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)


def edge_term(s, scale):
    """psi(s) = s ln(s / scale) for s > 0, 0 for s <= 0 (its limit at the edge)."""
    s = np.asarray(s, dtype=np.float64)
    pos = s > 0
    return np.where(pos, s * np.log(np.where(pos, s, 1.0) / np.maximum(scale, 1e-300)), 0.0)


def edge_psi_mean(sc, R, scale):
    """(mean of s, mean of psi(s)) over a disc of radius R whose centre lies sc from a line, the part past the
    line (s < 0) cut off: s = sc + R sin(theta), weight 2 R^2 cos^2(theta), Gauss-Legendre in theta."""
    sc = np.asarray(sc, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    th0 = np.arcsin(np.clip(-sc / np.maximum(R, 1e-300), -1.0, 1.0))
    half = 0.5 * (np.pi / 2 - th0)
    th = th0[..., None] + half[..., None] * (_GL_X + 1.0)
    w = half[..., None] * _GL_W * np.cos(th) ** 2
    s = sc[..., None] + R[..., None] * np.sin(th)
    W = np.maximum(w.sum(axis=-1), 1e-300)
    return (w * s).sum(axis=-1) / W, (w * edge_term(s, np.asarray(scale)[..., None])).sum(axis=-1) / W


def solve_stack(S, b):
    """(m, n): S[k] x[k] = b[k] for a stack of small systems S (m, n, n), b (m, n), one right-hand side each.
    (np.linalg.inv of the stack, or solve with several right-hand sides, goes through OpenBLAS' threaded
    paths: 1,500 3x3 systems took 18-40 ms to invert, 25-250 ms with 3-6 right-hand sides, against 1 ms for
    one, on this 2-core machine while other work ran.)"""
    return np.linalg.solve(S, b[..., None])[..., 0]


def _sum_rows(x, idx, M):
    """(M, ...): the rows of x summed into rows idx (np.add.at's sums in the same order, by a bincount per
    column: add.at is several times slower)."""
    x = np.asarray(x, dtype=np.float64)
    flat = x.reshape(len(x), int(np.prod(x.shape[1:], dtype=np.int64)))  # (no -1: x may have no rows)
    out = np.zeros((M, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(idx, flat[:, c], M)
    return out.reshape((M,) + x.shape[1:])


_GL16_X, _GL16_W = np.polynomial.legendre.leggauss(16)


def _corner_psi_means(i, j, centers, t1, t2, u, Dk, r, chunk=8192):
    """(n, 2): the mean of edge_term(s_k) for disc i's two lines k (in-plane normals u_k, D_k from c_i) over
    neighbour j's disc as both lines cut it (s_k = D_k - u_k.(p - c_i) >= 0), each k by a 1D quadrature
    across line k as ``edge_psi_mean``'s (s_k = s_c + R sin(theta)), each chord parallel to line k trimmed
    by the other line, Gauss-Legendre on the pieces of theta between the trim's kinks (``chunk`` pairs at a
    time). Against a 48 x 8192-point polar quadrature on 400 random pairs (lines 30-150 degrees apart): 1.8e-4
    at most, where psi reaches 0.6."""
    if len(i) > chunk:
        return np.concatenate([_corner_psi_means(i[k:k + chunk], j[k:k + chunk], centers, t1, t2, u, Dk, r, chunk)
                               for k in range(0, len(i), chunk)])
    n = len(i)
    out = np.zeros((n, 2))
    if n == 0:
        return out
    d = centers[j] - centers[i]
    X = np.einsum("ij,ij->i", d, t1[i])
    Y = np.einsum("ij,ij->i", d, t2[i])
    R = r[j]
    ab = np.stack([np.einsum("ikj,ij->ik", u[i], t1[i]), np.einsum("ikj,ij->ik", u[i], t2[i])], axis=2)  # (n,2,2)
    ab /= np.maximum(np.linalg.norm(ab, axis=2), 1e-300)[..., None]
    sc_all = Dk[i] - (ab[..., 0] * X[:, None] + ab[..., 1] * Y[:, None])  # (n, 2): each line's s at c_j
    for k in range(2):
        o = 1 - k
        a, b = ab[:, k, 0], ab[:, k, 1]
        ao, bo = ab[:, o, 0], ab[:, o, 1]
        cuv = ao * a + bo * b  # u_o.u_k
        cvv = ao * -b + bo * a  # u_o.v, v = (-b, a) along line k
        sc, so = sc_all[:, k], sc_all[:, o]
        th0 = np.arcsin(np.clip(-sc / np.maximum(R, 1e-300), -1.0, 1.0))
        # The trim's kinks: the other line through a chord's end, so / R + sin(theta -+ phi) = 0.
        phi = np.arctan2(cvv, cuv)
        q = np.clip(-so / np.maximum(R, 1e-300), -1.0, 1.0)
        base = np.arcsin(q)
        cand = np.stack([phi + base, phi + np.pi - base, -phi + base, -phi + np.pi - base], axis=1)
        cand = np.mod(cand + np.pi, 2 * np.pi) - np.pi  # to [-pi, pi)
        cand = np.where(np.abs(q)[:, None] < 1.0, cand, np.nan)
        lo, hi = th0[:, None], np.full((n, 1), np.pi / 2)
        cand = np.where((cand > lo) & (cand < hi), cand, np.nan)
        brk = np.sort(np.concatenate([lo, cand, hi], axis=1), axis=1)  # (n, 6), NaNs last
        brk = np.where(np.isnan(brk), np.pi / 2, brk)
        a0, a1 = brk[:, :-1], brk[:, 1:]  # (n, 5) pieces
        half = 0.5 * (a1 - a0)
        th = (a0 + half)[..., None] + half[..., None] * _GL16_X  # (n, 5, 16)
        w = half[..., None] * _GL16_W
        st, ct = np.sin(th), np.cos(th)
        Rr = R[:, None, None]
        s = sc[:, None, None] + Rr * st
        # The chord t in [-R cos, R cos] (from c_j's foot, along v) where so + R sin cuv - t cvv >= 0.
        lim = so[:, None, None] + Rr * st * cuv[:, None, None]
        cv = cvv[:, None, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            tb = lim / cv
        half_c = Rr * ct
        par = np.abs(cv) < 1e-12
        t_hi = np.where(par | (cv < 0), half_c, np.minimum(half_c, tb))
        t_lo = np.where(par | (cv > 0), -half_c, np.maximum(-half_c, tb))
        length = np.maximum(t_hi - t_lo, 0.0) * np.where(par & (lim < 0), 0.0, 1.0)
        wt = w * length * Rr * ct
        W = wt.sum(axis=(1, 2))
        val = (wt * edge_term(s, r[i][:, None, None])).sum(axis=(1, 2))
        out[:, k] = val / np.maximum(W, 1e-300)
    return out


def _edge_fit(out, E, centers, normals, offsets, clip, radii, i, j, use, edge, min_det, max_change, pool=None):
    """recentre's fit for the discs ``edge`` cut by one chord (along an edge) or by two (at a corner).

    An edge disc: E_j - E_i = g.(x_j - x_i) + beta (psi_j - psi_i), psi the mean of edge_term over each disc of
    the distance from the chord's line (the disc cut by that line), and E(c_i) = E_i - g.o_i - beta (psi_i -
    psi(D_i)), its normal equations pooled along the edge (``pool``). A corner (two walls' lines): the same
    with a term for each wall, sum_k beta_k (psi_jk - psi_ik), each mean over the disc cut by both lines
    (``_corner_psi_means``). Its quarter disc's neighbours pin four terms only noisily, so each
    beta_k is the mean of those fitted by the edge discs near it along wall k, and its gradient alone is
    fitted (its normal equations pooled with the corner discs' near it cut by the same two walls). Those edge
    discs' betas are fitted with the corner's other wall's term as well (that wall's line from the nearest
    corner disc): without it, its curvature along the edge (psi'' = 1 / s) biased them (by 10-25% on
    tests/test_clipping.py's corner). Their own values are moved by the one-wall fit (moved by the four-term
    fit, the Cornell box's one-chord vertices read noisier: 3.20/3.47% -> 3.28/3.52% RMS against Cycles-4096,
    1 M photons, seeds 0, 1). Writes ``out``
    in place for the discs it fits (the others are left to the linear fit).
    """
    M = len(E)
    sel = use & edge[i]
    i, j = i[sel], j[sel]
    if len(i) == 0:
        return
    ch = as_chords(clip)
    r = np.asarray(radii, dtype=np.float64)
    act = ch[..., 3] < r[:, None]
    two = act.sum(axis=1) == 2
    order = np.argsort(~act, axis=1, kind="stable")[:, :2]  # each disc's active chords first
    u = np.take_along_axis(ch[..., :3], order[..., None], axis=1)  # (M, 2, 3)
    u = u - np.einsum("ikj,ij->ik", u, normals)[..., None] * normals[:, None, :]
    u /= np.maximum(np.linalg.norm(u, axis=2), 1e-300)[..., None]
    Dk = np.take_along_axis(ch[..., 3], order, axis=1)  # (M, 2)
    t1, t2 = orthonormal_basis(normals)
    C = E.shape[1]
    # The discs fitted with two walls' terms: the corners, and the edge discs near one along one of its walls
    # (with the corner's other wall, whose line clears the disc).
    has2 = two.copy()
    if pool is not None and (two & edge).any():
        pi, pj = pool
        m = edge[pi] & ~two[pi] & edge[pj] & two[pj]
        pi, pj = pi[m], pj[m]
        d0 = np.einsum("ij,ij->i", u[pi, 0], u[pj, 0]) > SAME_COS
        d1 = np.einsum("ij,ij->i", u[pi, 0], u[pj, 1]) > SAME_COS
        ko = np.where(d0, 1, 0)
        uo = u[pj, ko]
        D2 = Dk[pj, ko] - np.einsum("ij,ij->i", uo, centers[pi] - centers[pj])
        m = (d0 ^ d1) & (D2 >= r[pi])
        pi, pj, uo, D2 = pi[m], pj[m], uo[m], D2[m]
        first = np.lexsort((np.linalg.norm(centers[pj] - centers[pi], axis=1), pi))  # the nearest corner first
        _, k1 = np.unique(pi[first], return_index=True)
        n1 = pi[first[k1]]
        u[n1, 1], Dk[n1, 1], has2[n1] = uo[first[k1]], D2[first[k1]], True
    # Each disc's own terms and each neighbour's, from disc i's lines: one line by the 1D quadrature, two by
    # the 2D one.
    psi_own = np.zeros((M, 2))
    psi_j = np.zeros((len(i), 2))
    _, psi_own[:, 0] = edge_psi_mean(Dk[:, 0], r, r)
    sj = Dk[i, 0] - np.einsum("ij,ij->i", centers[j] - centers[i], u[i, 0])
    _, psi_j[:, 0] = edge_psi_mean(sj, r[j], r[i])
    c2 = has2[i]
    if c2.any():
        rows2 = np.nonzero(has2 & edge)[0]
        psi_own[rows2] = _corner_psi_means(rows2, rows2, centers, t1, t2, u, Dk, r)
        # A line that clears disc j leaves the other line's term to the 1D quadrature; only the terms over a
        # disc the other line cuts take the 2D one.
        ii, jj = i[c2], j[c2]
        s2 = Dk[ii, 1] - np.einsum("ij,ij->i", centers[jj] - centers[ii], u[ii, 1])
        _, p1 = edge_psi_mean(s2, r[jj], r[ii])
        p2 = np.stack([psi_j[c2, 0], p1], axis=1)
        cut = np.stack([sj[c2], s2], axis=1) < r[jj][:, None]
        m = cut.any(axis=1)
        if m.any():
            q = _corner_psi_means(ii[m], jj[m], centers, t1, t2, u, Dk, r)
            p2[m] = np.where(cut[m][:, ::-1], q, p2[m])
        psi_j[c2] = p2
    x = centers + offsets
    dx = x[j] - x[i]
    A = np.stack([np.einsum("ij,ij->i", dx, t1[i]), np.einsum("ij,ij->i", dx, t2[i]), psi_j[:, 0] - psi_own[i, 0],
                  np.where(c2, psi_j[:, 1] - psi_own[i, 1], 0.0)], axis=1)
    P = 4
    S = np.zeros((M, P, P))
    for p in range(P):
        for q in range(p, P):
            S[:, p, q] = S[:, q, p] = np.bincount(i, A[:, p] * A[:, q], M)
    bvs = np.stack([np.stack([np.bincount(i, A[:, p] * (E[j, c] - E[i, c]), M) for p in range(P)], axis=1)
                    for c in range(C)], axis=2)  # (M, P, C)
    o = np.stack([np.einsum("ij,ij->i", offsets, t1), np.einsum("ij,ij->i", offsets, t2),
                  psi_own[:, 0] - edge_term(Dk[:, 0], r), psi_own[:, 1] - edge_term(Dk[:, 1], r)], axis=1)

    def pooled(S, bv, same):
        """S and bv summed over ``pool``'s pairs where ``same``."""
        if pool is None:
            return S, bv
        pi, pj = pool[0][same], pool[1][same]
        return S + _sum_rows(S[pj], pi, M), bv + _sum_rows(bv[pj], pi, M)

    def solve(rows, S, bv, terms):
        """The fit's coefficients (len(rows), terms, C) of the rows whose normal equations (scaled to unit
        diagonal) pin their terms, and those rows."""
        Sr = S[rows][:, :terms, :terms]
        d = np.einsum("mii->mi", Sr)
        dg = np.sqrt(np.maximum(d, 1e-300))
        good = (d > 0).all(axis=1) & (np.abs(np.linalg.det(Sr / dg[:, :, None] / dg[:, None, :])) > min_det)
        rows, Sr = rows[good], Sr[good]
        if len(rows) == 0:
            return rows, np.zeros((0, terms, C))
        b = bv[rows][:, :terms]
        return rows, np.stack([solve_stack(Sr, b[..., c]) for c in range(C)], axis=2)

    def write(rows, corr):
        lim = max_change * E[rows]
        out[rows] = np.maximum(E[rows] - np.clip(corr, -lim, lim), 0.0)

    pi, pj = pool if pool is not None else (np.zeros(0, int), np.zeros(0, int))
    along = edge[pi] & edge[pj] & ~two[pi] & ~two[pj] & (pi != pj) & (
        np.abs(np.einsum("ij,ij->i", u[pi, 0], u[pj, 0])) > SAME_COS)
    # The edge discs: moved by the one-wall fit, pooled along the edge.
    rows, coef = solve(np.nonzero(edge & ~two)[0], *pooled(S, bvs, along), 3)
    write(rows, np.einsum("mpc,mp->mc", coef, o[rows, :3]))
    rows2 = np.nonzero(edge & two)[0]
    if len(rows2) == 0 or pool is None:
        return
    # Their betas for the corners: the edge discs near one fitted with both walls' terms, pooled with those
    # along the same two lines.
    beta = np.full((M, C), np.nan)
    beta[rows] = coef[:, 2]
    same2 = along & (has2[pi] == has2[pj]) & (~has2[pi] | (np.einsum("ij,ij->i", u[pi, 1], u[pj, 1]) > SAME_COS))
    rows4 = np.nonzero(edge & ~two & has2)[0]
    r4, coef4 = solve(rows4, *pooled(S, bvs, same2), 4)
    beta[rows4] = np.nan
    beta[r4] = coef4[:, 2]
    # The corners: each wall's beta the mean of the edge discs' near it along that wall.
    ok = two[pi] & edge[pi] & ~two[pj] & np.isfinite(beta[pj, 0])
    qi, qj = pi[ok], pj[ok]
    bk = np.full((M, 2, C), np.nan)
    for k in range(2):
        on = np.einsum("ij,ij->i", u[qi, k], u[qj, 0]) > SAME_COS
        n_k = np.bincount(qi[on], minlength=M)
        for c in range(C):
            bk[:, k, c] = np.where(n_k > 0, np.bincount(qi[on], beta[qj[on], c], M) / np.maximum(n_k, 1), np.nan)
    # ... and its gradient fitted to the rest, E_j - E_i - sum_k beta_k (psi_jk - psi_ik) = g.(x_j - x_i), its
    # normal equations pooled with the corner discs' near it cut by the same two walls (in either order).
    rows2 = rows2[np.isfinite(bk[rows2, :, 0]).all(axis=1)]
    if len(rows2) == 0:
        return
    bvc = bvs - np.einsum("mpk,mkc->mpc", S[:, :, 2:], np.nan_to_num(bk))
    cs = lambda p, q: np.einsum("ij,ij->i", u[pi, p], u[pj, q]) > SAME_COS  # noqa: E731
    keep, swap = cs(0, 0) & cs(1, 1), cs(0, 1) & cs(1, 0)
    same = edge[pi] & edge[pj] & two[pi] & two[pj] & (pi != pj) & (keep | swap)
    qi, qj = pi[same], pj[same]
    S2 = S + _sum_rows(S[qj], qi, M)  # (the gradient's rows do not depend on the terms' order)
    bv2 = bvc + _sum_rows(bvc[qj], qi, M)
    rows2, g = solve(rows2, S2, bv2, 2)
    write(rows2, np.einsum("mpc,mp->mc", g, o[rows2, :2]) + np.einsum("mkc,mk->mc", bk[rows2], o[rows2, 2:]))


def half_centroid(radii, half):
    """(M,) the distance from the line of the centroid of one half of a disc of radius r cut to the strip
    |s| <= a along a line through its centre (``half`` a; a >= r: the half-disc, 4 r / (3 pi)):
    (2/3) (r^3 - (r^2 - a^2)^(3/2)) / (a sqrt(r^2 - a^2) + r^2 asin(a / r))."""
    r = np.asarray(radii, dtype=np.float64)
    a = np.minimum(np.asarray(half, dtype=np.float64), r)
    q = np.sqrt(np.maximum(r * r - a * a, 0.0))
    area = a * q + r * r * np.arcsin(np.clip(a / np.maximum(r, 1e-300), 0.0, 1.0))
    return np.where(area > 0, (2.0 / 3.0) * (r ** 3 - q ** 3) / np.maximum(area, 1e-300), 0.0)


def through_limits(E, centers, radii, through, pairs, max_k=0.75, floor=0.0, weight=None, half=None):
    """Both sides' limits at the line for discs with a surface passing through them (``through`` (M, 3), the
    surface's in-plane normal, 0 where none: stage_clip), from their uncut discs' means ``E`` (M, C).

    Such a disc reads each side over a half-disc whose centroid lies c = 4 r / (3 pi) off the line, not at it:
    where the light changes fast next to the line (the concave corner a wall makes with the floor or the
    roof it passes through) the half's mean is far from the limit at the line that Cycles bakes (its corners
    are shaded a hair inside each face, and averaged). With each side's light linear between its limit L_s
    and the mean E_s of the disc's mesh neighbours on that side (at mean distance h_s along ``through``),
    the half reads L_s (1 - k_s) + k_s E_s, k_s = c / h_s (capped at ``max_k``), and the disc's mean is
    E = (L_+ (1 - k_+) + L_- (1 - k_-) + k_+ E_+ + k_- E_-) / 2. The photons give that sum, not each side:
    the sides' limits are taken to split as their neighbours do, L_s = lam E_s, so
    lam = (2 E - k_+ E_+ - k_- E_-) / (E_+ (1 - k_+) + E_- (1 - k_-)), and the vertex's value is
    lam (w E_+ + (1 - w) E_-), ``weight`` w (M,) the + side's share of the vertex's corners (clip_discs'
    ``through_w``; default 0.5). For k_+ = k_-, w = 0.5 that is (E - k (E_+ + E_-) / 2) / (1 - k) whatever the
    split. Neighbours that are themselves such discs, or lie on the line, are no side's. A disc with no
    neighbour on one side, or dark neighbours, is left as it is; values stay >= ``floor``. ``half`` (M,): a
    disc cut to a strip |s| <= a along the line (bake.stage_through_strips), its half-width a, whose halves'
    centroid lies ``half_centroid`` off the line instead (default: whole discs).

    Returns (L (M, C), g (M,)): g = dL/dE, the factor on the disc's own noise (1 where unchanged)."""
    E = np.asarray(E, dtype=np.float64)
    out = E.copy()
    M = len(E)
    g = np.ones(M)
    both = (np.abs(through) > 0).any(axis=1)
    if pairs is None or len(pairs) == 0 or not both.any():
        return out, g
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    keep = both[a] & ~both[b]
    a, b = a[keep], b[keep]
    s = np.einsum("ij,ij->i", centers[b] - centers[a], through[a])
    on_line = np.abs(s) <= 1e-6 * radii[a]
    a, b, s = a[~on_line], b[~on_line], s[~on_line]
    c = 4 * radii / (3 * np.pi) if half is None else half_centroid(radii, half)
    k = np.zeros((M, 2))
    Es = np.zeros((M, 2, E.shape[1]))
    for side, sel in enumerate((s > 0, s < 0)):
        n = np.bincount(a[sel], minlength=M)
        h = np.bincount(a[sel], np.abs(s[sel]), M) / np.maximum(n, 1)
        for ch in range(E.shape[1]):
            Es[:, side, ch] = np.bincount(a[sel], E[b[sel], ch], M) / np.maximum(n, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            k[:, side] = np.where(n > 0, np.minimum(c / np.maximum(h, 1e-300), max_k), 0.0)
    w = np.full(M, 0.5) if weight is None else np.asarray(weight, dtype=np.float64)
    kp, km = k[:, 0, None], k[:, 1, None]
    den = Es[:, 0] * (1 - kp) + Es[:, 1] * (1 - km)
    ok = both & (k > 0).all(axis=1) & (den > 0).all(axis=1)
    if not ok.any():
        return out, g
    num = 2 * E - kp * Es[:, 0] - km * Es[:, 1]
    wE = w[:, None] * Es[:, 0] + (1 - w[:, None]) * Es[:, 1]
    L = num[ok] / den[ok] * wE[ok]
    out[ok] = L if floor is None else np.maximum(L, floor)
    g[ok] = (2 * wE[ok] / den[ok]).mean(axis=1)
    return out, g


def through_chords(clip, through, M):
    """The chords (M, MAX_CHORDS, 4) as the denoise filter reads them, a disc with a surface through it
    (``through`` (M, 3), stage_clip; None or 0: none) given one more along that surface: a chord of the
    surface's in-plane normal that no centre lies beyond (D = 1e28, under denoise.NO_CLIP), so the filter's
    contact-line test keeps its neighbours to those along the line (its value, both sides' mean, is no one
    side's). ``clip`` None: no disc was cut. Returns ``clip`` itself where no disc has a surface through it."""
    if through is None or not (np.abs(through) > 0).any():
        return clip
    out = np.full((M, MAX_CHORDS, 4), NO_CLIP) if clip is None else np.array(clip, dtype=np.float64)
    free = out[..., 3] >= 1e29
    rows = np.nonzero((np.abs(through) > 0).any(axis=1) & free.any(axis=1))[0]
    slot = np.argmax(free[rows], axis=1)  # the first free slot (such a disc is not cut: all, but a strip's)
    out[rows, slot, :3] = through[rows]
    out[rows, slot, 3] = 1e28
    return out
