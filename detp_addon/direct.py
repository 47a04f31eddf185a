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
  cone mean), from ``samples`` stratified directions in the cone.

Point and spot lights with a radius (soft falloff or a sphere), emissive meshes and the world stay with the
photons: their emission models are not point-to-point closed forms here.

What it trades: the direct light is taken at the disc's centre (the vertex or texel) instead of averaged over
the disc, so it has no blur (no disc-size bias at shadow edges and contact lines) and, for lamps, noise only
in penumbrae; the photons then carry the smooth indirect light, where wide discs cost little bias. Each
disc's direct noise is estimated from the spread of its samples (zero for single-ray lights).
"""
from __future__ import annotations

import numpy as np

from . import sampling as S
from .emission import AreaEmitter, PointEmitter, SpotEmitter, SunEmitter

DIRECTS = ("shadow_rays", "photons")


def shadow_ray_lights(emitters) -> list[int]:
    """Indices of the emitters whose direct light is taken by shadow rays."""
    out = []
    for i, e in enumerate(emitters):
        if isinstance(e, (AreaEmitter, SunEmitter)):
            out.append(i)
        elif isinstance(e, (PointEmitter, SpotEmitter)) and e.light.radius <= 0:
            out.append(i)
    return out


def _grid(rng, M, K):
    """(M, K, 2) points in [0, 1)^2: a jittered g x g grid (g = ceil(sqrt K)) cut to K cells, a new jitter
    and a random cell order per row (so a cut grid stays uniform on average)."""
    g = int(np.ceil(np.sqrt(K)))
    cells = np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), axis=-1).reshape(-1, 2)
    pick = np.argsort(rng.random((M, g * g)), axis=1)[:, :K]
    return (cells[pick] + rng.random((M, K, 2))) / g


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
    o = x + eps * n
    if side is not None:
        o = o + (SIDE_STEP * eps) * side
    if np.isfinite(dist).all():
        d = y_or_dir - o
        L = np.linalg.norm(d, axis=1)
        d = d / np.maximum(L, 1e-300)[:, None]
    else:
        d, L = y_or_dir, dist
    tol = 10.0 * eps
    vis = np.zeros(len(o), bool)
    idx = np.arange(len(o))
    start = np.zeros(len(o))
    for _ in range(3):
        t, prim = tracer.intersect(o[idx] + start[idx, None] * d[idx], d[idx])
        t = t + start[idx]
        clear = (prim < 0) | (t >= L[idx] * (1.0 - 1e-6) - eps)
        vis[idx[clear]] = True
        near = ~clear & (t - start[idx] < tol)
        start[idx[near]] = t[near] + tol
        idx = idx[near]
        if not len(idx):
            break
    return vis


def direct_light(emitters, which, tracer, centers, normals, eps, *, side=None, samples=16, seed=0,
                 chunk=1 << 18):
    """(E (M, 3), var (M,)): direct irradiance at the points ``centers`` facing ``normals`` from the
    emitters ``which`` (indices), and the variance of its channel mean (from the samples' spread).

    ``tracer`` is an ``EmbreeTracer`` of the scene; ``eps`` the offset of the shadow rays' origins;
    ``side`` (M, 3) the points' unit in-plane directions into their own faces (``discs.own_side``), for the
    points on contact lines (see ``_visible``).
    """
    M = len(centers)
    E = np.zeros((M, 3))
    var = np.zeros(M)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7_000]))
    x_all = np.asarray(centers, np.float64)
    n_all = np.asarray(normals, np.float64)
    s_all = np.zeros_like(n_all) if side is None else np.asarray(side, np.float64)
    for i in which:
        e = emitters[i]
        K = 1
        if isinstance(e, AreaEmitter) or (isinstance(e, SunEmitter) and e.cos_max < 1.0 - 1e-12):
            K = max(1, int(samples))
        step = max(1, chunk // K)
        for s in range(0, M, step):
            f = _light_samples(e, rng, x_all[s:s + step], n_all[s:s + step], s_all[s:s + step], K, tracer, eps)  # (m, K, 3)
            E[s:s + step] += f.mean(axis=1)
            if K > 1:
                var[s:s + step] += f.mean(axis=2).var(axis=1, ddof=1) / K
    return E, var


def _light_samples(e, rng, x, n, side, K, tracer, eps):
    m = len(x)
    xr = np.repeat(x, K, axis=0)
    nr = np.repeat(n, K, axis=0)
    sr = np.repeat(side, K, axis=0)
    if isinstance(e, AreaEmitter):
        L = e.light
        uv = _grid(rng, m, K).reshape(-1, 2)
        if L.shape in ("DISK", "ELLIPSE"):
            rad, phi = np.sqrt(uv[:, 0]), 2.0 * np.pi * uv[:, 1]
            a, b = rad * np.cos(phi), rad * np.sin(phi)
        else:
            a, b = 2.0 * uv[:, 0] - 1.0, 2.0 * uv[:, 1] - 1.0
        y = np.asarray(L.position) + a[:, None] * np.asarray(L.axis_u) + b[:, None] * np.asarray(L.axis_v)
        nl = S.normalize(np.asarray(L.normal, dtype=np.float64))
        w = y - xr
        d2 = np.einsum("ij,ij->i", w, w)
        dist = np.sqrt(d2)
        u = w / np.maximum(dist, 1e-300)[:, None]
        cx = np.einsum("ij,ij->i", u, nr)
        cy = -(u @ nl)
        g = np.where((cx > 0) & (cy > 0), cx * cy / np.maximum(d2, 1e-300), 0.0)
        val = g[:, None] * (e.power / np.pi)[None, :]  # radiance P / (pi A), times A for the uniform pdf
        ok = g > 0
        vis = np.zeros(len(g), bool)
        vis[ok] = _visible(tracer, xr[ok], nr[ok], y[ok], dist[ok], eps, sr[ok])
    elif isinstance(e, SunEmitter):
        axis = S.normalize(np.asarray(e.light.direction, dtype=np.float64))
        if K > 1:
            uv = _grid(rng, m, K).reshape(-1, 2)
            z = e.cos_max + (1.0 - e.cos_max) * uv[:, 0]
            phi = 2.0 * np.pi * uv[:, 1]
            sz = np.sqrt(np.maximum(1.0 - z * z, 0.0))
            t, b = S.orthonormal_basis(axis)
            d = z[:, None] * axis + (sz * np.cos(phi))[:, None] * t + (sz * np.sin(phi))[:, None] * b
            norm = 0.5 * (1.0 + e.cos_max)
        else:
            d = np.broadcast_to(axis, (m * K, 3))
            norm = 1.0
        cx = -np.einsum("ij,ij->i", d, nr)
        g = np.maximum(cx, 0.0) / norm
        val = g[:, None] * np.asarray(e.light.strength, dtype=np.float64)[None, :]
        ok = g > 0
        vis = np.zeros(len(g), bool)
        vis[ok] = _visible(tracer, xr[ok], nr[ok], -d[ok], np.full(int(ok.sum()), np.inf), eps, sr[ok])
    else:  # point or spot of radius 0
        pos = np.asarray(e.light.position, dtype=np.float64)
        w = pos - xr
        d2 = np.einsum("ij,ij->i", w, w)
        dist = np.sqrt(d2)
        u = w / np.maximum(dist, 1e-300)[:, None]
        cx = np.einsum("ij,ij->i", u, nr)
        I = np.asarray(e.light.power, dtype=np.float64) / (4.0 * np.pi)
        mask = np.ones(len(u))
        if isinstance(e, SpotEmitter):
            axis = S.normalize(np.asarray(e.light.direction, dtype=np.float64))
            mask = e._mask(-(u @ axis))
        g = np.where(cx > 0, cx * mask / np.maximum(d2, 1e-300), 0.0)
        val = g[:, None] * I[None, :]
        ok = g > 0
        vis = np.zeros(len(g), bool)
        vis[ok] = _visible(tracer, xr[ok], nr[ok], np.broadcast_to(pos, (int(ok.sum()), 3)), dist[ok], eps,
                            sr[ok])
    return (val * vis[:, None]).reshape(m, K, 3)
