# SPDX-License-Identifier: GPL-3.0-or-later
"""A denoising filter for vertex bakes that knows each vertex's noise (issue 27; docs/denoise.md).

``mesh_filter`` builds, from a bake's per-element values and their measured noise, a *linear* filter W (a sparse
matrix, rows summing to 1) on the mesh: each element's new value is a weighted local-linear fit to the values of
the elements around it, evaluated at its own centre. The weights are fixed once from the data; the filter is then
applied as a linear map, so the noise it leaves can be measured by applying the same W to a perturbation of the
size of the noise (the bake's held-out halves: ``MeshFilter.apply``) and, for noise that is independent per
element (the shadow rays'), computed exactly (``MeshFilter.variance``).

Explicit inputs (no bpy, no bake state): positions (the discs' centres, where the values are), normals, radii,
mesh connectivity (pairs of elements across mesh edges), the per-element estimate and its standard error, and
optionally albedo, material ids and clip chords (clipping.py: a chord is a wall through the disc).

Which neighbours count. Element j is a neighbour of i if it is reached from i through at most a few rings of
mesh edges, each edge passing every test below, lies within rho_i = ``strength`` x RADIUS_FACTOR x r_i of it
(r_i the disc radius: wider discs at fewer photons, so wider filters), and passes the same tests against i
itself:

- **crease**: normals within ``crease_deg`` (25 degrees);
- **material / albedo edge**: the same material id (if given), albedo within ``albedo_tol`` (0.1, any channel);
- **contact line**: neither centre lies beyond a clip chord of the other (a wall stands between them), and
  near a wall (a clipped disc: one within its radius) the neighbours lie along it, within CONTACT_BAND (half)
  of the disc's radius of its parallel through the element: across a contact line the light changes fastest
  and not linearly (the corner's occlusion), along it slowly;
- **statistical edge** (shadow boundaries, bright strips, anything else): |E_j - E_i| <= k sqrt(s_i^2 + s_j^2),
  k = EDGE_K (3), s the elements' noise (smoothed over their 1-ring, see below). Two values that differ by more
  than k combined standard deviations are not from one smooth field; below that the filter cannot tell a step
  from noise, and its smear there is at most about the noise it removes.

The weights: w_ij = (1 - (d_ij / rho_i)^2) / s_j^2 (Epanechnikov in distance, inverse variance in noise), and
the value is the intercept of the weighted least-squares plane E(x) = a + g.(x - c_i) in i's tangent plane. So a
linear gradient is reproduced exactly (no bias on gradients, also where the neighbourhood is one-sided, at a
contact line or a mesh border); a small ridge on g (RIDGE x the weights x rho^2) keeps a neighbourhood that
does not span the plane (a strip) near the weighted mean. An element whose filtered variance (neighbours taken
as independent) would exceed its own keeps its value, as do elements of no noise (exact values stay exact).

Inverse-variance weights with noise estimated from the same photons would favour the elements that happened to
get fewer photons (their Sum phi^2 is smaller too), a downward bias of order the squared relative noise; the
weights therefore use each element's variance averaged over its 1-ring (s^2), which cuts that correlation by
the ring's size.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import DetpError

__all__ = ["MeshFilter", "mesh_filter", "RADIUS_FACTOR", "EDGE_K", "CREASE_DEG", "ALBEDO_TOL", "MODES"]

MODES = ("OFF", "MESH")  # the bake's denoise setting: off, or this filter on vertex bakes
RADIUS_FACTOR = 2.0  # the filter's reach at strength 1, in disc radii
EDGE_K = 3.0  # the statistical edge test's threshold, in combined standard deviations
CREASE_DEG = 25.0
ALBEDO_TOL = 0.1
RIDGE = 1e-3
MAX_RINGS = 8
CONTACT_BAND = 0.5  # near a wall (a clipped disc), neighbours only this far (in disc radii) off its parallel
NO_CLIP = 1e29  # clipping.py's "no chord"


class DenoiseError(DetpError):
    """The filter's inputs do not fit together; the message says how."""


@dataclass
class MeshFilter:
    """A linear filter y = W x over M elements, W in coordinate form (rows, cols, weights); rows sum to 1."""

    M: int
    rows: np.ndarray
    cols: np.ndarray
    weights: np.ndarray
    stats: dict = field(default_factory=dict)

    def apply(self, x):
        """W x for x of shape (M,) or (M, C)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[0] != self.M:
            raise DenoiseError(f"the filter is over {self.M} elements, not {x.shape[0]}")
        if x.ndim == 1:
            return np.bincount(self.rows, self.weights * x[self.cols], self.M)
        return np.stack([np.bincount(self.rows, self.weights * x[self.cols, c], self.M)
                         for c in range(x.shape[1])], axis=1)

    def variance(self, v):
        """(M,) the variance of W x where x's elements are independent with variances v (M,)."""
        v = np.asarray(v, dtype=np.float64)
        return np.bincount(self.rows, self.weights * self.weights * v[self.cols], self.M)

    @classmethod
    def identity(cls, M):
        i = np.arange(M)
        return cls(M, i, i.copy(), np.ones(M), {"neighbours_mean": 0.0, "filtered": 0})


