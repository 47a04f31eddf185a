"""Open Image Denoise on lightmaps through Blender's compositor (operators/oidn.py; docs/denoise.md).

Skipped where this Blender cannot run it (oidn.available: no OIDN in the build, no compositor node groups).
Tolerances: the synthetic lightmap's noise is 5% per texel, independent (what OIDN is made for): the mean of a
border strip of ~150 texels has 0.4% noise before denoising, so 1% is 2.5 of its standard deviations; the dilation
it guards moves those means by 1.7-2.8% when the gap is left black (measured).
"""
import json

import bpy
import numpy as np
import pytest

import test_lightmap as TL
from detp_bake.operators import oidn

pytestmark = [pytest.mark.usefixtures("registered"),
              pytest.mark.skipif(not oidn.available()[0], reason=f"no OIDN here: {oidn.available()[1]}")]


def _two_islands(res=64, seed=1):
    """Two 2 x 2 m quads side by side in 3D (touching at x = 0), two UV islands with a gap of 0.1 in u between
    them; values 1 on the left, 10 on the right, 5% independent noise per texel."""
    from detp_bake.detp_addon.texels import texel_discs

    quads = [((-2, -1, 0), (0, -1, 0), (0, 1, 0), (-2, 1, 0)), ((0, -1, 0), (2, -1, 0), (2, 1, 0), (0, 1, 0))]
    uvq = [((0.05, 0.05), (0.45, 0.05), (0.45, 0.95), (0.05, 0.95)),
           ((0.55, 0.05), (0.95, 0.05), (0.95, 0.95), (0.55, 0.95))]
    tris, uvs, tv = [], [], []
    for q, (p, u) in enumerate(zip(quads, uvq)):
        for a, b, c in ((0, 1, 2), (0, 2, 3)):
            tris.append([p[a], p[b], p[c]])
            uvs.append([u[a], u[b], u[c]])
            tv.append([4 * q + a, 4 * q + b, 4 * q + c])
    tris = np.array(tris, float)
    t = texel_discs("P", tris, np.tile([0, 0, 1.0], (4, 3, 1)), np.array(uvs), np.full((4, 3), 0.5), res, res,
                    radius=0.05, tri_verts=np.array(tv))
    assert t.n_islands == 2
    ds = t.discs
    left = ds.centers[:, 0] < 0
    truth = np.where(left, 1.0, 10.0)
    v = truth * (1 + 0.05 * np.random.default_rng(seed).standard_normal(len(ds)))
    return t, v[:, None] * np.ones(3), truth, left


def test_oidn_keeps_the_islands_apart_and_leaves_nothing_behind():
    """Dilated before, masked after: each island's border texels keep their own island's level (no black gap
    and no other island bled in); the noise falls; the temporary scene, images and node tree are gone."""
    before = (len(bpy.data.scenes), len(bpy.data.images), len(bpy.data.node_groups), bpy.context.scene.name)
    td, v, truth, left = _two_islands()
    out = oidn.denoise_lightmaps([td], [v])[0][:, 0]
    after = (len(bpy.data.scenes), len(bpy.data.images), len(bpy.data.node_groups), bpy.context.scene.name)
    assert after == before
    x = td.discs.centers[:, 0]
    h = 4.0 / (0.8 * 64)  # metres per texel
    for side, level in ((left, 1.0), (~left, 10.0)):
        border = side & (np.abs(x) < 3 * h)  # the three texel columns at the gap
        assert border.sum() > 100
        assert abs(out[border].mean() / level - 1) < 0.01
        inner = side & (np.abs(x) > 4 * h) & (np.abs(x) < 1.8)
        assert np.sqrt(np.mean((out[inner] / level - 1) ** 2)) < 0.5 * np.sqrt(np.mean((v[inner, 0] / level - 1) ** 2))


