"""The shadow rays' sampling of lights with an extent (direct.py): a sun's cone that dips under the horizon,
a disc light seen from all around. Written to kill what mutation testing left alive (docs/mutation.md).

Tolerances: both compare to a quadrature of the light (independent of the code) in units of the noise the
bake itself reports per point (direct_light's variance: collapsed strata, scaled to an independent second
sampling): the mean over points within 4 of its
standard errors, each point within 5 of its own (64 points: a 5-sigma excursion has odds ~4e-5).
"""
import math

import numpy as np

from detp_bake.detp_addon.direct import direct_light
from detp_bake.detp_addon.emission import build_emitters, scene_bounds
from detp_bake.detp_addon.photons import EmbreeTracer
from detp_bake.detp_addon.scene import AreaLight, Scene, SunLight

from test_direct import _disc_light_E


def _floor_scene(lights):
    tris = np.array([[[-3, -3, 0], [3, -3, 0], [3, 3, 0]], [[-3, -3, 0], [3, 3, 0], [-3, 3, 0]]], dtype=np.float64)
    return Scene(tris, np.zeros((2, 3)), np.zeros((2, 3)), lights=lights)


def _ring(n=64, rho=0.5):
    a = (np.arange(n) + 0.25) * 2 * math.pi / n
    return np.column_stack([rho * np.cos(a), rho * np.sin(a), np.zeros(n)])


def test_sun_cone_under_the_horizon():
    """A sun of 20 degrees' angular diameter 85 degrees off the normal, its axis out of every coordinate
    plane: part of its cone is below the horizon of the floor, so E = S x mean over the cone of max(-d.n, 0)
    / mean of d.axis, which is not S cos 85 (what the cone's axis alone would give, +12% here)."""
    tilt, az = math.radians(85.0), math.radians(35.0)
    axis = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
    half = math.radians(10.0)
    scene = _floor_scene([SunLight(axis, np.array([3.0] * 3), angle=2 * half)])
    em = build_emitters(scene, scene_bounds(scene))
    x = _ring()
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    E, var = direct_light(em, [0], EmbreeTracer(scene), x, n, 1e-6, samples=64, seed=1)
    # The quadrature: directions uniform in solid angle over the cone (z = cos from the axis uniform).
    k = 1500
    z = math.cos(half) + (1 - math.cos(half)) * (np.arange(k) + 0.5) / k
    phi = (np.arange(2 * k) + 0.5) * math.pi / k
    Z, PHI = np.meshgrid(z, phi, indexing="ij")
    t = np.cross(axis, [0.0, 0.0, 1.0])
    t /= np.linalg.norm(t)
    b = np.cross(axis, t)
    sz = np.sqrt(1 - Z ** 2)
    dn = Z * axis[2] + sz * np.cos(PHI) * t[2] + sz * np.sin(PHI) * b[2]
    truth = 3.0 * np.maximum(-dn, 0).mean() / Z.mean()
    assert abs(truth / (3.0 * math.cos(tilt)) - 1) > 0.05  # the horizon matters here
    se = np.sqrt(var)
    v = E[:, 0]
    assert np.all(np.abs(v - truth) < 5 * se + 1e-9), np.abs(v - truth).max() / se.max()
    assert abs(v.mean() - truth) < 4 * np.sqrt(var.mean() / len(v)) + 1e-9


def test_disc_light_is_seen_the_same_from_every_side():
    """A downward disc light of radius 0.3 at height 0.8 above the centre of a ring of points of radius 0.5:
    by symmetry every point reads the same E, the quadrature's; a light sampled unevenly in angle would
    read higher on one side."""
    a, h, P = 0.3, 0.8, 50.0
    light = AreaLight(np.array([0.0, 0.0, h]), np.array([a, 0, 0]), np.array([0, a, 0]), np.array([0, 0, -1.0]),
                      np.array([P] * 3), shape="DISK")
    scene = _floor_scene([light])
    em = build_emitters(scene, scene_bounds(scene))
    x = _ring()
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    E, var = direct_light(em, [0], EmbreeTracer(scene), x, n, 1e-6, samples=256, seed=2)
    truth = _disc_light_E(x[:1], light.position, a, P)[0]
    se = np.sqrt(var)
    v = E[:, 0]
    assert np.all(se > 0) and np.all(np.abs(v - truth) < 5 * se), (np.abs(v - truth) / se).max()
    assert abs(v.mean() - truth) < 4 * np.sqrt(var.mean() / len(v))
    # Symmetry: the ring's first and second harmonics, each with noise sqrt(2 mean(var) / n) per
    # component, must be within 4 of it (a light sampled more densely on one side shows as a harmonic).
    ang = np.arctan2(x[:, 1], x[:, 0])
    for k in (1, 2):
        amp = np.abs((v * np.exp(1j * k * ang)).mean()) * 2
        assert amp < 4 * np.sqrt(2 * var.mean() / len(v)) * math.sqrt(2), (k, amp / truth)