def _both_ways(edges, M):
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(e) and (e.min() < 0 or e.max() >= M):
        raise DenoiseError(f"an edge names an element outside 0..{M - 1}")
    e = e[e[:, 0] != e[:, 1]]
    a = np.concatenate([e[:, 0], e[:, 1]])
    b = np.concatenate([e[:, 1], e[:, 0]])
    key = np.unique(a * M + b)
    return key // M, key % M


def _across_wall(clip, i, j, centers, radii):
    """(n,) bool: c_j lies beyond one of i's clip chords (u.(c_j - c_i) > D: a wall between them), or off the
    band along it (|u.(c_j - c_i)| > CONTACT_BAND r_i: at another distance from the wall, where the light
    changes fastest)."""
    if clip is None:
        return np.zeros(len(i), bool)
    ch = clip[i]  # (n, K, 4)
    cut = ch[..., 3] < NO_CLIP
    d = centers[j] - centers[i]
    proj = np.einsum("nkc,nc->nk", ch[..., :3], d)
    off = (proj > ch[..., 3] * (1 + 1e-9) + 1e-12) | (np.abs(proj) > CONTACT_BAND * radii[i][:, None])
    return (cut & off).any(axis=1)


def _geo_ok(i, j, normals, albedo, material, clip, centers, radii, cos_crease, albedo_tol):
    """The pair tests that do not read the values: crease, albedo, material, contact line (clip chord)."""
    ok = np.einsum("ij,ij->i", normals[i], normals[j]) >= cos_crease
    if albedo is not None and np.isfinite(albedo_tol):
        ok &= np.abs(albedo[i] - albedo[j]).max(axis=1) <= albedo_tol
    if material is not None:
        ok &= material[i] == material[j]
    if clip is not None:
        ok &= ~_across_wall(clip, i, j, centers, radii) & ~_across_wall(clip, j, i, centers, radii)
    return ok


