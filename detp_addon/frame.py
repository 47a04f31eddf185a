# SPDX-License-Identifier: GPL-3.0-or-later
"""The frame a bake works in: local to the scene, so its precision does not depend on where the scene is.

Embree traces in float32, the GPU backend's textures and buffers are float32, and the tracer's offsets
(``PhotonTracer.eps``, 10^-5 of the scene's bounding radius R) assume coordinates of the order of R. A scene
1 km from the origin has float32 coordinates rounded to 6e-5 m, more than those offsets for a 2 m room:
bounced photons started inside the surface they left and its indirect light was lost (0.58 of the origin's
at 1 km), and at 10 km shadow rays too (direct light 0). So ``bake()`` moves a scene whose bounding box's
centre lies farther than R from the origin by that centre, in float64, before anything is built from it
(discs, tracer, clipping, grids, GPU buffers): every coordinate the engine holds is then within about 2 R of
0, and float32 rounds it to 2 R x 6e-8, far under the offsets. Irradiance does not change under a
translation, so only the reported disc centres are moved back. A scene within R of the origin is left as it
is (bit for bit the bake it was).

What the frame cannot give back is precision lost before the engine sees the scene: Blender keeps object
matrices and vertices in float32, so at a distance D from the origin positions are rounded to about
D x 6e-8 (6 cm at 1000 km). ``far_warning`` says so when that rounding passes 1% of the discs' median radius.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .discs import DiscSet, MeshArrays
from .emission import scene_bounds
from .scene import Scene

# Blender's float32 storage rounds a coordinate x to within |x| * 2^-24.
F32_ROUND = 2.0 ** -24
FAR_WARN = 1e-2  # warn when that rounding passes this fraction of the median disc radius


def local_origin(scene: Scene) -> np.ndarray | None:
    """The origin of the bake's local frame (the centre of the scene's bounding box, float64), or None when
    the scene already lies within its bounding radius of the origin."""
    b = scene_bounds(scene)
    c = np.asarray(b.center, dtype=np.float64)
    if not np.all(np.isfinite(c)) or float(np.abs(c).max()) <= b.radius:
        return None
    return c


def _moved(light, origin):
    if hasattr(light, "position"):
        return dataclasses.replace(light, position=np.asarray(light.position, np.float64) - origin)
    return light


def scene_to_local(scene: Scene, origin) -> Scene:
    """The scene moved by -origin (triangles and positional lights; colours, textures and the world as they
    are)."""
    return dataclasses.replace(scene, triangles=scene.triangles - origin,
                               lights=[_moved(light, origin) for light in scene.lights])


def target_to_local(m, origin):
    """A MeshArrays or DiscSet moved by -origin."""
    if isinstance(m, DiscSet):
        return dataclasses.replace(m, centers=np.asarray(m.centers, np.float64) - origin)
    if isinstance(m, MeshArrays):
        return dataclasses.replace(m, positions=np.asarray(m.positions, np.float64) - origin)
    return m


def far_warning(scene: Scene, radii) -> str | None:
    """A warning when Blender's float32 storage, at this scene's distance from the origin, rounds positions
    by more than FAR_WARN of the discs' median radius (``radii``), else None."""
    b = scene_bounds(scene)
    far = float(np.abs(np.asarray(b.center, np.float64)).max()) + b.radius
    r = np.asarray(radii, np.float64)
    r = r[np.isfinite(r) & (r > 0)]
    if not r.size or not np.isfinite(far):
        return None
    rmed = float(np.median(r))
    u = far * F32_ROUND
    if u <= FAR_WARN * rmed:
        return None
    return (f"the scene lies {far:,.0f} scene units from the origin, where Blender's float32 coordinates are "
            f"rounded to about {u:.2g} ({u / rmed:.1%} of the discs' median radius): objects meant to touch "
            "can gap or overlap by that much, in Cycles too. The bake itself traces in a frame local to the "
            "scene; move the scene nearer the origin to keep Blender's own precision")
