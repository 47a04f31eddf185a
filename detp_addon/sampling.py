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


# -- quasi-Monte Carlo -----------------------------------------------------------------------------------------

_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97)


class HaltonStream:
    """A stand-in for a numpy Generator whose draws are a scrambled Halton point set (randomised QMC).

    The points are rows ``index`` (int array) of the sequence; every ``random``/``uniform`` call returns the
    next dimension(s) of those rows, so a sampler that draws its dimensions in a fixed order (as every sampler
    here does) maps low-discrepancy points in the unit cube to its domain. Dimension d uses base prime d and a
    random permutation of the digits at every digit position, drawn from ``seed`` (Faure-Tezuka style
    random digit scrambling): each point is uniform in the cube and different seeds give independent
    estimates, so an estimate made with it stays unbiased while its error falls faster than N^-1/2 where
    the integrand is regular in the low dimensions (the emission of a light, the first bounce).
    Dimensions past the primes' list fall back to independent uniform numbers.
    """

    def __init__(self, seed, index, dim0=0):
        self.seed = tuple(int(s) for s in np.atleast_1d(seed))
        self.index = np.asarray(index, dtype=np.int64)
        self.dim = int(dim0)

    def _dimension(self):
        d = self.dim
        self.dim += 1
        k = len(self.index)
        rs = np.random.default_rng([*self.seed, d, 0x5EED])
        if d >= len(_PRIMES):
            return rs.random(k)
        b = _PRIMES[d]
        levels = int(np.ceil(31 * np.log(2) / np.log(b))) + 1
        perms = np.argsort(rs.random((levels, b)), axis=1).astype(np.float64)
        scales = float(b) ** -np.arange(1, levels + 1)
        # Digits in chunks of m: a table of b^m entries gives a chunk's permuted contribution at once.
        m = max(1, int(np.log(4096) / np.log(b)))
        top = int(self.index.max(initial=0))
        chunks = 1
        while chunks * m < levels and b ** (chunks * m) <= top:
            chunks += 1
        used = min(levels, chunks * m)
        # Digits past the largest index are 0: their (permuted) contribution is one constant.
        out = np.full(k, float((perms[used:, 0] * scales[used:]).sum()))
        digits = np.arange(b ** m)
        idx = self.index.copy()
        for c in range(chunks):
            table = np.zeros(b ** m)
            v = digits.copy()
            for j in range(m):
                lev = c * m + j
                if lev >= used:
                    break
                v, dg = np.divmod(v, b)
                table += perms[lev][dg] * scales[lev]
            idx, rest = np.divmod(idx, b ** m)
            out += table[rest]
        return np.minimum(out, np.nextafter(1.0, 0.0))

    def random(self, size=None):
        k = len(self.index)
        shape = (k,) if size is None else tuple(np.atleast_1d(size))
        if shape[0] != k:
            raise ValueError(f"HaltonStream draws {k} points, not {shape[0]}")
        if len(shape) == 1:
            return self._dimension()
        return np.stack([self._dimension() for _ in range(int(np.prod(shape[1:])))], axis=1).reshape(shape)

    def uniform(self, low=0.0, high=1.0, size=None):
        return low + (high - low) * self.random(size)
