"""Engine-level physics on arrays (no Blender data): conservation, seeds, emitters."""
import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.discs import MeshArrays
from detp_bake.detp_addon.emission import build_emitters
from detp_bake.detp_addon.photons import PhotonTracer
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene, SceneError, SpotLight, SunLight


def box_triangles(lo=-1.0, hi=1.0):
    """A closed axis-aligned box as 12 triangles."""
    c = np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (lo, hi)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, cc, d in quads:
        tris += [(a, b, cc), (a, cc, d)]
    return c[np.array(tris)]


def test_closed_black_box_absorbs_everything():
    tris = box_triangles()
    lights = [PointLight(np.array([0.1, -0.2, 0.3]), np.array([50.0, 20.0, 10.0])),
              AreaLight(np.array([0, 0, 0.9]), np.array([0.2, 0, 0]), np.array([0, 0.2, 0]),
                        np.array([0, 0, -1.0]), np.array([30.0, 30.0, 30.0]))]
    scene = Scene(tris, np.zeros((12, 3)), np.zeros((12, 3)), lights=lights)
    tracer = PhotonTracer(scene, max_bounces=8, seed=1)
    segs = list(tracer.batches(200_000, batch_size=50_000))
    power = np.concatenate([s.power for s in segs])
    bounce = np.concatenate([s.bounce for s in segs])
    length = np.concatenate([s.lengths for s in segs])
    # Power leaving the lights equals the power on first segments, to rounding.
    np.testing.assert_allclose(power[bounce == 0].sum(axis=0), [80.0, 50.0, 40.0], rtol=1e-9)
    np.testing.assert_allclose(tracer.emitted_power, [80.0, 50.0, 40.0], rtol=1e-9)
    # Black walls: nothing bounces, nothing escapes (every segment ends inside the box).
    assert bounce.max() == 0
    assert length.max() < 2 * np.sqrt(3) + 1e-6


def test_white_box_energy_balance():
    """Albedo rho everywhere, no bounce limit to speak of: power on segments of bounce k is P rho^k."""
    rho = 0.6
    scene = Scene(box_triangles(), np.full((12, 3), rho), np.zeros((12, 3)),
                  lights=[PointLight(np.zeros(3), np.array([10.0, 10.0, 10.0]))])
    tracer = PhotonTracer(scene, max_bounces=6, seed=2)
    segs = list(tracer.batches(400_000, batch_size=200_000))
    power = np.concatenate([s.power for s in segs])[:, 0]
    bounce = np.concatenate([s.bounce for s in segs])
    for k in range(4):
        # Russian roulette keeps the expectation: relative noise ~ 1/sqrt(survivors) ~ 0.5%.
        got = power[bounce == k].sum()
        assert got == pytest.approx(10.0 * rho ** k, rel=0.02), k


def test_emitters_carry_their_nominal_power():
    rng = np.random.default_rng(0)
    tris = box_triangles(-5, 5)
    lights = [SpotLight(np.zeros(3), np.array([0, 0, -1.0]), np.array([100.0] * 3), 0.8, 0.2),
              SunLight(np.array([0, 0, -1.0]), np.array([2.0] * 3), 0.05)]
    scene = Scene(tris, np.zeros((12, 3)), np.zeros((12, 3)), lights=lights)
    for e in build_emitters(scene):
        k = 400_000
        _, d, p = e.sample(rng, k, k)
        # Sums of k i.i.d. weights: relative noise well under 1% at this k.
        np.testing.assert_allclose(p.sum(axis=0), e.power, rtol=0.01)
        assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    spot = build_emitters(scene)[0]
    # Intensity P/(4 pi) over the cone, blend included: between the blend's inner and outer cones.
    inner = 2 * np.pi * (1 - np.cos(0.4 * (1 - 0.2))) * 100 / (4 * np.pi)
    outer = 2 * np.pi * (1 - np.cos(0.4)) * 100 / (4 * np.pi)
    assert inner < spot.power[0] < outer


def _plane_mesh(n=20, size=2.0, albedo=(0.0, 0.0, 0.0), name="plane"):
    """A grid plane at z = 0 facing +z, (n x n) faces over [-size/2, size/2]^2, every face of albedo
    ``albedo``: (triangles, MeshArrays)."""
    xs = np.linspace(-size / 2, size / 2, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    edges = np.unique(np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]],
                                              quads[:, [3, 0]]]), axis=1), axis=0)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mesh = MeshArrays(name, P, edges, quads.ravel(), np.repeat(np.arange(len(quads)), 4),
                      np.tile([0.0, 0.0, 1.0], (quads.size, 1)), np.tile(np.asarray(albedo, float), (len(quads), 1)))
    return P[tris], mesh


