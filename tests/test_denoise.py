"""The mesh filter (detp_addon/denoise.py) and the bake's denoise stage (bake.stage_denoise).

Where it must not smear, against closed forms, on one scene: a black floor (2 x 2 m, 40 x 40 cells, 1,681
vertices) with two black walls standing on it (0.3 m high, as long as the floor), under a uniform sky of
radiance 1 (photons: the noise) and a sun of angle 0 at 45 degrees across the walls (shadow rays: exact).
The sun draws a sharp shadow edge behind each wall and a thin lit strip (2 vertex columns) between the first
wall's shadow and the second wall; each wall's foot is a contact line. The truth, E/pi per vertex:
sky x the visible fraction of the sky (a quadrature over 128 x 512 cosine-weighted directions, the walls as
rectangles: 1e-3 accurate), plus the sun's S cos 45 / pi where its ray is not blocked (exact).

Tolerances. The denoised bake is compared with the undenoised one *of the same photons* (two seeds pooled), so
their noise is shared, and the test asks that in each region the denoised RMSE be at most 1.05 x the
undenoised (a shared-noise comparison: the ratio's spread from seed to seed was 0.01-0.03 there). Each region
fails with the filter's edge stopping switched off (k = inf, no crease, albedo or chord test): measured ratios
are in the test's comments.

Flat region: a plane under the sky alone (E/pi = 1 exactly), the denoised error at least 1.5x lower at the
same photons. Honest error: the denoised bake's expected error against its noise measured from seeds 1-4 (two
pairs, noise.pooled_noise), within 20% + 3 of that measurement's standard errors.
"""
import numpy as np
import pytest

from detp_bake.detp_addon import denoise as D
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.denoise import DenoiseError, mesh_filter
from detp_bake.detp_addon.errors import SettingsError
from detp_bake.detp_addon.noise import pooled_noise
from detp_bake.detp_addon.scene import Scene, SunLight

from test_noise import _panel

N = 40  # floor cells per side
H = 0.3  # wall height
X1 = -0.4 + 0.025  # first wall, between vertex columns (spacing 0.05)
STRIP = 0.1  # the lit strip's width
X2 = X1 + H + STRIP  # second wall: the sun at 45 degrees throws the first wall's shadow over [X1, X1 + H]
SUN = 2.0
SPACING = 2.0 / N
R = 2.0 * SPACING  # the discs' radius


def _quad(x, y0, y1, h):
    """The wall x = const, y0..y1, 0..h, as two triangles."""
    a, b, c, d = [x, y0, 0], [x, y1, 0], [x, y1, h], [x, y0, h]
    return np.array([[a, b, c], [a, c, d]], float)


def _walls_scene(walls=True):
    tris, floor = _panel("Floor", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=N, albedo=0.0)
    if walls:
        tris = np.concatenate([tris, _quad(X1, -1, 1, H), _quad(X2, -1, 1, H)])
    zero = np.zeros((len(tris), 3))
    d = np.array([np.sin(np.pi / 4), 0.0, -np.cos(np.pi / 4)])  # the sun's light travels +x and down
    lights = [SunLight(d, np.array([SUN] * 3))] if walls else []
    return Scene(tris, zero, zero.copy(), lights=lights, world=np.array([1.0, 1.0, 1.0])), floor


def _truth(c):
    """E/pi on the floor at points c (n, 3): the sky's visible fraction plus the sun where it is not blocked."""
    nt, na = 128, 512
    u = (np.arange(nt) + 0.5) / nt
    phi = (np.arange(na) + 0.5) / na * 2 * np.pi
    st = np.sqrt(u)[:, None]  # cosine-weighted: sin(theta) = sqrt(u)
    w = np.stack([np.broadcast_to(st * np.cos(phi), (nt, na)), np.broadcast_to(st * np.sin(phi), (nt, na)),
                  np.broadcast_to(np.sqrt(1 - u)[:, None], (nt, na))], -1).reshape(-1, 3)
    out = np.empty(len(c))
    for a in range(0, len(c), 32):
        p = c[a:a + 32, None, :]
        blocked = np.zeros((len(p), len(w)), bool)
        for xw in (X1, X2):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (xw - p[..., 0]) / w[None, :, 0]
            blocked |= (t > 0) & (np.abs(p[..., 1] + t * w[None, :, 1]) <= 1) & (t * w[None, :, 2] <= H)
        out[a:a + 32] = 1.0 - blocked.mean(axis=1)
    x = c[:, 0]
    shade = ((x > X1) & (x < X1 + H)) | ((x > X2) & (x < X2 + H))
    return out + np.where(shade, 0.0, SUN * np.cos(np.pi / 4) / np.pi)


def _settings(denoise, seed, photons=200_000, **kw):
    return BakeSettings(photons=photons, backend="CPU", direct="shadow_rays", radius=R, seed=seed,
                        batch_size=16_384, denoise=denoise, **kw)


def _regions(c):
    x, inner = c[:, 0], np.abs(c[:, 1]) < 0.9
    near = (lambda a, tol=1.5 * SPACING: np.abs(x - a) < tol)
    return {"shadow edge": inner & (near(X1 + H) | near(X2 + H)),
            "contact line": inner & (near(X1) | near(X2)),
            "thin strip": inner & (x > X1 + H) & (x < X2)}


def _lightmap(scene, res=64):
    """The floor's lightmap discs: UV = (x + 1, y + 1) / 2, res x res texels, one island."""
    from detp_bake.detp_addon.texels import texel_discs

    tris = scene.triangles[:2 * N * N]
    _, tv = np.unique(np.round(tris.reshape(-1, 3), 9), axis=0, return_inverse=True)
    return texel_discs("Floor", tris, np.tile([0, 0, 1.0], (len(tris), 3, 1)), (tris[..., :2] + 1) / 2,
                       np.zeros((len(tris), 3)), res, res, radius=R, tri_verts=tv.reshape(-1, 3)).discs