def test_an_oidn_lightmap_bake_is_named_and_no_worse_than_undenoised(tmp_path):
    """Denoise 'OIDN' on the split plane of test_lightmap: the report and the panel name it (its noise measured), the
    image written is the denoised one, and its error against the closed form is below the undenoised bake's
    (the same photons: measured 8.8% against 9.3%)."""
    from detp_bake.operators import bake_job, panel

    TL.lit_scene(split=True, photons=300_000, radius=0.1, tmp=tmp_path, denoise="OIDN")
    job, rep = TL.bake_job_run()
    d = rep.summary()["denoise"]
    assert d["mode"] == "OIDN" and d["measured"] is True
    assert 0 < d["expected_relative_rmse"] < 0.9 * d["expected_relative_rmse_undenoised"]  # (5.9% against 8.9%)
    line = panel.denoise_line(json.loads(bake_job.summary_json(job, rep, 1.0))["denoise"])
    assert "Open Image Denoise" in line and "(measured)" in line, line
    td = job.texels[0]
    img = TL.U.image_pixels(bpy.data.images[job.images[0]]).reshape(-1, 3)[td.covered][:, 0]
    idx = td.discs.element_to_disc[td.covered]
    truth = TL.disc_mean(td.discs.centers[idx, :2], 0.1)
    raw = rep.values[0][idx, 0]
    assert not np.allclose(img, raw, rtol=1e-3)
    err = np.sqrt(np.mean((img - truth) ** 2))
    assert err < np.sqrt(np.mean((raw - truth) ** 2))


def test_where_oidn_cannot_run_the_lightmaps_get_the_texel_filter(monkeypatch):
    """Denoise 'OIDN' (the default) on a Blender without it: the texel filter and its discs, and a note says so."""
    from detp_bake.operators import bake_job

    TL.lit_scene(split=True, photons=10_000, radius=0.0, denoise="OIDN")
    monkeypatch.setattr(oidn, "available", lambda: (False, "a build without it"))
    job = bake_job.prepare(bpy.context)
    assert not job.oidn and job.settings.denoise
    assert any("a build without it" in n and "texel filter" in n for n in job.notes)
    assert np.median(job.texels[0].discs.radii) >= job.texels[0].stats["texel_spacing_median"]


def test_under_oidn_the_automatic_discs_do_not_overlap():
    """OIDN is made for noise independent from pixel to pixel: under Denoise 'OIDN' the automatic radius is half
    the texel spacing and the noise floor is off (discs of neighbouring texels share no photons); under 'ON' it is
    at least the spacing (the texel filter's discs)."""
    from detp_bake.operators import bake_job

    for mode, lo, hi in (("OIDN", 0.45, 0.55), ("ON", 1.0, np.inf)):
        TL.lit_scene(split=True, photons=1_000_000, radius=0.0, denoise=mode)
        job = bake_job.prepare(bpy.context)
        ratio = np.median(job.texels[0].discs.radii) / job.texels[0].stats["texel_spacing_median"]
        assert lo <= ratio <= hi, (mode, ratio)
        assert job.oidn == (mode == "OIDN")


