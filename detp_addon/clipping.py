# SPDX-License-Identifier: GPL-3.0-or-later
"""Clipping discs against nearby geometry (concave edges, thin walls).

A disc near a wall that meets its surface (floor meets wall, a thin wall
between two rooms) reaches past the wall: the part behind it gets no rays
(a concave 90 degree edge reads 0.5 E at the wall), or gets the light of the
other side (a wall thinner than r leaks up to 0.5 E). Each disc is probed
with ``PROBES`` rays in its own plane, lifted just above the surface (by its
concave reach plus 1e-3 r, so a curved surface of its own does not stop
them). The free distance s_k along each direction gives:

- a half-plane clip (u, D): the line where the nearest occluder's plane cuts
  the disc's plane; crossings with (p - c).u > D are not counted;
- a shrunk radius, where some other direction is blocked closer than r and
  the half-plane does not already cut it off (a corner of two walls);
- the area of what is left, r^2 (pi - acos q + q sqrt(1 - q^2)), q = D / r,
  which replaces pi r^2 in E = flux / area.

Trade: the bias of the wall is replaced by the assumption that E is uniform
across the disc (the clipped disc's centroid is off the vertex, so a gradient
towards the wall is sampled a little off-centre), and a smaller disc near a
wall is noisier (its area is smaller).
"""
from __future__ import annotations

import numpy as np

from .sampling import orthonormal_basis

PROBES = 16
NO_CLIP = 1e30


def clipped_area(r, D):
    """Area of a disc of radius r cut by a chord at distance D from the centre."""
    r = np.asarray(r, dtype=np.float64)
    q = np.clip(np.divide(D, r, out=np.ones_like(r), where=r > 0), -1.0, 1.0)
    return r * r * (np.pi - np.arccos(q) + q * np.sqrt(1.0 - q * q))


def clip_discs(centers, normals, radii, reach, intersect, face_normals, inward=None):
    """Probe each disc's neighbourhood; return (clip (M, 4) as u.xyz + D, radii, areas).

    ``intersect(origins, directions)`` returns (t, prim) for closest hits (t = inf, prim -1 on a
    miss); ``face_normals[prim]`` is the hit triangle's normal. The chord is the occluder's own
    plane cut with the disc's plane, through the nearest hit: exact for a straight wall at any
    distance, also one that passes through the vertex. A wall through the vertex is seen at
    distance ~0 from both sides; ``inward`` (the in-plane direction towards the disc's own faces)
    then says which side to keep.
    """
    M = len(radii)
    clip = np.zeros((M, 4))
    clip[:, 3] = NO_CLIP
    r = np.asarray(radii, dtype=np.float64).copy()
    if M == 0:
        return clip, r, np.zeros(0)
    lift = (np.zeros(M) if reach is None else reach) + 1e-3 * r
    back = 1e-3 * r  # start a little behind the centre, so a wall through the vertex is seen
    t, b = orthonormal_basis(normals)
    ang = (np.arange(PROBES) + 0.5) * (2 * np.pi / PROBES)
    cs = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (K, 2) in the (t, b) basis
    dirs = cs[None, :, :1] * t[:, None, :] + cs[None, :, 1:] * b[:, None, :]  # (M, K, 3)
    orig = (centers + lift[:, None] * normals)[:, None, :] - back[:, None, None] * dirs
    th, prim = intersect(orig.reshape(-1, 3), dirs.reshape(-1, 3))
    th, prim = th.reshape(M, PROBES), prim.reshape(M, PROBES)
    s = np.clip(th - back[:, None], 0.0, r[:, None])
    blocked = (s < r[:, None] * (1 - 1e-9)) & (prim >= 0)
    has = blocked.any(axis=1)
    rows = np.arange(M)
    score = np.where(blocked, s, np.inf)
    if inward is not None:
        # Near-zero hits that point towards the disc's own surface are the far side of a wall through
        # the vertex: rank them after every other hit.
        towards_own = np.einsum("mkj,mj->mk", dirs, inward) > 1e-9 * r[:, None]
        score = np.where(blocked & (s < 0.02 * r[:, None]) & towards_own, 10.0 * r[:, None] + s, score)
    k = np.argmin(score, axis=1)
    # The occluder's normal in the disc's plane, pointing from the disc towards the occluder.
    nw = np.asarray(face_normals)[np.maximum(prim[rows, k], 0)]
    nw = np.where((np.einsum("ij,ij->i", nw, dirs[rows, k]) > 0)[:, None], nw, -nw)
    nw = nw - np.einsum("ij,ij->i", nw, normals)[:, None] * normals
    ln = np.linalg.norm(nw, axis=1)
    u = np.where((ln > 1e-6)[:, None], nw / np.maximum(ln, 1e-300)[:, None], dirs[rows, k])
    D = s[rows, k] * np.einsum("ij,ij->i", dirs[rows, k], u)
    if inward is not None:
        # A wall through the vertex (D ~ 0) is hit at ~0 from both sides, also by probes that start inside
        # it (at a corner of the disc's surface, a probe pointing off the surface's open edge starts
        # behind the centre, in the wall): whichever was picked, keep the side the disc's own faces are on.
        flip = (np.abs(D) < 0.02 * r) & (np.einsum("ij,ij->i", inward, u) > 0)
        u = np.where(flip[:, None], -u, u)
        D = np.where(flip, -D, D)
    clip[has, :3] = u[has]
    clip[has, 3] = D[has]
    # Blocked probe points well inside the half-plane belong to another occluder: shrink the radius to them.
    proj = s * np.einsum("mkj,mj->mk", dirs, u)
    other = blocked & has[:, None] & (proj < D[:, None] - 0.02 * r[:, None])
    if other.any():
        s_min = np.where(other, s, np.inf).min(axis=1)
        r = np.where(np.isfinite(s_min), np.minimum(r, np.maximum(s_min, 1e-3 * r)), r)
    D_eff = np.where(has, np.minimum(clip[:, 3], r), r)
    area = clipped_area(r, D_eff)
    return clip, r, area


