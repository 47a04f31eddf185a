# SPDX-License-Identifier: GPL-3.0-or-later
"""A denoising filter for bakes that knows each element's noise (issue 27; docs/denoise.md): on a mesh's
vertices (``mesh_filter``) and on a lightmap's texels (``texel_filter``: the same filter, its neighbours on a
grid of steps within each UV island).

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
mesh edges, each edge passing every test below (from a noisy element), lies within rho_i = ``strength`` x
RADIUS_FACTOR x r_i of it (r_i the disc radius: wider discs at fewer photons, so wider filters), and passes the
same tests against i itself (``MeshPlan``: what of this reads no values, kept between a mesh's filters):

- **crease**: normals within ``crease_deg`` (25 degrees);
- **material / albedo edge**: the same material id (if given), albedo within ``albedo_tol`` (0.1, any channel);
- **contact line**: neither centre lies beyond a clip chord of the other (a wall stands between them), and
  near a wall (a clipped disc: one within its radius) the neighbours lie along it, within CONTACT_BAND (half)
  of the disc's radius of its parallel through the element: across a contact line the light changes fastest
  and not linearly (the corner's occlusion), along it slowly;
- **statistical edge** (shadow boundaries, bright strips, anything else): |E_j - E_i| <= k sqrt(s_i^2 + s_j^2)
  in every channel, k = EDGE_K (3), s the elements' noise (smoothed over their 1-ring, see below; a channel's
  is the channel mean's relative noise times the channel's value: lights of different colours draw colour
  edges that the mean need not show). Two values that differ by more than k combined standard deviations
  are not from one smooth field; below that the filter cannot tell a step from noise, and its smear there is
  at most about the noise it removes. A second pass tests each neighbour's residual from the first pass' fit,
  so a steep gradient is not taken for an edge.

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

from .clipping import ACROSS_TOL
from .errors import DetpError

__all__ = ["MeshFilter", "GridFilter", "MeshPlan", "mesh_filter", "texel_filter", "TexelPlan", "RADIUS_FACTOR", "EDGE_K",
           "CREASE_DEG",
           "ALBEDO_TOL"]

RADIUS_FACTOR = 2.0  # the filter's reach at strength 1, in disc radii
EDGE_K = 3.0  # the statistical edge test's threshold, in combined standard deviations
CREASE_DEG = 25.0
ALBEDO_TOL = 0.1
RIDGE = 1e-3
MAX_RINGS = 8
CONTACT_BAND = 0.5  # near a wall (a clipped disc), neighbours only this far (in disc radii) off its parallel
NO_CLIP = 1e29  # clipping.py's "no chord"
CONTACT_REACH = 2.0  # a clipped element's reach (along its wall) over the others' (mesh_filter)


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
    # rows in order, every row 0..M-1 present (mesh_filter's): the row sums by np.add.reduceat over their runs,
    # a tenth of a bincount's time (_Gather.sum)
    row_runs: bool = False

    def _row_sum(self, x):
        if not self.row_runs:
            return np.bincount(self.rows, x, self.M)
        if self.M == 0:
            return np.zeros(0)
        starts = self.__dict__.get("_starts")
        if starts is None:
            starts = self.__dict__["_starts"] = np.searchsorted(self.rows, np.arange(self.M))
        return np.add.reduceat(x, starts)

    def apply(self, x):
        """W x for x of shape (M,) or (M, C)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[0] != self.M:
            raise DenoiseError(f"the filter is over {self.M} elements, not {x.shape[0]}")
        if x.ndim == 1:
            return self._row_sum(self.weights * x[self.cols])
        return np.stack([self._row_sum(self.weights * x[self.cols, c]) for c in range(x.shape[1])], axis=1)

    def variance(self, v):
        """(M,) the variance of W x where x's elements are independent with variances v (M,)."""
        v = np.asarray(v, dtype=np.float64)
        return self._row_sum(self.weights * self.weights * v[self.cols])

    @classmethod
    def identity(cls, M):
        i = np.arange(M)
        return cls(M, i, i.copy(), np.ones(M), {"neighbours_mean": 0.0, "filtered": 0}, row_runs=True)


@dataclass
class GridFilter(MeshFilter):
    """A MeshFilter in dense form (the texel filter's): ``cols`` and ``weights`` (K + 1, M), row i's weights
    on elements cols[:, i] (the element itself first, then its K neighbours; weight 0 where there is none);
    ``rows`` is None. Applied without bincounts."""

    def apply(self, x):
        x = np.asarray(x, dtype=np.float64)
        if x.shape[0] != self.M:
            raise DenoiseError(f"the filter is over {self.M} elements, not {x.shape[0]}")
        if x.ndim == 1:
            return (self.weights * x[self.cols]).sum(axis=0)
        return np.stack([(self.weights * x[:, c][self.cols]).sum(axis=0) for c in range(x.shape[1])], axis=1)

    def variance(self, v):
        v = np.asarray(v, dtype=np.float64)
        return (self.weights * self.weights * v[self.cols]).sum(axis=0)


def _both_ways(edges, M):
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(e) and (e.min() < 0 or e.max() >= M):
        raise DenoiseError(f"an edge names an element outside 0..{M - 1}")
    e = e[e[:, 0] != e[:, 1]]
    a = np.concatenate([e[:, 0], e[:, 1]])
    b = np.concatenate([e[:, 1], e[:, 0]])
    key = np.unique(a * M + b)
    return key // M, key % M


def _inv3(S):
    """(n, 3, 3) inverses of symmetric positive definite 3 x 3 matrices, by cofactors (numpy's batched inv is
    several times slower on many small matrices)."""
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    d, e, f = S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]
    C = np.empty_like(S)
    C[:, 0, 0] = d * f - e * e
    C[:, 0, 1] = C[:, 1, 0] = c * e - b * f
    C[:, 0, 2] = C[:, 2, 0] = b * e - c * d
    C[:, 1, 1] = a * f - c * c
    C[:, 1, 2] = C[:, 2, 1] = b * c - a * e
    C[:, 2, 2] = a * d - b * b
    det = a * C[:, 0, 0] + b * C[:, 0, 1] + c * C[:, 0, 2]
    return C / det[:, None, None]


def _clip_columns(clip):
    """The chord slots (M, K, 4) some element uses, each as a contiguous (4, M) array (u.xyz, D): the pair tests
    gather them a column at a time. A slot no element uses cuts nothing, so leaving it out changes no test."""
    used = np.nonzero((clip[:, :, 3] < NO_CLIP).any(axis=0))[0]
    return [np.ascontiguousarray(clip[:, k, :].T) for k in used]