def test_too_few_photons_for_the_texels_bring_the_texel_filter_back():
    """Discs of half the spacing getting under 1% of the noise floor's crossings (the ratio of radii under
    oidn.MIN_FLOOR_RATIO): OIDN does no better than the texel filter there, so the bake takes the texel filter and
    its discs, and says why; at more photons the same scene keeps OIDN."""
    from detp_bake.operators import bake_job

    from detp_bake.detp_addon import pieces

    made = []
    real = pieces.texel_discs

    def counted(*a, **k):
        made.append(a[0])
        return real(*a, **k)

    from detp_bake.detp_addon.memo import MEMO

    TL.lit_scene(split=True, photons=10_000, radius=0.0, res=128, denoise="OIDN")  # radii ratio 0.08
    MEMO.clear()  # (no map kept from an earlier test's bake: pieces.TexelSource.discs)
    pieces.texel_discs = counted
    try:
        job = bake_job.prepare(bpy.context)
    finally:
        pieces.texel_discs = real
    assert not job.oidn and job.settings.denoise
    # Each map rasterised once: the texel filter's discs are OIDN's texels at its own radii, the same bit for
    # bit as the texel filter's own (Denoise 'ON'), and the spacing they were made from is not kept.
    assert len(made) == len(job.texels) == len(set(made))
    TL.lit_scene(split=True, photons=10_000, radius=0.0, res=128, denoise="ON")
    ref = bake_job.prepare(bpy.context)
    for a, b in zip(job.texels, ref.texels):
        assert np.array_equal(a.discs.radii, b.discs.radii) and np.array_equal(a.discs.centers, b.discs.centers)
        assert a.spacing is None and b.spacing is None
    note = next(n for n in job.notes if "Open Image Denoise left out" in n)
    # The crossings it names: TARGET_CROSSINGS (100) x the ratio squared, 0.64 here, printed 0.6 (mutants,
    # bake_job 221: the ratio divided, 1.6e4; the radii multiplied, 0.0; 100 ** (the ratio squared), 1.0).
    import re
    crossings = float(re.search(r"about ([0-9.]+) photon crossings", note).group(1))
    assert 0.1 < crossings < 100 * oidn.MIN_FLOOR_RATIO ** 2, note
    assert 0.4 <= crossings <= 0.8, note
    # ... and its noise, about 1 / sqrt(crossings): 125% (mutant: sqrt(crossings), 80%).
    noise = float(re.search(r"noise about ([0-9]+)%", note).group(1))
    assert 110 <= noise <= 160, note
    assert np.median(job.texels[0].discs.radii) >= job.texels[0].stats["texel_spacing_median"]
    TL.lit_scene(split=True, photons=2_000_000, radius=0.0, res=128, denoise="OIDN")
    assert bake_job.prepare(bpy.context).oidn
    # A radius the user set is kept, and OIDN with it, however few the photons (mutant, bake_job 218: the
    # automatic radius's test taken for every radius).
    TL.lit_scene(split=True, photons=10_000, radius=0.004, res=128, denoise="OIDN")
    assert bake_job.prepare(bpy.context).oidn


def test_lightmaps_baked_in_pieces_get_the_texel_filter(monkeypatch):
    """OIDN reads a whole map at once; a map past the bake memory budget is baked in pieces of rows
    (pieces.py), each denoised with its halo by the texel filter: the job says so and keeps its sources for
    the pieces (watched failing with OIDN kept there)."""
    from detp_bake.detp_addon import memory_budget as MB
    from detp_bake.operators import bake_job, preferences

    TL.lit_scene(split=True, photons=2_000_000, radius=0.0, res=128, denoise="OIDN")
    assert bake_job.prepare(bpy.context).oidn  # (at once: OIDN)
    monkeypatch.setattr(MB, "PROCESS_BYTES", 0)
    monkeypatch.setitem(preferences.DEFAULTS, "bake_memory_mb", 20)  # (29.5 MB at once: pieces)
    job = bake_job.prepare(bpy.context)
    assert job.sources and not job.texels and not job.oidn and job.settings.denoise
    assert any("baked in pieces of rows" in n for n in job.notes)


def test_a_dark_lightmap_stays_exactly_dark_beside_a_lit_one():
    """Two lightmaps denoised in one call: the one that is 0 everywhere (a closed dark room) stays 0 exactly,
    and the lit one is not darkened by it (each is its own image to OIDN)."""
    td, v, truth, left = _two_islands()
    lit, dark = oidn.denoise_lightmaps([td, td], [v, np.zeros_like(v)])
    assert np.array_equal(dark, np.zeros_like(v))
    assert abs(lit[left, 0].mean() - 1.0) < 0.01


