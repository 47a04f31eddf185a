"""The exact part of a bake's direct light, carried in its report (BakeReport.exact_direct: bake.exact_parts,
direct_light's ``exact``: the light of each shadow-rayed light that is quiet nearly everywhere it reaches,
where its standard error is at most direct.EXACT_TOL of it), and what Open Image Denoise reads (bake_job.oidn_parts: that part set aside, added
back after).

Tolerances: none but float rounding. The black plane's shadow-rayed point light is exact (one ray a disc, no
photons carried: the values are that part bit for bit, and its closed form to 1e-9 relative); a point light's
rays are deterministic and an area light's draws are the same with it or without it (it comes first), so
the parts add up to 1e-12.
"""
import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene

from test_noise import DOWN, _panel

LIGHT = np.array([0.2, -0.1, 1.0])
POWER = 60.0


def _black_plane(cover=False):
    """A black 2 m plane under a point light; ``cover``: a black 0.8 m quad lying on it (coincident faces,
    not baked), under which Cycles reads 0 (bake.stage_coverage)."""
    tris, mesh = _panel("Floor", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=10, albedo=0.0)
    if cover:
        tris = np.concatenate([tris, _panel("Cover", (-0.9, -0.9, 0), (0.8, 0, 0), (0, 0.8, 0), n=2)[0]])
    zero = np.zeros((len(tris), 3))
    return Scene(tris, zero, zero.copy(), lights=[PointLight(LIGHT, np.array([POWER] * 3))]), mesh


def _settings(**kw):
    return BakeSettings(**{"photons": 20_000, "backend": "CPU", "direct": "shadow_rays", "radius": 0.1,
                           "quantity": "IRRADIANCE", "seed": 1, **kw})


def test_a_point_lights_part_is_its_closed_form_and_the_whole_of_a_black_planes_values():
    """A point light shadow-rayed onto a black plane: the photons carry nothing (no first hits, no bounces), so the
    values are its exact part bit for bit, which is the quantity (LIGHTING: E / pi) of P / (4 pi) h / d^3 at each
    disc's centre. (Mutants, each failing: the part left out of the report, taken as irradiance whatever the
    quantity.)"""
    scene, mesh = _black_plane()
    rep = bake(scene, [mesh], _settings(quantity="LIGHTING"))
    (d,), (share,) = rep.exact_direct, rep.exact_share
    assert np.array_equal(share, np.zeros(len(d)))
    c = rep.discs[0].centers
    r = np.linalg.norm(c - LIGHT, axis=1)
    want = POWER / (4 * np.pi) * LIGHT[2] / r ** 3 / np.pi
    assert np.allclose(d, want[:, None], rtol=1e-9, atol=0)
    assert np.array_equal(d, rep.values[0])


def test_under_a_coincident_face_the_part_is_scaled_as_the_values_are():
    """Discs under a face lying on the plane read their uncovered share (0 under it, as Cycles): the exact part
    the same, so on the black plane it is still the values bit for bit (mutant: the share left out)."""
    scene, mesh = _black_plane(cover=True)
    rep = bake(scene, [mesh], _settings())
    assert any("coincides" in w for w in rep.warnings), rep.warnings
    (d,) = rep.exact_direct
    assert (rep.values[0].mean(axis=1) == 0).sum() >= 9  # the covered vertices (16 read 0)
    assert np.array_equal(d, rep.values[0])


def test_an_area_lights_part_is_set_aside_only_where_the_light_is_quiet_nearly_everywhere():
    """An area light shadow-rayed onto the black plane (its noise the bake's noise there: the photons carry
    nothing), 1.5 m up: its relative standard error is 0.10-0.27% over the plane (10th to 90th percentile), so
    it is quiet (at most direct.EXACT_TOL) at 10% of the points, not direct.QUIET_SHARE: no exact part (None).
    With a tolerance of 1% it is quiet everywhere: its light is the exact part, with all of the variance (share
    1; the point light's share is 0). Beside it a point light's part is the point light's, the same bits as a
    bake of it alone (mutants, each failing: every light's part kept, the quiet points kept whatever their
    share, the tolerance on the variance instead of the standard error, the share of the photons' variance)."""
    from detp_bake.detp_addon import direct

    area = AreaLight(np.array([0.1, 0.0, 1.5]), np.array([0.3, 0, 0]), np.array([0, 0.3, 0]), DOWN,
                     np.array([60.0] * 3))
    scene, mesh = _black_plane()
    alone = bake(scene, [mesh], _settings()).exact_direct[0]
    scene.lights = [area]
    rep = bake(scene, [mesh], _settings())
    quiet = rep.noise[0] <= direct.EXACT_TOL
    assert 0.02 < quiet.mean() < 0.5, quiet.mean()
    assert rep.exact_direct is None
    scene.lights = [area, PointLight(LIGHT, np.array([POWER] * 3))]
    both = bake(scene, [mesh], _settings())
    assert np.array_equal(both.exact_direct[0], alone)
    assert np.allclose(both.values[0], alone + rep.values[0], rtol=1e-12, atol=0)
    direct.EXACT_TOL, tol = 0.01, direct.EXACT_TOL
    try:
        assert (rep.noise[0] <= 0.01).all()
        loose = bake(scene, [mesh], _settings())
        assert np.allclose(loose.exact_direct[0], both.values[0], rtol=1e-12, atol=0)
        lit = rep.values[0].mean(axis=1) > 0
        assert lit.all() and np.allclose(loose.exact_share[0], 1.0)
    finally:
        direct.EXACT_TOL = tol