def _region_errors(monkeypatch=None, off=False, seeds=(1, 2), texels=False):
    scene, floor = _walls_scene()
    if texels:
        floor = _lightmap(scene)
    if off:  # every edge-stopping test switched off
        for name in ("mesh_filter", "texel_filter"):
            kw = getattr(D, name).__kwdefaults__
            monkeypatch.setitem(kw, "k", np.inf)
            monkeypatch.setitem(kw, "crease_deg", 180.0)
            monkeypatch.setitem(kw, "albedo_tol", np.inf)
            real = getattr(D, name)
            monkeypatch.setattr(D, name, (lambda f: lambda *a, **k: f(*a, **{**k, "clip": None}))(real))
        # a vertex target's plan (bake.mesh_plan: the rings and the geometric tests), made afresh with them off,
        # and its filter's statistical test off
        from detp_bake.detp_addon import bake as B

        monkeypatch.setattr(B, "mesh_plan", lambda nb, geo, kw: D.MeshPlan(
            nb, *geo, **{**kw, "clip": None}, crease_deg=180.0, albedo_tol=np.inf))
        real_filter = D.MeshPlan.filter
        monkeypatch.setattr(D.MeshPlan, "filter", lambda self, v, s, k=None: real_filter(self, v, s, k=np.inf))
    sq = {}
    for seed in seeds:
        for dn in (False, True):
            rep = bake(scene, [floor], _settings(dn, seed))
            c = rep.discs[0].centers
            regions = _regions(c)
            if not sq:
                need = np.logical_or.reduce(list(regions.values()))
                truth = np.full(len(c), np.nan)
                truth[need] = _truth(c[need])
            err = rep.values[0][:, 0] - truth
            for name, m in regions.items():
                sq.setdefault((name, dn), []).append(err[m] ** 2)
    return {name: float(np.sqrt(np.mean(np.concatenate(sq[(name, True)])) /
                                np.mean(np.concatenate(sq[(name, False)]))))
            for name in ("shadow edge", "contact line", "thin strip")}


def test_the_closed_form_is_what_the_undenoised_bake_reads():
    """The premise: the scene's truth is right (the undenoised bake within its noise of it, off the edges)."""
    scene, floor = _walls_scene()
    rep = bake(scene, [floor], _settings(False, 3))
    c = rep.discs[0].centers
    far = np.ones(len(c), bool)
    for a in (X1, X2, X1 + H, X2 + H):
        far &= np.abs(c[:, 0] - a) > 2.5 * R
    far &= np.abs(c[:, :2]).max(axis=1) < 0.9
    v, t = rep.values[0][far, 0], _truth(c[far])
    z = (v - t) / (rep.noise[0][far] * v)
    # Measured: mean z 0.01, RMS z 0.67 (the QMC halves' noise estimate is on the safe side, docs/method.md).
    assert abs(z.mean()) < 0.25 and 0.4 < np.sqrt(np.mean(z * z)) < 1.3, (z.mean(), np.sqrt(np.mean(z * z)))


@pytest.mark.parametrize("texels", [False, True])
def test_denoising_does_not_smear_edges_contact_lines_or_a_thin_strip(texels):
    """The floor's vertices, and its 64 x 64 lightmap (the texel filter). Measured (seeds 1, 2): vertices:
    shadow edge 0.54, contact line 0.91, thin strip 0.95; texels 0.57, 0.93, 0.95 (0.63, 0.92, 0.93 with the
    photons' and the shadow rays' parts filtered together, bake.SPLIT_DIRECT_TEXELS off)."""
    ratios = _region_errors(texels=texels)
    for name, r in ratios.items():
        assert r <= 1.05, (name, ratios)


def test_a_lightmaps_quiet_light_passes_the_texel_filter_as_it_is(monkeypatch):
    """The texel filter leaves the quiet lights' light (Direct.exact: the sun of angle 0 here) out of what it
    filters and adds it back (bake.SPLIT_DIRECT_TEXELS), so the sun's shadow edge is its own: against filtering
    the sum, the same photons, the shadow edge's denoised error over the undenoised reads 0.57 against 0.63
    (seeds 1, 2; 0.64 against 0.69 on seeds 3, 4, 0.60 against 0.65 on 5, 6: the pair moves together, the gap
    stays). Asked: at most 0.97 of the sum's, paired. The other regions read the same to 1e-6 (the sky's photons
    are what is filtered there either way): within 1%."""
    from detp_bake.detp_addon import bake as B

    apart = _region_errors(texels=True)
    monkeypatch.setattr(B, "SPLIT_DIRECT_TEXELS", False)
    summed = _region_errors(texels=True)
    assert apart["shadow edge"] <= 0.97 * summed["shadow edge"], (apart, summed)
    for name in ("contact line", "thin strip"):
        assert abs(apart[name] / summed[name] - 1) < 0.01, (apart, summed)


def test_a_lightmap_with_a_quiet_and_a_noisy_light_is_filtered_and_its_noise_measured():
    """The walls' floor as a lightmap under its sun (quiet: set aside) and an area light (noisy: filtered with the
    photons, its noise drawn into the filter's input): the filter runs and measures its noise, which falls below
    the undenoised figure. Measured (seeds 1-4): expected 2.35-2.43% against 1.33% from the seeds (1.8x, on the
    safe side as this QMC black floor reads in docs/denoise.md's table), undenoised 2.87%. Asked: measured, the
    figure within [0.9, 2.5] x the seeds' noise and below the undenoised one, the values finite and >= 0."""
    from detp_bake.detp_addon.scene import AreaLight

    scene, _ = _walls_scene()
    scene.lights = scene.lights + [AreaLight(np.array([0.3, 0.0, 1.2]), np.array([0.3, 0, 0]),
                                             np.array([0, 0.3, 0]), np.array([0, 0, -1.0]), np.array([40.0] * 3))]
    floor = _lightmap(scene)
    outs, exps = [], []
    for seed in (1, 2):
        rep = bake(scene, [floor], _settings(True, seed))
        d = rep.denoise
        assert d["mode"] == "TEXEL" and d["measured"]
        assert 0 < d["expected_relative_rmse"] < d["expected_relative_rmse_undenoised"]
        v = rep.values[0]
        assert np.isfinite(v).all() and v.min() >= 0
        outs.append(v.mean(axis=1))
        exps.append(d["expected_relative_rmse"])
    a, b = outs
    noise = np.sqrt(np.mean((a - b) ** 2) / 2) / (0.5 * (a.mean() + b.mean()))
    assert 0.9 <= np.mean(exps) / noise <= 2.5, (exps, noise)


@pytest.mark.parametrize("texels", [False, True])
def test_without_edge_stopping_it_smears(monkeypatch, texels):
    """The mutant the test above guards against: every stopping test off. Measured: vertices: contact line
    1.24, thin strip 1.97 (the sky's photons filtered across the walls); texels 1.41, 2.17. The sun's shadow
    edge stays (vertices 0.65, texels 1.02): the bake filters the shadow rays' part apart from the photons'
    (bake.SPLIT_DIRECT, SPLIT_DIRECT_TEXELS), and a sun of angle 0 has no noise there to filter (it read 4.1
    on vertices and 3.7 on texels when the sum was filtered)."""
    ratios = _region_errors(monkeypatch, off=True, texels=texels)
    for name, r in ratios.items():
        if name == "shadow edge":
            assert r <= 1.05, (name, ratios)
        else:
            assert r > 1.2, (name, ratios)