def test_a_seam_under_oidn_has_no_step(tmp_path):
    """test_lightmap's split plane (two UV islands meeting at x = 0 on one plane, the light off centre, so the
    light has a gradient across the seam), Denoise 'OIDN' at 1 M photons: matched texels on the two sides of
    the seam differ by under 5% of the mean on average (measured 2.9%, as undenoised: 2.8%, the seam texels'
    shared noise). Extended as a plateau across the island border before OIDN, they differed by 8.2%: OIDN
    pulls each border towards its plateau, the two sides opposite ways (oidn.dilate's ramp)."""
    TL.lit_scene(split=True, photons=1_000_000, radius=0.0, res=64, tmp=tmp_path, denoise="OIDN")
    job, rep = TL.bake_job_run()
    assert job.oidn
    td = job.texels[0]
    img = TL.U.image_pixels(bpy.data.images[job.images[0]]).reshape(-1, 3)[td.covered][:, 0]
    idx = td.discs.element_to_disc[td.covered]
    cen, isl = td.discs.centers[idx], td.island[td.covered]
    sp = td.stats["texel_spacing_median"]
    ia = np.nonzero((isl == 0) & (np.abs(cen[:, 0]) < 0.5 * sp))[0]
    ib = np.nonzero((isl == 1) & (np.abs(cen[:, 0]) < 0.5 * sp))[0]
    assert len(ia) > 20 and len(ib) > 20
    m = ib[np.argmin(np.abs(cen[ia, 1][:, None] - cen[ib, 1][None]), axis=1)]
    mean = TL.disc_mean(cen[:, :2], 1e-4).mean()
    assert abs((img[ia] - img[m]).mean()) < 0.05 * mean


@pytest.mark.parametrize("direct", ["PHOTONS", "SHADOW_RAYS"])
def test_the_modal_bake_denoises_with_oidn_as_the_synchronous_one(tmp_path, monkeypatch, direct):
    """The Bake button's route (the worker process, then the modal's last step writes in Blender's process,
    where the compositor runs OIDN) writes the same denoised image as the synchronous bake of the same
    settings, and its last-bake JSON names OIDN; with the point light shadow-rayed its exact light crosses
    the result file (jobio's exact_direct) and is set aside there as here (mutant: the result file without
    it: the modal image differs by percents). Tolerance: the worker's values are the synchronous bake's
    bit for bit (test_ui.test_worker_bake_matches_the_synchronous_bake) and OIDN's CPU filter is deterministic,
    so the images agree to float32 storage (1e-6 relative); an undenoised or texel-filtered image differs from
    the denoised one by percents (test_an_oidn_lightmap_bake_is_named_and_no_worse_than_undenoised)."""
    import time

    import test_ui as UI

    def image():
        img = bpy.data.images["Plane_DETP"]
        return TL.U.image_pixels(img).copy()

    TL.lit_scene(split=True, photons=300_000, radius=0.1, tmp=tmp_path / "sync", denoise="OIDN")
    bpy.context.scene.detp.direct = direct
    (tmp_path / "sync").mkdir()
    assert bpy.ops.detp.bake() == {"FINISHED"}
    want = image()
    d = json.loads(bpy.context.scene.detp.last_bake_json)["denoise"]
    assert d["mode"] == "OIDN" and ("less the direct light" in d["oidn"]["input"]) == (direct == "SHADOW_RAYS")

    TL.lit_scene(split=True, photons=300_000, radius=0.1, tmp=tmp_path / "modal", denoise="OIDN")
    bpy.context.scene.detp.direct = direct
    (tmp_path / "modal").mkdir()
    op, ctx, wm, texts = UI.fake_operator_and_context(monkeypatch)
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    timer = UI.fake_event(type="TIMER", value="NOTHING")
    t_end = time.perf_counter() + 180
    while (r := op.modal(ctx, timer)) == {"PASS_THROUGH"} and time.perf_counter() < t_end:
        time.sleep(0.02)
    assert r == {"FINISHED"}, op.reports
    info = json.loads(ctx.scene.detp.last_bake_json)
    assert info["denoise"]["mode"] == "OIDN" and "Open Image Denoise" in ctx.scene.detp.last_bake_json
    assert info["denoise"]["oidn"]["input"] == d["oidn"]["input"]
    got = image()
    assert got.shape == want.shape
    assert np.allclose(got, want, rtol=1e-6, atol=1e-9), float(np.abs(got - want).max())