def centroid_offsets(clip, radii, normals):
    """(M, 3): from each disc's centre to the centroid of what clipping left of it (0 for uncut discs).

    The cut disc {|p - c| <= r, (p - c).u <= D} has first moment -(2/3) (r^2 - D^2)^(3/2) along u.
    """
    M = len(radii)
    off = np.zeros((M, 3))
    if clip is None or M == 0:
        return off
    r = np.asarray(radii, dtype=np.float64)
    D = np.minimum(clip[:, 3], r)
    cut = (clip[:, 3] < 1e29) & (D < r) & (r > 0)
    if not cut.any():
        return off
    area = clipped_area(r[cut], D[cut])
    moment = -(2.0 / 3.0) * np.clip(r[cut] ** 2 - D[cut] ** 2, 0.0, None) ** 1.5
    u = clip[cut, :3] - np.einsum("ij,ij->i", clip[cut, :3], normals[cut])[:, None] * normals[cut]
    off[cut] = u * (moment / np.maximum(area, 1e-300))[:, None]
    return off


def recentre(E, centers, normals, offsets, pairs, min_det=1e-3, max_offset=None, max_change=0.3, rings=2):
    """E at the disc centres from E averaged over cut discs (their centroid is off the vertex).

    A cut disc's value is E near its centroid c + o; with the in-plane gradient g fitted by least squares
    to its neighbours' values (each at its own centroid), E(c) = E - g.o. The fitted gradient is noisy, so
    the move adds some noise (Cornell box, 300k photons: 3.2% -> 3.6%) while it removes the centroid's bias
    (3.9% -> 3.4%). Discs with no offset, with one over ``max_offset`` (per disc), or whose neighbours do
    not span the plane (det of the normal equations under ``min_det`` of its scale), are unchanged; the
    move is at most ``max_change`` of the value, and values stay >= 0.
    """
    E = np.asarray(E, dtype=np.float64)
    out = E.copy()
    if pairs is None or len(pairs) == 0:
        return out
    olen = np.linalg.norm(offsets, axis=1)
    need = olen > 0
    if max_offset is not None:
        need &= olen <= max_offset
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
    sel = need[a]
    i, j = a[sel], b[sel]
    for _ in range(rings - 1):
        deg = start[j + 1] - start[j]
        ii = np.repeat(i, deg)
        kk = b[np.repeat(start[j], deg) + (np.arange(int(deg.sum())) - np.repeat(np.cumsum(deg) - deg, deg))]
        i, j = np.concatenate([i, ii]), np.concatenate([j, kk])
        key = np.unique(i * M + j)
        i, j = key // M, key % M
        keep = i != j
        i, j = i[keep], j[keep]
    dx = x[j] - x[i]
    a1 = np.einsum("ij,ij->i", dx, t1[i])
    a2 = np.einsum("ij,ij->i", dx, t2[i])
    dE = E[j] - E[i]
    s11 = np.bincount(i, a1 * a1, M)
    s12 = np.bincount(i, a1 * a2, M)
    s22 = np.bincount(i, a2 * a2, M)
    det = s11 * s22 - s12 * s12
    scale = (s11 + s22) ** 2
    ok = need & (det > min_det * np.maximum(scale, 1e-300)) & (scale > 0)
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