def _sky_plane(seed, denoise, photons=40_000, texels=False, **kw):
    scene, floor = _walls_scene(walls=False)
    return bake(scene, [_lightmap(scene) if texels else floor], _settings(denoise, seed, photons=photons, **kw))


@pytest.mark.parametrize("texels", [False, True])
def test_flat_region_error_is_at_least_one_and_a_half_times_lower(texels):
    """A plane under the sky alone: E/pi = 1 everywhere (exact); at the same photons the denoised RMSE is at
    least 1.5x lower (measured over seeds 1, 2: 2.1x on the vertices at strength 1; 2.8x on a 64 x 64
    lightmap). Its inner part only (the open edge's elements have one-sided neighbourhoods)."""
    e = {}
    for dn in (False, True):
        sq = []
        for seed in (1, 2):
            rep = _sky_plane(seed, dn, texels=texels)
            assert not dn or rep.denoise["mode"] == ("TEXEL" if texels else "MESH")
            inner = np.abs(rep.discs[0].centers[:, :2]).max(axis=1) < 0.8
            sq.append((rep.values[0][inner, 0] - 1.0) ** 2)
        e[dn] = float(np.sqrt(np.mean(np.concatenate(sq))))
    assert e[False] / e[True] >= 1.5, e


def test_the_texel_filter_keeps_a_dim_planes_mean():
    """A 128 x 128 lightmap of the sky plane at 2,500 photons: about 48% noise per disc, the discs 6 texels
    in radius, so a texel's 1-ring holds nearly its own photons. Weights kern / s2 with s2 averaged over that
    1-ring followed each texel's own photons and took a harmonic mean: the denoised mean read 0.857 and 0.887
    of the undenoised (seeds 1, 2; 0.859, 0.844 at 3, 4). With the kernel alone: 0.984, 0.996 (0.982,
    0.988). The fresh L-room's default 512² lightmaps (bench/lightmap_fresh.py, 1 M photons) read 10-21% low
    on their dimmest faces that way (0.98-1.01 undenoised)."""
    scene, _ = _walls_scene(walls=False)
    lm = _lightmap(scene, res=128)
    m = {}
    for dn in (False, True):
        vals = []
        for seed in (1, 2):
            rep = bake(scene, [lm], _settings(dn, seed, photons=2_500))
            assert not dn or rep.denoise["mode"] == "TEXEL"
            vals.append(rep.values[0][np.abs(rep.discs[0].centers[:, :2]).max(axis=1) < 0.8, 0])
        m[dn] = float(np.concatenate(vals).mean())
    assert m[True] / m[False] >= 0.96, m


def _photon_discs(seed, n=96, crossings=8.0, heavy=0.1, big=10.0):
    """A synthetic n x n texel grid on a unit plane, discs of 6 texels' radius, each texel the sum of the
    photons in its disc: a Poisson field of about ``crossings`` photons a disc, a share ``heavy`` of them
    ``big`` times the others' power (photons of several lights and bounces), and the noise each texel's own
    sqrt(sum phi^2), as the bake's."""
    rng = np.random.default_rng(seed)
    h, r = 1.0 / n, 6.0 / n
    y, x = np.mgrid[0:n, 0:n]
    P = np.stack([(x.ravel() + 0.5) * h, (y.ravel() + 0.5) * h, np.zeros(n * n)], axis=1)
    k = rng.poisson(crossings / (np.pi * r * r))
    at = rng.random((k, 2))
    w = np.where(rng.random(k) < heavy, big, 1.0)
    inside = ((P[:, None, :2] - at[None]) ** 2).sum(axis=-1) < r * r
    a = np.pi * r * r
    return (inside * w).sum(axis=1) / a, np.sqrt((inside * w * w).sum(axis=1)) / a, P, r, n


def test_the_texel_filters_guard_does_not_keep_the_texels_that_got_fewer_photons():
    """The guard (an element whose filtered variance would exceed its noise keeps its value) read each texel's
    own noise, which follows its own photons: with photons of unequal power it kept the texels that got fewer
    (and the weaker ones) and filtered the others toward their neighbours, a downward bias. Over four seeds
    of _photon_discs (noise 58-69% per disc) the filtered mean read 0.957 of the unfiltered (0.944-0.971);
    against the candidates' mean noise, 1.003 (0.994-1.011). The fresh L-room's dimmest faces read 0.93 of
    Cycles that way (bench/lightmap_fresh.py), 1.00 after."""
    ratios = []
    for seed in range(4):
        v, s, P, r, n = _photon_discs(seed)
        vals = v[:, None] * np.ones(3)
        F = D.texel_filter(vals, s, np.arange(n * n), np.zeros(n * n, np.int64), n, P,
                           np.tile([0.0, 0.0, 1.0], (n * n, 1)), np.full(n * n, r))
        inner = np.abs(P[:, :2] - 0.5).max(axis=1) < 0.4
        ratios.append(F.apply(vals)[inner, 0].mean() / v[inner].mean())
    assert abs(np.mean(ratios) - 1.0) <= 0.02, ratios


def test_a_texture_edge_stays_sharp_in_the_written_colour():
    """A plane of two albedos (0.9 | 0.1, the edge between vertex columns) under the sky alone, baked as
    COMBINED (albedo x E / pi; truth: albedo x 1): the filter runs on the irradiance, before the albedo is
    multiplied in, so the edge is not blurred. Measured: denoised/undenoised RMSE 0.64 within 2 spacings of
    the edge; with the filter run on the written colour instead (and the albedo test off), 2.2."""
    tris, floor = _panel("Floor", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=N, albedo=0.0)
    fx = tris.mean(axis=1)[:, 0]
    alb = np.where((fx < 0.025)[:, None], 0.9, 0.1) * np.ones(3)
    quads = np.arange(N * N)
    floor.face_albedo = alb[quads]  # _panel's triangles: quads' first halves, then their second halves
    scene = Scene(tris, alb, np.zeros_like(alb), world=np.array([1.0, 1.0, 1.0]))
    sq = {}
    for seed in (1, 2):
        for dn in (False, True):
            rep = bake(scene, [floor], _settings(dn, seed, photons=40_000, quantity="COMBINED"))
            c = rep.discs[0].centers
            truth = rep.discs[0].albedo[:, 0]
            m = (np.abs(c[:, 0] - 0.025) < 2 * SPACING) & (np.abs(c[:, 1]) < 0.9)
            sq.setdefault(dn, []).append((rep.values[0][m, 0] - truth[m]) ** 2)
    ratio = float(np.sqrt(np.mean(np.concatenate(sq[True])) / np.mean(np.concatenate(sq[False]))))
    assert ratio <= 1.05, ratio


