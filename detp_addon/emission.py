# SPDX-License-Identifier: GPL-3.0-or-later
"""Photon emission from the scene's lights, in proportion to their power.

Every emitter knows its total emitted power (RGB, watts) and draws photons
whose powers add up, in expectation, to that total. The conventions are
Cycles' (see docs/reference.md and the tests against Cycles):

- point / spot: radiant intensity I = P / (4 pi); a spot is a point light cut
  to its cone with Cycles' smoothstep blend (no cosine factor);
- sphere (point with radius, soft falloff off): uniform radiance P / (4 pi^2 R^2) over the sphere, seen
  from outside and from inside, as Cycles' sphere light (PointEmitter); a spot with a radius and soft
  falloff off is that sphere, its light cut by the cone where the receiver is outside it and not inside,
  as Cycles' (SpotEmitter);
- soft falloff on (Cycles' default for a point or spot with a radius): a disc of
  that radius facing the receiver, E = I cos / (d^2 + R^2) where the disc is above the receiver's horizon.
  A point light's photons leave its centre and take Cycles' irradiance at their first hit
  (PointEmitter, soft_falloff_factor). A spot's the same, each disc point's light cut by the cone's mask of
  its direction to the receiver, as Cycles' (SpotEmitter);
- sun: irradiance ``strength`` on a surface facing it, over a cone of
  directions of its angular diameter;
- area: one-sided Lambertian, total power P (``normalize``) or P * area;
- emissive triangles: radiance L on both sides, total 2 pi L A; a textured L is read at each photon's
  point (see MeshEmitter);
- world: uniform radiance L from every direction, entering through a disc
  tangent to the scene's bounding sphere.

Portals (Cycles' light portals, scene.Portal): where a scene has them, the sun's and the world's photons are
split in two exact parts (PortalSunEmitter, PortalWorldEmitter; docs/portals.md):

- the portal part: a point uniform on a portal, a direction of the light's own distribution that passes the
  portal inward, the power the light brings there along it (sun: strength x cos x A over the pick's
  probability; world: pi L A for a cosine-weighted direction), kept only where nothing (geometry, or another
  portal crossed first) lies behind the point towards the light (a shadow ray, photons.py: ``clear``);
- the rest: the usual photons from the scene's disc, each of whose first segment ends where it first crosses a
  portal inward before any geometry (that light is the portal part's).

Together they are the light's photons, whatever the portals cover: an opening with no portal still gets its
light from the rest, only more noisily. RESIDUAL_SHARE of the light's photons are the rest's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import sampling as S
from .scene import AreaLight, PointLight, Scene, SpotLight, SunLight
from .textures import barycentric


@dataclass
class Bounds:
    center: np.ndarray
    radius: float


def scene_bounds(scene: Scene) -> Bounds:
    lo, hi = scene.bounds()
    center = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3) * 1.01
    return Bounds(center, radius)


class Emitter:
    """Base: ``power`` is the total emitted RGB power; ``sample`` draws k photons."""

    name = "emitter"
    power: np.ndarray

    @property
    def scalar_power(self) -> float:
        return float(np.mean(self.power))

    #: the radius R of a soft-falloff light, whose photons leave its centre and are weighed at their first hit
    #: by one sample of Cycles' disc facing it (photons.PhotonTracer._soft_weights); 0 for every other emitter
    centre_soft = 0.0

    def sample(self, rng, k, n_total):
        """k photons (origins, directions, powers) of a run drawing n_total from this emitter."""
        raise NotImplementedError


class PointEmitter(Emitter):
    """A point light; with a radius, Cycles' sphere light, or with soft falloff its disc facing the receiver.

    - Sphere (radius R, soft falloff off): Cycles gives it radiance L = P / (4 pi^2 R^2) seen from outside
      (the sphere's solid angle) and from inside (every direction, up to the sphere). So it emits, Lambertian,
      outward from its surface (power P) and inward from its surface (power P), an inward photon ending
      where its chord meets the sphere again (``sample``'s fourth array: the chord, inf for the others).
      A side with no scene geometry is left out (no photon of it could reach any), so a sphere that encloses
      the baked objects emits inward only, and one clear of every triangle's box outward only.
    - Soft falloff (radius R): Cycles' disc of radius R at the light, facing the receiving point x, of the
      same radiance L: E(x) = L x integral over the disc of V cos_x+ cos_y / s^2. Photons leave the light's
      centre uniformly (power P) and take, at their first hit x (distance t, cos a to its surface), one
      sample of that E over the point light's I cos a / t^2 (photons.py, ``soft_sample_factor``): a point y
      of the disc drawn with density ~ 1 / s^4 (``disc_uv``), whose weight is then
      V(x, y) [n . (y - x)]+ t / ((t^2 + R^2) cos a), V a shadow ray from x to y. Unbiased for any R, a
      radius that encloses the baked objects included (the old emulation's photons, from a disc facing each
      photon's direction, missed a scene smaller than the disc), and its shadows are the disc's.
    """

    name = "point"
    def __init__(self, light: PointLight, triangles=None):
        self.light = light
        p = np.asarray(light.power, dtype=np.float64)
        R = float(light.radius)
        self.centre_soft = R if (light.soft_falloff and R > 0) else 0.0
        self.sphere = R > 0 and not light.soft_falloff
        self.outward, self.inward = True, False
        if self.sphere and triangles is not None and len(triangles):
            c = np.asarray(light.position, dtype=np.float64)
            tri = np.asarray(triangles, dtype=np.float64)
            # Some triangle reaches outside the sphere iff one of its vertices does (the ball is convex);
            # some triangle may reach inside if its box does (conservative: an inward photon that finds
            # nothing only costs its trace).
            self.outward = bool((np.linalg.norm(tri - c, axis=2) > R).any())
            lo, hi = tri.min(axis=1), tri.max(axis=1)
            gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)
            self.inward = bool((np.einsum("ij,ij->i", gap, gap) < R * R).any())
            if not (self.outward or self.inward):
                self.outward = True
        self.power = p * (int(self.outward) + int(self.inward))

    def sample(self, rng, k, n_total):
        pos = np.asarray(self.light.position, dtype=np.float64)
        R = float(self.light.radius)
        tmax = None
        if self.sphere:
            nrm = S.uniform_sphere(rng, k)
            o = pos + R * nrm
            d = S.cosine_hemisphere(rng, nrm)
            if self.inward:
                cos_out = np.einsum("ij,ij->i", d, nrm)
                inward = (rng.random(k) < 0.5) if self.outward else np.ones(k, bool)
                # Cosine-weighted about -nrm: the mirror image through the tangent plane.
                d = np.where(inward[:, None], d - 2.0 * cos_out[:, None] * nrm, d)
                tmax = np.where(inward, 2.0 * R * cos_out, np.inf)
        else:
            o = np.broadcast_to(pos, (k, 3)).copy()
            d = S.uniform_sphere(rng, k)
        phi = np.broadcast_to(self.power / n_total, (k, 3)).copy()
        if self.centre_soft > 0:
            # The point of the disc each photon's first hit looks at (photons.py: its soft-falloff weight).
            return o, d, phi, {"disc_uv": rng.random((k, 2))}
        return (o, d, phi) if tmax is None else (o, d, phi, {"tmax": tmax})


_GL_X, _GL_W = np.polynomial.legendre.leggauss(48)
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W  # on [0, 1]


def soft_falloff_irradiance(dist, cos_a, R):
    """Cycles' soft-falloff point light of radius R at distance ``dist`` from a point whose normal makes the
    angle a with the direction to the light: E / I, I = P / (4 pi) (the disc of radius R facing the point,
    radiance I / (pi R^2), cut by the point's horizon).

    With the disc's polar coordinates (rho R, phi) and B = rho R sin a, A = dist cos a, the integrand is
    max(A + B cos phi, 0) dist / s^4, s^2 = dist^2 + rho^2 R^2; its mean over phi is closed form (A where the
    disc ring is above the horizon, 0 where below, (A acos(-A/B) + sqrt(B^2 - A^2)) / pi where cut), and
    rho is integrated by 48-point Gauss-Legendre. Wholly above the horizon (A >= R sin a) it is
    cos a / (dist^2 + R^2), exactly."""
    dist = np.asarray(dist, dtype=np.float64)
    cos_a = np.clip(np.asarray(cos_a, dtype=np.float64), -1.0, 1.0)
    sin_a = np.sqrt(np.maximum(1.0 - cos_a * cos_a, 0.0))
    A = dist * cos_a
    out = np.where(cos_a > 0, cos_a / (dist * dist + R * R), 0.0)
    cut = A < R * sin_a
    if cut.any() and R > 0:
        Ac, sc, dc = A[cut][:, None], sin_a[cut][:, None], dist[cut][:, None]
        rho = _GL_X[None, :]
        B = rho * R * sc
        with np.errstate(invalid="ignore", divide="ignore"):
            mid = (Ac * np.arccos(np.clip(-Ac / np.maximum(B, 1e-300), -1.0, 1.0))
                   + np.sqrt(np.maximum(B * B - Ac * Ac, 0.0))) / np.pi
        ring = np.where(Ac >= B, Ac, np.where(Ac <= -B, 0.0, mid))
        s2 = dc * dc + (rho * R) ** 2
        out[cut] = (_GL_W[None, :] * 2.0 * rho * ring * dc / (s2 * s2)).sum(axis=1)
    return out


def soft_disc_points(c, d, t, R, uv):
    """Points y (K, 3) of the soft-falloff discs (centre c, radius R, facing x = c + t d) drawn from ``uv``
    (K, 2) with density ~ 1 / s^4 over the disc (s = |y - x|): rho^2 = (1 / q - t^2) / R^2,
    q = 1 / t^2 - u0 (1 / t^2 - 1 / (t^2 + R^2)), phi = 2 pi u1."""
    t2 = t * t
    q = 1.0 / t2 - uv[:, 0] * (1.0 / t2 - 1.0 / (t2 + R * R))
    rho = np.sqrt(np.clip((1.0 / q - t2) / (R * R), 0.0, 1.0))
    ph = 2.0 * np.pi * uv[:, 1]
    e1, e2 = S.orthonormal_basis(d)
    return c + (R * rho * np.cos(ph))[:, None] * e1 + (R * rho * np.sin(ph))[:, None] * e2


def soft_sample_factor(x, y, n, t, cos_a, R):
    """One sample's weight of a centre photon at its first hit x (``soft_disc_points``' y, the hit's normal
    n facing the light, distance t, cos a = |d . n|): [n . (y - x)]+ t / ((t^2 + R^2) max(cos a, 1e-2)),
    visibility left to the caller. Its mean over y is ``soft_falloff_factor``."""
    up = np.maximum(np.einsum("ij,ij->i", y - x, n), 0.0)
    return up * t / ((t * t + R * R) * np.maximum(np.abs(cos_a), 1e-2))


def soft_falloff_factor(dist, cos_a, R):
    """A centre photon's weight at its first hit (distance ``dist``, cos a = |d . n|): Cycles' soft-falloff
    irradiance over the point light's I cos a / dist^2 (``soft_falloff_irradiance``). For cos a under 1e-2
    the point light's density is taken at 1e-2: a grazing photon does not get an unbounded weight."""
    dist = np.asarray(dist, dtype=np.float64)
    c = np.maximum(np.abs(np.asarray(cos_a, dtype=np.float64)), 1e-2)
    return soft_falloff_irradiance(dist, np.abs(cos_a), R) * dist * dist / c


class SpotEmitter(Emitter):
    name = "spot"

    def __init__(self, light: SpotLight, triangles=None):
        self.light = light
        self.cos_half = float(np.cos(min(light.spot_size, np.pi) / 2.0))
        self.smooth = (1.0 - self.cos_half) * float(np.clip(light.blend, 0.0, 1.0))
        intensity = np.asarray(light.power, dtype=np.float64) / (4.0 * np.pi)
        omega = 2.0 * np.pi * (1.0 - self.cos_half)
        z = np.linspace(self.cos_half, 1.0, 4097)
        mean_mask = float(np.mean(self._mask(z)))
        self._i_omega = intensity * omega
        self.power = intensity * omega * mean_mask
        # Soft falloff (radius R): Cycles' spot is its point light's disc of radius R at the light facing the
        # receiving point x, each of the disc's points y cut by the cone's mask of the direction from y to x
        # (kernel/light/spot.h, not is_sphere). Photons leave the centre as the point light's do (``centre_soft``:
        # one disc point y per photon at its first hit, photons.py), times the mask of (x - y) (``soft_mask``).
        # The direction to x is within atan(R / d) of that from y, so only the cone of half-angle
        # half + atan(R / d_min) (d_min: the nearest triangle's box) can be lit: the photons fill it uniformly.
        # (Before, photons left a disc facing each photon's direction into the cone only: a radius enclosing
        # the 2 m box read 0.19-0.23 of Cycles.)
        if light.radius > 0 and light.soft_falloff:
            R = float(light.radius)
            self.centre_soft = R
            d_min = 0.0
            if triangles is not None and len(triangles):
                c = np.asarray(light.position, dtype=np.float64)
                tri = np.asarray(triangles, dtype=np.float64)
                gap = np.maximum(np.maximum(tri.min(axis=1) - c, c - tri.max(axis=1)), 0.0)
                d_min = float(np.sqrt(np.einsum("ij,ij->i", gap, gap).min()))
            half = min(float(light.spot_size), np.pi) / 2.0
            beta = min(np.pi, half + (np.arctan(R / d_min) if d_min > 0 else np.pi / 2))
            self.cos_emit = float(np.cos(beta))
            self.power = intensity * 2.0 * np.pi * (1.0 - self.cos_emit)
        # A radius without soft falloff: Cycles' spot is its point light's sphere (uniform radiance
        # P / (4 pi^2 R^2)) whose light is cut by the cone where the receiver is outside the sphere (the mask
        # of the direction from the sphere's point to it) and not inside (kernel/light/spot.h, is_sphere): the
        # point light's sphere photons, the outward ones weighted by the mask of their direction, the inward
        # ones (receivers inside) not.
        self.sphere = None
        if light.radius > 0 and not light.soft_falloff:
            self.sphere = PointEmitter(PointLight(np.asarray(light.position, dtype=np.float64),
                                                  np.asarray(light.power, dtype=np.float64), float(light.radius)),
                                       triangles)
            self.power = (self.power if self.sphere.outward else 0.0) + (
                np.asarray(light.power, dtype=np.float64) if self.sphere.inward else 0.0)

    def _mask(self, cos_theta):
        if self.smooth <= 0:
            return (cos_theta > self.cos_half).astype(np.float64)
        return S.smoothstep((cos_theta - self.cos_half) / self.smooth)

    def sample(self, rng, k, n_total):
        axis = S.normalize(np.asarray(self.light.direction, dtype=np.float64))
        if self.sphere is not None:
            o, d, phi, *extra = self.sphere.sample(rng, k, n_total)
            inward = np.isfinite(extra[0]["tmax"]) if extra else np.zeros(k, bool)
            phi = phi * np.where(inward, 1.0, self._mask(d @ axis))[:, None]
            return (o, d, phi, *extra)
        pos = np.asarray(self.light.position, dtype=np.float64)
        o = np.broadcast_to(pos, (k, 3)).copy()
        if self.centre_soft > 0:
            d = S.uniform_cone(rng, axis, self.cos_emit, k)
            phi = np.broadcast_to(self.power / n_total, (k, 3)).copy()
            return o, d, phi, {"disc_uv": rng.random((k, 2))}
        d = S.uniform_cone(rng, axis, self.cos_half, k)
        w = self._mask(d @ axis)
        return o, d, w[:, None] * (self._i_omega / n_total)

    def soft_mask(self, x, y):
        """(K,) the cone's mask of the directions from the soft-falloff disc's points y to the points x."""
        axis = S.normalize(np.asarray(self.light.direction, dtype=np.float64))
        u = x - y
        return self._mask((u @ axis) / np.maximum(np.linalg.norm(u, axis=1), 1e-300))


class SunEmitter(Emitter):
    name = "sun"

    def __init__(self, light: SunLight, bounds: Bounds):
        self.light = light
        self.bounds = bounds
        self.cos_max = float(np.cos(min(light.angle, np.pi) / 2.0))
        area = np.pi * bounds.radius ** 2
        # With an angle, each photon starts on a disc facing its own direction, so every direction of the
        # cone covers the whole scene (a disc facing the axis misses the scene's rim for the tilted ones).
        # The radiance is strength / (cone solid angle x mean of d.axis): a photon carries strength x area /
        # mean(d.axis) / N, and a surface gets strength x mean(d.n) / mean(d.axis).
        norm = 0.5 * (1.0 + self.cos_max) if self.cos_max < 1.0 - 1e-12 else 1.0
        self.power = np.asarray(light.strength, dtype=np.float64) * area / norm

    def sample(self, rng, k, n_total):
        axis = S.normalize(np.asarray(self.light.direction, dtype=np.float64))
        R = self.bounds.radius
        xy = S.uniform_disk(rng, k) * R
        if self.cos_max < 1.0 - 1e-12:
            d = S.uniform_cone(rng, axis, self.cos_max, k)
            t, b = S.orthonormal_basis(d)
        else:
            d = np.broadcast_to(axis, (k, 3)).copy()
            t, b = S.orthonormal_basis(axis)
        o = self.bounds.center - 2.0 * R * d + xy[:, :1] * t + xy[:, 1:2] * b
        return o, d, np.broadcast_to(self.power / n_total, (k, 3)).copy()


class AreaEmitter(Emitter):
    name = "area"

    def __init__(self, light: AreaLight, normalize_power: bool = True):
        self.light = light
        p = np.asarray(light.power, dtype=np.float64)
        self.power = p if normalize_power else p * light.area

    def sample(self, rng, k, n_total):
        L = self.light
        if L.shape in ("DISK", "ELLIPSE"):
            uv = S.uniform_disk(rng, k)
        else:
            uv = rng.uniform(-1.0, 1.0, (k, 2))
        o = np.asarray(L.position) + uv[:, :1] * np.asarray(L.axis_u) + uv[:, 1:2] * np.asarray(L.axis_v)
        nrm = np.broadcast_to(S.normalize(np.asarray(L.normal, dtype=np.float64)), (k, 3))
        d = S.cosine_hemisphere(rng, nrm)
        return o, d, np.broadcast_to(self.power / n_total, (k, 3)).copy()


class MeshEmitter(Emitter):
    """All emissive triangles together, each picked in proportion to its power."""

    name = "emissive surfaces"

    def __init__(self, triangles, emission, normals, areas, surfaces=None, bounds: Bounds | None = None):
        sel = (emission.max(axis=1) > 0) & (areas > 0)
        # Photons leave from just off their triangle, on the side they head to, so the first intersection
        # does not find the emitting triangle itself at t ~ 0 (the tracer's own offset, photons.py).
        R = bounds.radius if bounds is not None else float(np.abs(triangles).max(initial=1.0))
        self.offset = 1e-6 * max(R, 1.0) + 1e-5 * R
        self.index = np.nonzero(sel)[0]
        self.tris = triangles[sel]
        self.normals = normals[sel]
        self.tri_power = 2.0 * np.pi * emission[sel] * areas[sel, None]
        self.surfaces = None
        pick = self.tri_power
        if surfaces is not None and surfaces.varying("emission")[sel].any():
            # Textured emission: a triangle is picked in proportion to its area times its mean radiance (from
            # a quadrature rule) plus a tenth of its flat value (the image means: positive wherever the
            # material emits at all, so no emitting texel is left out), and each photon carries its point's
            # radiance over that choice's density: unbiased, whatever the quadrature missed.
            self.surfaces = surfaces
            self.varying = surfaces.varying("emission")[sel]
            q = surfaces.triangle_means("emission", triangles)[sel]
            q = np.where(self.varying[:, None], np.maximum(q, 0.0), emission[sel])
            self.tri_power = 2.0 * np.pi * q * areas[sel, None]
            pick = 2.0 * np.pi * (q + 0.1 * emission[sel]) * areas[sel, None]
            self.areas = areas[sel]
        self.power = self.tri_power.sum(axis=0)
        s = pick.mean(axis=1)
        self.prob = s / s.sum() if s.sum() > 0 else s
        self.cdf = np.cumsum(self.prob)
        self.flat_power = 2.0 * np.pi * emission[sel] * areas[sel, None]

    def sample(self, rng, k, n_total):
        idx = np.minimum(np.searchsorted(self.cdf, rng.random(k) * self.cdf[-1], side="right"), len(self.cdf) - 1)
        o = S.uniform_triangle(rng, self.tris[idx])
        side = np.where(rng.random(k) < 0.5, 1.0, -1.0)
        nrm = self.normals[idx] * side[:, None]
        d = S.cosine_hemisphere(rng, nrm)
        if self.surfaces is None:
            o = o + self.offset * nrm
            power = self.tri_power[idx] / (self.prob[idx, None] * n_total)
        else:
            L = self.flat_power[idx] / (2.0 * np.pi * self.areas[idx, None])
            v = self.varying[idx]
            if v.any():
                L[v] = self.surfaces.evaluate("emission", self.index[idx[v]], barycentric(self.tris[idx[v]], o[v]))
            power = 2.0 * np.pi * np.maximum(L, 0.0) * self.areas[idx, None] / (self.prob[idx, None] * n_total)
            o = o + self.offset * nrm
        return o, d, power


class WorldEmitter(Emitter):
    name = "world"

    def __init__(self, radiance, bounds: Bounds):
        self.radiance = np.asarray(radiance, dtype=np.float64)
        self.bounds = bounds
        R = bounds.radius
        self.power = self.radiance * 4.0 * np.pi * np.pi * R * R

    def sample(self, rng, k, n_total):
        R = self.bounds.radius
        d = S.uniform_sphere(rng, k)
        t, b = S.orthonormal_basis(d)
        xy = S.uniform_disk(rng, k) * R
        o = self.bounds.center - 2.0 * R * d + xy[:, :1] * t + xy[:, 1:2] * b
        return o, d, np.broadcast_to(self.power / n_total, (k, 3)).copy()


#: the share of a portal-split sun's or world's photons emitted the usual way (over the scene's disc)
RESIDUAL_SHARE = 0.125


class PortalSet:
    """The scene's portals as arrays: points on them, and where rays cross them going in."""

    def __init__(self, portals):
        f = lambda k: np.array([np.asarray(getattr(p, k), dtype=np.float64) for p in portals]).reshape(-1, 3)
        self.c, self.u, self.v = f("position"), f("axis_u"), f("axis_v")
        self.n = S.normalize(f("normal"))
        self.round = np.array([p.shape in ("DISK", "ELLIPSE") for p in portals], dtype=bool)
        self.area = np.array([p.area for p in portals], dtype=np.float64)
        self.names = [p.name for p in portals]
        # The dual basis of (u, v) in the portal's plane: a = (x - c) . du, b = (x - c) . dv for x = c + a u + b v.
        uu, uv, vv = (np.einsum("ij,ij->i", a, b) for a, b in ((self.u, self.u), (self.u, self.v), (self.v, self.v)))
        det = uu * vv - uv * uv
        det = np.where(det > 0, det, np.inf)
        self.du = (vv / det)[:, None] * self.u - (uv / det)[:, None] * self.v
        self.dv = (uu / det)[:, None] * self.v - (uv / det)[:, None] * self.u

    def __len__(self):
        return len(self.c)

    def points(self, idx, uv):
        """Points uniform on portals ``idx`` from uniform ``uv`` (k, 2)."""
        rect_a, rect_b = 2.0 * uv[:, 0] - 1.0, 2.0 * uv[:, 1] - 1.0
        r, ph = np.sqrt(uv[:, 0]), 2.0 * np.pi * uv[:, 1]
        rd = self.round[idx]
        a = np.where(rd, r * np.cos(ph), rect_a)
        b = np.where(rd, r * np.sin(ph), rect_b)
        return self.c[idx] + a[:, None] * self.u[idx] + b[:, None] * self.v[idx]

    def crossings(self, o, d):
        """(P, k) the ray parameter s where o + s d crosses each portal going in (d . n > 0), inf where not."""
        out = np.full((len(self), len(o)), np.inf)
        for p in range(len(self)):
            dn = d @ self.n[p]
            go = dn > 1e-12
            if not go.any():
                continue
            s = np.where(go, ((self.c[p] - o) @ self.n[p]) / np.where(go, dn, 1.0), np.inf)
            x = o + np.where(go, s, 0.0)[:, None] * d - self.c[p]
            a, b = x @ self.du[p], x @ self.dv[p]
            inside = (a * a + b * b <= 1.0) if self.round[p] else ((np.abs(a) <= 1.0) & (np.abs(b) <= 1.0))
            out[p] = np.where(go & inside, s, np.inf)
        return out

    def first_crossing(self, o, d):
        """(k,) the smallest s > 0 at which o + s d crosses a portal going in; inf where none."""
        s = self.crossings(o, d)
        s = np.where(s > 0, s, np.inf)
        return s.min(axis=0) if len(self) else np.full(len(o), np.inf)

    def owns(self, idx, x, d, tol):
        """(k,) bool: the rays through x (on portals ``idx``) along d cross no other portal going in before x
        (ties within ``tol``, as coplanar overlapping portals give, go to the lower index), so each ray from
        outside is the portal part's once."""
        s = self.crossings(x, d)
        ok = np.ones(len(x), dtype=bool)
        for q in range(len(self)):
            other = idx != q
            before = (s[q] < -tol) | ((np.abs(s[q]) <= tol) & (q < idx))
            ok &= ~(other & before)
        return ok


def _cone_dirs(axis, cos_max, uv):
    """Directions uniform in the cone (half-angle acos cos_max about unit axis) from uniform ``uv`` (k, 2)."""
    z = cos_max + (1.0 - cos_max) * uv[:, 0]
    ph = 2.0 * np.pi * uv[:, 1]
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    t, b = S.orthonormal_basis(np.broadcast_to(axis, (len(uv), 3)))
    return (s * np.cos(ph))[:, None] * t + (s * np.sin(ph))[:, None] * b + z[:, None] * axis


def _disc_origins(bounds, d, uv):
    """Origins on the disc of the scene's bounding sphere facing each d (the sun's and world's photons)."""
    R = bounds.radius
    r, ph = np.sqrt(uv[:, 0]) * R, 2.0 * np.pi * uv[:, 1]
    t, b = S.orthonormal_basis(d)
    return bounds.center - 2.0 * R * d + (r * np.cos(ph))[:, None] * t + (r * np.sin(ph))[:, None] * b


class _PortalSplit:
    """What the portal-split sun and world share: the portal pick, the residual share, the offset off the
    portal (the tracer's epsilon: a photon starts that far inside, and its shadow ray back to the light
    starts there too, so the two parts meet exactly where the rest's first segments end)."""

    def _split_init(self, portals: PortalSet, pick, bounds):
        self.portals = portals
        self.pick_prob = pick / pick.sum()
        self.pick_cdf = np.cumsum(self.pick_prob)
        R = bounds.radius
        self.offset = 1e-6 * max(R, 1.0) + 1e-5 * R
        self.residual = RESIDUAL_SHARE

    def _pick(self, u):
        return np.minimum(np.searchsorted(self.pick_cdf, u * self.pick_cdf[-1], side="right"), len(self.pick_cdf) - 1)

    def _assemble(self, resid, x, idx, d, wA, oB, wB, n_total):
        """(o, d, phi, extra) of a batch: portal photons (o on the portal, ``clear`` to be shadow-rayed back to
        the light) and the rest (from the disc, their first segment ending at the first portal they cross)."""
        ok = self.portals.owns(idx, x, d, self.offset)
        wA = np.where(ok, wA, 0.0)
        oA = x + self.offset * d
        o = np.where(resid[:, None], oB, oA)
        tB = self.portals.first_crossing(oB, d) + self.offset
        tmax = np.where(resid, tB, np.inf)
        scale = np.where(resid, wB / (n_total * self.residual), wA / (n_total * (1.0 - self.residual)))
        phi = scale[:, None] * self.colour[None, :]
        return o, d, phi, {"tmax": tmax, "clear": ~resid & (wA > 0)}


class PortalSunEmitter(SunEmitter, _PortalSplit):
    """A sun whose photons start on the scene's portals (and RESIDUAL_SHARE of them on the disc: the module
    doc). A portal photon: portal p picked with probability ~ A_p max over the sun's cone of d . n_p, a
    point uniform on it, a direction uniform in the cone; it carries strength / norm x (d . n_p)+ x A_p /
    P(p) (norm as SunEmitter's), the sun's radiance times the portal's projected area over the pdf."""

    def __init__(self, light: SunLight, bounds: Bounds, portals: PortalSet):
        super().__init__(light, bounds)
        axis = S.normalize(np.asarray(light.direction, dtype=np.float64))
        half = float(np.arccos(np.clip(self.cos_max, -1.0, 1.0)))
        ang = np.arccos(np.clip(portals.n @ axis, -1.0, 1.0))
        best = np.cos(np.clip(ang - half, 0.0, np.pi))  # the largest d . n over the cone
        pick = portals.area * np.maximum(best, 0.0)
        self.usable = bool(pick.sum() > 0)
        self.disc_power = self.power
        self.norm = 0.5 * (1.0 + self.cos_max) if self.cos_max < 1.0 - 1e-12 else 1.0
        self.strength = np.asarray(light.strength, dtype=np.float64)
        if self.usable:
            self._split_init(portals, pick, bounds)
            # The photon split's power: what comes through the portals unshadowed (d . n at the axis).
            through = float((portals.area * np.maximum(portals.n @ axis, 0.0)).sum())
            self.power = self.strength * max(through, 1e-3 * float(pick.sum())) / (1.0 - self.residual)
            m = float(np.mean(self.strength))
            self.colour = self.strength / m if m > 0 else self.strength

    def sample(self, rng, k, n_total):
        if not self.usable:
            return super().sample(rng, k, n_total)
        axis = S.normalize(np.asarray(self.light.direction, dtype=np.float64))
        resid = rng.random(k) < self.residual
        idx = self._pick(rng.random(k))
        uv = rng.random((k, 2))
        if self.cos_max < 1.0 - 1e-12:
            d = _cone_dirs(axis, self.cos_max, rng.random((k, 2)))
        else:
            d = np.broadcast_to(axis, (k, 3)).copy()
        x = self.portals.points(idx, uv)
        cos = np.maximum(np.einsum("ij,ij->i", d, self.portals.n[idx]), 0.0)
        m = float(np.mean(self.strength))
        wA = m / self.norm * cos * self.portals.area[idx] / self.pick_prob[idx]
        wB = np.full(k, float(np.mean(self.disc_power)))
        return self._assemble(resid, x, idx, d, wA, _disc_origins(self.bounds, d, uv), wB, n_total)


class PortalWorldEmitter(WorldEmitter, _PortalSplit):
    """The world's photons on the scene's portals (and RESIDUAL_SHARE of them on the disc: the module doc). A
    portal photon: portal p picked in proportion to its area, a point uniform on it, a cosine-weighted
    direction into its inward hemisphere; it carries pi L A (A: all portals' area), the uniform radiance L
    times cos over the pdf cos / (pi A)."""

    def __init__(self, radiance, bounds: Bounds, portals: PortalSet):
        super().__init__(radiance, bounds)
        self.usable = True
        self.disc_power = self.power
        self._split_init(portals, portals.area.copy(), bounds)
        self.power = self.radiance * np.pi * float(portals.area.sum()) / (1.0 - self.residual)
        m = float(np.mean(self.radiance))
        self.colour = self.radiance / m if m > 0 else self.radiance

    def sample(self, rng, k, n_total):
        resid = rng.random(k) < self.residual
        idx = self._pick(rng.random(k))
        uv = rng.random((k, 2))
        w2 = rng.random((k, 2))
        # The portal part: cosine-weighted about the portal's inward normal; the rest: uniform on the sphere.
        r, ph = np.sqrt(w2[:, 0]), 2.0 * np.pi * w2[:, 1]
        n = self.portals.n[idx]
        t, b = S.orthonormal_basis(n)
        dA = (r * np.cos(ph))[:, None] * t + (r * np.sin(ph))[:, None] * b + np.sqrt(np.maximum(1.0 - r * r, 0.0))[:, None] * n
        z = 2.0 * w2[:, 0] - 1.0
        s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        dB = np.stack([s * np.cos(ph), s * np.sin(ph), z], axis=1)
        d = np.where(resid[:, None], dB, dA)
        x = self.portals.points(idx, uv)
        m = float(np.mean(self.radiance))
        wA = np.full(k, np.pi * m * float(self.portals.area.sum()))
        wB = np.full(k, float(np.mean(self.disc_power)))
        return self._assemble(resid, x, idx, d, wA, _disc_origins(self.bounds, d, uv), wB, n_total)



def build_emitters(scene: Scene, bounds: Bounds | None = None) -> list[Emitter]:
    """All emitters of the scene with power > 0."""
    bounds = bounds or scene_bounds(scene)
    portals = PortalSet(scene.portals) if getattr(scene, "portals", None) else None
    out: list[Emitter] = []
    for light in scene.lights:
        if isinstance(light, SpotLight):
            out.append(SpotEmitter(light, scene.triangles))
        elif isinstance(light, PointLight):
            out.append(PointEmitter(light, scene.triangles))
        elif isinstance(light, SunLight):
            sun = PortalSunEmitter(light, bounds, portals) if portals is not None else None
            out.append(sun if sun is not None and sun.usable else SunEmitter(light, bounds))
        elif isinstance(light, AreaLight):
            out.append(AreaEmitter(light, light.normalize))
        else:
            raise TypeError(f"unknown light type {type(light).__name__}")
    if len(scene.emission) and scene.emission.max(initial=0) > 0:
        mesh = MeshEmitter(scene.triangles, scene.emission, scene.face_normals, scene.areas, scene.surfaces, bounds)
        if len(mesh.tris):
            out.append(mesh)
    if scene.world.max() > 0:
        out.append(PortalWorldEmitter(scene.world, bounds, portals) if portals is not None
                   else WorldEmitter(scene.world, bounds))
    return [e for e in out if e.scalar_power > 0]
