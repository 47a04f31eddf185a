"""The bake's error estimate against its measured noise (detp_addon/noise.py, direct.py).

The check, for every kind of light: bake a small open box (floor and two walls of grey 0.5, 1,875 discs,
30,000 photons, about 0.3 s a bake on the CPU backend) with seeds 1 to 4, and compare the reported
``expected_error`` (the mean of the four bakes') with the noise measured from the differences of the pairs
(1, 2) and (3, 4) (``noise.pooled_noise``: the RMS over discs of (a - b) / sqrt 2, relative to the mean, the
weighting of expected_error, pooled over the two pairs). Issue 13's goal is agreement within 25%.

Tolerance: the measured noise is itself a noisy figure. Its relative standard error comes from the data
(``pooled_noise``: squared differences summed per block of space wider than the discs' correlation, each
block's variance from its spread over the two pairs); it is 1.5-3% here, and two independent measurements
of the same case agreed within 0.1-5%. The test allows 25% plus three of those standard errors, and
requires the error under 5% (so the check means something). Measured: every case within 0.93-1.01.
"""
import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.direct import samples_for
from detp_bake.detp_addon.discs import MeshArrays
from detp_bake.detp_addon.errors import SettingsError
from detp_bake.detp_addon.noise import pooled_noise
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene, SpotLight, SunLight

N = 24  # cells per side of each panel


def _panel(name, origin, u, v, n=N, albedo=0.5):
    """A quad origin + [0,1]u + [0,1]v cut into n x n cells, facing u x v: (triangles, MeshArrays)."""
    o, u, v = (np.asarray(x, float) for x in (origin, u, v))
    f = np.linspace(0, 1, n + 1)
    A, B = np.meshgrid(f, f, indexing="ij")
    P = o + A.reshape(-1, 1) * u + B.reshape(-1, 1) * v
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    edges = np.unique(np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]],
                                              quads[:, [3, 0]]]), axis=1), axis=0)
    nrm = np.cross(u, v)
    nrm /= np.linalg.norm(nrm)
    mesh = MeshArrays(name, P, edges, quads.ravel(), np.repeat(np.arange(len(quads)), 4),
                      np.tile(nrm, (quads.size, 1)), np.full((len(quads), 3), albedo))
    return P[np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])], mesh


def _box(lights, emitter=False, world=(0.0, 0.0, 0.0), albedo=0.5):
    """Floor (z = 0), back wall (y = 1) and left wall (x = -1) of a 2 m box, open above, in front and on the
    right, of grey ``albedo``; ``emitter``: a 0.4 m emissive square (not baked) at z = 1.6 that lights both
    ways."""
    parts = [_panel("Floor", (-1, -1, 0), (2, 0, 0), (0, 2, 0)),
             _panel("Back", (-1, 1, 0), (2, 0, 0), (0, 0, 2)),
             _panel("Left", (-1, -1, 0), (0, 2, 0), (0, 0, 2))]
    tris = np.concatenate([t for t, _ in parts])
    alb, emi = np.full((len(tris), 3), float(albedo)), np.zeros((len(tris), 3))
    if emitter:
        et, _ = _panel("Lamp", (-0.2, -0.2, 1.6), (0.4, 0, 0), (0, 0.4, 0), n=2)
        tris = np.concatenate([tris, et])
        alb = np.concatenate([alb, np.zeros((len(et), 3))])
        emi = np.concatenate([emi, np.full((len(et), 3), 20.0)])
    return Scene(tris, alb, emi, lights=lights, world=np.asarray(world, float)), [m for _, m in parts]


DOWN = np.array([0.0, 0.0, -1.0])
SUN_DIR = np.array([0.35, -0.45, -0.82]) / np.linalg.norm([0.35, -0.45, -0.82])
CASES = {
    "area": lambda: _box([AreaLight(np.array([0.1, 0.0, 1.5]), np.array([0.3, 0, 0]), np.array([0, 0.3, 0]),
                                    DOWN, np.array([60.0] * 3))]),
    # Black walls: the shadow rays' noise alone (the photons carry nothing), a 0.8 m light 0.5 m from the back wall.
    "area_direct_only": lambda: _box([AreaLight(np.array([0.0, 0.1, 1.2]), np.array([0.4, 0, 0]),
                                                np.array([0, 0.4, 0]), DOWN, np.array([60.0] * 3))], albedo=0.0),
    "sun": lambda: _box([SunLight(SUN_DIR, np.array([3.0] * 3))]),
    "sun_with_angle": lambda: _box([SunLight(SUN_DIR, np.array([3.0] * 3), angle=np.radians(20.0))]),
    "point": lambda: _box([PointLight(np.array([0.2, 0.1, 1.2]), np.array([60.0] * 3))]),
    "spot": lambda: _box([SpotLight(np.array([0.5, -0.6, 1.6]), np.array([-0.4, 0.5, -0.77]) / 1.06,
                                    np.array([150.0] * 3), spot_size=np.radians(70), blend=0.3)]),
    "point_with_radius": lambda: _box([PointLight(np.array([0.2, 0.1, 1.2]), np.array([60.0] * 3), radius=0.1)]),
    "emissive_mesh": lambda: _box([], emitter=True),
    "world": lambda: _box([], world=(0.6, 0.6, 0.6)),
}