def test_same_seed_same_result_and_seeds_differ():
    tris, mesh = _plane_mesh()
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0, 0, 1.0]), np.array([30.0] * 3))])
    s = BakeSettings(photons=60_000, backend="CPU", seed=7, batch_size=16_384)
    a = bake(scene, [mesh], s).values[0]
    b = bake(scene, [mesh], s).values[0]
    assert np.array_equal(a, b)
    s.seed = 8
    c = bake(scene, [mesh], s).values[0]
    assert not np.array_equal(a, c)
    # ...but they agree to within the noise (about 1/sqrt(crossings) per disc).
    assert abs(c.mean() / a.mean() - 1) < 0.02


def test_no_light_is_an_error():
    tris, mesh = _plane_mesh()
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)))
    with pytest.raises(SceneError, match="no light"):
        bake(scene, [mesh], BakeSettings(photons=1000, backend="CPU"))
    bad = Scene(tris * np.nan, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                lights=[PointLight(np.zeros(3), np.ones(3))])
    with pytest.raises(SceneError, match="NaN"):
        bad.validate()


def _lit_plane(power=30.0, h=1.0):
    tris, mesh = _plane_mesh(n=20, size=2.0)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0, 0, h]), np.array([power] * 3))])
    return scene, mesh


def _closed_form_error(rep, power=30.0, h=1.0):
    """Relative RMSE against the point formula, and the (r/h)^2 bias bound there."""
    c = rep.discs[0].centers
    s2 = (c[:, :2] ** 2).sum(axis=1)
    truth = power / (4 * np.pi) * h / (h * h + s2) ** 1.5 / np.pi
    v = rep.values[0][:, 0]
    r = rep.discs[0].radii.max()
    return float(np.sqrt(np.mean((v - truth) ** 2)) / truth.mean()), 0.75 * (r / h) ** 2


def test_expected_error_predicts_the_actual_error():
    scene, mesh = _lit_plane()
    rep = bake(scene, [mesh], BakeSettings(photons=40_000, backend="CPU", clip=False, sampler="random"))
    actual, bias = _closed_form_error(rep)
    # Independent photons: the sum of squared powers is the variance. The noise dominates at 40k photons
    # (~14%); the bias is ~1% here.
    assert rep.noise_factor == 1.0
    assert 0.75 < actual / rep.expected_error < 1.35 + bias / rep.expected_error


def test_qmc_photons_cut_the_noise_and_the_estimate_follows():
    """Scrambled Halton photons (the default) on the point-lit plane: the emission is 2D and smooth, so the
    error falls well below the independent-photon noise (measured: 4.0% against 14%). The noise is then
    measured from the two halves' difference, which over-states it (QMC halves are negatively correlated):
    the expected error must stay above the actual one (less the bias) but not by more than 2.5x; with no
    QMC measurement at all (factor 1) the ratio would be ~0.3 and fail."""
    scene, mesh = _lit_plane()
    rnd = bake(scene, [mesh], BakeSettings(photons=40_000, backend="CPU", clip=False, sampler="random"))
    rep = bake(scene, [mesh], BakeSettings(photons=40_000, backend="CPU", clip=False))
    actual, bias = _closed_form_error(rep)
    actual_rnd, _ = _closed_form_error(rnd)
    assert actual < 0.5 * actual_rnd
    assert rep.noise_factor < 0.7
    assert 0.4 < actual / rep.expected_error < 1.0 + bias / rep.expected_error


def test_quality_target_traces_until_met():
    scene, mesh = _lit_plane()
    s = BakeSettings(photons=1, backend="CPU", quality=0.04, batch_size=20_000, clip=False)
    rep = bake(scene, [mesh], s)
    assert rep.stop_reason == "quality" and rep.expected_error <= 0.04
    assert rep.photons % 20_000 == 0 and rep.photons >= 40_000  # one batch is far too noisy (~14%)
    actual, bias = _closed_form_error(rep)
    assert actual < 1.35 * 0.04 + bias
    np.testing.assert_allclose(rep.emitted_power, [30.0] * 3, rtol=1e-9)  # averaged runs keep the units


def test_time_budget_and_photon_cap_stop_the_bake():
    scene, mesh = _lit_plane()
    rep = bake(scene, [mesh], BakeSettings(backend="CPU", time_budget=0.5, batch_size=10_000, clip=False))
    assert rep.stop_reason == "time budget" and rep.photons >= 10_000
    rep = bake(scene, [mesh], BakeSettings(backend="CPU", quality=1e-6, max_photons=30_000, batch_size=10_000))
    assert rep.stop_reason == "photon cap" and rep.photons == 30_000 and "asked for" in rep.warnings[-1]
    # A cap under one open run (131,072 photons; the extension's --photons 3000 with --quality): honoured.
    rep = bake(scene, [mesh], BakeSettings(backend="CPU", quality=1e-6, max_photons=3_000))
    assert rep.stop_reason == "photon cap" and rep.photons == 3_000