def test_oidns_measured_noise_is_the_noise_of_bakes_that_differ_in_the_seed():
    """OIDN's noise is measured per bake (bake_job.oidn_noise: OIDN run again on the lightmaps plus a draw of
    their measured noise, its output's change); against the noise of two OIDN bakes that differ in the seed
    (test_lightmap's plane, a point light by photons, 300 k photons, the automatic half-spacing discs).
    Measured: 2.82% expected against 2.46% (1.15; at 1 M photons 1.85% against 1.68%, 1.10), the input's
    28.4%. Required: 0.75-1.5 (the mesh filter's calibration read 0.88-1.19, docs/denoise.md; the two-seed
    figure over 4,096 texels is good to about 2%). Watched failing with the draw left out of the second run
    (a zero change: 0) and with the draw at twice the noise (2.15)."""
    from detp_bake.operators import bake_job

    outs, exps = [], []
    for seed in (1, 2):
        TL.lit_scene(split=False, photons=300_000, radius=0.0, denoise="OIDN")
        bpy.context.scene.detp.seed = seed
        job = bake_job.prepare(bpy.context)
        rep = bake_job.run(job)
        vals = bake_job._oidn(job, rep)
        bake_job.discard(job)
        assert rep.denoise["measured"] and rep.expected_error == rep.denoise["expected_relative_rmse"]
        outs.append(np.concatenate([v.mean(axis=1) for v in vals]))
        exps.append(rep.denoise["expected_relative_rmse"])
    a, b = outs
    noise = np.sqrt(np.mean((a - b) ** 2) / 2) / (0.5 * (a.mean() + b.mean()))
    assert 0.75 < np.mean(exps) / noise < 1.5, (exps, noise)


def test_the_texel_filter_or_no_denoiser_on_lightmaps_is_no_missing_oidn(monkeypatch):
    """Only Denoise 'OIDN' that cannot run is noted as such: a lightmap bake with the texel filter ('ON') or none
    ('OFF') gets no note about Open Image Denoise (mutant, bake_job 173: ``or`` for ``and`` noted it on every
    bake where OIDN is not used)."""
    from detp_bake.operators import bake_job

    for mode in ("ON", "OFF"):
        TL.lit_scene(split=True, photons=10_000, radius=0.0, denoise=mode)
        job = bake_job.prepare(bpy.context)
        try:
            assert not job.oidn and not any("Open Image Denoise" in n for n in job.notes), (mode, job.notes)
        finally:
            bake_job.discard(job)


def test_the_engines_filter_follows_the_denoise_setting_and_the_target(monkeypatch):
    """engine_denoise: under 'OIDN' a color-attribute bake gets the mesh filter (OIDN is for images), a lightmap
    bake leaves the engine's filter off where OIDN runs (unless it runs after the texel filter) and turns it on
    where OIDN cannot run; 'ON' and 'OFF' as they say (mutant, bake_job 96: ``and`` for the first ``or`` left
    color attributes under 'OIDN' undenoised)."""
    from types import SimpleNamespace

    from detp_bake.operators import bake_job

    def eng(denoise, target):
        return bake_job.engine_denoise(SimpleNamespace(denoise=denoise, target=target))

    monkeypatch.setattr(oidn, "AFTER_TEXEL_FILTER", False)
    monkeypatch.setattr(oidn, "available", lambda: (True, ""))
    assert eng("OIDN", "VERTEX_COLORS") and not eng("OIDN", "IMAGE_TEXTURES")
    assert eng("ON", "IMAGE_TEXTURES") and not eng("OFF", "VERTEX_COLORS")
    monkeypatch.setattr(oidn, "available", lambda: (False, "a build without it"))
    assert eng("OIDN", "IMAGE_TEXTURES") and eng("OIDN", "VERTEX_COLORS")


