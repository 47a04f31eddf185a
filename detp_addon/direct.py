# SPDX-License-Identifier: GPL-3.0-or-later
"""Direct light at the discs' centres by shadow rays (next-event estimation).

With ``BakeSettings.direct = "shadow_rays"`` the lights listed by ``shadow_ray_lights`` give their direct
light this way, and their photons' first segments (light to first hit) are left out of the disc estimate,
which then carries the indirect light only. The sum is the same irradiance in expectation:

- an area light (one-sided Lambertian, power P, area A): E(x) = P / (pi A) * integral over the light of
  cos_x cos_y / d^2 dA, from ``samples`` points per disc, stratified on the light (a jittered grid, a new
  jitter per disc);
- a point light of radius 0: E = P / (4 pi) * cos_x / d^2, one ray;
- a spot light of radius 0: the same times the cone's smoothstep mask, one ray;
- a sun of angle 0: E = strength * cos_x, one ray; of angle a > 0: the photons' weighting (d . axis over its
  cone mean), from ``samples`` stratified directions in the cone;
- a point or spot light with a radius, as Cycles' sphere or soft-falloff disc (``_round_light_samples``),
  from ``samples`` stratified points on the disc or directions to the sphere, a spot's times its cone's mask
  of the direction from the light's point to x (a sphere's only for x outside it).

Emissive meshes and the world stay with the photons.

What it trades: the direct light is taken at the disc's centre (the vertex or texel) instead of averaged over
the disc, so it has no blur (no disc-size bias at shadow edges and contact lines) and, for lamps, noise only
in penumbrae; the photons then carry the smooth indirect light, where wide discs cost little bias. Each
disc's direct noise: the collapsed-strata variance of its stratified samples, scaled to the level a second,
independent sampling of a subset of the discs measures (``direct_light``); 0 for a deterministic single ray.
How many samples: ``samples_for`` (automatic: from the photon count, so the direct noise falls with the
photons').
"""
from __future__ import annotations

import numpy as np

from . import sampling as S
from .emission import AreaEmitter, PointEmitter, SpotEmitter, SunEmitter
from .errors import SettingsError

DIRECTS = ("shadow_rays", "photons")


def shadow_ray_lights(emitters) -> list[int]:
    """Indices of the emitters whose direct light is taken by shadow rays."""
    out = []
    for i, e in enumerate(emitters):
        if isinstance(e, (AreaEmitter, SunEmitter)):
            out.append(i)
        elif isinstance(e, (PointEmitter, SpotEmitter)):
            out.append(i)
    return out


def _grid(rng, M, K):
    """(M, K, 2) points in [0, 1)^2: a jittered g x g grid (g = ceil(sqrt K)) cut to K cells, a new jitter
    per row. A full grid (K = g^2) keeps its cells in order (point k in cell (k // g, k % g); see
    ``_stratified_var``); a cut one takes K cells in a random order per row (so it stays uniform on average)."""
    g = int(np.ceil(np.sqrt(K)))
    cells = np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), axis=-1).reshape(-1, 2)
    if K == g * g:
        return (cells[None] + rng.random((M, K, 2))) / g
    pick = np.argsort(rng.random((M, g * g)), axis=1)[:, :K]
    return (cells[pick] + rng.random((M, K, 2))) / g