@pytest.mark.parametrize("case", ["area", "world"])
def test_denoised_expected_error_is_its_measured_noise(case):
    """The expected error after denoising (the filter's effect measured on the held-out halves) against the
    noise of four denoised bakes that differ in the seed (two pairs, noise.pooled_noise), on test_noise.py's
    open box (30,000 photons, automatic radius). Measured: expected / measured 0.88 (area light, 0.0292
    against 0.0330), 1.19 (world, 0.095 against 0.080). The filter's weights read the values, which the
    measurement (a fixed W on the held-out halves) does not see; the QMC halves overstate the smooth part of the
    noise, which the filter leaves (docs/denoise.md). Required: between 0.8 and 1.45, each widened by 3 of the
    measurement's standard errors, and under 0.9 x the undenoised figure. Watched failing: the filter's
    measured ratio left out (the undenoised noise reported for the denoised bake: 1.28 and 1.8 the measured,
    and not under 0.9 x itself). Not told apart: the noise of independent neighbours (sum W^2 v), which read
    0.9-1.0 here too."""
    from test_noise import CASES

    scene, meshes = CASES[case]()
    vals, errs = [], []
    for seed in (1, 2, 3, 4):
        rep = bake(scene, meshes, BakeSettings(photons=30_000, backend="CPU", direct="shadow_rays",
                                               seed=seed, batch_size=8_192, denoise=True))
        assert rep.denoise["mode"] == "MESH" and rep.denoise["measured"]
        vals.append(np.concatenate([v.mean(axis=1) for v in rep.values]))
        errs.append(rep.expected_error)
    centers = np.concatenate([d.centers for d in rep.discs])
    radii = np.concatenate([d.radii for d in rep.discs])
    measured, se = pooled_noise([(vals[0], vals[1]), (vals[2], vals[3])], radii > 0, centers, radii)
    expected = float(np.mean(errs))
    assert 0.8 - 3 * se < expected / measured < 1.45 + 3 * se, (expected, measured, se)
    assert expected < 0.9 * rep.denoise["expected_relative_rmse_undenoised"]  # it did denoise


def test_linear_gradients_and_exact_values_pass_unchanged():
    """The local-linear fit reproduces a linear field (to rounding), at the open border too; elements of no
    noise (single-ray direct light) keep their values bit for bit."""
    _, floor = _panel("P", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=20)
    from detp_bake.detp_addon.discs import build_discs

    ds = build_discs(floor, radius=0.13)
    c = ds.centers
    f = 2.0 + 0.7 * c[:, 0] - 0.4 * c[:, 1]
    F = mesh_filter(f, np.full(len(f), 0.05), ds.neighbours, c, ds.normals, ds.radii, k=np.inf)
    assert F.stats["filtered"] == len(f)
    # The report's mean neighbour count is the filter's own: its off-diagonal entries over the rows filtered
    # (mutant: times for over).
    assert F.stats["neighbours_mean"] == (F.rows != F.cols).sum() / F.stats["filtered"] > 4
    # The ridge on the slope (RIDGE) leaves a little at the open border.
    assert np.abs(F.apply(f) - f).max() < 2e-3 * f.mean()
    G = mesh_filter(f, np.zeros(len(f)), ds.neighbours, c, ds.normals, ds.radii)
    assert np.array_equal(G.apply(f), f)


def test_albedo_and_crease_edges_stop_it():
    """A step in the values along an albedo edge (or a crease) that the statistical test alone would not see
    (half a standard deviation): the filter does not cross it; with the albedo test off it does."""
    _, floor = _panel("P", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=30)
    from detp_bake.detp_addon.discs import build_discs

    ds = build_discs(floor, radius=0.09)
    c = ds.centers
    left = c[:, 0] < 0
    alb = np.where(left[:, None], 0.8, 0.2) * np.ones(3)
    f = np.where(left, 1.0, 1.025)  # the true step, half of sigma
    sig = np.full(len(f), 0.05)
    on = mesh_filter(f, sig, ds.neighbours, c, ds.normals, ds.radii, albedo=alb).apply(f)
    off = mesh_filter(f, sig, ds.neighbours, c, ds.normals, ds.radii, albedo=alb, albedo_tol=np.inf).apply(f)
    edge = np.abs(c[:, 0]) < 0.1
    assert np.abs(on - f)[edge].max() < 1e-9
    assert np.abs(off - f)[edge].max() > 5e-3
    # A crease: the same values, the right half's normals turned by 40 degrees.
    n = np.where(left[:, None], ds.normals, [np.sin(0.7), 0.0, np.cos(0.7)])
    cr = mesh_filter(f, sig, ds.neighbours, c, n, ds.radii).apply(f)
    assert np.abs(cr - f)[edge].max() < 1e-9


def test_texel_grid_survives_a_job_file(tmp_path):
    """A lightmap bake in a worker process reads its discs from a job file: the texel grid goes with them."""
    from detp_bake.detp_addon import jobio

    scene, _ = _walls_scene(walls=False)
    ds = _lightmap(scene, res=16)
    jobio.save_job(tmp_path / "job.npz", scene, [ds], BakeSettings())
    got = jobio.load_job(tmp_path / "job.npz")[1][0]
    assert got.texel_width == 16 and np.array_equal(got.texel_island, ds.texel_island)


def test_settings_and_report():
    with pytest.raises(SettingsError, match="denoise_strength must be a number from 0.05 to 4"):
        BakeSettings(denoise_strength=0.0).validate()
    with pytest.raises(SettingsError, match="denoise_strength must be a number from 0.05 to 4"):
        BakeSettings(denoise_strength="strong").validate()
    rep = _sky_plane(1, True, photons=8_000)
    s = rep.summary()["denoise"]
    assert s["mode"] == "MESH" and s["strength"] == 1.0 and s["measured"]
    assert s["expected_relative_rmse"] == pytest.approx(rep.expected_error)
    assert s["expected_relative_rmse"] < s["expected_relative_rmse_undenoised"]
    assert _sky_plane(1, False, photons=8_000).summary()["denoise"] == {"mode": "OFF"}
    with pytest.raises(DenoiseError, match="rows"):
        mesh_filter(np.ones(3), np.ones(2), np.zeros((0, 2), int), np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3))