def test_a_failure_of_oidn_after_the_bake_writes_the_lightmap_undenoised_with_a_warning(tmp_path, monkeypatch):
    """Where OIDN fails after the bake (the compositor errs), the bake is not lost: the lightmap is written
    undenoised, a warning says why, and the report does not name OIDN; where only its noise measurement fails,
    the denoised map is written and the report says the noise was not measured (mutants, bake_job 384 and
    393: the OIDNError not caught, the bake failed)."""
    from detp_bake.operators import bake_job

    def broken(*a, **k):
        raise oidn.OIDNError("the compositor said no")

    for where in ("denoise_lightmaps", "oidn_noise"):
        TL.lit_scene(split=True, photons=20_000, radius=0.1, tmp=tmp_path / where, denoise="OIDN")
        with monkeypatch.context() as m:
            m.setattr(oidn if where == "denoise_lightmaps" else bake_job, where, broken)
            job, rep = TL.bake_job_run()
        d = rep.summary()["denoise"]
        assert bpy.data.images[job.images[0]].has_data
        if where == "denoise_lightmaps":
            # (OIDN alone, no texel filter before it: written undenoised; mutants, bake_job 386: the other text)
            assert any("Open Image Denoise failed (the compositor said no): the lightmaps are written undenoised"
                       in w for w in rep.warnings), rep.warnings
            assert d["mode"] == "OFF"
        else:
            assert any("noise was not measured (the compositor said no)" in w for w in rep.warnings)
            assert d["mode"] == "OIDN" and d["measured"] is False


def test_oidns_measured_error_rescales_the_noise_written_and_its_time_is_its_own(tmp_path, monkeypatch):
    """After OIDN the per-texel noise written beside the lightmap is its input's shape scaled to the measured
    error (err / the undenoised expected error), and ``oidn_s`` is the seconds OIDN took (mutants, bake_job
    398: the scale left at 1; 402: perf_counter's time plus the start, thousands of seconds)."""
    from detp_bake.operators import bake_job

    seen = {}
    real = bake_job.oidn_noise

    def spy(job, report, values, *args):
        seen["noise"] = [np.array(n, dtype=np.float64) for n in report.noise]
        seen["expected"] = float(report.expected_error)
        return real(job, report, values, *args)

    monkeypatch.setattr(bake_job, "oidn_noise", spy)
    TL.lit_scene(split=True, photons=100_000, radius=0.1, tmp=tmp_path, denoise="OIDN")
    t = __import__("time").perf_counter()
    job, rep = TL.bake_job_run()
    took = __import__("time").perf_counter() - t
    d = rep.summary()["denoise"]
    assert d["measured"] and 0 < d["oidn_s"] < took
    scale = d["expected_relative_rmse"] / seen["expected"]
    assert abs(scale - 1) > 0.05  # OIDN changed the error: the scale is not 1
    for before, after in zip(seen["noise"], rep.noise):
        np.testing.assert_allclose(after, before * scale, rtol=1e-12)


# OIDN in a Blender process that has no GPU context of its own: Blender's EGL found no driver (glvnd pointed at no
# vendor file) and no DISPLAY. Blender 5.3 makes new scenes with the GPU compositor, which then crashed the whole
# process (a segfault in bpy.ops.render.render, the lightmap bake lost) where the CPU backend would have baked.
_NO_GPU_OIDN = """
import sys
import numpy as np
import bpy
from detp_bake.operators import oidn
seen = []
bpy.app.handlers.render_init.append(lambda scene, *a: seen.append(scene.render.compositor_device))
rng = np.random.default_rng(5)
c, a = rng.random((24, 40, 3)), np.full((24, 40, 3), 0.5)
n = np.zeros((24, 40, 3)); n[..., 2] = 1.0
np.save(sys.argv[1], oidn.run_compositor(c, a, n))
print("DEVICE", seen)
"""


