# SPDX-License-Identifier: GPL-3.0-or-later
"""Direction and point sampling helpers (vectorised, numpy Generator based)."""
from __future__ import annotations

import numpy as np


def normalize(v):
    ln = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, ln, out=np.zeros_like(v), where=ln > 0)


def orthonormal_basis(n):
    """Two unit vectors (t, b) orthogonal to unit n, (..., 3) each (Duff et al. 2017)."""
    n = np.asarray(n, dtype=np.float64)
    sign = np.where(n[..., 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    t = np.stack([1.0 + sign * n[..., 0] ** 2 * a, sign * b, -sign * n[..., 0]], axis=-1)
    bb = np.stack([b, sign + n[..., 1] ** 2 * a, -n[..., 1]], axis=-1)
    return t, bb


def uniform_sphere(rng, k):
    z = rng.uniform(-1.0, 1.0, k)
    phi = rng.uniform(0.0, 2 * np.pi, k)
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def uniform_disk(rng, k):
    """Points in the unit disk, (k, 2)."""
    r = np.sqrt(rng.random(k))
    phi = rng.uniform(0.0, 2 * np.pi, k)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)


def cosine_hemisphere(rng, n):
    """Cosine-weighted directions about unit normals n (k, 3)."""
    k = len(n)
    xy = uniform_disk(rng, k)
    z = np.sqrt(np.maximum(0.0, 1.0 - (xy ** 2).sum(axis=1)))
    t, b = orthonormal_basis(n)
    return xy[:, :1] * t + xy[:, 1:2] * b + z[:, None] * n


def uniform_cone(rng, axis, cos_max, k):
    """Directions uniform in solid angle within the cone of half-angle acos(cos_max) about unit axis."""
    z = rng.uniform(cos_max, 1.0, k)
    phi = rng.uniform(0.0, 2 * np.pi, k)
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    axis = np.broadcast_to(np.asarray(axis, dtype=np.float64), (k, 3))
    t, b = orthonormal_basis(axis)
    return (s * np.cos(phi))[:, None] * t + (s * np.sin(phi))[:, None] * b + z[:, None] * axis


def uniform_triangle(rng, tris):
    """Uniform points in triangles (k, 3, 3)."""
    u = rng.random(len(tris))
    v = rng.random(len(tris))
    flip = u + v > 1.0
    u = np.where(flip, 1.0 - u, u)
    v = np.where(flip, 1.0 - v, v)
    return tris[:, 0] + u[:, None] * (tris[:, 1] - tris[:, 0]) + v[:, None] * (tris[:, 2] - tris[:, 0])


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def allocate(total, weights):
    """Split an integer total in proportion to weights (largest remainder)."""
    w = np.asarray(weights, dtype=np.float64)
    if total <= 0 or w.sum() <= 0:
        return np.zeros(len(w), dtype=np.int64)
    share = w / w.sum() * total
    base = np.floor(share).astype(np.int64)
    rest = total - int(base.sum())
    if rest > 0:
        order = np.argsort(-(share - base), kind="stable")
        base[order[:rest]] += 1
    return base
