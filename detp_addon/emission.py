# SPDX-License-Identifier: GPL-3.0-or-later
"""Photon emission from the scene's lights, in proportion to their power.

Every emitter knows its total emitted power (RGB, watts) and draws photons
whose powers add up, in expectation, to that total. The conventions are
Cycles' (see docs/reference.md and the tests against Cycles):

- point / spot: radiant intensity I = P / (4 pi); a spot is a point light cut
  to its cone with Cycles' smoothstep blend (no cosine factor);
- sphere (point with radius, soft falloff off): uniform radiance over the sphere, total P;
- soft falloff on (Cycles' default for a point or spot with a radius): a disc of
  that radius facing the receiver, E = I cos / (d^2 + R^2). Emitted from a disc
  facing each photon's direction, the photon's power is scaled by
  d^2 / (d^2 + R^2) with d its first segment's length (exact where the first
  segment ends, an approximation for discs it crosses before);
- sun: irradiance ``strength`` on a surface facing it, over a cone of
  directions of its angular diameter;
- area: one-sided Lambertian, total power P (``normalize``) or P * area;
- emissive triangles: radiance L on both sides, total 2 pi L A; a textured L is read at each photon's
  point (see MeshEmitter);
- world: uniform radiance L from every direction, entering through a disc
  tangent to the scene's bounding sphere.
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

    #: radius of a soft-falloff light (see the module doc); 0 for every other emitter
    soft_radius = 0.0

    def sample(self, rng, k, n_total):
        """k photons (origins, directions, powers) of a run drawing n_total from this emitter."""
        raise NotImplementedError


def _facing_disc(rng, pos, d, radius):
    """Points on discs of ``radius`` centred at pos, facing the directions d."""
    t, b = S.orthonormal_basis(d)
    xy = S.uniform_disk(rng, len(d)) * radius
    return pos + xy[:, :1] * t + xy[:, 1:2] * b


class PointEmitter(Emitter):
    name = "point"

    def __init__(self, light: PointLight):
        self.light = light
        self.power = np.asarray(light.power, dtype=np.float64)
        self.soft_radius = light.radius if light.soft_falloff else 0.0

    def sample(self, rng, k, n_total):
        pos = np.asarray(self.light.position, dtype=np.float64)
        if self.soft_radius > 0:
            d = S.uniform_sphere(rng, k)
            o = _facing_disc(rng, pos, d, self.soft_radius)
        elif self.light.radius > 0:
            nrm = S.uniform_sphere(rng, k)
            o = pos + self.light.radius * nrm
            d = S.cosine_hemisphere(rng, nrm)
        else:
            o = np.broadcast_to(pos, (k, 3)).copy()
            d = S.uniform_sphere(rng, k)
        return o, d, np.broadcast_to(self.power / n_total, (k, 3)).copy()


class SpotEmitter(Emitter):
    name = "spot"

    def __init__(self, light: SpotLight):
        self.light = light
        self.cos_half = float(np.cos(min(light.spot_size, np.pi) / 2.0))
        self.smooth = (1.0 - self.cos_half) * float(np.clip(light.blend, 0.0, 1.0))
        intensity = np.asarray(light.power, dtype=np.float64) / (4.0 * np.pi)
        omega = 2.0 * np.pi * (1.0 - self.cos_half)
        z = np.linspace(self.cos_half, 1.0, 4097)
        mean_mask = float(np.mean(self._mask(z)))
        self._i_omega = intensity * omega
        self.power = intensity * omega * mean_mask
        self.soft_radius = light.radius if light.soft_falloff else 0.0

    def _mask(self, cos_theta):
        if self.smooth <= 0:
            return (cos_theta > self.cos_half).astype(np.float64)
        return S.smoothstep((cos_theta - self.cos_half) / self.smooth)

    def sample(self, rng, k, n_total):
        axis = S.normalize(np.asarray(self.light.direction, dtype=np.float64))
        d = S.uniform_cone(rng, axis, self.cos_half, k)
        pos = np.asarray(self.light.position, dtype=np.float64)
        if self.soft_radius > 0:
            o = _facing_disc(rng, pos, d, self.soft_radius)
        elif self.light.radius > 0:
            # A spot with a radius emits from a disc facing its axis (Cycles' spot is a disc light).
            t, b = S.orthonormal_basis(axis)
            xy = S.uniform_disk(rng, k) * self.light.radius
            o = pos + xy[:, :1] * t + xy[:, 1:2] * b
        else:
            o = np.broadcast_to(pos, (k, 3)).copy()
        w = self._mask(d @ axis)
        return o, d, w[:, None] * (self._i_omega / n_total)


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


def build_emitters(scene: Scene, bounds: Bounds | None = None) -> list[Emitter]:
    """All emitters of the scene with power > 0."""
    bounds = bounds or scene_bounds(scene)
    out: list[Emitter] = []
    for light in scene.lights:
        if isinstance(light, SpotLight):
            out.append(SpotEmitter(light))
        elif isinstance(light, PointLight):
            out.append(PointEmitter(light))
        elif isinstance(light, SunLight):
            out.append(SunEmitter(light, bounds))
        elif isinstance(light, AreaLight):
            out.append(AreaEmitter(light, light.normalize))
        else:
            raise TypeError(f"unknown light type {type(light).__name__}")
    if len(scene.emission) and scene.emission.max(initial=0) > 0:
        mesh = MeshEmitter(scene.triangles, scene.emission, scene.face_normals, scene.areas, scene.surfaces, bounds)
        if len(mesh.tris):
            out.append(mesh)
    if scene.world.max() > 0:
        out.append(WorldEmitter(scene.world, bounds))
    return [e for e in out if e.scalar_power > 0]
