"""Issue 23, case 5: point lights with a radius as Cycles defines them, and negative lights refused by name.

Cycles (intern/cycles/kernel/light/point.h): a point light of radius R has radiance L = P / (4 pi^2 R^2);
with Soft Falloff off it is a sphere, seen from outside as its cone of directions and from inside as L from
every direction (up to the sphere); with Soft Falloff on it is a disc of radius R at the light facing the
receiving point. A black floor (no bounces) under each, so the bake is the direct light alone:

- a sphere of R = 3 m around a 2 m floor (the issue's radius that encloses the scene; before: exactly 0,
  "no light reached the baked objects"): E = L pi = P / (4 pi R^2) at every point. Shadow rays see nothing
  in the way, so all their samples are equal: exact to rounding. Photons (the sphere's inward emission):
  the floor's mean within 3x the bake's expected error (the RMS of the per-disc noise: the mean over 121
  overlapping discs has far less noise than one disc, so 3x one disc's is generous and still far under
  the failure);
- a soft-falloff light of R = 3 m (before: 0.43 of Cycles here): E = I x the disc's mean of cos_x+ cos_y /
  s^2, from a brute polar quadrature in the test. Shadow rays (256 per point): each vertex within 5x its
  reported noise (the stratified samples' measured noise) + 1e-6; photons: the mean within 3x the expected
  error + 1% (the discs average a curved E: -0.75 (r/h)^2 is 1.3% at r = 0.2 m, h = 1.5 m);
- a sphere of R = 0.5 m above the floor: wholly above every point's horizon it is a point light,
  E = I cos / d^2 (a uniform sphere's field), each vertex within 5x its reported noise.
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.emission import soft_falloff_irradiance
from detp_bake.detp_addon.scene import PointLight, Scene, SceneError, SunLight

from test_failure_cases import grid, mesh_from

POS = np.array([0.0, 0.0, 1.5])
POWER = 60.0
I = POWER / (4 * math.pi)


def brute_soft(d, cos_a, R, n=400):
    """The soft-falloff disc's mean of cos_x+ cos_y / s^2, by a midpoint rule over its polar coordinates."""
    sin_a = math.sqrt(max(1 - cos_a * cos_a, 0.0))
    rho = (np.arange(n) + 0.5) / n
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * math.pi
    Rr, Ph = np.meshgrid(rho, ph, indexing="ij")
    g = np.maximum(d * cos_a + Rr * R * sin_a * np.cos(Ph), 0) * d / (d * d + (Rr * R) ** 2) ** 2
    return float((g * 2 * Rr).mean())


def floor_bake(radius, soft, direct, photons=200_000, samples=256):
    P, q = grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 10, 10)
    floor, tri = mesh_from("floor", P, q)
    scene = Scene(tri, np.zeros((len(tri), 3)), np.zeros((len(tri), 3)),
                  lights=[PointLight(POS, np.full(3, POWER), radius, soft, name="Lamp")])
    rep = bake(scene, [floor], BakeSettings(photons=photons, backend="CPU", direct=direct, direct_samples=samples))
    c = rep.discs[0].centers
    u = POS - c
    d = np.linalg.norm(u, axis=1)
    return rep, rep.values[0][:, 0], d, u[:, 2] / d


def test_the_soft_falloff_irradiance_is_the_quadrature():
    rng = np.random.default_rng(3)
    for _ in range(12):
        d, c, R = rng.uniform(0.2, 4), rng.uniform(0.01, 1), rng.uniform(0.1, 3)
        got = float(soft_falloff_irradiance(np.array([d]), np.array([c]), R)[0])
        assert got == pytest.approx(brute_soft(d, c, R), rel=1e-4)
    # Wholly above the horizon: cos / (d^2 + R^2) exactly.
    assert soft_falloff_irradiance(np.array([2.0]), np.array([1.0]), 1.0)[0] == pytest.approx(1 / 5, rel=1e-12)