def _across_wall(clip, i, j, centers, radii, clipped=None, cols=None, PT=None):
    """(n,) bool: c_j lies beyond one of i's clip chords (u.(c_j - c_i) > D: a wall between them), or off the
    band along it (|u.(c_j - c_i)| > CONTACT_BAND r_i: at another distance from the wall, where the light
    changes fastest). ``clipped`` (M,) bool: the elements with a chord, ``cols`` (_clip_columns) and ``PT``
    (3, M) (the centres' columns), if known (made here if not)."""
    out = np.zeros(len(i), bool)
    if clip is None:
        return out
    # only the clipped elements' pairs need the chords
    some = (clip[i, :, 3] < NO_CLIP).any(axis=1) if clipped is None else clipped[i]
    i, j = i[some], j[some]
    if cols is None:
        cols = _clip_columns(clip)
    if PT is None:
        PT = np.ascontiguousarray(np.asarray(centers).T)
    d = [np.take(PT[c], j) - np.take(PT[c], i) for c in range(3)]
    r = np.take(radii, i)
    tol, band = ACROSS_TOL * r, CONTACT_BAND * r
    hit = np.zeros(len(i), bool)
    for ch in cols:
        D = np.take(ch[3], i)
        # u.d summed as einsum("nkc,nc->nk") sums its three terms ((x + z) + y), so the same values bit for bit
        proj = (np.take(ch[0], i) * d[0] + np.take(ch[2], i) * d[2]) + np.take(ch[1], i) * d[1]
        # beyond: past the chord's line by more than ACROSS_TOL of the radius (clipping's rule): an element on
        # the wall's foot itself (its chord through its centre, D about 0 either side) is on the line, not beyond
        hit |= (D < NO_CLIP) & ((proj > D + tol) | (np.abs(proj) > band))
    out[some] = hit
    return out


def _dist(PT, a, b):
    """|P[a] - P[b]| for index arrays a, b, from the (3, M) columns PT: np.linalg.norm(P[a] - P[b], axis=1)'s
    values bit for bit (the same squares summed in the same order), several times faster (row gathers and
    norm's axis reduction are slow on (n, 3))."""
    s = None
    for c in range(3):
        x = np.take(PT[c], a) - np.take(PT[c], b)
        x *= x
        s = x if s is None else s + x
    return np.sqrt(s)


def _geo_ok(i, j, normals, albedo, material, clip, clipped, centers, radii, cos_crease, albedo_tol, NT=None,
            AT=None, PT=None, cols=None, at_i=None):
    """The pair tests that do not read the values: crease, albedo, material, contact line (clip chord;
    ``clipped`` (M,): the elements with one). ``NT``, ``AT``, ``PT`` (the normals', albedo's and centres'
    columns) and ``cols`` (_clip_columns): made once by the caller (_Ctx), else here. ``at_i``: np.take(x, i)
    for an (M,) column x, done faster by a caller that knows i sorted (_Gather)."""
    take_i = (lambda x: np.take(x, i)) if at_i is None else at_i
    if NT is None:
        NT = np.ascontiguousarray(np.asarray(normals).T)
    # n_i.n_j a column at a time, summed as einsum("ij,ij->i") sums three terms ((x + z) + y): its values
    ok = ((take_i(NT[0]) * np.take(NT[0], j) + take_i(NT[2]) * np.take(NT[2], j))
          + take_i(NT[1]) * np.take(NT[1], j)) >= cos_crease
    if albedo is not None and np.isfinite(albedo_tol):
        if AT is None:
            AT = np.ascontiguousarray(np.asarray(albedo).T)
        worst = None  # max over the channels of |albedo_i - albedo_j|, a column at a time (exact, as max is)
        for a in AT:
            x = np.abs(take_i(a) - np.take(a, j))
            worst = x if worst is None else np.maximum(worst, x)
        ok &= worst <= albedo_tol
    if material is not None:
        ok &= material[i] == material[j]
    if clip is not None:
        # the contact line's test on the pairs still passing that have a clipped element (the others pass it)
        pick = ok & (clipped[i] | clipped[j]) if clipped is not None else ok
        k = np.nonzero(pick)[0]
        if len(k):
            a, b = i[k], j[k]
            ok[k] = ~(_across_wall(clip, a, b, centers, radii, clipped, cols, PT)
                      | _across_wall(clip, b, a, centers, radii, clipped, cols, PT))
    return ok


def _cross(a, b):
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _basis(n):
    x = np.abs(n[:, 0]) < 0.9  # n x (1, 0, 0) where n is not near the x axis, else n x (0, 1, 0)
    z = np.zeros(len(n))
    t1 = np.stack([np.where(x, z, -n[:, 2]), np.where(x, n[:, 2], z), np.where(x, -n[:, 1], n[:, 0])], axis=1)
    t1 /= np.sqrt((t1 * t1).sum(axis=1))[:, None]
    return t1, _cross(n, t1)


class _Ctx:
    """What every pair test and fit reads: the values' channel mean g, the smoothed variance s2, rho, ..."""

    def __init__(self, values, sigma, ring1, positions, normals, radii, albedo, material, clip, strength, k,
                 crease_deg, albedo_tol):
        v = np.asarray(values, dtype=np.float64)
        M = self.M = v.shape[0]
        self.g = v if v.ndim == 1 else v.mean(axis=1)
        # Each channel is tested (a colour edge of lights of different colours need not show in the mean), its
        # standard error taken as the mean's relative noise times the channel's value.
        self.ch = v.reshape(M, -1)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.ch_scale = np.where(self.g[:, None] > 0, self.ch / self.g[:, None], 1.0)
        sigma = np.asarray(sigma, dtype=np.float64).reshape(-1)
        self.P = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        self.PT = np.ascontiguousarray(self.P.T)  # (3, M): columns for fast pair gathers (_dist)
        self.N = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        self.r = np.asarray(radii, dtype=np.float64).reshape(-1)
        for name, a in (("sigma", sigma), ("positions", self.P), ("normals", self.N), ("radii", self.r)):
            if len(a) != M:
                raise DenoiseError(f"{name} has {len(a)} rows for {M} elements")
        try:
            strength = float(strength)
        except (TypeError, ValueError):
            strength = float("nan")
        if not (np.isfinite(strength) and strength > 0):
            raise DenoiseError(f"the denoise strength must be > 0, not {strength}")
        albedo = None if albedo is None else np.asarray(albedo, dtype=np.float64).reshape(M, -1)
        material = None if material is None else np.asarray(material).reshape(-1)
        clip = None if clip is None else np.asarray(clip, dtype=np.float64).reshape(M, -1, 4)
        self.usable = np.isfinite(sigma) & np.isfinite(self.g) & (self.r > 0) & np.isfinite(self.P).all(axis=1)
        self.noisy = self.usable & (sigma > 0)
        cos_crease = float(np.cos(np.radians(min(max(crease_deg, 0.0), 180.0))))
        a, b = ring1
        geo = self.usable[a] & self.usable[b]
        a, b = a[geo], b[geo]
        # The noise the tests and weights read: each element's variance averaged over itself and its 1-ring.
        s2_raw = np.where(self.usable, sigma * sigma, 0.0)
        deg = np.bincount(a, minlength=M).astype(np.float64)
        s2 = (s2_raw + np.bincount(a, s2_raw[b], M)) / (1.0 + deg)
        self.s2 = np.where(self.usable, np.maximum(s2, 0.0), np.inf)
        self.s2w = self.s2  # the variance the fit's weights read (the texel filter's: 1 where known, TexelPlan)
        self.guard_local = False  # the guard against the candidates' mean noise, not the element's (texels)
        self.rho = strength * RADIUS_FACTOR * self.r
        self.k = k
        self._var_ch = None  # each channel's variance, made by close() on its first call
        # the elements with a clip chord (contact lines), once per filter, not per pair or per test
        self.clipped = None if clip is None else (clip[:, :, 3] < NO_CLIP).any(axis=1)
        self.geo_args = (self.N, albedo, material, clip, self.clipped, self.P, self.r, cos_crease, albedo_tol)
        # columns for the pair tests' gathers, once per filter
        self.geo_cols = dict(NT=np.ascontiguousarray(self.N.T),
                             AT=None if albedo is None else np.ascontiguousarray(albedo.T), PT=self.PT,
                             cols=None if clip is None else _clip_columns(clip))
        self._chT = np.ascontiguousarray(self.ch.T)  # (C, M)
        self.ring1 = (a, b)

    def close(self, i, j, resid=None, at_i=None):
        """The statistical edge test in every channel, on the plain difference or on a fit's residual (C
        columns (n,)). ``at_i``: as _geo_ok's."""
        if not np.isfinite(self.k):
            return np.ones(len(i), bool)
        take_i = (lambda x: np.take(x, i)) if at_i is None else at_i
        ok = np.ones(len(i), bool)
        for c, (var, ch) in enumerate(zip(self.var_channels(), self._chT)):
            dv = np.take(ch, j) - take_i(ch) if resid is None else resid[c]
            tol = self.k * np.sqrt(take_i(var) + np.take(var, j))
            ok &= np.abs(dv) <= tol
        return ok

    def var_channels(self):
        """(C, M): each channel's variance (the edge test's), made on the first call."""
        if self._var_ch is None:  # (C, M) columns: the pairs' gathers a channel at a time
            with np.errstate(invalid="ignore"):  # (an unusable element's inf times a 0 scale: no pair reads it)
                self._var_ch = np.ascontiguousarray((self.s2[:, None] * self.ch_scale ** 2).T)
        return self._var_ch

    def geo_ok(self, i, j, at_i=None):
        return _geo_ok(i, j, *self.geo_args, **self.geo_cols, at_i=at_i)