def _two_islands(n=30, seed=0, offset=0.0, scale=1.0):
    """A synthetic n x n lightmap of a plane, its left and right halves two UV islands that meet in 3D (a seam):
    positions on a grid of spacing h, a smooth field with a step (a shadow edge, 6 sigma: the statistical test
    stops at it) and a gradient, noise 5% (sigma known), a clip chord along the bottom rows (a wall there)."""
    h = 2.0 / n
    y, x = np.mgrid[0:n, 0:n]
    P = np.stack([x.ravel() * h, y.ravel() * h, np.zeros(n * n)], axis=1) + offset
    N = np.tile([0.0, 0.0, 1.0], (n * n, 1))
    r = np.full(n * n, 1.5 * h)
    island = (x >= n // 2).ravel().astype(np.int64)
    truth = 1.0 + 0.3 * x.ravel() / n + np.where(y.ravel() > n // 3, 0.3, 0.0)
    sig = 0.05 * truth
    rng = np.random.default_rng(seed)
    v = (truth + sig * rng.standard_normal(n * n))[:, None] * np.array([1.0, 0.9, 1.1])
    clip = np.full((n * n, 1, 4), 1e30)
    low = y.ravel() < 2
    clip[low, 0] = [0.0, -1.0, 0.0, 0.5 * h]  # a wall half a spacing below the first row
    return dict(values=v * scale, sigma=sig * scale, e2d=np.arange(n * n), island=island, width=n, positions=P,
                normals=N, radii=r, clip=clip)


def test_the_texel_grid_filter_is_the_general_filter_on_its_neighbours():
    """The texel filter's dense grid arrays (float32) give the filter the general pair-list code (_core, float64:
    the mesh filter's) gives on the same candidate neighbours: the same weights to float32 rounding (1e-5 of
    the values, against errors of 5%)."""
    a = _two_islands()
    plan = D.TexelPlan(a["e2d"], a["island"], a["width"], a["positions"], a["normals"], a["radii"], clip=a["clip"])
    F = plan.filter(a["values"], a["sigma"])
    M = len(a["radii"])
    ctx = D._Ctx(a["values"], a["sigma"], plan.ring1, a["positions"], a["normals"], a["radii"], None, None,
                 a["clip"], 1.0, D.EDGE_K, D.CREASE_DEG, D.ALBEDO_TOL)
    ctx.s2w = np.where(np.isfinite(ctx.s2), 1.0, np.inf)  # (the texel filter's weights: the kernel alone)
    ctx.guard_local = True  # (and its guard: against its candidates' mean noise)
    live = plan.kern > 0
    I = np.broadcast_to(np.arange(M), plan.J.shape)[live]
    J = plan.J[live]
    sel = ctx.noisy[I]
    rows, cols, L, _ = D._core(ctx, 0, M, I[sel], J[sel], geo_done=int(live.sum()))
    G = D.MeshFilter(M, rows, cols, L)
    assert F.stats["filtered"] > 0.9 * M and F.stats["stopped_fraction"] > 0.05  # the tests do stop some
    z = np.random.default_rng(5).standard_normal((M, 3))
    for x in (a["values"], z):
        assert np.abs(F.apply(x) - G.apply(x)).max() < 1e-5 * np.abs(x).max()
    assert np.abs(F.variance(a["sigma"] ** 2) - G.variance(a["sigma"] ** 2)).max() < 1e-5 * a["sigma"].max() ** 2


def test_the_texel_filter_keeps_to_its_islands_and_walls_and_to_any_scale():
    """No weight joins two UV islands (a seam's two sides are filtered apart, though they meet in 3D), none
    crosses a wall's chord; the filter is the same far from the origin and for values 1e20 times smaller
    (float32 inside)."""
    a = _two_islands()
    F = D.texel_filter(a["values"], a["sigma"], a["e2d"], a["island"], a["width"], a["positions"], a["normals"],
                       a["radii"], clip=a["clip"])
    nz = F.weights != 0
    rows = np.broadcast_to(np.arange(F.M), F.cols.shape)
    assert nz[1:].sum() > 5 * F.M  # it does filter
    assert (a["island"][rows[nz]] == a["island"][F.cols[nz]]).all()
    # The wall lies along -y of the bottom two rows: nothing below it, and their neighbours along it only.
    y = a["positions"][:, 1]
    h = 2.0 / a["width"]
    low = rows[nz] < 2 * a["width"]
    assert (np.abs(y[F.cols[nz]][low] - y[rows[nz]][low]) <= 0.5 * 1.5 * h + 1e-9).all()
    one = D.texel_filter(a["values"], a["sigma"], a["e2d"], np.zeros_like(a["island"]), a["width"],
                         a["positions"], a["normals"], a["radii"], clip=a["clip"])
    cross = one.weights != 0
    assert (a["island"][rows[cross]] != a["island"][one.cols[cross]]).any()  # the check above can fail
    y0 = F.apply(a["values"])
    for kw in (dict(offset=np.array([3e5, -2e5, 1e5])), dict(scale=1e-20)):
        b = _two_islands(**kw)
        G = D.texel_filter(b["values"], b["sigma"], b["e2d"], b["island"], b["width"], b["positions"], b["normals"],
                           b["radii"], clip=b["clip"])
        s = kw.get("scale", 1.0)
        assert np.abs(G.apply(b["values"]) / s - y0).max() < 1e-5 * np.abs(y0).max()


def test_elements_on_a_walls_foot_are_each_others_neighbours():
    """A floor ending at a wall's foot (y = 0), its last vertex row on the line: each of those discs has the
    wall's chord through its centre, D about 0 and of either sign in float32 geometry (the Cornell box's
    ceiling edge read D = -3.2e-8), so with no tolerance every neighbour along the line lay "beyond" it and the
    row was left unfiltered (3.8% of the box's error was that row's noise). The row's elements take each other
    (within the contact band), never the rows behind them, and their noise falls; watched failing with the
    chord test's tolerance back at 1e-9 x D + 1e-12 (no neighbours, variance ratio 1), and with the contact
    reach at 1 (two neighbours: the longer reach along a wall is what the noisier half discs need)."""
    _, floor = _panel("P", (-1, -1, 0), (2, 0, 0), (0, 1, 0), n=20)  # y in -1..0, spacing 0.1 by 0.05
    from detp_bake.detp_addon.discs import build_discs

    ds = build_discs(floor, radius=0.08)  # the contact band (0.04) short of the next row (0.05)
    c = ds.centers
    M = len(c)
    clip = np.full((M, 1, 4), D.NO_CLIP)
    near = -c[:, 1] < ds.radii  # the wall (y = 0) within the radius
    rng = np.random.default_rng(3)
    clip[near, 0, :3] = [0.0, 1.0, 0.0]
    clip[near, 0, 3] = -c[near, 1] + rng.choice([-3.2e-8, 3.2e-8], near.sum())  # the float32 geometry's D
    f = 1.0 + 0.05 * rng.standard_normal(M)
    F = mesh_filter(f, np.full(M, 0.05), ds.neighbours, c, ds.normals, ds.radii, clip=clip, k=np.inf)
    foot = np.abs(c[:, 1]) < 1e-9
    nb = np.bincount(F.rows[F.rows != F.cols], minlength=M)
    # along the line the reach is CONTACT_REACH (2) x rho = 0.32: three each way at 0.1 (rho alone: one)
    assert foot.sum() == 21 and nb[foot & (np.abs(c[:, 0]) < 0.65)].min() >= 5, nb[foot]
    assert nb[foot].max() <= 6, nb[foot]  # ... and no farther (mutant: CONTACT_REACH / rho, metres of reach)
    pairs = F.rows != F.cols
    i, j = F.rows[pairs], F.cols[pairs]
    assert not (foot[i] & ~foot[j]).any()  # the rows behind: off the contact band
    v = F.variance(np.full(M, 0.05 ** 2))
    assert np.median(v[foot]) < 0.6 * 0.05 ** 2, np.median(v[foot]) / 0.05 ** 2


def test_the_shadow_rays_light_is_not_blurred_with_the_photons():
    """A black floor under the sky (photons: the noise) and a point light 0.3 m above it (shadow rays: exact,
    a peak of curvature -6 / h^2): the photons' and the shadow rays' parts are filtered apart, each by its own
    noise, so the exact peak passes as it is and only the sky's noise is filtered. Truth: 1 + the point
    light's E / pi. Within 0.4 m of the peak the denoised RMSE over the undenoised (same photons, seeds 1 and
    2): 0.35 measured; filtering their sum (bake.SPLIT_DIRECT off, the mutant) blurred the peak: 0.80."""
    from detp_bake.detp_addon.scene import PointLight

    tris, floor = _panel("Floor", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=N, albedo=0.0)
    zero = np.zeros((len(tris), 3))
    h, power = 0.3, 6.0
    scene = Scene(tris, zero, zero.copy(), lights=[PointLight(np.array([0.0, 0.0, h]), np.array([power] * 3))],
                  world=np.array([1.0, 1.0, 1.0]))
    sq = {False: [], True: []}
    for seed in (1, 2):
        for dn in (False, True):
            rep = bake(scene, [floor], _settings(dn, seed, photons=40_000))
            c = rep.discs[0].centers
            truth = 1.0 + power / (4 * np.pi) * h / ((c ** 2).sum(axis=1) + h * h) ** 1.5 / np.pi
            near = np.hypot(c[:, 0], c[:, 1]) < 0.4
            sq[dn].append((rep.values[0][near, 0] - truth[near]) ** 2)
    ratio = float(np.sqrt(np.mean(np.concatenate(sq[True])) / np.mean(np.concatenate(sq[False]))))
    assert ratio < 0.5, ratio


def _grow_reference(P, rho, adj, ring1, max_rings):
    """Each element's neighbourhood by a plain breadth-first search: ring 1 its pairs ``ring1``, then each ring
    the elements one passing edge further, not i, within rho_i and not met before, for max_rings rings."""
    out = []
    for i in range(len(P)):
        front = [j for j in ring1[i]]
        met = set(front)
        for _ in range(max_rings - 1):
            nxt = set()
            for j in front:
                for k in adj[j]:
                    d = P[k] - P[i]
                    if k != i and k not in met and np.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]) < rho[i]:
                        nxt.add(k)
            if not nxt:
                break
            met |= nxt
            front = sorted(nxt)
        out += [(i, j) for j in sorted(met)]
    return out