def _stratified_var(f):
    """(m,) the variance of the mean of ``f`` (m, K): per point, one sample per cell of ``_grid``.

    For a full grid of even side g, the collapsed-strata estimate: cells (2a, b) and (2a + 1, b) paired, and
    sum over pairs of (f1 - f2)^2 / K^2. Its expectation is the stratified estimator's variance plus the
    spread of the pairs' cell means, so it is on the safe side, and much closer than the spread of the
    samples read as independent (var / K: 3x the actual noise at 16 samples on the Cornell box's area light,
    8x at 256). Other K: that independent-sample bound, var(ddof=1) / K (never below a stratified
    estimator's variance). Either is then scaled to the measured level (``direct_light``)."""
    m, K = f.shape
    g = int(round(np.sqrt(K)))
    if K >= 4 and g * g == K and g % 2 == 0:
        pairs = f.reshape(m, g // 2, 2, g)
        return ((pairs[:, :, 0] - pairs[:, :, 1]) ** 2).sum(axis=(1, 2)) / (K * K)
    return f.var(axis=1, ddof=1) / K


# Automatic shadow rays (samples_for): a budget of DIRECT_RAYS_PER_PHOTON rays per photon over the discs,
# between DIRECT_MIN and DIRECT_MAX per disc and light, rounded up to a full grid of even side (16, 36, 64,
# 100, ...: the collapsed-strata variance needs it). See docs/method.md for the measurement behind it.
DIRECT_RAYS_PER_PHOTON = 0.5
DIRECT_MIN = 16
DIRECT_MAX = 4096


def samples_for(photons: int, setting: int = 0, discs: int = 1) -> int:
    """Shadow rays per disc and area light (or sun with an angle): ``setting`` if > 0, else from the photon
    count (0 = automatic): DIRECT_RAYS_PER_PHOTON x photons / discs, at least DIRECT_MIN, at most DIRECT_MAX,
    up to the next square of an even side. The direct noise then keeps falling with the photon noise (on
    the Cornell box its standard error goes as K^-0.87)."""
    setting = int(setting)
    if setting < 0:
        raise SettingsError(f"direct samples must be >= 0 (0 = automatic), not {setting}")
    if setting > 0:
        return setting
    k = DIRECT_RAYS_PER_PHOTON * max(int(photons), 1) / max(int(discs), 1)
    k = min(max(k, DIRECT_MIN), DIRECT_MAX)
    g = 2 * int(np.ceil(np.sqrt(k) / 2 - 1e-9))
    return g * g


SIDE_STEP = 20.0  # the origin's step into its own faces, in eps: past the 10 eps near-hit tolerance


def _visible(tracer, x, n, y_or_dir, dist, eps, side=None):
    """Shadow rays from x toward points y (dist finite) or along directions (dist inf).

    The origin is pushed eps along n and, where ``side`` (unit, in-plane, towards the point's own faces;
    see ``discs.own_side``) is given, SIDE_STEP eps along it. A point on a contact line (a floor's vertex at the
    foot of a wall, a wall's at the floor, a texel sampled on that edge) has the other surface passing
    through it; its light is the limit from its own side, from inside the faces it belongs to, and the
    step puts the origin there: a ray into the wall then meets it at t >= SIDE_STEP eps (the distance to a
    plane along any ray is at least the perpendicular one) and is blocked; a ray along the wall or away
    from it does not meet it.

    A hit within 10 eps of the origin does not occlude: the ray is traced again from past it. With the
    step that is left for a surface passing through a point that has faces on both of its sides (a floor
    running on under a wall: ``side`` is 0 there), where either side's limit is the point's own.
    """
    return _visible_from(tracer, _origins(x, n, side, eps), y_or_dir, dist, eps)


def _origins(x, n, side, eps):
    """The shadow rays' origins of points x (see ``_visible``)."""
    o = x + eps * n
    if side is not None:
        o = o + (SIDE_STEP * eps) * side
    return o


def _visible_from(tracer, o, y_or_dir, dist, eps, tint=False):
    """``_visible`` of shadow rays from the origins o (``_origins``). With ``tint`` and a tracer that passes
    transparent surfaces (StochasticShadows), (visible, colour (N, 3)): the colour the passed surfaces left
    on each ray (ones where none, and where the tracer has no colours)."""
    if np.isfinite(dist).all():
        # Unit directions towards the points y, a component at a time (cheaper than (N, 3) broadcasts).
        dc = [y_or_dir[:, j] - o[:, j] for j in range(3)]
        L = np.sqrt(dc[0] * dc[0] + dc[1] * dc[1] + dc[2] * dc[2])
        inv = 1.0 / np.maximum(L, 1e-300)
        d = np.empty((len(o), 3))
        for j in range(3):
            d[:, j] = dc[j] * inv
    else:
        d, L = y_or_dir, dist
    tol = 10.0 * eps
    vis = np.zeros(len(o), bool)
    weighted = tint and hasattr(tracer, "intersect_weighted")
    colour = np.ones((len(o), 3)) if tint else None
    idx = np.arange(len(o))
    start = np.zeros(len(o))
    if hasattr(tracer, "maybe_occluded"):
        # Rays with no triangle before their end at all are visible whatever the near-hit rule below says;
        # only the others need the closest hits (an occlusion query is several times cheaper).
        maybe = tracer.maybe_occluded(o, d, L * (1.0 - 1e-6) - eps)
        vis[~maybe] = True
        idx = idx[maybe]
    for _ in range(3):
        if weighted:  # the surfaces passed before a near hit tint the ray too: the weights multiply
            t, prim, wt = tracer.intersect_weighted(o[idx] + start[idx, None] * d[idx], d[idx])
            colour[idx] *= wt
        else:
            t, prim = tracer.intersect(o[idx] + start[idx, None] * d[idx], d[idx])
        t = t + start[idx]
        clear = (prim < 0) | (t >= L[idx] * (1.0 - 1e-6) - eps)
        vis[idx[clear]] = True
        near = ~clear & (t - start[idx] < tol)
        start[idx[near]] = t[near] + tol
        idx = idx[near]
        if not len(idx):
            break
    return (vis, colour) if tint else vis


# The level check of the direct noise: this many of the points with a variance shape (all of them below it),
# or this fraction of them, are sampled a second time, independently.
CHECK_MIN, CHECK_FRACTION = 512, 1 / 8


# direct_light's ``exact`` part: the lights whose standard error is at most EXACT_TOL of their light at
# QUIET_SHARE of the points they light. Measured on the interiors' 64² lightmaps at 1 M photons
# (bench/denoise_rooms.py's setup), the 10th to 90th percentile over the lit texels: the sun of 0.53 degrees
# in sun_opening 1e-4 to 2e-4, the area lights of window and furniture 0.3-11% and 0.3-1.4%, an area light
# 1.5 m over a plane 0.1-0.3% (tests/test_direct_parts.py): a tolerance between. The share of points: the area
# lights of the rooms are quiet at 0-1.3% of theirs, suns at 98% on an open floor (0.53-2 degrees), but in
# sun_opening a sun of 1 degree at 73% (its patch's penumbrae are a quarter of what it lights), where setting
# it aside read 15.7% against Cycles (its own reference at 1 degree) and OIDN on the sum 28.7%; at 3 degrees
# (quiet at 25%) 18.1% against 19.0%. Half, then: every sun tried of up to 2 degrees, no room's area light.
EXACT_TOL = 1e-3
QUIET_SHARE = 0.5


def direct_light(emitters, which, tracer, centers, normals, eps, *, side=None, samples=16, seed=0,
                 chunk=1 << 18, target=None, exact=False):
    """(E (M, 3), var (M,)): direct irradiance at the points ``centers`` facing ``normals`` from the
    emitters ``which`` (indices), and the variance of its channel mean. ``exact``: also the part of E (M, 3)
    and of var (M,) of the lights of next to no noise: those whose standard error is at most EXACT_TOL of their
    light at QUIET_SHARE of the points they light (a point or spot light of radius 0 or a sun of angle 0, one
    deterministic ray a point; suns of 0.53-2 degrees, noisy in their penumbrae only; not an area light in a
    room). A light is in or out as a whole (a part set aside at scattered points would leave
    holes in what a denoiser reads).

    ``tracer`` is an ``EmbreeTracer`` of the scene (or StochasticShadows); ``eps`` the offset of the shadow
    rays' origins; ``side`` (M, 3) the points' unit in-plane directions into their own faces
    (``discs.own_side``), for the points on contact lines (see ``_visible``).

    The variance: per light, a per-point shape (``_stratified_var``, or E^2 for single-ray lights, whose
    only noise is a stochastic shadow's) scaled to the level measured on random subsets of the points with
    a shape > 0 and of those without (CHECK_MIN of each, or CHECK_FRACTION) sampled again independently:
    sum of (E_a - E_b)^2 / 2 over the sum of the shape, each subset's sums over its sampling fraction. With
    the uniform weight of the bake's expected error this makes that error's direct part unbiased whatever
    the shape's own bias. The scale is not cut at 1: points whose samples all agreed this time (shape 0) may
    still be noisy (a narrow penumbra: a sun of 0.53 degrees through a ceiling opening), and their part of
    the variance is spread over the others (cut at 1, that room's direct noise read 0.8x; uncut, 0.98-1.03x
    over 20 seeds). A deterministic single ray measures 0.

    ``target`` (> 0): a relative error for the direct part alone (the RMS of its standard errors over the
    mean E of the points, all lights together); where the first pass misses it, the area lights and suns
    with an angle are sampled again with more rays (K ~ (error / target)^(2 / 1.75), as the Cornell box's
    noise falls), up to DIRECT_MAX. For bakes that stop on a quality target.
    """
    M = len(centers)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7_000]))
    x_all = np.asarray(centers, np.float64)
    n_all = np.asarray(normals, np.float64)
    s_all = np.zeros_like(n_all) if side is None else np.asarray(side, np.float64)
    def one(e, K):
        E, shape = np.zeros((M, 3)), np.zeros(M)
        step = max(1, chunk // K)
        for s in range(0, M, step):
            w, col, tint = _light_samples(e, rng, x_all[s:s + step], n_all[s:s + step], s_all[s:s + step], K,
                                          tracer, eps)
            if tint is None:
                wm = w.mean(axis=1)
                E[s:s + step] = wm[:, None] * col
                shape[s:s + step] = _stratified_var(w * col.mean()) if K > 1 else (wm * col.mean()) ** 2
            else:  # coloured shadow rays: each sample's channel mean is what the shape is of
                wc = w[:, :, None] * tint * col
                E[s:s + step] = wc.mean(axis=1)
                shape[s:s + step] = (_stratified_var(wc.mean(axis=2)) if K > 1
                                     else E[s:s + step].mean(axis=1) ** 2)
        # The check: points drawn apart from those with a shape and those without (all samples equal: unlit,
        # or one penumbra's side this time), so a light that reaches few points, through a small opening
        # say, is not missed, and the variance of points whose samples happened to agree is still counted:
        # each part's sum is scaled by its sampling fraction (a Horvitz-Thompson sum).
        num = den = 0.0
        for part in (np.flatnonzero(shape > 0), np.flatnonzero(shape <= 0)):
            n = len(part) if len(part) <= CHECK_MIN else max(CHECK_MIN, int(np.ceil(len(part) * CHECK_FRACTION)))
            if not n:
                continue
            check = np.sort(rng.choice(part, n, replace=False)) if n < len(part) else part
            for s in range(0, len(check), step):
                c = check[s:s + step]
                w, col, tint = _light_samples(e, rng, x_all[c], n_all[c], s_all[c], K, tracer, eps)
                Ec = w.mean(axis=1)[:, None] * col if tint is None else (w[:, :, None] * tint * col).mean(axis=1)
                d = Ec.mean(axis=1) - E[c].mean(axis=1)  # E's own arithmetic
                num += 0.5 * float((d * d).sum()) * len(part) / n
                den += float(shape[c].sum()) * len(part) / n
        if den <= 0:  # no shape to spread it over: the measured total, evenly
            return E, np.full(M, num / max(M, 1))
        k2 = num / den
        return E, shape * k2

    def extent(e):
        return (isinstance(e, AreaEmitter) or (isinstance(e, SunEmitter) and e.cos_max < 1.0 - 1e-12)
                or (isinstance(e, (PointEmitter, SpotEmitter)) and e.light.radius > 0))

    parts = {}
    for i in which:
        e = emitters[i]
        parts[i] = one(e, max(1, int(samples)) if extent(e) else 1)
    if target is not None and target > 0 and M:
        E = sum(p[0] for p in parts.values())
        mean = E.mean()
        err = np.sqrt(np.mean(sum(p[1] for p in parts.values()))) / mean if mean > 0 else 0.0
        if err > target:
            K = min(DIRECT_MAX, int(np.ceil(max(1, int(samples)) * (err / target) ** (2 / 1.75) * 1.2)))
            g = 2 * int(np.ceil(np.sqrt(K) / 2 - 1e-9))
            for i in which:
                if extent(emitters[i]) and g * g > int(samples):
                    parts[i] = one(emitters[i], g * g)
    E, var, E_exact, var_exact = np.zeros((M, 3)), np.zeros(M), np.zeros((M, 3)), np.zeros(M)
    for i, (Ei, vi) in parts.items():
        E += Ei
        var += vi
        if exact:
            Em = Ei.mean(axis=1)
            lit = Em > 0  # (a negative power is refused: scene.py)
            quiet = vi <= (EXACT_TOL * Em) ** 2
            if lit.any() and (quiet & lit).sum() >= QUIET_SHARE * lit.sum():
                E_exact += Ei
                var_exact += vi
    return (E, var, E_exact, var_exact) if exact else (E, var)


def _light_samples(e, rng, x, n, side, K, tracer, eps):
    """(w (m, K), colour (3,), tint): sample k of point i brings w[i, k] * colour * tint[i, k] to its
    irradiance. The light's colour factors out of every kind of light, so the samples are scalars (a third
    of the arrays); ``tint`` (m, K, 3) is the colour coloured transparent surfaces left on the shadow rays
    (StochasticShadows), None where every ray's is grey (no transparency, or grey: T / mean(T) = 1)."""
    m = len(x)
    o = _origins(x, n, side, eps)  # per point; a sample's shadow ray starts at its point's
    tints = []

    def shadowed(g, target, dist):
        """g with the samples whose light is blocked set to 0 (only those with g > 0 are traced)."""
        ok = np.flatnonzero(g > 0)
        if len(ok):
            vis, colour = _visible_from(tracer, o[ok // K], target(ok), dist(ok), eps, tint=True)
            g.reshape(-1)[ok[~vis]] = 0.0
            if np.any(np.abs(colour - 1.0) > 1e-12):  # (grey: T / mean(T) is 1 to rounding)
                tint = np.ones((g.size, 3))
                tint[ok] = colour
                tints.append(tint.reshape(m, K, 3))
        return g

    def out(g, col):
        return g, col, (tints[0] if tints else None)

    if isinstance(e, AreaEmitter):
        L = e.light
        uv = _grid(rng, m, K).reshape(-1, 2)
        if L.shape in ("DISK", "ELLIPSE"):
            rad, phi = np.sqrt(uv[:, 0]), 2.0 * np.pi * uv[:, 1]
            a, b = rad * np.cos(phi), rad * np.sin(phi)
        else:
            a, b = 2.0 * uv[:, 0] - 1.0, 2.0 * uv[:, 1] - 1.0
        pos, au, av = (np.asarray(v, np.float64) for v in (L.position, L.axis_u, L.axis_v))
        nl = S.normalize(np.asarray(L.normal, dtype=np.float64))
        # The sample points y and the unit vectors w towards them, a component at a time ((m, K) arrays:
        # three times as fast as (m, K, 3) broadcasts and einsums here).
        y = np.empty((m * K, 3))
        w = []
        for j in range(3):
            yj = pos[j] + a * au[j] + b * av[j]
            y[:, j] = yj
            w.append(yj.reshape(m, K) - x[:, j, None])
        d2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        dist = np.sqrt(d2)
        inv = 1.0 / np.maximum(dist, 1e-300)
        for j in range(3):
            w[j] *= inv
        cx = w[0] * n[:, 0, None] + w[1] * n[:, 1, None] + w[2] * n[:, 2, None]
        cy = -(w[0] * nl[0] + w[1] * nl[1] + w[2] * nl[2])
        g = np.where((cx > 0) & (cy > 0), cx * cy / np.maximum(d2, 1e-300), 0.0)
        g = shadowed(g, lambda k: y[k], lambda k: dist.reshape(-1)[k])
        return out(g, np.asarray(e.power, np.float64) / np.pi)  # radiance P / (pi A), times A for the uniform pdf
    if isinstance(e, SunEmitter):
        axis = S.normalize(np.asarray(e.light.direction, dtype=np.float64))
        if K > 1:
            uv = _grid(rng, m, K).reshape(-1, 2)
            z = e.cos_max + (1.0 - e.cos_max) * uv[:, 0]
            phi = 2.0 * np.pi * uv[:, 1]
            sz = np.sqrt(np.maximum(1.0 - z * z, 0.0))
            t, b = S.orthonormal_basis(axis)
            # Directions towards the sun's disc and their cosines at the points, a component at a time.
            cp, sp = sz * np.cos(phi), sz * np.sin(phi)
            d = np.empty((m * K, 3))
            cx = np.zeros((m, K))
            for j in range(3):
                dj = z * axis[j] + cp * t[j] + sp * b[j]
                d[:, j] = dj
                cx -= dj.reshape(m, K) * n[:, j, None]
            norm = 0.5 * (1.0 + e.cos_max)
        else:
            d = np.broadcast_to(axis, (m, 3))
            norm = 1.0
            cx = -(n @ axis)[:, None]
        g = np.maximum(cx, 0.0) / norm
        g = shadowed(g, lambda k: -d[k], lambda k: np.full(len(k), np.inf))
        return out(g, np.asarray(e.light.strength, dtype=np.float64))
    if isinstance(e, (PointEmitter, SpotEmitter)) and e.light.radius > 0:
        return out(*_round_light_samples(e, rng, x, n, K, shadowed))
    # point or spot of radius 0: one sample (K = 1)
    pos = np.asarray(e.light.position, dtype=np.float64)
    w = np.repeat(pos[None, :] - x, K, axis=0)
    d2 = np.einsum("ij,ij->i", w, w)
    dist = np.sqrt(d2)
    u = w / np.maximum(dist, 1e-300)[:, None]
    cx = np.einsum("ij,ij->i", u, np.repeat(n, K, axis=0))
    mask = np.ones(len(u))
    if isinstance(e, SpotEmitter):
        axis = S.normalize(np.asarray(e.light.direction, dtype=np.float64))
        mask = e._mask(-(u @ axis))
    g = np.where(cx > 0, cx * mask / np.maximum(d2, 1e-300), 0.0).reshape(m, K)
    g = shadowed(g, lambda k: np.broadcast_to(pos, (len(k), 3)), lambda k: dist[k])
    return out(g, np.asarray(e.light.power, dtype=np.float64) / (4.0 * np.pi))


def _round_light_samples(e, rng, x, n, K, shadowed):
    """A point light of radius R as Cycles defines it (emission.PointEmitter), K stratified samples per point;
    a spot light's (emission.SpotEmitter) the same, each sample times the cone's mask of the direction from its
    point of the light to x (kernel/light/spot.h), but for x inside a sphere (Cycles' is_sphere, d <= R).

    - Soft falloff: the disc of radius R at the light, facing the point x, of radiance I / (pi R^2):
      E = I x the disc's mean of cos_x+ cos_y / s^2 (uniform points on the disc: pdf 1 / (pi R^2)).
    - Sphere, x outside (d > R): directions uniform in the cone of the sphere (solid angle
      2 pi (1 - cos t), sin t = R / d), each to the sphere's near side: E = L x Omega x mean(cos_x+),
      L = I / (pi R^2).
    - Sphere, x inside (d <= R): Cycles' inside case, cosine-weighted directions about n, each to the
      sphere's far side: E = L x pi x the fraction visible. A sphere that encloses the baked objects lights
      every one of them (E = P / (4 pi R^2) on an unoccluded surface).
    Returns (w (m, K), colour) as ``_light_samples``."""
    m = len(x)
    pos = np.asarray(e.light.position, dtype=np.float64)
    R = float(e.light.radius)
    I = np.asarray(e.light.power, dtype=np.float64) / (4.0 * np.pi)
    spot = S.normalize(np.asarray(e.light.direction, dtype=np.float64)) if isinstance(e, SpotEmitter) else None
    uv = _grid(rng, m, K)  # (m, K, 2)
    u = pos[None, :] - x  # towards the light's centre
    dist = np.linalg.norm(u, axis=1)
    u = u / np.maximum(dist, 1e-300)[:, None]
    if e.centre_soft > 0:
        t1, t2 = S.orthonormal_basis(u)
        rad, phi = R * np.sqrt(uv[..., 0]), 2.0 * np.pi * uv[..., 1]
        y = (pos[None, None, :] + (rad * np.cos(phi))[..., None] * t1[:, None, :]
             + (rad * np.sin(phi))[..., None] * t2[:, None, :])  # (m, K, 3)
        w = y - x[:, None, :]
        s2 = np.einsum("mki,mki->mk", w, w)
        s = np.sqrt(s2)
        cx = np.einsum("mki,mi->mk", w, n) / np.maximum(s, 1e-300)
        cy = dist[:, None] / np.maximum(s, 1e-300)  # the disc faces x: cos at y = d / s
        g = np.where(cx > 0, cx * cy / np.maximum(s2, 1e-300), 0.0)
        if spot is not None:
            g = g * e._mask(-np.einsum("mki,i->mk", w, spot) / np.maximum(s, 1e-300))
        yk = y.reshape(-1, 3)
        g = shadowed(g, lambda k: yk[k], lambda k: s.reshape(-1)[k])
        return g, I
    L = I / (np.pi * R * R)
    outside = dist > R
    dirs = np.empty((m, K, 3))
    tlen = np.empty((m, K))
    g = np.zeros((m, K))
    if outside.any():
        io = np.flatnonzero(outside)
        cos_max = np.sqrt(np.maximum(1.0 - (R / dist[io]) ** 2, 0.0))
        z = cos_max[:, None] + (1.0 - cos_max[:, None]) * uv[io, :, 0]
        ph = 2.0 * np.pi * uv[io, :, 1]
        sz = np.sqrt(np.maximum(1.0 - z * z, 0.0))
        t1, t2 = S.orthonormal_basis(u[io])
        D = ((sz * np.cos(ph))[..., None] * t1[:, None] + (sz * np.sin(ph))[..., None] * t2[:, None]
             + z[..., None] * u[io][:, None])
        dd = dist[io][:, None]
        # The near side of the sphere along D (law of cosines).
        tlen[io] = dd * z - np.sqrt(np.maximum(R * R - dd * dd * (1.0 - z * z), 0.0))
        dirs[io] = D
        cx = np.einsum("mki,mi->mk", D, n[io])
        omega = 2.0 * np.pi * (1.0 - cos_max)
        g[io] = np.maximum(cx, 0.0) * omega[:, None]
        if spot is not None:
            g[io] = g[io] * e._mask(-np.einsum("mki,i->mk", D, spot))
    if (~outside).any():
        ii = np.flatnonzero(~outside)
        rad, ph = np.sqrt(uv[ii, :, 0]), 2.0 * np.pi * uv[ii, :, 1]
        zc = np.sqrt(np.maximum(1.0 - rad * rad, 0.0))
        t1, t2 = S.orthonormal_basis(n[ii])
        D = ((rad * np.cos(ph))[..., None] * t1[:, None] + (rad * np.sin(ph))[..., None] * t2[:, None]
             + zc[..., None] * n[ii][:, None])
        dd = dist[ii][:, None]
        c = np.einsum("mki,mi->mk", D, u[ii])
        # The far side of the sphere along D, from inside it.
        tlen[ii] = dd * c + np.sqrt(np.maximum(R * R - dd * dd * (1.0 - c * c), 0.0))
        dirs[ii] = D
        g[ii] = np.pi
    yk = (x[:, None, :] + tlen[..., None] * dirs).reshape(-1, 3)
    g = shadowed(g, lambda k: yk[k], lambda k: tlen.reshape(-1)[k])
    return g, L