def test_a_sun_with_an_angle_is_set_aside_where_it_is_quiet_at_half_its_points():
    """direct_light's rule (direct.QUIET_SHARE, 0.5): a sun of 1 degree down past the edge of a roof 1 m up, at
    points along the floor across the edge: its penumbra (1.75 cm wide) holds 28% of the lit points from 5 mm
    in the shadow to 35 mm out, the rest are quiet (72%): set aside, all of its light (the penumbra's too) and
    its variance. Points within 8 mm of the edge (22% quiet): not. (Mutant: the share at 0.9, as first set,
    fails the first.)"""
    import math

    from detp_bake.detp_addon import direct as DI
    from detp_bake.detp_addon.emission import build_emitters, scene_bounds
    from detp_bake.detp_addon.photons import EmbreeTracer
    from detp_bake.detp_addon.scene import SunLight

    floor = [[[-3, -3, 0], [3, -3, 0], [3, 3, 0]], [[-3, -3, 0], [3, 3, 0], [-3, 3, 0]]]
    roof = [[[-3, -3, 1], [0, -3, 1], [0, 3, 1]], [[-3, -3, 1], [0, 3, 1], [-3, 3, 1]]]
    zero = np.zeros((4, 3))
    scene = Scene(np.array(floor + roof, float), zero, zero.copy(),
                  lights=[SunLight(np.array([0, 0, -1.0]), np.array([3.0] * 3), angle=math.radians(1.0))])
    em = build_emitters(scene, scene_bounds(scene))
    for (lo, hi), kept in (((-0.005, 0.035), True), ((-0.008, 0.008), False)):
        x = np.column_stack([np.linspace(lo, hi, 200), np.zeros(200), np.full(200, 1e-4)])
        E, var, Ex, vx = DI.direct_light(em, [0], EmbreeTracer(scene), x, np.tile([0, 0, 1.0], (200, 1)), 1e-6,
                                         samples=16, seed=1, exact=True)
        lit = E.mean(axis=1) > 0
        quiet = (var[lit] <= (DI.EXACT_TOL * E[lit].mean(axis=1)) ** 2).mean()
        assert (0.5 < quiet < 0.9) if kept else (quiet < 0.5), quiet
        if kept:
            assert np.array_equal(Ex, E) and np.array_equal(vx, var) and (var > 0).any()
        else:
            assert not Ex.any() and not vx.any()


@pytest.mark.parametrize("kw", [dict(direct="photons"), dict(denoise=True)])
def test_no_part_where_nothing_was_shadow_rayed_or_the_engine_denoised(kw):
    scene, mesh = _black_plane()
    rep = bake(scene, [mesh], _settings(**kw))
    assert rep.exact_direct is None


def test_oidn_reads_all_but_the_exact_part():
    """bake_job.oidn_parts: the exact part is set aside, the rest is OIDN's input (input + set aside = the
    values); without an exact part, the values."""
    from detp_bake.operators import bake_job

    scene, mesh = _black_plane()
    rep = bake(scene, [mesh], _settings())
    v = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    rep.values, rep.exact_direct = [v], [np.array([[0.5, 1.0, 1.5], [0, 0, 0], [3.5, 4.0, 4.5]])]
    (x,), (k,) = bake_job.oidn_parts(rep)
    assert np.array_equal(k, rep.exact_direct[0]) and np.array_equal(x + k, v)
    rep.exact_direct = None
    (x,), k = bake_job.oidn_parts(rep)
    assert k is None and np.array_equal(x, v)