# Only for direct = photons: a point light over black walls, where the QMC photons' noise is 0.4x the
# independent-photon one (docs/method.md), so the measured QMC factor matters most.
PHOTON_CASES = {"point_black": lambda: _box([PointLight(np.array([0.2, 0.1, 1.2]), np.array([60.0] * 3))],
                                            albedo=0.0)}


def _measure(case, photons=30_000, direct="shadow_rays", **kw):
    scene, meshes = (CASES.get(case) or PHOTON_CASES[case])()
    vals, errs = [], []
    for seed in (1, 2, 3, 4):
        s = BakeSettings(photons=photons, backend="CPU", direct=direct, radius=2.2 / N, seed=seed,
                         batch_size=8_192, **kw)
        rep = bake(scene, meshes, s)
        vals.append(np.concatenate([v.mean(axis=1) for v in rep.values]))
        errs.append(rep.expected_error)
    centers = np.concatenate([d.centers for d in rep.discs])
    radii = np.concatenate([d.radii for d in rep.discs])
    measured, se = pooled_noise([(vals[0], vals[1]), (vals[2], vals[3])], radii > 0, centers, radii)
    return float(np.mean(errs)), measured, se


@pytest.mark.parametrize("case", list(CASES))
def test_expected_error_matches_the_measured_noise(case):
    expected, measured, se = _measure(case)
    assert measured > 0 and se < 0.05, (measured, se)  # the check itself is precise enough to mean something
    ratio = expected / measured
    assert abs(ratio - 1) < 0.25 + 3 * se, f"{case}: expected {expected:.4f}, measured {measured:.4f} (se {se:.3f})"


@pytest.mark.parametrize("case", ["area", "point", "point_black"])
def test_expected_error_with_photons_only_is_on_the_safe_side(case):
    """All light from the QMC photons (direct = photons): the photon part with its QMC factor measured from
    the even and the odd batches (noise.noise_scale). The two halves of one Halton sequence are negatively
    correlated, so their difference over-reads the noise where QMC works best, on photons that carry direct
    light: measured 1.16 (area), 1.22 (point) and 1.58 (point over black walls) of the noise; 1.24 and 1.64 for
    the last two since recentring's concave-edge term (clipping.edge_term), which lowers the box's edge discs'
    noise more than the expected error reads (measured 0.0697 -> 0.0660, expected 0.1103 -> 0.1085). The test
    pins that: over 0.75 and under 1.7, each widened by three standard errors of the measurement. Without the
    QMC factor (Sigma phi^2 alone) they read 1.26, 1.86 and 2.85: the last two fail. Issue 13's 25% holds
    for the default (shadow rays), where photons carry the indirect light only (test above)."""
    expected, measured, se = _measure(case, direct="photons")
    assert measured > 0 and se < 0.05, (measured, se)
    ratio = expected / measured
    assert 0.75 - 3 * se < ratio < 1.7 + 3 * se, f"{case}: expected {expected:.4f}, measured {measured:.4f} (se {se:.3f})"


def test_direct_samples_follow_the_photons():
    """0 = automatic: at least 16, then half a ray per photon over the discs, on full grids of even side;
    a set count is kept; a negative one is refused with the reason."""
    assert samples_for(100_000, 0, 8_000) == 16
    assert samples_for(1_000_000, 0, 8_000) == 64  # 62.5 -> the next even square
    assert samples_for(3_000_000, 0, 8_000) == 196
    assert samples_for(1_000_000, 0, 1_310_720) == 16  # a 512^2 lightmap keeps the floor
    assert samples_for(10 ** 12, 0, 1) == 4096
    ks = [samples_for(n, 0, 8_000) for n in (1e5, 3e5, 1e6, 3e6, 1e7, 3e7)]
    assert ks == sorted(ks) and ks[-1] > 16 * ks[0]
    for k in ks:
        g = int(round(np.sqrt(k)))
        assert g * g == k and g % 2 == 0
    assert samples_for(1_000_000, 9, 8_000) == 9
    with pytest.raises(SettingsError, match=">= 0"):
        samples_for(1_000, -1, 10)
    with pytest.raises(SettingsError, match="direct_samples"):
        BakeSettings(direct_samples=-2).validate()
    assert BakeSettings().direct_samples == 0