def test_area_light_flush_with_the_ceiling_is_not_shadowed_by_it():
    """A ceiling light placed exactly in the ceiling's plane (the usual way to model one): the shadow rays
    end on the ceiling within float32 rounding of their length, which must count as reaching the light.
    E on the floor: the disc light's quadrature, within the reported noise."""
    a, h, P = 0.3, 2.0, 50.0
    light = AreaLight(np.array([0.0, 0.0, h]), np.array([a, 0, 0]), np.array([0, a, 0]), np.array([0, 0, -1.0]),
                      np.array([P] * 3), shape="DISK")
    floor = _floor_scene([light])
    ceiling = np.array([[[-3, -3, h], [3, 3, h], [3, -3, h]], [[-3, -3, h], [-3, 3, h], [3, 3, h]]], dtype=np.float64)
    tris = np.concatenate([floor.triangles, ceiling])
    scene = Scene(tris, np.zeros((4, 3)), np.zeros((4, 3)), lights=[light])
    em = build_emitters(scene, scene_bounds(scene))
    tracer = EmbreeTracer(scene)
    x = _ring(rho=0.4)
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    from detp_bake.detp_addon.photons import PhotonTracer

    eps = PhotonTracer(scene).eps
    E, var = direct_light(em, [0], tracer, x, n, eps, samples=64, seed=3)
    truth = _disc_light_E(x[:1], light.position, a, P)[0]
    assert abs(E[:, 0].mean() - truth) < 4 * np.sqrt(var.mean() / len(x)), (E[:, 0].mean(), truth)


def test_sun_shadow_of_a_blocker():
    """A sun straight down and a black quad hovering over x < 0: the floor under it reads 0, the rest S."""
    scene = _floor_scene([SunLight(np.array([0.0, 0.0, -1.0]), np.array([2.0] * 3))])
    blocker = np.array([[[-3, -3, 1], [0, -3, 1], [0, 3, 1]], [[-3, -3, 1], [0, 3, 1], [-3, 3, 1]]], dtype=np.float64)
    # The blocker first: its triangles are primitives 0 and 1 (0 is a hit like any other, not a miss).
    scene = Scene(np.concatenate([blocker, scene.triangles]), np.zeros((4, 3)), np.zeros((4, 3)),
                  lights=scene.lights)
    em = build_emitters(scene, scene_bounds(scene))
    x = np.array([[-1.0, 0.5, 0], [-0.2, -1.0, 0], [0.2, 0.3, 0], [1.5, -2.0, 0]])
    E, var = direct_light(em, [0], EmbreeTracer(scene), x, np.tile([0.0, 0.0, 1.0], (4, 1)), 1e-5)
    np.testing.assert_allclose(E[:, 0], [0, 0, 2.0, 2.0], rtol=1e-12, atol=0)
    assert np.all(var == 0)  # one ray each


def test_reported_noise_bounds_the_spread():
    """The variance the shadow rays report per point (their samples' spread over K, as if independent)
    against the actual spread of the ring's values (all with the same truth): stratified samples do better
    than independent ones, so the ratio is under 1, and not by orders of magnitude (0.19-0.22 measured
    over 4 seeds)."""
    a, h, P = 0.3, 0.8, 50.0
    light = AreaLight(np.array([0.0, 0.0, h]), np.array([a, 0, 0]), np.array([0, a, 0]), np.array([0, 0, -1.0]),
                      np.array([P] * 3), shape="DISK")
    scene = _floor_scene([light])
    em = build_emitters(scene, scene_bounds(scene))
    x = _ring(n=256)
    E, var = direct_light(em, [0], EmbreeTracer(scene), x, np.tile([0.0, 0.0, 1.0], (len(x), 1)), 1e-6,
                          samples=16, seed=4)
    ratio = E[:, 0].var(ddof=1) / var.mean()
    assert 0.02 < ratio < 1.2, ratio


def _polygon_E(x, verts, L):
    """E at points x (facing +z) from a Lambertian polygon of radiance L: docs/reference.md's closed form
    (L/2) |sum_i theta_i n.normalize(r_i x r_(i+1))|, the polygon wholly above the points' horizon."""
    out = []
    for p in x:
        r = verts - p
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        s = 0.0
        for i in range(len(r)):
            a, b = r[i], r[(i + 1) % len(r)]
            c = np.cross(a, b)
            s += math.acos(np.clip(a @ b, -1, 1)) * c[2] / np.linalg.norm(c)
        out.append(0.5 * L * abs(s))
    return np.array(out)


