"""bake_job (prepare / run / write): the settings it hands the engine, the lightmap's radius rule, the lines
and timings it reports. Written to kill what mutation testing left alive (docs/mutation.md); exact checks.
"""
import json
import os
from types import SimpleNamespace

import bpy
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")


def _props(**kw):
    base = dict(photons=200_000, max_bounces=3, radius=0.0, radius_scale=0.0, sampler="QMC", backend="CPU",
                quantity="LIGHTING", direct="SHADOW_RAYS", direct_samples=8, seed=2, quality=0.0,
                time_budget=0.0, denoise="ON", denoise_strength=0.5)
    base.update(kw)
    return SimpleNamespace(**base)


PREFS = SimpleNamespace(default_backend="GPU", memory_mb=50)


def test_settings_from_the_scene_and_the_preferences():
    from detp_bake.operators.bake_job import settings_from

    s = settings_from(_props(), PREFS)
    assert (s.photons, s.max_bounces, s.backend, s.sampler, s.direct, s.direct_samples, s.seed) == \
        (200_000, 3, "CPU", "qmc", "shadow_rays", 8, 2)
    assert (s.denoise, s.denoise_strength) == (True, 0.5)
    assert settings_from(_props(denoise="OFF"), PREFS).denoise is False
    assert settings_from(_props(backend="GPU"), PREFS).backend == "GPU"
    assert settings_from(_props(backend="DEFAULT"), PREFS).backend == "GPU"  # the preference decides
    assert settings_from(_props(backend="DEFAULT"), SimpleNamespace(default_backend="CPU", memory_mb=50)).backend \
        == "CPU"
    # Photons are the cap of an adaptive bake (a quality target or a time budget), else 50 M is.
    assert settings_from(_props(quality=0.05), PREFS).max_photons == 200_000
    assert settings_from(_props(time_budget=3.0), PREFS).max_photons == 200_000
    assert settings_from(_props(quality=0.05, time_budget=3.0), PREFS).max_photons == 200_000
    assert settings_from(_props(), PREFS).max_photons == 50_000_000
    # The one cache's budget follows the preference Bake Memory (capped at the engine's 2 GB); at 0 (3/4 of
    # the machine's memory) it is the cap on any machine of 2.7 GB or more.
    assert settings_from(_props(), SimpleNamespace(default_backend="GPU", memory_mb=50,
                                                   bake_memory_mb=300)).cache_mb == 300
    assert settings_from(_props(), PREFS).cache_mb == 2048


@pytest.mark.parametrize("scale, expect, denoise", [(0.0, 0.125, "ON"), (1.0, 0.125, "ON"), (2.0, 0.25, "ON"),
                                                    (0.0, 0.0625, "OIDN"), (2.0, 0.125, "OIDN")])
def test_lightmap_texel_radius_follows_the_scale(tmp_path, scale, expect, denoise):
    """A 2 m plane at 16 x 16 texels: sqrt(world area per texel) = 0.125 m, times the radius scale (0 means
    1), and under Denoise 'OIDN' half that (operators/oidn.py); the photon count is high enough that the noise
    floor (~0.02 m) does not bind. The UV map Smart UV Project makes leaves a margin round the island (0.1275 m
    measured), hence 3%."""
    from detp_bake.operators import bake_job

    from detp_bake.operators import oidn

    if denoise == "OIDN" and not oidn.available()[0]:
        pytest.skip(f"no OIDN here: {oidn.available()[1]}")
    plane, s = U.lit_lightmap_plane(tmp_path / "lm", photons=2_000_000, radius=0.0, radius_scale=scale)
    s.denoise = denoise
    job = bake_job.prepare(bpy.context)
    try:
        r = job.texels[0].discs.radii
        assert r.max() - r.min() < 1e-6 * r.max() and r.max() == pytest.approx(expect, rel=0.03)  # float32 UVs
    finally:
        bake_job.discard(job)


def test_lightmap_write_reports_each_object_and_its_timings(tmp_path):
    from detp_bake.operators import bake_job

    U.reset()
    a = U.grid_plane("A", size=2.0, cuts=4)
    b = U.grid_plane("B", size=2.0, cuts=4, location=(3, 0, 0))
    U.add_light("POINT", location=(1.5, 0, 1), energy=10.0)
    U.select_only([a, b])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.backend, s.radius_scale = "IMAGE_TEXTURES", 16, 20_000, "CPU", 0.0
    s.output_dir = str(tmp_path / "lm") + os.sep
    job = bake_job.prepare(bpy.context)
    report = bake_job.run(job)
    lines = bake_job.write(job, report)
    assert len(lines) == 2
    for line, name in zip(lines, ("A", "B")):
        assert line.startswith(f"{name}: ") and f"image '{name}_DETP'" in line
        assert line.endswith(os.path.join(str(tmp_path / "lm"), f"{name}.exr"))
    summary = json.loads(bake_job.summary_json(job, report, 1.0))
    t = summary["timings_s"]
    assert 0 <= t["extract"] <= t["total"] == 1.0
    assert summary["images"] == ["A_DETP", "B_DETP"] and summary["resolution"] == [[16, 16], [16, 16]]