def test_oidn_needs_no_gpu_context_of_blenders_own(tmp_path):
    """Blender's compositor runs OIDN on its CPU device, so a Blender without a GPU context (no EGL, no display)
    denoises as any other: no crash, the same pixels bit for bit (the GPU compositor's were the same where it ran:
    checked on bpy 5.3.1 with EGL)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "no-vendor.json"))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    out = tmp_path / "denoised.npy"
    r = subprocess.run([sys.executable, "-c", _NO_GPU_OIDN, str(out)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, f"rc {r.returncode}: " + (r.stdout + r.stderr)[-3000:]
    assert "DEVICE ['CPU']" in r.stdout, r.stdout[-2000:]
    rng = np.random.default_rng(5)
    c, a = rng.random((24, 40, 3)), np.full((24, 40, 3), 0.5)
    n = np.zeros((24, 40, 3))
    n[..., 2] = 1.0
    assert np.array_equal(np.load(out), oidn.run_compositor(c, a, n))


def test_oidn_leaves_a_suns_exact_shadow_edge_sharp_and_smears_nothing():
    """test_denoise's floor between two black walls (a sky by photons, a sun of angle 0 by shadow rays) as a 64²
    lightmap of half-spacing discs, through bake_job._oidn: the sun's exact light is set aside and added back
    after OIDN (oidn_parts), so its shadow edges stay its own. RMSE against the closed form over the undenoised
    bake's, the same photons, seeds 1 and 2 pooled. Measured: shadow edge 0.095, contact line 0.24, thin strip
    0.31; OIDN on the sum (the mutant: oidn_parts giving the values and no part) 0.26, 0.34, 0.39. Asked: the
    shadow edge under 0.15 (between the two; the regions hold some 700 texels a seed, so their ratios move by a
    few hundredths between seeds), every region no worse than undenoised (1.05, as test_denoise asks)."""
    import types

    import test_denoise as TD
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from detp_bake.detp_addon.texels import texel_discs
    from detp_bake.operators import bake_job

    scene, _ = TD._walls_scene()
    tris = scene.triangles[:2 * TD.N * TD.N]
    _, tv = np.unique(np.round(tris.reshape(-1, 3), 9), axis=0, return_inverse=True)
    res, rad = 64, 0.5 * 2.0 / 64
    td = texel_discs("Floor", tris, np.tile([0, 0, 1.0], (len(tris), 3, 1)), (tris[..., :2] + 1) / 2,
                     np.zeros((len(tris), 3)), res, res, radius=rad, tri_verts=tv.reshape(-1, 3))
    c = td.discs.centers
    regions = TD._regions(c)
    need = np.logical_or.reduce(list(regions.values()))
    truth = np.full(len(c), np.nan)
    truth[need] = TD._truth(c[need])
    sq = {}
    for seed in (1, 2):
        s = BakeSettings(photons=200_000, backend="CPU", direct="shadow_rays", radius=rad, seed=seed,
                         batch_size=16_384, denoise=False)
        rep = bake(scene, [td.discs], s)
        raw = rep.values[0][:, 0].copy()
        out = bake_job._oidn(types.SimpleNamespace(texels=[td], settings=s), rep)[0][:, 0]
        d = rep.denoise
        assert d["mode"] == "OIDN" and d["measured"] and "less the direct light" in d["oidn"]["input"]
        assert 0 < d["expected_relative_rmse"] < 0.5 * d["expected_relative_rmse_undenoised"]
        for name, m in regions.items():
            for k, v in (("raw", raw), ("oidn", out)):
                sq.setdefault((name, k), []).append((v[m] - truth[m]) ** 2)
    ratios = {name: float(np.sqrt(np.mean(np.concatenate(sq[(name, "oidn")])) /
                                  np.mean(np.concatenate(sq[(name, "raw")])))) for name in regions}
    assert ratios["shadow edge"] < 0.15, ratios
    assert max(ratios.values()) <= 1.05, ratios