class _Gather:
    """np.take(x, I) for pairs of first elements I (in lo..lo+n-1). Where I comes sorted (_grow's, and any
    subset of them in order), np.repeat of x's rows lo..lo+n-1 by each element's count of pairs: the same
    values (a copy either way), three times faster than the gather (23 against 73 us on 55 k pairs); else
    np.take."""

    def __init__(self, I, lo, n):
        self.I, self.lo, self.n = I, lo, n
        self.sorted = len(I) < 2 or bool((I[1:] >= I[:-1]).all())
        self.cnt = np.bincount(I - lo, minlength=n) if self.sorted else None
        self._segments = None

    def subset(self, keep):
        """The _Gather of the pairs I[keep] (keep (len(I),) bool): its counts from this one's runs where I is
        sorted (no bincount of the pairs again)."""
        if not self.sorted:
            return _Gather(self.I[keep], self.lo, self.n)
        g = _Gather.__new__(_Gather)
        g.I, g.lo, g.n, g.sorted, g._segments = self.I[keep], self.lo, self.n, True, None
        g.cnt = self._run_sums(keep.astype(np.int64))
        return g

    def sum(self, x):
        """(n,) the sums of x (one float per pair) by first element: np.bincount(I - lo, x, n)'s values, where I
        comes sorted by np.add.reduceat over each element's run of pairs (ten times faster: 0.024 against 0.25 ms
        on 92 k pairs; the same sums, each left to right)."""
        if not self.sorted:
            return np.bincount(self.I - self.lo, x, self.n)
        return self._run_sums(np.asarray(x, dtype=np.float64))

    def _run_sums(self, x):
        """(n,) x summed over each element's run of pairs (I sorted), in x's dtype."""
        if self._segments is None:
            nz = np.nonzero(self.cnt)[0]
            self._segments = (nz, (np.cumsum(self.cnt) - self.cnt)[nz])
        nz, starts = self._segments
        out = np.zeros(self.n, dtype=x.dtype)
        if len(nz):
            out[nz] = np.add.reduceat(x, starts)
        return out

    def __call__(self, x):
        """x (M,) at I."""
        if not self.sorted:
            return np.take(x, self.I)
        return np.repeat(x[self.lo:self.lo + self.n], self.cnt)

    def local(self, x):
        """x (n,) (one per element lo..lo+n-1) at I."""
        if not self.sorted:
            return np.take(x, self.I - self.lo)
        return np.repeat(x, self.cnt)


def _pair_geometry(ctx: _Ctx, lo, n, I, J, at=None):
    """(kern, u1, u2) of pairs (I in lo..lo+n-1, J): the Epanechnikov kernel in distance over rho_i and the
    offset's coordinates in i's tangent basis. ``at``: _Gather(I, lo, n), if made."""
    at = _Gather(I, lo, n) if at is None else at
    PT, rho = ctx.PT, ctx.rho
    # A column at a time (row gathers of (n, 3) are slow); each three-term sum in einsum("ij,ij->i")'s order,
    # ((x + z) + y), so the values are its bit for bit.
    d = [np.take(PT[c], J) - at(PT[c]) for c in range(3)]
    rI = at(rho)
    kern = np.maximum(1.0 - ((d[0] * d[0] + d[2] * d[2]) + d[1] * d[1]) / (rI * rI), 0.0)
    t1, t2 = (np.ascontiguousarray(t.T) for t in _basis(ctx.N[lo:lo + n]))
    u1 = (d[0] * at.local(t1[0]) + d[2] * at.local(t1[2])) + d[1] * at.local(t1[1])
    u2 = (d[0] * at.local(t2[0]) + d[2] * at.local(t2[2])) + d[1] * at.local(t2[1])
    return kern, u1, u2