@pytest.mark.parametrize("block", [1, 37, 1 << 23])
def test_the_rings_grow_as_a_breadth_first_search_in_any_block(monkeypatch, block):
    """_grow (mesh_filter's ring growth: a dense table of pairs, a block of elements at a time) gives the pairs a
    breadth-first search gives, sorted, each once, with the ring limit binding (3 rings; 8 give more pairs), in
    blocks of one element, of a few and of all 300. Watched failing with a block's offset left out of its
    pairs (blocks 1 and 37), and with the pairs already met not removed from a ring's new ones (all blocks)."""
    rng = np.random.default_rng(11)
    M = 300
    P = np.concatenate([rng.random((M, 2)), np.zeros((M, 1))], axis=1)
    rho = rng.uniform(0.08, 0.25, M)
    d2 = ((P[:, None, :] - P[None, :, :]) ** 2).sum(axis=2)
    nn = np.argsort(d2, axis=1)[:, 1:6]  # 5 nearest each, some edges dropped (the tests' failing ones)
    a = np.repeat(np.arange(M), 5)
    b = nn.ravel()
    keep = rng.random(len(a)) > 0.15
    pa, pb = a[keep], b[keep]  # sorted by pa
    start = np.concatenate([[0], np.cumsum(np.bincount(pa, minlength=M))])
    PT = np.ascontiguousarray(P.T)
    near = D._dist(PT, pb, pa) < rho[pa]
    I, J = pa[near], pb[near]
    adj = [pb[start[i]:start[i + 1]].tolist() for i in range(M)]
    ring1 = [[] for _ in range(M)]
    for i, j in zip(I, J):
        ring1[i].append(int(j))
    monkeypatch.setattr(D, "RING_BLOCK", block)
    for rings in (3, 8):
        gi, gj = D._grow(PT, rho, pb, start, I, J, M, rings)
        assert list(zip(gi.tolist(), gj.tolist())) == _grow_reference(P, rho, adj, ring1, rings)
    assert len(D._grow(PT, rho, pb, start, I, J, M, 3)[0]) < len(gi)  # the limit binds


def test_the_sorted_pairs_gather_is_nps_take():
    """denoise._Gather (np.repeat of the elements' rows by their pair counts, where the pairs come sorted by
    their first element: _grow's) gives np.take's values, with elements of no pair and an offset block (lo >
    0), and on pairs out of order (the texel test's _core call above) by np.take (mutant: the sortedness
    check dropped fails the shuffled case)."""
    rng = np.random.default_rng(3)
    lo, n = 5, 40
    I = np.sort(rng.choice(np.arange(lo, lo + n), 300))
    I = I[(I != lo + 7) & (I != lo + n - 1)]  # two elements without pairs, one of them the last
    x = rng.random(lo + n + 3)
    for pairs in (I, rng.permutation(I)):
        at = D._Gather(pairs, lo, n)
        assert np.array_equal(at(x), np.take(x, pairs))
        assert np.array_equal(at.local(x[lo:lo + n]), np.take(x, pairs))
    assert D._Gather(I, lo, n).sorted and not D._Gather(rng.permutation(I), lo, n).sorted