def _basis(n):
    a = np.where(np.abs(n[:, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def mesh_filter(values, sigma, edges, positions, normals, radii, *, albedo=None, material=None, clip=None,
                strength=1.0, k=EDGE_K, crease_deg=CREASE_DEG, albedo_tol=ALBEDO_TOL,
                max_rings=MAX_RINGS) -> MeshFilter:
    """The filter for one mesh's elements (see the module doc).

    values (M,) or (M, C): the estimate (the tests' statistic is the channel mean); sigma (M,): its standard
    error (inf or NaN: unknown, the element is left alone and not used); edges (K, 2): element pairs across
    mesh edges; positions, normals (M, 3); radii (M,) > 0 (0: a degenerate element, left alone); albedo (M, 3),
    material (M,) int, clip (M, K, 4) chords u.xyz + D (D >= 1e29: none), each optional. ``k = inf``,
    ``crease_deg = 180``, ``albedo_tol = inf`` and ``clip = None`` switch the tests off one by one.
    """
    v = np.asarray(values, dtype=np.float64)
    M = v.shape[0]
    g = v if v.ndim == 1 else v.mean(axis=1)
    sigma = np.asarray(sigma, dtype=np.float64).reshape(-1)
    P = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    N = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    for name, a in (("sigma", sigma), ("positions", P), ("normals", N), ("radii", r)):
        if len(a) != M:
            raise DenoiseError(f"{name} has {len(a)} rows for {M} elements")
    if not (np.isfinite(strength) and strength > 0):
        raise DenoiseError(f"the denoise strength must be > 0, not {strength}")
    if albedo is not None:
        albedo = np.asarray(albedo, dtype=np.float64).reshape(M, -1)
    if material is not None:
        material = np.asarray(material).reshape(-1)
    if clip is not None:
        clip = np.asarray(clip, dtype=np.float64)
        clip = clip.reshape(M, -1, 4)
    if M == 0:
        return MeshFilter.identity(0)
    usable = np.isfinite(sigma) & np.isfinite(g) & (r > 0) & np.isfinite(P).all(axis=1)
    noisy = usable & (sigma > 0)
    cos_crease = float(np.cos(np.radians(min(max(crease_deg, 0.0), 180.0))))
    a, b = _both_ways(edges, M)
    geo = usable[a] & usable[b]
    a, b = a[geo], b[geo]
    # The noise the tests and weights read: each element's variance averaged over itself and its 1-ring.
    s2_raw = np.where(usable, sigma * sigma, 0.0)
    deg = np.bincount(a, minlength=M).astype(np.float64)
    s2 = (s2_raw + np.bincount(a, s2_raw[b], M)) / (1.0 + deg)
    s2 = np.where(usable, np.maximum(s2, 0.0), np.inf)
    rho = strength * RADIUS_FACTOR * r
    geo_args = (N, albedo, material, clip, P, r, cos_crease, albedo_tol)

    def close(i, j, resid=None):  # the statistical edge test (on the plain difference, or a fit's residual)
        if not np.isfinite(k):
            return np.ones(len(i), bool)
        dv = g[j] - g[i] if resid is None else resid
        return np.abs(dv) <= k * np.sqrt(s2[i] + s2[j])

    ok = _geo_ok(a, b, *geo_args) & close(a, b) & noisy[a]
    pa, pb = a[ok], b[ok]  # the edges a neighbourhood grows through
    order = np.argsort(pa, kind="stable")
    pa, pb = pa[order], pb[order]
    start = np.concatenate([[0], np.cumsum(np.bincount(pa, minlength=M))])
    # Rings: grow each element's set through passing edges while the new elements lie within rho_i.
    d0 = np.linalg.norm(P[pb] - P[pa], axis=1)
    near = d0 < rho[pa]
    I, J = pa[near], pb[near]
    keys = I * M + J
    fi, fj = I, J
    for _ in range(max_rings - 1):
        if len(fi) == 0:
            break
        dg = start[fj + 1] - start[fj]
        ii = np.repeat(fi, dg)
        kk = pb[np.repeat(start[fj], dg) + (np.arange(int(dg.sum())) - np.repeat(np.cumsum(dg) - dg, dg))]
        sel = (kk != ii) & (np.linalg.norm(P[kk] - P[ii], axis=1) < rho[ii])
        new = np.unique(ii[sel] * M + kk[sel])
        new = new[~np.isin(new, keys, assume_unique=True)]
        if len(new) == 0:
            break
        keys = np.union1d(keys, new)
        fi, fj = new // M, new % M
    I, J = keys // M, keys % M
    candidates = len(I)
    geo = _geo_ok(I, J, *geo_args)
    I, J = I[geo], J[geo]
    d = P[J] - P[I]
    kern = np.maximum(1.0 - np.einsum("ij,ij->i", d, d) / (rho[I] * rho[I]), 0.0)
    t1, t2 = _basis(N)
    u1, u2 = np.einsum("ij,ij->i", d, t1[I]), np.einsum("ij,ij->i", d, t2[I])
    # Two passes: the first tests each neighbour's difference from the element, and its fit gives a plane; the
    # second tests each neighbour's residual from that plane (so a gradient is not taken for an edge).
    first = close(I, J) & (kern > 0)
    L, G1, G2 = _local_linear(M, I[first], J[first], kern[first], u1[first], u2[first], s2, rho, noisy)
    fit = _apply(M, L, g), _apply(M, G1, g), _apply(M, G2, g)
    resid = g[J] - (fit[0][I] + fit[1][I] * u1 + fit[2][I] * u2)
    second = close(I, J, resid) & (kern > 0)
    I, J, kern, u1, u2 = I[second], J[second], kern[second], u1[second], u2[second]
    (rows, cols, L), _, _ = _local_linear(M, I, J, kern, u1, u2, s2, rho, noisy)
    # Rows that would be noisier than the element alone (independent neighbours), or that do not filter: kept.
    v_f = np.bincount(rows, L * L * s2[cols], M)
    n_nb = np.bincount(I, minlength=M)
    filt = noisy & (n_nb > 0) & (v_f < s2) & np.isfinite(v_f)
    sel = filt[rows]
    rows, cols, L = rows[sel], cols[sel], L[sel]
    ident = np.nonzero(~filt)[0]
    rows = np.concatenate([rows, ident])
    cols = np.concatenate([cols, ident])
    L = np.concatenate([L, np.ones(len(ident))])
    stats = {"elements": int(M), "filtered": int(filt.sum()),
             "neighbours_mean": float(n_nb[filt].mean()) if filt.any() else 0.0,
             "stopped_fraction": float(1.0 - len(I) / candidates) if candidates else 0.0,
             "variance_ratio_median": float(np.median(v_f[filt] / s2[filt])) if filt.any() else 1.0}
    return MeshFilter(M, rows, cols, L, stats)


def _apply(M, coo, x):
    rows, cols, w = coo
    return np.bincount(rows, w * x[cols], M)


def _local_linear(M, I, J, kern, u1, u2, s2, rho, noisy):
    """The weighted local-linear fit's coefficients, each as (rows, cols, weights): the intercept at the
    element's centre (the filter) and the two slopes in its tangent basis."""
    w = kern / np.maximum(s2[J], 1e-2 * s2[I])
    rows = np.concatenate([np.arange(M), I])
    cols = np.concatenate([np.arange(M), J])
    ww = np.concatenate([np.where(noisy, 1.0 / np.where(noisy, s2, 1.0), 0.0), w])
    X = np.stack([np.ones(len(rows)), np.concatenate([np.zeros(M), u1]), np.concatenate([np.zeros(M), u2])], axis=1)
    S = np.zeros((M, 3, 3))
    for p in range(3):
        for q in range(p, 3):
            S[:, p, q] = S[:, q, p] = np.bincount(rows, ww * X[:, p] * X[:, q], M)
    lam = RIDGE * S[:, 0, 0] * rho * rho
    S[:, 1, 1] += lam
    S[:, 2, 2] += lam
    S[~noisy] = np.eye(3)
    inv = np.linalg.inv(S)  # (M, 3, 3), symmetric
    out = []
    for e in range(3):
        out.append((rows, cols, ww * np.einsum("ij,ij->i", X, inv[rows, :, e])))
    return out
