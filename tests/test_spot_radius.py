"""Issue 23, lights as Cycles defines them: a spot light with a radius and soft falloff off is Cycles' sphere
light cut by the cone only for receivers outside the sphere (kernel/light/spot.h); inside it, every direction
sees the sphere's radiance P / (4 pi^2 R^2). Engine level, CPU, a black plane (no bounces)."""
import math

import numpy as np

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import Scene, SpotLight

from test_engine import _plane_mesh


def _plane(n=10, size=2.0):
    return _plane_mesh(n, size)


def test_a_spot_whose_sphere_encloses_the_plane_lights_it_as_the_sphere_from_inside():
    """A 100 W spot of radius 3 m, 30 degrees, 1 m above a 2 m plane (every vertex inside its sphere): Cycles
    reads P / (4 pi^2 R^2) = 0.281 (E / pi) at every vertex, the cone cutting nothing inside. Before, the spot
    emitted from a disc facing its axis, into the cone only: the plane read the cone's patch (0.23-0.63 of
    Cycles over the open box of docs/user_scenes.md). Each vertex within 5 of its standard errors (the bake's
    own noise), the mean within 4 of the mean's; the disc averages a uniform field (no bias)."""
    tris, mesh = _plane()
    P, R = 100.0, 3.0
    spot = SpotLight(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), np.full(3, P), math.radians(30), 0.1,
                     radius=R, soft_falloff=False)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=[spot])
    rep = bake(scene, [mesh], BakeSettings(photons=100_000, backend="CPU", direct="photons", max_bounces=0))
    v = rep.values[0][:, 0]
    noise = rep.noise[0]
    truth = P / (4 * math.pi ** 2 * R * R)
    assert np.all(np.abs(v / truth - 1) < 5 * noise), (v / truth).min()
    sigma = np.sqrt(np.mean(noise ** 2) / len(v))
    assert abs(v.mean() / truth - 1) < 4 * sigma, (v.mean() / truth, sigma)
