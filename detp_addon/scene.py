# SPDX-License-Identifier: GPL-3.0-or-later
"""The scene as numpy arrays: what the photon tracer needs, nothing from bpy.

Units are Blender's (and Cycles'): lengths in scene units taken as metres,
light power in watts, sun strength in W/m^2, emission and world colour as
radiance (W m^-2 sr^-1 per channel). Colours are linear RGB.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .errors import DetpError


class SceneError(DetpError):
    """The scene cannot be baked; the message says why."""


@dataclass
class PointLight:
    """Power P watts; radiant intensity P/(4 pi) per channel. ``radius`` > 0 makes it a sphere."""

    position: np.ndarray
    power: np.ndarray  # (3,) W, colour included
    radius: float = 0.0
    soft_falloff: bool = False  # Cycles' "Soft Falloff": a disc facing the receiver instead of a sphere
    name: str = ""  # the Blender object's, for messages


@dataclass
class SpotLight:
    """A point light cut to a cone: intensity P/(4 pi) inside the cone, like Cycles.

    ``spot_size`` is the full cone angle, ``blend`` the smoothstep width.
    """

    position: np.ndarray
    direction: np.ndarray  # unit, the cone axis
    power: np.ndarray
    spot_size: float
    blend: float
    radius: float = 0.0
    soft_falloff: bool = False
    name: str = ""


@dataclass
class SunLight:
    """Irradiance ``strength`` W/m^2 on a surface facing it; ``angle`` its angular diameter."""

    direction: np.ndarray  # unit, the direction the light travels
    strength: np.ndarray  # (3,)
    angle: float = 0.0
    name: str = ""


@dataclass
class AreaLight:
    """One-sided Lambertian emitter facing ``normal``: radiance L = P / (pi * area).

    ``shape`` is 'SQUARE', 'RECTANGLE', 'DISK' or 'ELLIPSE'; ``axis_u``/``axis_v``
    are the half-extent vectors in world space (already scaled).
    """

    position: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    normal: np.ndarray
    power: np.ndarray
    shape: str = "SQUARE"
    normalize: bool = True  # Blender's "Normalize": power is the total, whatever the size
    name: str = ""

    @property
    def area(self) -> float:
        a = 4.0 * float(np.linalg.norm(np.cross(self.axis_u, self.axis_v)))
        return a * np.pi / 4.0 if self.shape in ("DISK", "ELLIPSE") else a


@dataclass
class Portal:
    """Cycles' light portal (an area light with Portal on): an opening the sun's and the world's light comes
    in through. Not a light: it emits nothing, it says where the sun's and the world's photons start
    (emission.PortalSet). ``axis_u``/``axis_v`` are its half-extent vectors, ``normal`` the direction light
    passes it in (the area light's -Z, facing into the room, as Cycles wants it); ``shape`` as AreaLight's."""

    position: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    normal: np.ndarray
    shape: str = "RECTANGLE"
    name: str = ""

    @property
    def area(self) -> float:
        a = 4.0 * float(np.linalg.norm(np.cross(self.axis_u, self.axis_v)))
        return a * np.pi / 4.0 if self.shape in ("DISK", "ELLIPSE") else a

    def corners(self) -> np.ndarray:
        c, u, v = (np.asarray(x, dtype=np.float64) for x in (self.position, self.axis_u, self.axis_v))
        return np.array([c + a * u + b * v for a in (-1.0, 1.0) for b in (-1.0, 1.0)])


@dataclass
class Scene:
    """Triangles with per-triangle materials, plus the lights.

    triangles : (T, 3, 3) float world positions.
    albedo : (T, 3) diffuse reflectance in [0, 1] (weighted by the opaque part: see transparency).
    emission : (T, 3) emitted radiance (both sides, as Cycles' mesh emission).
    world : (3,) uniform background radiance, or zeros.
    transparency : (T, 3) weight of a Transparent closure (Principled Alpha 1 - a, a Mix with a Transparent
        BSDF): light passes a surface with the probability of its channel mean, and the rest meets the
        opaque part, of albedo ``albedo / (1 - transparency)``. Zeros, or None, for opaque surfaces.
    surfaces : textures.Surfaces for triangles whose albedo, emission or transparency varies over the
        triangle (image textures at the hit's UV); the flat arrays then hold those triangles' means.
    portals : Portal list (Cycles' light portals): where the sun's and the world's photons start (emission.py).
    """

    triangles: np.ndarray
    albedo: np.ndarray
    emission: np.ndarray
    lights: list = field(default_factory=list)
    world: np.ndarray = field(default_factory=lambda: np.zeros(3))
    transparency: np.ndarray | None = None
    surfaces: object | None = None  # textures.Surfaces
    portals: list = field(default_factory=list)

    def __post_init__(self):
        self.triangles = np.asarray(self.triangles, dtype=np.float64).reshape(-1, 3, 3)
        T = len(self.triangles)
        self.albedo = np.asarray(self.albedo, dtype=np.float64).reshape(T, 3)
        self.emission = np.asarray(self.emission, dtype=np.float64).reshape(T, 3)
        self.world = np.asarray(self.world, dtype=np.float64).reshape(3)
        self.transparency = (np.zeros((T, 3)) if self.transparency is None
                             else np.asarray(self.transparency, dtype=np.float64).reshape(T, 3))
        if self.surfaces is not None and len(self.surfaces) != T:
            raise SceneError(f"the surfaces describe {len(self.surfaces)} triangles, the scene has {T}")

    # -- colours at points on the triangles ---------------------------------
    def _at(self, what, flat, prim, bary):
        v = flat[prim]
        if self.surfaces is not None and len(prim):
            m = self.surfaces.varying(what)[prim]
            if m.any():
                v[m] = self.surfaces.evaluate(what, prim[m], bary[m])
        return v

    def albedo_at(self, prim, bary):
        """(N, 3) weighted albedo at barycentrics ``bary`` (N, 3) of triangles ``prim``."""
        return np.clip(self._at("albedo", self.albedo, prim, bary), 0.0, 1.0)

    def transparency_at(self, prim, bary):
        return np.clip(self._at("transparency", self.transparency, prim, bary), 0.0, 1.0)

    @cached_property
    def maybe_transparent(self) -> np.ndarray:
        """(T,) bool: triangles light may pass (computed once: transparency and surfaces are not changed
        after the scene is made)."""
        m = self.transparency.max(axis=1) > 0
        if self.surfaces is not None:
            m = m | self.surfaces.present("transparency")
        return m

    # -- derived quantities -------------------------------------------------
    @property
    def face_normals(self) -> np.ndarray:
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        n = np.cross(e1, e2)
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)

    @property
    def areas(self) -> np.ndarray:
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)

    def bounds(self):
        """Axis-aligned box of the geometry and the positional lights."""
        pts = [self.triangles.reshape(-1, 3)]
        for light in self.lights:
            if hasattr(light, "position"):
                pts.append(np.asarray(light.position, dtype=np.float64).reshape(1, 3))
        for portal in self.portals:
            c = portal.corners()
            if np.all(np.isfinite(c)):
                pts.append(c)
        pts = np.concatenate(pts) if pts else np.zeros((0, 3))
        if len(pts) == 0:
            return np.zeros(3), np.zeros(3)
        return pts.min(axis=0), pts.max(axis=0)

    def validate(self):
        """Raise SceneError for a scene that cannot be traced."""
        if len(self.triangles) and not np.all(np.isfinite(self.triangles)):
            bad = int((~np.isfinite(self.triangles)).any(axis=(1, 2)).sum())
            raise SceneError(f"{bad} triangles have NaN or infinite coordinates")
        for name, a in (("albedo", self.albedo), ("emission", self.emission), ("world", self.world),
                        ("transparency", self.transparency)):
            if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
                raise SceneError(f"{name} must be finite and >= 0")
        if self.albedo.size and self.albedo.max() > 1.0:
            raise SceneError("albedo above 1 would create energy; clamp it to [0, 1]")
        if self.transparency.size and self.transparency.max() > 1.0:
            raise SceneError("transparency above 1 would create energy; clamp it to [0, 1]")
        for i, light in enumerate(self.lights):
            p = _light_power_rgb(light)
            if not np.all(np.isfinite(p)):
                raise SceneError(f"{light_label(light, i)} has a power that is not finite")
            if float(p.min(initial=0.0)) < 0:
                # Cycles subtracts a negative light. Here the photon split over the lights, the quality stop
                # and the expected error (a noise over the mean E, which a subtracting light can drive to 0)
                # all assume light adds: refused, before any work, rather than dropped (issue 23).
                raise SceneError(f"{light_label(light, i)} has a negative power ({_power_text(p)}): Cycles "
                                 "subtracts it, this bake cannot; set it to 0 or remove it")
        for i, portal in enumerate(self.portals):
            check_portal(portal, i)
        if not self.has_light():
            raise SceneError("the scene has no light: no lamp, emissive surface or world colour with power > 0")

    def has_light(self) -> bool:
        if any(float(np.max(_light_power_rgb(light))) > 0 for light in self.lights):
            return True
        if len(self.emission) and float((self.emission.max(axis=1) * self.areas).max(initial=0)) > 0:
            return True
        return float(self.world.max()) > 0


def check_portal(portal: Portal, index=None):
    """Raise SceneError for a portal photons cannot start on: not finite, of no area, or of no direction."""
    label = f"portal '{portal.name}'" if portal.name else f"portal {index}"
    vals = [np.asarray(getattr(portal, k), dtype=np.float64) for k in ("position", "axis_u", "axis_v", "normal")]
    if not all(v.shape == (3,) and np.all(np.isfinite(v)) for v in vals):
        raise SceneError(f"{label} has a position, size or direction that is not finite")
    if portal.shape not in ("SQUARE", "RECTANGLE", "DISK", "ELLIPSE"):
        raise SceneError(f"{label} has the shape {portal.shape!r}; a portal is a square, rectangle, disk or ellipse")
    u, v, n = vals[1], vals[2], vals[3]
    size = max(float(np.linalg.norm(u)), float(np.linalg.norm(v)), 1e-300)
    if not float(np.linalg.norm(np.cross(u, v))) > 1e-9 * size * size or not float(np.linalg.norm(n)) > 0:
        raise SceneError(f"{label} has no area (a size or scale of 0): photons cannot start on it; give it a "
                         "size, or turn Portal off")


def light_label(light, index=None) -> str:
    """'light 'Name'' (or its kind and index when it has no name), for messages."""
    name = getattr(light, "name", "")
    if name:
        return f"light '{name}'"
    kind = type(light).__name__.replace("Light", "").lower()
    return f"{kind} light" + ("" if index is None else f" {index}")


def _power_text(p) -> str:
    p = np.asarray(p, dtype=np.float64)
    return f"{p[0]:g}" if np.all(p == p[0]) else ", ".join(f"{x:g}" for x in p)


def _light_power_rgb(light) -> np.ndarray:
    if isinstance(light, SunLight):
        return np.asarray(light.strength, dtype=np.float64)
    return np.asarray(light.power, dtype=np.float64)
