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