def test_grow_reads_a_small_meshs_pairs_off_its_table_and_sorts_a_big_ones(monkeypatch):
    """_grow's two ways to its sorted pairs (read off the block's table, or sorted) give the same pairs, and the
    choice reads the table where it is dense: a Cornell wall's (55 k pairs in 1,225^2 entries) but not a big
    mesh's block (500 pairs in 8 M entries). Mutant: the choice inverted fails the last two asserts."""
    rng = np.random.default_rng(8)
    n = 30
    y, x = np.mgrid[0:n, 0:n]
    P = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1) + 0.01 * rng.standard_normal((n * n, 3))
    M = n * n
    idx = np.arange(M).reshape(n, n)
    edges = np.concatenate([np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1),
                            np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1)])
    a, b = D._both_ways(edges, M)
    start = np.concatenate([[0], np.cumsum(np.bincount(a, minlength=M))])
    rho = np.full(M, 3.5)
    PT = np.ascontiguousarray(P.T)
    near = D._dist(PT, b, a) < rho[a]
    args = (PT, rho, b, start, a[near], b[near], M, D.MAX_RINGS)
    got = {}
    for name, factor in (("dense", 10 ** 12), ("sorted", 0)):  # every block read off its table, or sorted
        for block in (1 << 23, 5 * M):  # one block, and several
            monkeypatch.setattr(D, "DENSE_KEYS", factor)
            monkeypatch.setattr(D, "RING_BLOCK", block)
            got[name, block] = D._grow(*args)
    ref = got["sorted", 1 << 23]
    assert len(ref[0]) > 10 * M
    for v in got.values():
        assert np.array_equal(v[0], ref[0]) and np.array_equal(v[1], ref[1])
    monkeypatch.undo()
    assert D._dense_keys(55_000, 1225 ** 2)
    assert not D._dense_keys(500, 1 << 23)


def test_the_pair_gather_takes_unsorted_pairs_as_np_take():
    """denoise._Gather: np.repeat where the pairs come sorted by their first element, np.take otherwise; pairs
    out of order whose first is the smallest are not sorted (mutant: each compared with the first, not with
    the one before, took them for sorted and repeated the wrong rows)."""
    x = np.arange(10.0) * 1.5
    for I in (np.array([2, 2, 3, 5, 5, 5, 9]), np.array([2, 5, 3, 3, 9, 2]), np.array([4]), np.zeros(0, int)):
        g = D._Gather(I, 2, 8)
        np.testing.assert_array_equal(g(x), np.take(x, I))
        np.testing.assert_array_equal(g.local(x[2:]), np.take(x[2:], I - 2))


def test_a_wall_is_filtered_as_a_floor_is():
    """The local-linear fit on panels facing each axis and a tilted one: every element filtered, a linear field
    reproduced (to the ridge's 2e-3 at the open border). The frame (_basis) of a wall facing y has t1 = (0, 0,
    -1) (mutant, denoise 366: d_y / t1_y for d_y t1_y, infinite there: the wall left unfiltered)."""
    from detp_bake.detp_addon.discs import build_discs

    for du, dv in (((2, 0, 0), (0, 2, 0)), ((2, 0, 0), (0, 0, 2)), ((0, 2, 0), (0, 0, 2)), ((2, 0, 0.6), (0, 2, 1.0))):
        _, mesh = _panel("P", (-1, -1, -1), du, dv, n=20)
        ds = build_discs(mesh, radius=0.13)
        c = ds.centers
        f = 2.0 + 0.7 * c[:, 0] - 0.4 * c[:, 1] + 0.3 * c[:, 2]
        F = mesh_filter(f, np.full(len(f), 0.05), ds.neighbours, c, ds.normals, ds.radii, k=np.inf)
        assert F.stats["filtered"] == len(f), (du, dv, F.stats)
        assert np.abs(F.apply(f) - f).max() < 2e-3 * f.mean(), (du, dv)



def test_a_kept_plan_gives_the_filter_a_fresh_one_gives_and_its_key_follows_the_geometry():
    """bake.mesh_plan keeps a vertex target's MeshPlan (its neighbourhoods, kernel and tangent offsets) for the
    next bake of the same discs (memo.cached): the kept plan's filter is a fresh plan's (the same rows, columns
    and weights, bit for bit), one plan serves two parts of other values and noise (the photons' and the shadow
    rays'), and a bake of another strength, albedo or clip gets its own plan, not the kept one. Watched failing
    with the strength left out of the key (the strength-2 filter read the strength-1 pairs) and with pairs()
    giving u1 and u2 swapped (the kept plan's weights differed)."""
    from detp_bake.detp_addon import bake as B
    from detp_bake.detp_addon.discs import build_discs
    from detp_bake.detp_addon.memo import MEMO

    _, mesh = _panel("P", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=16)
    ds = build_discs(mesh, radius=0.2)
    c, M = ds.centers, len(ds.centers)
    rng = np.random.default_rng(5)
    f = 2.0 + 0.3 * c[:, 0] + 0.1 * rng.standard_normal(M)  # a gradient (the slopes matter) and noise
    g = 1.0 + 0.05 * rng.standard_normal(M)
    clip = np.full((M, 1, 4), D.NO_CLIP)
    near = c[:, 1] > 1 - ds.radii
    clip[near, 0, :3], clip[near, 0, 3] = [0.0, 1.0, 0.0], 1 - c[near, 1]  # a wall along y = 1
    geo = (c, ds.normals, ds.radii)
    MEMO.clear()

    def same(F, G):
        return all(np.array_equal(getattr(F, k), getattr(G, k)) for k in ("rows", "cols", "weights"))

    variants = [dict(albedo=None, clip=None, strength=1.0), dict(albedo=None, clip=None, strength=2.0),
                dict(albedo=np.full((M, 3), 0.5), clip=None, strength=1.0),
                dict(albedo=None, clip=clip, strength=1.0)]
    for kw in variants:  # each made (and kept) in turn ...
        B.mesh_plan(ds.neighbours, geo, kw)
    for kw in variants:  # ... then taken from the cache: each its own geometry's
        kept = B.mesh_plan(ds.neighbours, geo, kw)
        fresh = D.MeshPlan(ds.neighbours, *geo, **kw)
        for vals, sig in ((f, np.full(M, 0.1)), (g, np.full(M, 0.05))):
            F = kept.filter(vals, sig)
            assert same(F, fresh.filter(vals, sig)), kw
            assert same(F, mesh_filter(vals, sig, ds.neighbours, *geo, **kw)), kw
            assert F.stats["filtered"] > 0.9 * M
    two = [B.mesh_plan(ds.neighbours, geo, kw).filter(f, np.full(M, 0.1)) for kw in variants[:2]]
    assert len(two[1].rows) > 1.5 * len(two[0].rows)  # a wider reach: more neighbours (the key's strength)
    MEMO.clear()