def _core(ctx: _Ctx, lo, hi, I, J, geo_done=None, pair_geometry=None):
    """The filter's rows for elements lo..hi-1 from their candidate neighbours (I in lo..hi-1, J): the pair
    tests against the element, the two-pass local-linear fit, the variance guard. Returns (rows, cols, weights,
    counts): rows global. ``geo_done``: the geometric tests were applied already, to this many candidates;
    ``pair_geometry``: the pairs' (kern, u1, u2) (_pair_geometry), if known."""
    n = hi - lo
    # I comes sorted from _grow: its gathers by _Gather's repeats, the same values as np.take's
    if geo_done is None:
        cand = len(I)
        keep = ctx.geo_ok(I, J, _Gather(I, lo, n))
        I, J = I[keep], J[keep]
    else:
        cand = geo_done
    at = _Gather(I, lo, n)
    s2, s2w, rho = ctx.s2, ctx.s2w, ctx.rho
    kern, u1, u2 = _pair_geometry(ctx, lo, n, I, J, at) if pair_geometry is None else pair_geometry
    noisy = ctx.noisy[lo:hi]
    s2g = s2[lo:hi]  # the guard's variance: the element's own, or (the texel filter) its candidates' mean
    if ctx.guard_local:
        known = (kern > 0) & np.isfinite(np.take(s2, J))
        s2g = (s2g + np.bincount(I - lo, np.where(known, np.take(s2, J), 0.0), n)) \
            / (1.0 + np.bincount(I - lo, known, n))
    # Two passes: the first tests each neighbour's difference from the element, and its fit gives a plane; the
    # second tests each neighbour's residual from that plane (so a gradient is not taken for an edge). Each
    # channel's values at the neighbours and the test's tolerance (ctx.close's), once for both.
    yJ = [np.take(x, J) for x in ctx._chT]
    first = kern > 0
    if np.isfinite(ctx.k):
        tol = [ctx.k * np.sqrt(at(var) + np.take(var, J)) for var in ctx.var_channels()]
        for c, x in enumerate(ctx._chT):
            first &= np.abs(yJ[c] - at(x)) <= tol[c]
    fits = _local_linear(n, lo, I[first], J[first], kern[first], u1[first], u2[first], s2w, rho, noisy,
                         ys=[(x[lo:hi], yJ[c][first]) for c, x in enumerate(ctx._chT)], at=at.subset(first))
    second = kern > 0
    if np.isfinite(ctx.k):
        for c, (a0, a1, a2) in enumerate(fits):
            resid = yJ[c] - ((at.local(a0) + at.local(a1) * u1) + at.local(a2) * u2)
            second &= np.abs(resid) <= tol[c]
    at2 = at.subset(second)
    I, J, kern, u1, u2 = at2.I, J[second], kern[second], u1[second], u2[second]
    rows, cols, L = _local_linear(n, lo, I, J, kern, u1, u2, s2w, rho, noisy, at=at2)
    # Rows that would be noisier than the element alone (independent neighbours), or that do not filter: kept.
    # (rows: the n elements' own first, then I's: their sums apart)
    LL = L * L * s2[cols]
    v_f = LL[:n] + at2.sum(LL[n:])
    n_nb = at2.cnt if at2.sorted else np.bincount(I - lo, minlength=n)
    filt = noisy & (n_nb > 0) & (v_f < s2g) & np.isfinite(v_f)
    if at2.sorted:
        # Row by row, in order (MeshFilter.row_runs): each element's own entry (weight 1 where it keeps its
        # value), then its neighbours' where it is filtered.
        kept_nb = np.where(filt, n_nb, 0)
        row_at = np.cumsum(1 + kept_nb) - (1 + kept_nb)  # each row's first entry
        pair_row = I - lo
        pick = filt[pair_row]
        # pair k's place: its row's start, past the own entry, then its rank within the row's pairs
        rank = np.arange(len(I)) - (np.cumsum(n_nb) - n_nb)[pair_row]
        pos = (row_at[pair_row] + 1 + rank)[pick]
        T = int(row_at[-1] + 1 + kept_nb[-1]) if n else 0
        out_r, out_c, out_L = np.empty(T, np.int64), np.empty(T, np.int64), np.empty(T)
        own = lo + np.arange(n)
        out_r[row_at], out_c[row_at], out_L[row_at] = own, own, np.where(filt, L[:n], 1.0)
        out_r[pos], out_c[pos], out_L[pos] = I[pick], J[pick], L[n:][pick]
        rows, cols, L = out_r, out_c, out_L
    else:
        sel = filt[rows - lo]
        ident = lo + np.nonzero(~filt)[0]
        rows = np.concatenate([rows[sel], ident])
        cols = np.concatenate([cols[sel], ident])
        L = np.concatenate([L[sel], np.ones(len(ident))])
    counts = {"filtered": int(filt.sum()), "neighbours": int(n_nb[filt].sum()), "candidates": cand,
              "kept": len(I), "ratios": v_f[filt] / s2[lo:hi][filt]}
    return rows, cols, L, counts


def _finish(M, parts):
    rows = np.concatenate([p[0] for p in parts])
    cols = np.concatenate([p[1] for p in parts])
    L = np.concatenate([p[2] for p in parts])
    c = [p[3] for p in parts]
    filtered = sum(x["filtered"] for x in c)
    cand = sum(x["candidates"] for x in c)
    ratios = np.concatenate([x["ratios"] for x in c])
    stats = {"elements": int(M), "filtered": int(filtered),
             "neighbours_mean": float(sum(x["neighbours"] for x in c) / filtered) if filtered else 0.0,
             "stopped_fraction": float(1.0 - sum(x["kept"] for x in c) / cand) if cand else 0.0,
             "variance_ratio_median": float(np.median(ratios)) if len(ratios) else 1.0}
    # rows in order, each present, where every part's are (mesh_filter's one part of sorted pairs)
    d = np.diff(rows)
    runs = len(rows) > 0 and rows[0] == 0 and rows[-1] == M - 1 and bool(((d == 0) | (d == 1)).all())
    return MeshFilter(M, rows, cols, L, stats, row_runs=runs)


def mesh_filter(values, sigma, edges, positions, normals, radii, *, albedo=None, material=None, clip=None,
                strength=1.0, k=EDGE_K, crease_deg=CREASE_DEG, albedo_tol=ALBEDO_TOL,
                max_rings=MAX_RINGS, plan=None) -> MeshFilter:
    """The filter for one mesh's elements (see the module doc).

    values (M,) or (M, C): the estimate (the tests' statistic is the channel mean); sigma (M,): its standard
    error (inf or NaN: unknown, the element is left alone and not used); edges (K, 2): element pairs across
    mesh edges; positions, normals (M, 3); radii (M,) > 0 (0: a degenerate element, left alone); albedo (M, 3),
    material (M,) int, clip (M, K, 4) chords u.xyz + D (D >= 1e29: none), each optional. ``k = inf``,
    ``crease_deg = 180``, ``albedo_tol = inf`` and ``clip = None`` switch the tests off one by one. ``plan``: a
    MeshPlan of these edges and geometry (what reads no values), used instead of them if given (the same filter).
    """
    if plan is not None:
        return plan.filter(values, sigma, k=k)
    # grown here through the passing edges alone (a plan grows every geometric ring first, to be kept)
    M = np.asarray(values).shape[0]
    if M == 0:
        return MeshFilter.identity(0)
    ctx = _mesh_context(values, sigma, _both_ways(edges, M), positions, normals, radii, albedo, material, clip,
                        strength, k, crease_deg, albedo_tol)
    a, b = ctx.ring1
    ok = ctx.geo_ok(a, b) & ctx.close(a, b) & ctx.noisy[a]
    I, J = _rings(ctx, ctx.ring1, ok, max_rings)
    return _finish(M, [_core(ctx, 0, M, I, J)])


def _mesh_context(values, sigma, ring1, positions, normals, radii, albedo, material, clip, strength, k,
                  crease_deg, albedo_tol) -> "_Ctx":
    """The mesh filter's _Ctx: a clipped element's reach CONTACT_REACH times the others'."""
    ctx = _Ctx(values, sigma, ring1, positions, normals, radii, albedo, material, clip, strength, k, crease_deg,
               albedo_tol)
    if clip is not None and CONTACT_REACH != 1.0:
        # Near a wall the neighbours lie along it (the contact band), where the light changes slowly: a longer
        # reach there, for elements whose half discs are the noisiest and have the fewest neighbours.
        ctx.rho = np.where(ctx.clipped, CONTACT_REACH * ctx.rho, ctx.rho)
    return ctx