def test_exr_header_names_the_radius_rule(tmp_path):
    """detpRadiusRule: 'fixed' for a set radius, else the automatic rule with its scale (0 means 1)."""
    from detp_bake.operators import bake_job

    plane, s = U.lit_lightmap_plane(tmp_path / "lm", photons=5_000)
    rules = {}
    for radius, scale, denoise in ((0.1, 0.0, "ON"), (0.0, 0.0, "ON"), (0.0, 2.0, "ON"), (0.0, 2.0, "OIDN")):
        s.radius, s.radius_scale, s.denoise = radius, scale, denoise
        job = bake_job.prepare(bpy.context)
        try:
            report = bake_job.run(job)
            hdr = bake_job.exr_header(job, report, plane, job.texels[0], job.uv_maps[0])
        finally:
            bake_job.discard(job)
        rules[(radius, scale) if denoise == "ON" else denoise] = (hdr["detpRadius"], hdr["detpRadiusRule"], job.oidn)
    assert rules[(0.1, 0.0)] == (pytest.approx(0.1), "fixed", False)
    assert rules[(0.0, 0.0)] == (0.0, "auto: max(1 x sqrt(world area per texel), noise floor)", False)
    assert rules[(0.0, 2.0)] == (0.0, "auto: max(2 x sqrt(world area per texel), noise floor)", False)
    from detp_bake.operators import oidn

    if oidn.available()[0]:
        assert rules["OIDN"] == (0.0, "auto: 1 x sqrt(world area per texel), no noise floor (Open Image Denoise)",
                                 True)


def test_texels_per_meter_sets_the_resolution(tmp_path):
    """16 texels per metre on a 2 m plane: about 32 texels across (the UV island fills ~98% of the map and
    the resolution is rounded up to a multiple of 4), whatever the resolution setting says."""
    from detp_bake.operators import bake_job

    plane, s = U.lit_lightmap_plane(tmp_path / "lm", resolution=128, photons=5_000, texels_per_meter=16.0)
    job = bake_job.prepare(bpy.context)
    try:
        assert 32 <= job.texels[0].width <= 36 and job.texels[0].height == job.texels[0].width
    finally:
        bake_job.discard(job)
        s.texels_per_meter = 0.0


def test_noise_attribute_is_each_element_s_own_noise():
    """write_noise: every element's noise value is its own disc's reported relative noise (float32)."""
    import numpy as np

    from detp_bake.operators import bake_job

    U.reset()
    plane = U.grid_plane(size=2.0, cuts=6)
    U.add_light("POINT", location=(0.2, 0, 1), energy=30.0, shadow_soft_size=0.0)
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.photons, s.backend, s.write_noise, s.direct = "VERTEX_COLORS", 20_000, "CPU", True, "PHOTONS"
    try:
        job = bake_job.prepare(bpy.context)
        report = bake_job.run(job)
        bake_job.write(job, report)
    finally:
        s.write_noise, s.direct = False, "SHADOW_RAYS"
    t = json.loads(bake_job.summary_json(job, report, 2.0))["timings_s"]
    assert 0 <= t["extract"] <= t["total"] == 2.0
    _, nz = U.read_attribute(plane, "DETP_Lighting_noise")
    e2d = report.discs[0].element_to_disc
    assert np.all(e2d >= 0) and (e2d == 0).sum() == 1
    np.testing.assert_allclose(nz[:, 0], report.noise[0][e2d], rtol=1e-6)


def test_summary_line_says_the_error_or_that_no_light_arrived():
    from detp_bake.operators.bake_job import summary_line

    rep = SimpleNamespace(expected_error=0.034, photons=20_000, backend="CPU", renderer="numpy (CPU)")
    assert summary_line(rep, 1.5) == "1.50 s, 20,000 photons, CPU (numpy (CPU)), expected error 3.4%"
    rep.expected_error = float("inf")
    assert summary_line(rep, 1.5).endswith("no light reached the baked objects")



def test_a_lightmap_without_margin_is_allowed(tmp_path):
    """Margin 0 (the property's minimum): no texels beyond the islands, not an error."""
    from detp_bake.operators import bake_job

    plane, s = U.lit_lightmap_plane(tmp_path / "lm", cuts=2, photons=2_000, margin=0)
    try:
        job = bake_job.prepare(bpy.context)
        bake_job.discard(job)
        assert job.margin == 0
    finally:
        s.margin = 16