def test_the_rings_do_not_grow_through_an_outlier_and_the_plans_sets_are_grown_again_where_they_would():
    """MeshPlan.filter's rings grow only through edges that pass the statistical test between noisy elements,
    as from scratch: on a line of elements with one outlier (10 standard deviations off) in the middle, the
    elements either side of it are not each other's neighbours through it (the plan's geometric sets hold
    them), and the outlier keeps its value. On a noisy panel with a step, an outlier and a patch of exact
    values, the plan's filter (its sets reused where no failing edge is met) is the filter with every row
    grown again (``regrow_all``): the same pairs, the weights to rounding. Watched failing with the rows that
    meet a failing edge in their grown set not grown again (only the blocked elements' own: (9, 11) came back
    and the panel's pairs differed)."""
    n = 21
    c = np.stack([np.linspace(0, 2, n), np.zeros(n), np.zeros(n)], axis=1)
    N = np.tile([0.0, 0.0, 1.0], (n, 1))
    r = np.full(n, 0.11)  # rho 0.22: two steps of 0.1 each way
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    f = np.ones(n)
    f[10] = 2.0
    plan = D.MeshPlan(edges, c, N, r)
    assert (9, 11) in set(zip(plan.I_grown.tolist(), plan.J_grown.tolist()))  # the geometric set
    F = plan.filter(f, np.full(n, 0.1))
    pairs = set(zip(F.rows[F.rows != F.cols].tolist(), F.cols[F.rows != F.cols].tolist()))
    assert (9, 8) in pairs and (9, 11) not in pairs and (11, 9) not in pairs
    assert not any(10 in p for p in pairs)
    assert F.apply(f)[10] == 2.0

    from detp_bake.detp_addon.discs import build_discs

    _, mesh = _panel("P", (-1, -1, 0), (2, 0, 0), (0, 2, 0), n=24)
    ds = build_discs(mesh, radius=0.17)
    c, M = ds.centers, len(ds.centers)
    rng = np.random.default_rng(9)
    v = np.where(c[:, 0] > 0.2, 2.0, 1.0) + 0.05 * rng.standard_normal(M)  # a step at x = 0.2
    v[np.argmin(np.abs(c[:, 0] + 0.5) + np.abs(c[:, 1]))] = 3.0  # an outlier
    sig = np.full(M, 0.05)
    sig[(c[:, 0] < -0.6) & (c[:, 1] > 0.5)] = 0.0  # exact values (a patch of no noise)
    plan = D.MeshPlan(ds.neighbours, c, ds.normals, ds.radii)
    F, G = plan.filter(v, sig), plan.filter(v, sig, regrow_all=True)
    assert len(F.rows) > 5 * M
    assert np.array_equal(F.rows, G.rows) and np.array_equal(F.cols, G.cols)
    np.testing.assert_allclose(F.weights, G.weights, rtol=0, atol=1e-12)


def test_a_plan_of_no_elements_or_one_filters_nothing():
    """MeshPlan and mesh_filter over 0 elements give the empty identity (the context of no values was built
    first and failed to reshape them), over one element without edges its value."""
    z3 = np.zeros((0, 3))
    for F in (mesh_filter(np.zeros(0), np.zeros(0), np.zeros((0, 2), int), z3, z3, np.zeros(0)),
              D.MeshPlan(np.zeros((0, 2), int), z3, z3, np.zeros(0)).filter(np.zeros(0), np.zeros(0))):
        assert F.M == 0 and len(F.apply(np.zeros(0))) == 0
    P, N, r = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([0.1])
    F = D.MeshPlan(np.zeros((0, 2), int), P, N, r).filter(np.array([2.5]), np.ones(1))
    assert F.apply(np.array([2.5])).tolist() == [2.5]


def test_the_pairs_kernel_and_tangent_offsets_are_their_closed_forms():
    """_pair_geometry (the plan keeps what it gives): on a tilted panel (every coordinate of the offsets
    non-zero) each pair's kernel is 1 - |c_j - c_i|^2 / rho_i^2 (0 outside), and its offsets are (c_j - c_i)
    on i's tangent basis (_basis), to float rounding; the filter a kept plan gives has its rows in order
    (MeshFilter.row_runs: the reduceat sums). Mutants: a sign in the kernel's squared distance (a local-linear
    fit still passes a linear field with the wrong kernel, so the other tests passed it), the runs check
    inverted (the filter still right, by bincount)."""
    from detp_bake.detp_addon.discs import build_discs

    _, mesh = _panel("P", (-1, -1, -1), (2, 0, 0.6), (0, 2, 1.0), n=12)
    ds = build_discs(mesh, radius=0.2)
    c, M = ds.centers, len(ds.centers)
    rng = np.random.default_rng(2)
    rho = rng.uniform(0.2, 0.5, M)
    plan = D.MeshPlan(ds.neighbours, c, ds.normals, rho / (D.RADIUS_FACTOR * 1.0))
    I, J = plan.I_grown[plan.keep], plan.J_grown[plan.keep]
    kern, u1, u2 = plan.geometry
    d = c[J] - c[I]
    assert (np.abs(d) > 1e-3).mean(axis=0).min() > 0.5 and len(I) > 10 * M  # (each coordinate in play)
    np.testing.assert_allclose(kern, np.maximum(1 - (d * d).sum(axis=1) / rho[I] ** 2, 0.0), rtol=0, atol=1e-12)
    t1, t2 = D._basis(ds.normals)
    np.testing.assert_allclose(u1, (d * t1[I]).sum(axis=1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(u2, (d * t2[I]).sum(axis=1), rtol=0, atol=1e-12)
    F = plan.filter(1.0 + 0.05 * rng.standard_normal(M), np.full(M, 0.05))
    assert F.row_runs and F.stats["filtered"] > 0.9 * M