@pytest.mark.parametrize("direct", ["shadow_rays", "photons"])
def test_a_sphere_light_that_encloses_the_floor_lights_it_as_cycles(direct):
    R = 3.0
    rep, v, _, _ = floor_bake(R, False, direct)
    truth = POWER / (4 * math.pi * R * R) / math.pi
    if direct == "shadow_rays":
        np.testing.assert_allclose(v, truth, rtol=1e-9)
    else:
        assert abs(v.mean() / truth - 1) < 3 * rep.expected_error
        assert rep.expected_error < 0.1


@pytest.mark.parametrize("direct", ["shadow_rays", "photons"])
def test_soft_falloff_of_a_radius_that_encloses_the_floor_follows_cycles(direct):
    R = 3.0
    rep, v, d, cos = floor_bake(R, True, direct)
    truth = I * np.array([brute_soft(a, b, R, 200) for a, b in zip(d, cos)]) / math.pi
    if direct == "shadow_rays":
        assert np.all(np.abs(v / truth - 1) <= 5 * rep.noise[0] + 1e-6)
        assert rep.noise[0].max() < 0.05
    else:
        assert abs(v.mean() / truth.mean() - 1) < 3 * rep.expected_error + 0.01


def test_a_small_sphere_above_the_floor_is_a_point_light():
    rep, v, d, cos = floor_bake(0.5, False, "shadow_rays")
    truth = I * cos / d ** 2 / math.pi
    assert np.all(np.abs(v / truth - 1) <= 5 * rep.noise[0] + 1e-6)
    assert rep.noise[0].max() < 0.01


@pytest.mark.parametrize("light", [PointLight(POS, np.full(3, -30.0), name="Neg"),
                                   SunLight(np.array([0, 0, -1.0]), np.array([1.0, -1.0, 1.0]), name="Neg")])
def test_a_negative_light_is_refused_by_name(light):
    """Cycles subtracts it; the bake refuses it, naming it, before any work (it was silently dropped: a
    -30 W and a +60 W light baked as the +60 W alone, 2x Cycles)."""
    P, q = grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 4, 4)
    floor, tri = mesh_from("floor", P, q)
    scene = Scene(tri, np.zeros((len(tri), 3)), np.zeros((len(tri), 3)),
                  lights=[PointLight(POS, np.full(3, 60.0)), light])
    with pytest.raises(SceneError, match="light 'Neg' has a negative power"):
        bake(scene, [floor], BakeSettings(photons=1000, backend="CPU"))


def test_soft_falloff_photons_carry_cycles_irradiance_where_the_disc_is_cut():
    """The photons' own flux (no discs): a black wall 0.5 m from a soft-falloff light of R = 3 m, where
    Cycles' disc dips below most of the wall's horizon (up to 2x under the on-axis I cos / (d^2 + R^2)).
    Per 1 m bin, the photons' power over its area against I x soft_falloff_irradiance averaged over the
    bin (8 x 8 points), within 5 sigma, sigma = sqrt(sum phi^2) / sum phi of the bin's own photons."""
    from detp_bake.detp_addon.photons import PhotonTracer

    P, q = grid((0.5, -3, -3), (0, 6, 0), (0, 0, 6), 6, 6)
    _, tri = mesh_from("wall", P, q)
    scene = Scene(tri, np.zeros((len(tri), 3)), np.zeros((len(tri), 3)),
                  lights=[PointLight(np.zeros(3), np.full(3, POWER), 3.0, True)])
    tracer = PhotonTracer(scene, max_bounces=0, sampler="random")
    segs = list(tracer.batches(200_000))
    end = np.concatenate([s.origins + s.lengths[:, None] * s.directions for s in segs])
    phi = np.concatenate([s.power[:, 0] for s in segs])
    hit = np.concatenate([s.hit for s in segs])
    end, phi = end[hit], phi[hit]
    iy = np.clip(np.floor(end[:, 1] + 3).astype(int), 0, 5)
    iz = np.clip(np.floor(end[:, 2] + 3).astype(int), 0, 5)
    worst = 0.0
    for by in range(6):
        for bz in range(6):
            m = (iy == by) & (iz == bz)
            got = phi[m].sum()  # bins of 1 m^2
            sigma = math.sqrt((phi[m] ** 2).sum()) / got
            a = (np.arange(8) + 0.5) / 8
            Y, Z = np.meshgrid(by - 3 + a, bz - 3 + a, indexing="ij")
            d = np.sqrt(0.25 + Y ** 2 + Z ** 2)
            want = I * soft_falloff_irradiance(d.ravel(), 0.5 / d.ravel(), 3.0).mean()
            worst = max(worst, abs(got / want - 1) / sigma)
    assert worst < 5