def test_lights_that_cannot_reach_the_baked_objects_cost_nothing():
    """Two closed boxes, a light in each; baking the floor of box A gives box B's light no photons."""
    a = box_triangles(-1, 1)
    b = box_triangles(3, 5)
    floor_tris, floor = _plane_mesh(n=10, size=1.8)
    floor_tris = floor_tris + [0, 0, -0.99]
    floor.positions = floor.positions + [0, 0, -0.99]
    tris = np.concatenate([a, b, floor_tris])
    lights = [PointLight(np.array([0, 0, 0.5]), np.full(3, 20.0)), PointLight(np.array([4, 4, 4]), np.full(3, 500.0))]
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=lights)
    rep = bake(scene, [floor], BakeSettings(photons=100_000, backend="CPU", clip=False))
    assert rep.light_weights[1] == 0.0 and rep.light_weights[0] == 1.0
    only_a = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=lights[:1])
    ref = bake(only_a, [floor], BakeSettings(photons=100_000, backend="CPU", clip=False))
    # Same photons on the one light that matters: the same result to within noise (~1% over the mean).
    assert abs(rep.values[0].mean() / ref.values[0].mean() - 1) < 0.02


def test_radius_grows_where_photons_are_few():
    """At 20k photons a 20x20 plane's discs (r = edge = 0.1) expect ~50 crossings: they grow (<= 2x) and the
    error against the closed form drops (noise ~1/r; bias ~0.75 (r/h)^2 = 3% at r = 0.2, h = 1). At 2M photons
    they expect > 400 crossings and keep the automatic radius."""
    scene, mesh = _lit_plane()
    # From the mesh spacing (radius scale 1, not the photon count's scale); off by default.
    plain = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", clip=False, radius_scale=1))
    grown = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", clip=False, min_crossings=400,
                                             radius_scale=1))
    r0, r1 = plain.discs[0].radii, grown.discs[0].radii
    assert np.all(r1 >= r0 - 1e-12) and np.all(r1 <= 2 * r0 + 1e-12) and np.median(r1 / r0) > 1.5
    e0, _ = _closed_form_error(plain)
    e1, _ = _closed_form_error(grown)
    assert e1 < 0.75 * e0 and grown.expected_error < 0.75 * plain.expected_error
    many = bake(scene, [mesh], BakeSettings(photons=2_000_000, backend="CPU", clip=False, batch_size=1 << 19,
                                            min_crossings=400, radius_scale=1))
    assert np.allclose(many.discs[0].radii[many.discs[0].radii > 0], r0[r0 > 0].max(), rtol=0.3)


def test_automatic_radius_scale_follows_the_photon_count():
    """Radius scale 0 (the default): (N / 2.56M)^(-1/4) within [1, 2.5], the grown radius under a tenth of the
    scene's bounding radius; an open-ended bake (quality, time) keeps 1; a set scale is used as it is."""
    from detp_bake.detp_addon.bake import auto_radius_scale

    assert auto_radius_scale(10_000) == 2.5 and auto_radius_scale(5_000_000) == 1.0
    assert auto_radius_scale(100_000) == pytest.approx(2.25, abs=0.01)
    assert auto_radius_scale(1_000_000) == pytest.approx(1.26, abs=0.01)
    from detp_bake.detp_addon.emission import scene_bounds

    scene, mesh = _lit_plane()  # 20 x 20 quads over [-1, 1]^2: spacing 0.1; with the light, bounding radius 1.5
    few = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", clip=False))
    one = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", clip=False, radius_scale=1))
    assert few.radius_scale == 2.5 and one.radius_scale == 1.0
    r = few.discs[0].radii[few.discs[0].radii > 0]
    assert np.allclose(r, 0.1 * scene_bounds(scene).radius)  # 2.5 x 0.1, capped at 0.1 x the bounding radius
    # Noise-bound at 20k photons (~10% at r = 0.1): the wider discs cut the error against the closed form
    # (noise ~1/r: 1/1.43; bias 0.75 (r/h)^2 = 1.5% at r = 0.14, h = 1).
    e_few, _ = _closed_form_error(few)
    e_one, _ = _closed_form_error(one)
    assert e_few < 0.85 * e_one
    q = bake(scene, [mesh], BakeSettings(photons=1, backend="CPU", clip=False, quality=0.2, batch_size=20_000))
    assert q.radius_scale == 1.0
    s = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", clip=False, radius_scale=0.5))
    assert s.radius_scale == 0.5 and np.allclose(s.discs[0].radii[s.discs[0].radii > 0], 0.05)