def test_quality_bake_samples_the_direct_light_to_its_target():
    """A quality bake asks the shadow rays for half its target: the area light's direct noise alone must
    then be under it, though 16 rays would not get there."""
    from detp_bake.detp_addon.direct import direct_light
    from detp_bake.detp_addon.emission import build_emitters, scene_bounds
    from detp_bake.detp_addon.photons import EmbreeTracer

    scene, meshes = CASES["area"]()
    x = meshes[0].positions + [0, 0, 0]
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    em = build_emitters(scene, scene_bounds(scene))
    tr = EmbreeTracer(scene)
    E16, v16 = direct_light(em, [0], tr, x, n, 1e-6, samples=16, seed=3)
    err16 = np.sqrt(v16.mean()) / E16.mean()
    target = err16 / 3
    E, v = direct_light(em, [0], tr, x, n, 1e-6, samples=16, seed=3, target=target)
    assert np.sqrt(v.mean()) / E.mean() < target


def test_recentred_discs_report_the_noise_recentring_adds():
    """Recentring moves a cut disc's value by a gradient fitted to its neighbours' noisy values, which adds
    noise (noise.recentre_noise). On the discs next to the box's three contact lines (within r of two of its
    planes, 288 discs), under the area light, eight seed pairs: the reported noise must agree with the
    measured one within 10% plus three of the measurement's standard errors (about 2.5% with eight pairs).
    Without the recentring term they read 0.75 of the measured noise (0.92 with it)."""
    scene, meshes = CASES["area"]()
    vals, sds = [], []
    for seed in range(1, 17):
        s = BakeSettings(photons=30_000, backend="CPU", direct="shadow_rays", radius=2.2 / N, seed=seed,
                         batch_size=8_192)
        rep = bake(scene, meshes, s)
        v = np.concatenate([x.mean(axis=1) for x in rep.values])
        nz = np.concatenate(rep.noise)
        vals.append(v)
        sds.append(np.where(np.isfinite(nz), nz, 0.0) * v)
    c = np.concatenate([d.centers for d in rep.discs])
    r = np.concatenate([d.radii for d in rep.discs])
    near = ((c[:, 2] < r).astype(int) + (c[:, 1] > 1 - r) + (c[:, 0] < -1 + r) >= 2) & (r > 0)
    assert near.sum() > 200
    measured, se = pooled_noise([(vals[i], vals[i + 1]) for i in range(0, 16, 2)], near, c, r)
    mean = np.mean([v[near].mean() for v in vals])
    expected = np.sqrt(np.mean([np.mean(sd[near] ** 2) for sd in sds])) / mean
    assert se < 0.04, se
    assert abs(expected / measured - 1) < 0.10 + 3 * se, (expected, measured, se)


def test_recentre_noise_of_a_known_linear_map():
    """recentre_noise against a map whose effect on independent noise is known: half the discs take the mean
    of themselves and their neighbour (variance x 0.5), the rest are left alone (x 1)."""
    from detp_bake.detp_addon.noise import recentre_noise

    M = 20_000
    rng = np.random.default_rng(5)
    moved = np.arange(M) < M // 2

    def rc(e):
        out = e.copy()
        out[moved] = 0.5 * (e[moved] + np.roll(e, -1, axis=0)[moved])
        return out

    E = 10.0 + np.sin(np.arange(M) * 0.37)  # no two neighbours equal: every moved disc changes
    f = recentre_noise(rc, E, rng.standard_normal(M))
    assert np.all(f[~moved] == 1.0)
    # The fit's own noise over 10,000 discs: the ratio of two chi-square sums, sd about 1.5%.
    assert f[moved][0] == pytest.approx(0.5, abs=0.05)
    assert np.all(recentre_noise(rc, E, np.zeros(M)) == 1.0)  # no difference measured: no factor


def test_automatic_direct_samples_are_at_least_half_a_ray_per_photon_on_the_smallest_even_grid():
    """The documented contract of 0 = automatic (docs/method.md), over photon counts 10^3..10^9 and disc
    counts 1..2*10^6: K >= min(max(0.5 N / M, 16), 4096) (half a shadow ray per photon at least), K is the
    square of an even side, and the next even side down would fall short (rounded up, not to nearest).
    Exact integer arithmetic: no tolerance. E.g. 3e5 photons over 8,000 discs want 18.75: 36, not 16."""
    assert samples_for(300_000, 0, 8_000) == 36
    for N in np.unique(np.logspace(3, 9, 61).astype(np.int64)):
        for M in (1, 7, 100, 1_000, 8_000, 8_153, 65_536, 1_310_720, 2_000_000):
            k = samples_for(int(N), 0, int(M))
            want = min(max(0.5 * N / M, 16), 4096)
            g = int(round(np.sqrt(k)))
            assert g * g == k and g % 2 == 0, (N, M, k)
            assert k >= want - 1e-9, (N, M, k, want)
            assert k == 16 or (g - 2) ** 2 < want, (N, M, k, want)  # the smallest even square that holds it