def _sphere_bake(pos, R, extra, photons=20_000, samples=64):
    """The 2 m black floor under a sphere light (position ``pos``, radius R, 60 W) with the black triangles
    ``extra`` (T, 3, 3) in the scene: each vertex's direct light by shadow rays alone (no bounces)."""
    P, q = grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 10, 10)
    floor, tri = mesh_from("floor", P, q)
    tri = np.concatenate([tri, extra]) if len(extra) else tri
    scene = Scene(tri, np.zeros((len(tri), 3)), np.zeros((len(tri), 3)),
                  lights=[PointLight(np.asarray(pos, float), np.full(3, POWER), R, False, name="Lamp")])
    rep = bake(scene, [floor], BakeSettings(photons=photons, backend="CPU", direct="shadow_rays",
                                            direct_samples=samples, max_bounces=0, seed=0))
    return rep, rep.values[0][:, 0], rep.discs[0].centers


def _quad(c, half, z):
    """A horizontal square of half-width ``half`` about (c, c) at height z, as two triangles."""
    a = np.array([[c - half, c - half, z], [c + half, c - half, z], [c + half, c + half, z], [c - half, c + half, z]])
    return a[[[0, 1, 2], [0, 2, 3]]]


def test_geometry_inside_a_sphere_light_casts_no_shadow():
    """A bulb inside its lamp's radius: two black squares wholly inside a sphere light of R = 0.3 m at 0.8 m
    over the floor (one through its centre, one at 0.6 m, 0.2 m under it). Seen from outside, the sphere
    is its near side (Cycles samples the cone of directions it fills, each to the near surface), so nothing
    inside shades the floor: every vertex reads exactly what it reads without them (the same seed, the
    same samples). The floor's vertices are 0.8 to 1.6 m from the light, so the near side's law-of-cosines
    length is checked both where d < 1 and d > 1 (mutants: the far side, dd z + sqrt(...); the length
    with dd / dd for dd * dd)."""
    pos, R = (0.0, 0.0, 0.8), 0.3
    bulb = np.concatenate([_quad(0.0, 0.2, 0.8), _quad(0.0, 0.15, 0.6)])
    assert np.linalg.norm(bulb - pos, axis=2).max() < R  # inside the sphere
    _, bare, _ = _sphere_bake(pos, R, np.zeros((0, 3, 3)))
    _, got, _ = _sphere_bake(pos, R, bulb)
    np.testing.assert_allclose(got, bare, rtol=1e-12)


def _share_past_the_wall(x, C, R, n=400):
    """The share of point x's cosine-weighted directions (normal +z) that reach the far side of the sphere
    (C, R) before the wall y = 0, |x| <= 10, 0 <= z <= 10: a midpoint rule over (u, phi), d = (sqrt(u) cos
    phi, sqrt(u) sin phi, sqrt(1 - u)), whose directions are cosine-distributed with equal weights."""
    u = (np.arange(n) + 0.5) / n
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * math.pi
    U, PH = np.meshgrid(u, ph, indexing="ij")
    d = np.stack([np.sqrt(U) * np.cos(PH), np.sqrt(U) * np.sin(PH), np.sqrt(1 - U)], axis=-1).reshape(-1, 3)
    w = x - C
    b = d @ w
    t_s = -b + np.sqrt(b * b - (w @ w - R * R))  # x is inside: the larger root
    with np.errstate(divide="ignore", invalid="ignore"):
        t_w = -x[1] / d[:, 1]
    hit = x + t_w[:, None] * d
    blocked = (t_w > 0) & (t_w < t_s) & (np.abs(hit[:, 0]) <= 10) & (hit[:, 2] >= 0) & (hit[:, 2] <= 10)
    return 1.0 - blocked.mean()