class MeshPlan:
    """mesh_filter's half that reads no values, for one mesh, made once for the filters of one mesh's parts (the
    photons' and the shadow rays' light, bake.stage_denoise) and kept for its next bake (``pairs()``, given back
    as ``pairs=``): each element's neighbourhood grown ring by ring through the mesh edges that pass the
    geometric tests (crease, albedo / material, contact line), within rho_i (the pairs before the tests against
    the element), which of those pairs pass the geometric tests against the element, and their kernel and
    tangent offsets.

    ``filter(values, sigma)`` gives mesh_filter's filter, whose rings grow only through the edges that also pass
    the statistical test between noisy elements: an element whose grown set met no edge failing it (nor any of
    its own) has the plan's set as it is; the others (near a shadow's edge, an outlier, an element of no noise)
    are grown again through the passing edges (``_grow``) and their pairs tested. So the filter is the one grown
    from scratch, and a smooth noisy mesh (the photons' light away from edges) costs no growth at all."""

    def __init__(self, edges, positions, normals, radii, *, albedo=None, material=None, clip=None, strength=1.0,
                 crease_deg=CREASE_DEG, albedo_tol=ALBEDO_TOL, max_rings=MAX_RINGS, pairs=None):
        r = np.asarray(radii, dtype=np.float64).reshape(-1)
        M = self.M = len(r)
        self.args = (positions, normals, radii, albedo, material, clip, strength, crease_deg, albedo_tol)
        self.ring1 = _both_ways(edges, M)
        self.max_rings = int(max_rings)
        (self.edge_ok, self.I_grown, self.J_grown, self.keep, *self.geometry) = \
            pairs if pairs is not None else self._plan()

    def _context(self, values, sigma, k):
        P, N, r, albedo, material, clip, strength, crease_deg, albedo_tol = self.args
        return _mesh_context(values, sigma, self.ring1, P, N, r, albedo, material, clip, strength, k, crease_deg,
                             albedo_tol)

    def _plan(self):
        M = self.M
        a, b = self.ring1
        if M == 0:
            z, f = np.zeros(0, np.int64), np.zeros(0)
            return np.zeros(len(a), bool), z, z.copy(), np.zeros(0, bool), f, f.copy(), f.copy()
        # the geometry's context: unit noise everywhere (its usable elements: a radius and a finite centre)
        ctx = self._context(np.zeros(M), np.ones(M), EDGE_K)
        edge_ok = ctx.usable[a] & ctx.usable[b]
        k = np.nonzero(edge_ok)[0]
        edge_ok[k] = ctx.geo_ok(a[k], b[k])
        I, J = _rings(ctx, self.ring1, edge_ok, self.max_rings)
        if M < 2 ** 31:  # (kept as int32: half the memory of the pairs the plan keeps)
            I, J = I.astype(np.int32), J.astype(np.int32)
        keep = ctx.geo_ok(I, J, _Gather(I, 0, M))
        return (edge_ok, I, J, keep) + _pair_geometry(ctx, 0, M, I[keep], J[keep])

    def pairs(self):
        """What ``MeshPlan(..., pairs=)`` takes back (arrays: memo.cached keeps them)."""
        return (self.edge_ok, self.I_grown, self.J_grown, self.keep, *self.geometry)

    def filter(self, values, sigma, k=EDGE_K, regrow_all=False) -> MeshFilter:
        """The filter of these values and their noise (mesh_filter's). ``regrow_all``: every row's rings grown
        again (the plan's sets not used; the same filter, for tests and benchmarks)."""
        if np.asarray(values).shape[0] != self.M:
            raise DenoiseError(f"the plan is for {self.M} elements, not {np.asarray(values).shape[0]}")
        M = self.M
        if M == 0:
            return MeshFilter.identity(0)
        ctx = self._context(values, sigma, k)
        a, b = self.ring1
        live = self.edge_ok & ctx.usable[a] & ctx.usable[b]
        passing = live & ctx.noisy[a]
        k_ = np.nonzero(passing)[0]
        passing[k_] = ctx.close(a[k_], b[k_])
        # elements with an edge the plan grew through and the filter's rings do not: a row whose grown set
        # holds one (or that is one) is grown again
        blocked = np.zeros(M, bool)
        blocked[a[self.edge_ok & ~passing]] = True
        grown = _Gather(self.I_grown, 0, M)
        hit = np.ones(M, bool) if regrow_all else blocked.copy()
        if blocked.any() and not regrow_all:
            hit |= grown.sum(blocked[self.J_grown].astype(np.float64)) > 0
        as_planned = ctx.noisy & ~hit
        regrow = ctx.noisy & hit
        Ik = self.I_grown[self.keep]
        sel = as_planned[Ik]
        Jk = self.J_grown[self.keep]
        parts = [(Ik, Jk, *self.geometry) if sel.all() else (Ik[sel], Jk[sel], *(g[sel] for g in self.geometry))]
        cand = int(grown.cnt[as_planned].sum())
        if regrow.any():
            I2, J2 = _rings(ctx, self.ring1, passing, self.max_rings, rows=regrow)
            cand += len(I2)
            keep = ctx.geo_ok(I2, J2, _Gather(I2, 0, M))
            I2, J2 = I2[keep], J2[keep]
            parts.append((I2, J2, *_pair_geometry(ctx, 0, M, I2, J2)))
        I, J, *geo = _merge_rows(M, parts)
        return _finish(M, [_core(ctx, 0, M, I, J, geo_done=cand, pair_geometry=geo)])


def _rings(ctx: _Ctx, ring1, edge_ok, max_rings, rows=None):
    """The pairs (I, J), sorted, of each element's neighbourhood grown through the ring-1 edges ``ring1``
    (a, b) where ``edge_ok``, within rho_i, from the elements ``rows`` (M,) bool (all if None)."""
    M = ctx.M
    a, b = ring1
    pa, pb = a[edge_ok], b[edge_ok]  # the edges a neighbourhood grows through
    if len(pa) > 1 and not (pa[1:] >= pa[:-1]).all():  # (_both_ways' pairs come sorted by their first)
        order = np.argsort(pa, kind="stable")
        pa, pb = pa[order], pb[order]
    start = np.concatenate([[0], np.cumsum(np.bincount(pa, minlength=M))])
    # Rings: grow each element's set through passing edges while the new elements lie within rho_i.
    near = _dist(ctx.PT, pb, pa) < ctx.rho[pa]
    if rows is not None:
        near &= rows[pa]
    return _grow(ctx.PT, ctx.rho, pb, start, pa[near], pb[near], M, max_rings)


def _merge_rows(M, parts):
    """Pairs (I, J, *per-pair arrays) of parts whose rows are disjoint, each sorted by I, as one set sorted by
    I (each row's pairs in their part's order)."""
    parts = [p for p in parts if len(p[0])] or parts[:1]
    if len(parts) == 1:
        return parts[0]
    cnt = [np.bincount(p[0], minlength=M) for p in parts]
    row_at = np.cumsum(sum(cnt)) - sum(cnt)  # each row's first place
    n = sum(len(p[0]) for p in parts)
    out = [np.empty(n, dtype=x.dtype) for x in parts[0]]
    for p, c in zip(parts, cnt):
        I = p[0]
        pos = row_at[I] + np.arange(len(I)) - (np.cumsum(c) - c)[I]
        for o, x in zip(out, p):
            o[pos] = x
    return out


RING_BLOCK = 1 << 23  # _grow's pair table, in (element, element) entries: rows of elements at a time within it
DENSE_KEYS = 64  # _grow reads a block's sorted pairs off its table where it holds one in this many entries or more


def _dense_keys(n_keys, table):
    """Whether _grow reads a block's sorted pairs off its table (np.flatnonzero: a pass over the table) rather
    than sorting them (n log n): the same pairs either way (each is marked once). A small mesh's table (a
    Cornell wall's 1,225 elements: 1.5 M entries, 55 k pairs) takes 1.2 ms read against 3.5 ms sorted; a big
    mesh's block (8 M entries, a few hundred pairs) is sorted."""
    return n_keys * DENSE_KEYS >= table