def test_rectangle_light_is_the_polygon_closed_form():
    """A 0.8 x 0.4 m rectangle light, power 40 W, at height 0.5 facing down, over a ring of floor points:
    E is the polygon formula with L = P / (pi A); the mean within 4 standard errors, each point within 5."""
    hu, hv, h, P = 0.4, 0.2, 0.5, 40.0
    light = AreaLight(np.array([0.1, 0.0, h]), np.array([hu, 0, 0]), np.array([0, hv, 0]), np.array([0, 0, -1.0]),
                      np.array([P] * 3), shape="RECTANGLE")
    scene = _floor_scene([light])
    em = build_emitters(scene, scene_bounds(scene))
    x = _ring(n=32, rho=0.45)
    E, var = direct_light(em, [0], EmbreeTracer(scene), x, np.tile([0.0, 0.0, 1.0], (len(x), 1)), 1e-6,
                          samples=64, seed=5)
    corners = np.array([[0.1 - hu, -hv, h], [0.1 + hu, -hv, h], [0.1 + hu, hv, h], [0.1 - hu, hv, h]])
    truth = _polygon_E(x, corners, P / (math.pi * 4 * hu * hv))
    se = np.sqrt(var)
    v = E[:, 0]
    assert np.all(np.abs(v - truth) < 5 * se), (np.abs(v - truth) / se).max()
    assert abs((v - truth).mean()) < 4 * np.sqrt(var.mean() / len(v))


def test_point_light_shadow_of_a_near_blocker():
    """A point light 0.5 m above the origin and a black quad at 0.25 m over x < 0: its shadow is x < 0 (the
    light is above its edge), which reads 0, the rest the closed form. Distances under 1 m: a shadow ray
    whose direction is not unit length would measure the blocker's distance in the wrong units and miss it."""
    from detp_bake.detp_addon.scene import PointLight

    scene = _floor_scene([PointLight(np.array([0.0, 0.0, 0.5]), np.array([20.0] * 3))])
    blocker = np.array([[[-3, -3, 0.25], [0, -3, 0.25], [0, 3, 0.25]], [[-3, -3, 0.25], [0, 3, 0.25], [-3, 3, 0.25]]],
                       dtype=np.float64)
    scene = Scene(np.concatenate([blocker, scene.triangles]), np.zeros((4, 3)), np.zeros((4, 3)), lights=scene.lights)
    em = build_emitters(scene, scene_bounds(scene))
    x = np.array([[-0.3, 0.1, 0], [-0.05, -0.2, 0], [0.05, 0.2, 0], [0.4, -0.3, 0]])
    E, _ = direct_light(em, [0], EmbreeTracer(scene), x, np.tile([0.0, 0.0, 1.0], (4, 1)), 1e-5)
    d2 = (x[:, :2] ** 2).sum(axis=1) + 0.25
    lit = 20.0 / (4 * math.pi) * 0.5 / d2 ** 1.5
    np.testing.assert_allclose(E[:, 0], np.where(x[:, 0] < 0, 0.0, lit), rtol=1e-9, atol=0)


def test_narrow_penumbra_noise_is_reported_at_its_level():
    """A sun of 0.53 degrees (Blender's default) through a 0.6 m opening in a slab 2 m above a floor of 1,681
    points (5 cm apart; the penumbra is 2 cm wide, so an edge point's 16 samples mostly agree in one pass and
    not in the next). Over 40 seeds, the mean reported variance (summed over the points, the weighting of the
    bake's expected error) must match the variance of E across the seeds within three standard errors of
    that ratio (a jackknife over the seeds: 3-5% here). Measured 0.97. Cutting the level's scale at 1 (the
    collapsed strata's bound holds in expectation, not for an edge point's few differing samples) read 0.85:
    that fails; the samples' spread read as independent (var / K) fails by far."""
    def quad(x0, x1, y0, y1, z):
        return [[[x0, y0, z], [x1, y0, z], [x1, y1, z]], [[x0, y0, z], [x1, y1, z], [x0, y1, z]]]

    h = 0.3
    tris = np.array(quad(-3, 3, -3, 3, 0) + quad(-3, -h, -3, 3, 2) + quad(h, 3, -3, 3, 2)
                    + quad(-h, h, -3, -h, 2) + quad(-h, h, h, 3, 2), float)
    d = np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0])
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[SunLight(d, np.array([3.0] * 3), angle=math.radians(0.53))])
    em = build_emitters(scene, scene_bounds(scene))
    g = np.linspace(-1, 1, 41)
    X, Y = np.meshgrid(g, g, indexing="ij")
    x = np.column_stack([X.ravel() + 0.6, Y.ravel() + 0.4, np.zeros(X.size)])
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    tracer = EmbreeTracer(scene)
    runs = [direct_light(em, [0], tracer, x, n, 1e-6, samples=16, seed=s) for s in range(40)]
    E = np.array([r[0].mean(axis=1) for r in runs])
    V = np.array([r[1].sum() for r in runs])
    lit = E.mean(axis=0) > 0
    assert 100 < lit.sum() < 400  # the sun patch, and most points in the dark (both check subsets used)

    def ratio(keep):
        return V[keep].mean() / E[keep].var(axis=0, ddof=1).sum()

    full = ratio(np.ones(40, bool))
    jk = np.array([ratio(np.arange(40) != i) for i in range(40)])
    se = np.sqrt(39 / 40 * ((jk - jk.mean()) ** 2).sum())
    assert se < 0.08, se
    assert abs(full - 1) < 3 * se, (full, se)