def test_a_wall_shades_a_sphere_light_that_encloses_the_floor_as_the_visible_share_of_directions():
    """The sphere of R = 3 m round the 2 m floor, and a black wall standing on the floor along y = 0, taller
    and wider than the sphere. Inside the sphere a point reads L pi x the share of its cosine-weighted
    directions that reach the sphere (Cycles' inside case), from 0.5 beside the wall to 0.65 at 1 m from
    it. Against that share by a fine quadrature (_share_past_the_wall): the mean ratio on each side of the
    wall (55 vertices each, the row on the wall left out: a contact line) within 5 standard errors of the
    reported shadow-ray noise (0.3% here). The wall blocks +y on one side and -y on the other, so a bias in
    the azimuth shows with opposite signs (mutants: the azimuth 2 ** pi u over 8.8 rad, which put 64% of
    the samples towards +y: 0.78x on the first side; the direction's cos term ** t1, 1.69x)."""
    R = 3.0
    wall = np.array([[[-10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 0.0, 10.0]],
                     [[-10.0, 0.0, 0.0], [10.0, 0.0, 10.0], [-10.0, 0.0, 10.0]]])
    rep, v, c = _sphere_bake(POS, R, wall, samples=256)
    truth = POWER / (4 * math.pi * R * R) / math.pi * np.array([_share_past_the_wall(x, POS, R) for x in c])
    for side in (c[:, 1] < -0.1, c[:, 1] > 0.1):
        assert side.sum() == 55
        ratio = (v[side] / truth[side]).mean()
        se = np.sqrt(np.mean(rep.noise[0][side] ** 2) / side.sum())
        assert abs(ratio - 1) < 5 * se, (ratio, se)


def test_every_shadow_ray_of_a_sphere_light_ends_on_its_surface():
    """direct._round_light_samples for a sphere light (R = 0.5 m): each sample's shadow ray ends on the
    sphere, |y - C| = R, at the length it is traced to, its near side from a point outside (d = 0.7, 1.5
    and 3 m: the law of cosines either side of d = 1) and its far side from a point inside (d = 0, 0.3,
    0.45), every target at its ray's length along a unit direction (mutants: the near side's length with
    + sqrt or dd / dd, the far side's with dd ** dd, the cone's directions z u, not unit, for sz = 0)."""
    from detp_bake.detp_addon import direct
    from detp_bake.detp_addon.emission import PointEmitter

    C, R = np.array([0.2, -0.1, 1.0]), 0.5
    e = PointEmitter(PointLight(C, np.full(3, POWER), R, False, name="Lamp"))
    dirs = np.array([[0.0, 0, -1], [0.6, 0, -0.8], [0, 0.28, -0.96]])
    x = np.concatenate([C + d * dirs for d in (0.7, 1.5, 3.0, 0.0, 0.3, 0.45)])  # below C
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    seen = []

    def shadowed(g, target, dist):
        k = np.flatnonzero(g > 0)
        seen.append((k, target(k), dist(k)))
        return g

    K = 64
    direct._round_light_samples(e, np.random.default_rng(0), x, n, K, shadowed)
    (k, y, t), = seen
    assert len(k) > 0.4 * len(x) * K and {int(i) for i in k // K} == set(range(len(x)))
    np.testing.assert_allclose(np.linalg.norm(y - C, axis=1), R, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(y - x[k // K], axis=1), t, rtol=1e-9)
    inside = np.linalg.norm(x[k // K] - C, axis=1) < R
    assert inside.any() and (~inside).any()
    # from outside, the near side: the target is no farther than the sphere's centre's tangent length
    d_out = np.linalg.norm(x[k // K] - C, axis=1)[~inside]
    assert np.all(t[~inside] <= np.sqrt(d_out ** 2 - R * R) * (1 + 1e-9))