def _grow(PT, rho, pb, start, I, J, M, max_rings):
    """Each element's neighbourhood grown ring by ring from its 1-ring (I, J sorted by I) through the passing
    edges (pb, its slices ``start`` by first element), keeping the elements within rho_i: the pairs (I, J) of
    all rings, sorted by I then J (each once). A block of elements at a time, each block's pairs marked in a
    dense table of (element in the block, element) (RING_BLOCK entries at most, so memory stays bounded on big
    meshes): a ring's new pairs are those not marked, one of each kept (stamped with its position), without the
    sorts of a set union per ring; the pairs are sorted once at the end."""
    rows = max(1, RING_BLOCK // max(M, 1))
    seen = np.zeros(min(rows, M) * M, bool)
    stamp = np.empty(len(seen), np.int32)
    bounds = np.searchsorted(I, np.arange(0, M + rows, rows))
    out = []
    for blk in range(len(bounds) - 1):
        b0, b1 = bounds[blk], bounds[blk + 1]
        if b0 == b1:
            continue
        r0 = blk * rows
        fi, fj = I[b0:b1], J[b0:b1]
        keys = [(fi - r0) * M + fj]
        seen[keys[0]] = True
        diag = np.arange(r0, min(r0 + rows, M))
        seen[(diag - r0) * M + diag] = True  # (i, i): never a pair
        for _ in range(max_rings - 1):
            dg = start[fj + 1] - start[fj]
            ends = np.cumsum(dg)
            ii = np.repeat(fi, dg)
            kk = pb[np.repeat(start[fj] - (ends - dg), dg) + np.arange(ends[-1] if len(ends) else 0)]
            new = (ii - r0) * M + kk
            new = new[~seen[new]]  # not met before (nor i itself)
            at = np.arange(len(new), dtype=np.int32)
            stamp[new] = at
            new = new[stamp[new] == at]  # one of each
            ii, kk = new // M + r0, new % M
            near = _dist(PT, kk, ii) < np.take(rho, ii)  # within rho_i
            if not near.any():
                break
            new = new[near]
            seen[new] = True
            keys.append(new)
            fi, fj = ii[near], kk[near]
        seen[(diag - r0) * M + diag] = False
        n_keys, table = sum(len(k) for k in keys), len(diag) * M
        if _dense_keys(n_keys, table):  # the block's pairs, in order, read off its table
            k = np.flatnonzero(seen[:table])
            seen[:table] = False
        else:
            k = np.concatenate(keys)
            seen[k] = False
            k.sort()
        out.append(k + r0 * M)
    keys = np.concatenate(out) if out else np.zeros(0, np.int64)
    return keys // M, keys % M


def _local_linear(n, lo, I, J, kern, u1, u2, s2, rho, noisy, ys=None, at=None):
    """The weighted local-linear fit for elements lo..lo+n-1 (X = (1, u1, u2) per row, the element's own row
    (1, 0, 0) first): its intercept at the element's centre (the filter) as (rows, cols, weights), rows the
    elements themselves (first) then I. ``ys``: [(y at the elements (n,), y at J)] per channel: then the fits
    of those values instead, [(a0, a1, a2)] per channel (each (n,)): inv(S) b, b the weighted sums of X y (the
    plane the weights give, without forming them).

    The sums are those of the plain form (each S_pq a sum of w X_p X_q) bit for bit: an own row's terms in the
    slopes' sums are w_own x 0, added after the neighbours' (x + 0 is x; a NaN stays one), and the weights
    sum their three terms in einsum("ij,ij->i")'s order ((x + z) + y). ``at``: _Gather(I, lo, n), if made."""
    at = _Gather(I, lo, n) if at is None else at
    w = kern / np.maximum(np.take(s2, J), 1e-2 * at(s2))
    s2o = s2[lo:lo + n]
    w_own = np.where(noisy, 1.0 / np.where(noisy, s2o, 1.0), 0.0)
    z = w_own * 0.0
    wu1, wu2 = w * u1, w * u2
    S = np.empty((n, 3, 3))
    S[:, 0, 0] = w_own + at.sum(w)
    S[:, 0, 1] = S[:, 1, 0] = at.sum(wu1) + z
    S[:, 0, 2] = S[:, 2, 0] = at.sum(wu2) + z
    S[:, 1, 1] = at.sum(wu1 * u1) + z
    S[:, 1, 2] = S[:, 2, 1] = at.sum(wu1 * u2) + z
    S[:, 2, 2] = at.sum(wu2 * u2) + z
    lam = RIDGE * S[:, 0, 0] * rho[lo:lo + n] ** 2
    S[:, 1, 1] += lam
    S[:, 2, 2] += lam
    S[~noisy] = np.eye(3)
    inv = _inv3(S)
    if ys is not None:
        out = []
        for y_own, y in ys:
            wy = w * y
            b = (at.sum(wy) + w_own * y_own, at.sum(wy * u1), at.sum(wy * u2))
            out.append(tuple((inv[:, e, 0] * b[0] + inv[:, e, 1] * b[1]) + inv[:, e, 2] * b[2] for e in range(3)))
        return out
    own = lo + np.arange(n)
    c0, c1, c2 = (np.ascontiguousarray(inv[:, q, 0]) for q in range(3))
    L = np.concatenate([w_own * ((c0 + 0.0 * c2) + 0.0 * c1),
                        w * ((at.local(c0) + u2 * at.local(c2)) + u1 * at.local(c1))])
    return np.concatenate([own, I]), np.concatenate([own, J]), L


STENCIL = 2  # texels: neighbours on a grid of steps within STENCIL steps, the step rho / STENCIL in texels
OFFSETS = [(dx, dy) for dx in range(-STENCIL, STENCIL + 1) for dy in range(-STENCIL, STENCIL + 1)
           if (dx, dy) != (0, 0) and dx * dx + dy * dy <= STENCIL * STENCIL]  # 12 steps


def _sym3_inverse(s00, s01, s02, s11, s12, s22):
    """The six distinct entries of the inverses of symmetric 3 x 3 matrices given by their six (arrays)."""
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    det = s00 * c00 + s01 * c01 + s02 * c02
    inv = 1.0 / det
    return (c00 * inv, c01 * inv, c02 * inv, (s00 * s22 - s02 * s02) * inv, (s01 * s02 - s00 * s12) * inv,
            (s00 * s11 - s01 * s01) * inv)


class TexelPlan:
    """What texel_filter's neighbourhoods need that does not read the values, on the image grid: each texel's
    candidate neighbours are K = 12 texel offsets (a grid of steps around it, within STENCIL steps) in its own
    UV island and within rho, with the geometric tests (crease, albedo, contact line) applied, kept as dense
    (K, M) arrays: the neighbour's index (the element itself where there is none), the kernel (0 where there is
    none or a test failed) and the offset's two tangent coordinates over rho (float32). The filter is then numpy
    over those arrays, a channel at a time (no pair lists, no bincounts)."""

    def __init__(self, e2d, island, width, positions, normals, radii, *, albedo=None, clip=None, strength=1.0,
                 crease_deg=CREASE_DEG, albedo_tol=ALBEDO_TOL, chunk=1 << 14):
        e2d = np.asarray(e2d, dtype=np.int64).reshape(-1)
        island = np.asarray(island, dtype=np.int64).reshape(-1)
        W = int(width)
        if W < 1 or len(e2d) % W or len(island) != len(e2d):
            raise DenoiseError("the texel grid does not fit its width")
        H = len(e2d) // W
        M = self.M = len(np.asarray(radii).reshape(-1))
        tex = np.nonzero(e2d >= 0)[0]
        if len(tex) != M or (M and not np.array_equal(np.sort(e2d[tex]), np.arange(M))):
            raise DenoiseError(f"the texel grid names {len(tex)} discs for {M} elements")
        self.key = (clip, float(strength), float(crease_deg), float(albedo_tol))
        self.args = (positions, normals, radii, albedo, None, clip, strength)
        self.crease_deg, self.albedo_tol = crease_deg, albedo_tol
        self.chunk = max(1, int(chunk))
        i32 = np.int32 if max(W, H, M + 1) < 2 ** 30 else np.int64
        xs, ys, isl = np.empty(M, i32), np.empty(M, i32), np.empty(M, np.int64)
        xs[e2d[tex]], ys[e2d[tex]], isl[e2d[tex]] = tex % W, tex // W, island[tex]
        isl_img = np.where(e2d >= 0, island, -1)
        e2d_s = e2d.astype(i32)

        def at(dx, dy):
            """(M,) the disc dx, dy texels from each element in the same island, or -1."""
            x, y = xs + dx, ys + dy
            inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            idx = np.clip(y, 0, H - 1) * W + np.clip(x, 0, W - 1)
            j = e2d_s[idx]
            return np.where(inside & (j >= 0) & (isl_img[idx] == isl), j, -1)

        allm = np.arange(M)
        ring = np.stack([at(dx, dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))])  # (4, M)
        self.ring1 = (np.concatenate([allm[j >= 0] for j in ring]), np.concatenate([j[j >= 0] for j in ring]))
        K = len(OFFSETS)
        self.J = np.zeros((K, M), np.int64)
        self.kern = np.zeros((K, M), np.float32)
        self.u1 = np.zeros((K, M), np.float32)
        self.u2 = np.zeros((K, M), np.float32)
        self.candidates = [0]  # per chunk: candidates within rho, before the geometric tests
        if M == 0:
            return
        geo = _Ctx(np.zeros(M), np.ones(M), self.ring1, positions, normals, radii, albedo, None, clip, strength,
                   np.inf, crease_deg, albedo_tol)
        P, N, rho = geo.P, geo.N, geo.rho
        rc = np.where(ring >= 0, ring, allm)
        foot = np.sqrt(sum((P[:, c][rc] - P[:, c]) ** 2 for c in range(3))).sum(axis=0) \
            / np.maximum((ring >= 0).sum(axis=0), 1)
        foot = np.where(foot > 0, foot, np.median(foot[foot > 0]) if (foot > 0).any() else 1.0)
        step = np.maximum(1, np.floor(rho / foot / STENCIL)).astype(i32)
        for k, (dx, dy) in enumerate(OFFSETS):
            self.J[k] = at(dx * step, dy * step)
        _n, alb, _m, clip_a, clipped, _c, _r, cos_crease, albedo_tol = geo.geo_args
        f32 = np.float32
        # float32 from here: positions about the object's middle (a point far from the origin keeps its
        # offsets to a texel's neighbours to about 1e-7 of the object's size), the offsets over rho.
        fin = np.isfinite(P).all(axis=1)
        mid = P[fin].mean(axis=0) if fin.any() else np.zeros(3)
        PT = np.ascontiguousarray((P - mid).T, dtype=f32)
        NT = np.ascontiguousarray(N.T, dtype=f32)
        # The albedo test, where the albedo varies by more than its tolerance over the object (else all pass).
        AT = None
        if alb is not None and np.isfinite(albedo_tol) and len(alb):
            spread = np.max(alb, axis=0) - np.min(alb, axis=0)
            if not (np.max(spread) <= albedo_tol):
                AT = np.ascontiguousarray(alb.T)
        t1, t2 = _basis(N)
        inv_rho = (1.0 / np.where(rho > 0, rho, 1.0)).astype(f32)
        T1 = np.ascontiguousarray((t1 * inv_rho[:, None]).T, f32)
        T2 = np.ascontiguousarray((t2 * inv_rho[:, None]).T, f32)
        cosc = f32(cos_crease)
        # The crease test, unless every normal lies within half the crease angle (less a margin) of their mean
        # (a plane: then any two are within the crease angle).
        m = N[fin].sum(axis=0)
        m = m / max(float(np.linalg.norm(m)), 1e-300)
        half = 0.5 * np.arccos(np.clip(cos_crease, -1.0, 1.0)) - 1e-6
        crease = not (half > 0 and fin.all() and (N @ m).min() >= np.cos(half))
        self.candidates = []
        for lo in range(0, M, self.chunk):
            hi = min(M, lo + self.chunk)
            el = np.arange(lo, hi)
            J = self.J[:, lo:hi]
            has = J >= 0
            Jc = np.where(has, J, el)
            d = [PT[c][Jc] - PT[c, lo:hi] for c in range(3)]
            kern = 1.0 - (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) * (inv_rho[lo:hi] ** 2)
            ok = has & (kern > 0)
            self.candidates.append(int(ok.sum()))
            if crease:
                ok &= (NT[0][Jc] * NT[0, lo:hi] + NT[1][Jc] * NT[1, lo:hi] + NT[2][Jc] * NT[2, lo:hi]) >= cosc
            if AT is not None:
                for c in range(len(AT)):
                    ok &= np.abs(AT[c][Jc] - AT[c, lo:hi]) <= albedo_tol
            if clipped is not None:
                pick = ok & (clipped[lo:hi] | clipped[Jc])
                if pick.any():
                    pk, pi = np.nonzero(pick)
                    i, j = el[pi], Jc[pk, pi]
                    gc = geo.geo_cols
                    ok[pk, pi] = ~(_across_wall(clip_a, i, j, P, geo.r, clipped, gc["cols"], gc["PT"])
                                   | _across_wall(clip_a, j, i, P, geo.r, clipped, gc["cols"], gc["PT"]))
            self.J[:, lo:hi] = Jc
            self.kern[:, lo:hi] = np.where(ok, kern, f32(0))
            self.u1[:, lo:hi] = d[0] * T1[0, lo:hi] + d[1] * T1[1, lo:hi] + d[2] * T1[2, lo:hi]
            self.u2[:, lo:hi] = d[0] * T2[0, lo:hi] + d[1] * T2[1, lo:hi] + d[2] * T2[2, lo:hi]

    def matches(self, clip, strength, crease_deg, albedo_tol):
        return self.key[0] is clip and self.key[1:] == (float(strength), float(crease_deg), float(albedo_tol))

    def filter(self, values, sigma, k=EDGE_K) -> MeshFilter:
        """The filter of these values and their noise (texel_filter's), on the plan's fixed neighbours."""
        if np.asarray(values).shape[0] != self.M:
            raise DenoiseError(f"the texel plan is for {self.M} elements, not {np.asarray(values).shape[0]}")
        if self.M == 0:
            return MeshFilter.identity(0)
        P, N, r, albedo, material, clip, strength = self.args
        ctx = _Ctx(values, sigma, self.ring1, P, N, r, albedo, material, clip, strength, k, self.crease_deg,
                   self.albedo_tol)
        # float32, the values over their mean (the filter does not change with the values' scale)
        pos = ctx.noisy & (ctx.g > 0)
        scale = 1.0 / float(ctx.g[pos].mean()) if pos.any() else 1.0
        f32 = np.float32
        with np.errstate(over="ignore", invalid="ignore"):
            ch = np.ascontiguousarray((ctx.ch * scale).T, dtype=f32)  # (C, M)
            s2 = (ctx.s2 * (scale * scale)).astype(f32)
            vc = np.ascontiguousarray((s2[:, None] * ctx.ch_scale ** 2).T, dtype=f32)
        arrays = (ch, s2, vc, ctx.noisy, float(ctx.k))
        parts = [self._rows(arrays, lo, min(self.M, lo + self.chunk)) for lo in range(0, self.M, self.chunk)]
        none = np.zeros(0)
        F = _finish(self.M, [(none, none, none, p[3]) for p in parts])  # the counts
        return GridFilter(self.M, None, np.concatenate([p[1] for p in parts], axis=1),
                          np.concatenate([p[2] for p in parts], axis=1), F.stats)

    def _rows(self, arrays, lo, hi):
        """_core on the dense (K, n) arrays, for elements lo..hi-1: the two-pass local-linear fit and the variance
        guard. The fit's weights are taken relative to the element's own (1 / s2_i) and the offsets over rho,
        which leaves the intercept's weights as they are and keeps the 3 x 3 systems of order 1."""
        ch, s2, vc, noisy_all, k = arrays
        f32, f64 = np.float32, np.float64
        J, kern, u1, u2 = self.J[:, lo:hi], self.kern[:, lo:hi], self.u1[:, lo:hi], self.u2[:, lo:hi]
        C = len(ch)
        el = np.arange(lo, hi)
        s2i = s2[lo:hi]
        noisy = noisy_all[lo:hi]
        live = (kern > 0) & noisy
        s2j = s2[J]
        with np.errstate(invalid="ignore", divide="ignore"):
            # The kernel alone, not kern / s2_j: a texel's noise s2 (averaged over its 1-ring, whose discs lie a
            # texel apart, a small fraction of their radius, so they hold nearly its own photons) follows its own
            # photon count, and weights 1 / s2 favoured the texels that got fewer photons: a harmonic mean, -12%
            # at 48% noise per disc on a uniformly lit plane (tests/test_denoise.py). Neighbours of unknown
            # noise are left out, as before.
            wn = np.where(live & np.isfinite(s2j), kern, f32(0))
        chi = ch[:, lo:hi]
        chJ = [ch[c][J] for c in range(C)]
        fin = np.isfinite(k)
        if fin:
            k2 = f32(k * k)
            tol2 = [k2 * (vc[c][J] + vc[c, lo:hi]) for c in range(C)]

        def close(dv):
            if not fin:
                return live
            m = live.copy()
            for c in range(C):
                m &= dv[c] * dv[c] <= tol2[c]
            return m

        def solve(w):
            wu1, wu2 = w * u1, w * u2
            s00 = 1.0 + w.sum(axis=0).astype(f64)
            lam = RIDGE * s00
            inv = _sym3_inverse(s00, wu1.sum(axis=0).astype(f64), wu2.sum(axis=0).astype(f64),
                                (wu1 * u1).sum(axis=0).astype(f64) + lam, (wu1 * u2).sum(axis=0).astype(f64),
                                (wu2 * u2).sum(axis=0).astype(f64) + lam)
            return inv, wu1, wu2

        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            # First pass: each neighbour's difference from the element tested; its fit gives a plane.
            w = np.where(close([chJ[c] - chi[c] for c in range(C)]), wn, f32(0))
            (i00, i01, i02, i11, i12, i22), wu1, wu2 = solve(w)
            resid = []
            for c in range(C):
                b0 = chi[c] + (w * chJ[c]).sum(axis=0).astype(f64)
                b1 = (wu1 * chJ[c]).sum(axis=0).astype(f64)
                b2 = (wu2 * chJ[c]).sum(axis=0).astype(f64)
                a0 = (i00 * b0 + i01 * b1 + i02 * b2).astype(f32)
                a1 = (i01 * b0 + i11 * b1 + i12 * b2).astype(f32)
                a2 = (i02 * b0 + i12 * b1 + i22 * b2).astype(f32)
                resid.append(chJ[c] - (a0 + a1 * u1 + a2 * u2))
            # Second pass: each neighbour's residual from that plane tested; the intercept's weights.
            second = close(resid)
            w = np.where(second, wn, f32(0))
            (i00, i01, i02, _, _, _), _, _ = solve(w)
            L_own = i00
            L = w * (i00.astype(f32) + u1 * i01.astype(f32) + u2 * i02.astype(f32))
            v_f = L_own * L_own * s2i + (L * L * s2j).sum(axis=0).astype(f64)
        n_nb = second.sum(axis=0)
        # The guard: against the noise averaged over the element and its candidates, not its own s2 (which
        # follows its own photons: it kept the texels that got fewer, a downward bias; docs/denoise.md)
        known = live & np.isfinite(s2j)
        s2g = (s2i + np.where(known, s2j, f32(0)).sum(axis=0)) / (1 + known.sum(axis=0))
        filt = noisy & (n_nb > 0) & (v_f < s2g) & np.isfinite(v_f)
        cols = np.concatenate([el[None, :], J])
        weights = np.concatenate([np.where(filt, L_own, 1.0)[None, :], np.where(second & filt, L, f32(0))]) \
            .astype(f64)
        counts = {"filtered": int(filt.sum()), "neighbours": int(n_nb[filt].sum()),
                  "candidates": self.candidates[lo // self.chunk], "kept": int(second.sum()),
                  "ratios": v_f[filt] / s2i[filt]}
        return None, cols, weights, counts


def texel_filter(values, sigma, e2d, island, width, positions, normals, radii, *, albedo=None, clip=None,
                 strength=1.0, k=EDGE_K, crease_deg=CREASE_DEG, albedo_tol=ALBEDO_TOL, chunk=1 << 14,
                 plan=None) -> MeshFilter:
    """The same filter on a lightmap's texels: ``e2d`` (height x width,) the disc of each texel (-1 empty),
    ``island`` (height x width,) its UV island. A texel's candidate neighbours are the texels of its own island on
    a grid of steps around it (a step of rho / STENCIL texels, rho in texels from the distance to its 4-neighbours),
    so the count stays bounded at any resolution (at most 12); everything else is mesh_filter's. Elements are
    taken ``chunk`` at a time (memory: about 250 bytes per element for the plan). ``plan``: a TexelPlan of the same
    grid and geometry, reused if its clip, strength, crease and albedo settings are these (else a new one is made)."""
    if plan is None or not plan.matches(clip, strength, crease_deg, albedo_tol):
        plan = TexelPlan(e2d, island, width, positions, normals, radii, albedo=albedo, clip=clip, strength=strength,
                         crease_deg=crease_deg, albedo_tol=albedo_tol, chunk=chunk)
    return plan.filter(values, sigma, k=k)
