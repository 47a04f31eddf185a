"""The lightmap (IMAGE_TEXTURES) target: texels against closed forms, the EXR, margins and seams, Cycles.

Noise model (as in test_bake_blender.py, docs/reference.md): a disc expecting K crossings has relative standard
deviation 1/sqrt(K), K = photons x (power through the disc) / (light power). The expected value of a disc is
the mean of E over it (quadrature), so what is left is noise. Texel discs overlap (radius > texel spacing), so
texel errors are correlated; tests on means divide by the number of *independent* discs, texels / overlap.
"""
import json
import math
import os
import subprocess
import sys

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")

P_LIGHT = 100.0
H = 1.5
LX, LY = 0.5, -0.3  # the light is off centre, so a flipped or transposed image fails


def disc_mean(xy, r, lx=LX, ly=LY, h=H, nr=16, na=32):
    """Mean over a horizontal disc of radius r of E/pi under a point light of P_LIGHT at (lx, ly, h)."""
    I = P_LIGHT / (4 * math.pi)
    rr = (np.arange(nr) + 0.5) / nr * r
    aa = (np.arange(na) + 0.5) / na * 2 * math.pi
    R, A = np.meshgrid(rr, aa, indexing="ij")
    w = (R / R.sum()).ravel()
    px = xy[:, :1] - lx + (R * np.cos(A)).ravel()[None]
    py = xy[:, 1:2] - ly + (R * np.sin(A)).ravel()[None]
    E = I * h / (h * h + px ** 2 + py ** 2) ** 1.5
    return (E * w).sum(axis=1) / math.pi


def uv_plane(size=4.0, cuts=8, split=False, name="Plane"):
    """A black grid plane with UVs: u, v = (x, y)/size + 0.5, or two islands split at x = 0 (a seam)."""
    plane = U.grid_plane(name, size=size, cuts=cuts, color=(0.0, 0.0, 0.0))
    half = size / 2

    def full(co, fc):
        return co[:, :2] / size + 0.5

    def two(co, fc):
        left = fc[:, 0] < 0
        u = np.where(left, 0.05 + (co[:, 0] + half) / half * 0.4, 0.55 + co[:, 0] / half * 0.4)
        v = 0.05 + (co[:, 1] + half) / size * 0.9
        return np.column_stack([u, v])

    U.set_uvs(plane, two if split else full)
    return plane


def lit_scene(split=False, photons=300_000, radius=0.1, res=64, tmp=None, denoise="OFF"):
    U.reset()
    plane = uv_plane(split=split)
    U.add_light("POINT", location=(LX, LY, H), energy=P_LIGHT, shadow_soft_size=0.0)
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.radius, s.backend = "IMAGE_TEXTURES", res, photons, radius, "CPU"
    # Random photons: the tests check the texels' noise against the crossing count's Poisson law (quasi-
    # random photons beat it; test_engine checks those).
    s.sampler = "RANDOM"
    s.direct = "PHOTONS"  # the disc estimator's noise is what these tests check (shadow rays: see test_direct)
    s.denoise = denoise  # ... undenoised (the texel filter: tests/test_denoise.py)
    if tmp is not None:
        s.output_dir = str(tmp) + os.sep
    return plane


def bake_job_run(context=None):
    """prepare / run / write through bake_job, returning the job and report (the tests need the texels)."""
    from detp_bake.operators import bake_job

    job = bake_job.prepare(context or bpy.context)
    report = bake_job.run(job)
    bake_job.write(job, report)
    return job, report


def test_point_light_texels_match_closed_form(tmp_path):
    lit_scene(tmp=tmp_path)
    assert bpy.ops.detp.bake() == {"FINISHED"}
    img = U.image_pixels(bpy.data.images["Plane_DETP"])
    assert img.shape == (64, 64, 3) and np.allclose(img[..., 0], img[..., 1])
    assert bpy.data.images["Plane_DETP"].is_float
    assert bpy.data.images["Plane_DETP"].colorspace_settings.name == "Non-Color"
    # Texel (x, y) with row 0 at the bottom sits at u, v = (x + 0.5, y + 0.5) / 64, world (u - 0.5, v - 0.5) * 4.
    c = (np.arange(64) + 0.5) / 64 * 4 - 2
    X, Y = np.meshgrid(c, c)  # Y varies along rows: row 0 is y = -2
    xy = np.column_stack([X.ravel(), Y.ravel()])
    r = 0.1
    expect = disc_mean(xy, r)
    v = img[..., 0].ravel()
    K = 300_000 * expect * math.pi * math.pi * r * r / P_LIGHT
    rel = v / expect - 1
    z = rel * np.sqrt(K)
    # Every texel's error is what its crossing count predicts (RMS z ~ 1; 4096 texels but ~8x overlap, so
    # the RMS itself is known to ~ +-5%: 0.8 .. 1.25 is a wide, safe band).
    assert 0.8 < np.sqrt(np.mean(z ** 2)) < 1.25, np.sqrt(np.mean(z ** 2))
    # No bias: the mean relative error over ~4096/8 independent discs, 4 sigma.
    overlap = math.pi * r * r / (4 / 64) ** 2
    assert abs(rel.mean()) < 4 * np.sqrt(np.mean(1 / K) / (len(rel) / overlap)), rel.mean()
    # Peak under the light: texels within 0.3 m of it (K > 250, noise < 6.3% each), mean within 4 sigma of
    # the mean noise plus the disc-average bias of the *point* value (-0.75 (r/h)^2 = -0.3%).
    near = np.hypot(xy[:, 0] - LX, xy[:, 1] - LY) < 0.3
    point = P_LIGHT / (4 * math.pi) / H ** 2 / math.pi
    assert K[near].min() > 250
    assert abs(v[near].mean() / point - 1) < 4 * np.sqrt(np.mean(1 / K[near]) / max(1, near.sum() / overlap)) + 0.005
    # The engine's own per-texel noise estimate agrees with the model (within 20%).
    out = json.loads(bpy.context.scene.detp.last_bake_json)
    assert out["images"] == ["Plane_DETP"] and out["exr"] == [str(tmp_path / "Plane.exr")]
    assert out["median_relative_noise"] == pytest.approx(np.median(1 / np.sqrt(K)), rel=0.2)


def test_exr_round_trip(tmp_path):
    import OpenEXR

    from detp_bake.operators.write import LightmapWriter

    U.reset()
    # A gradient: value = row index (0 at the bottom, Blender's order) in R, column in G, constant B.
    Hh, Ww = 12, 20
    px = np.zeros((Hh, Ww, 3), dtype=np.float32)
    px[..., 0] = np.arange(Hh)[:, None]
    px[..., 1] = np.arange(Ww)[None, :]
    px[..., 2] = 0.25
    path = str(tmp_path / "grad.exr")
    w = LightmapWriter()
    w.stage("Grad_DETP", px, path, {"detpQuantity": "LIGHTING", "detpPhotons": 12345, "detpRadius": 0.5,
                                    "detpSeed": 7})
    w.commit()
    f = OpenEXR.File(path)
    hdr = f.header()
    ch = f.channels()
    assert sorted(c.name for c in hdr["channels"]) == ["B", "G", "R"]
    data = ch["RGB"].pixels
    assert data.dtype == np.float32 and data.shape == (Hh, Ww, 3)
    assert np.all(data[0, :, 0] == Hh - 1) and np.all(data[-1, :, 0] == 0)  # first scanline = top row
    assert np.array_equal(data[::-1], px)
    assert hdr["detpQuantity"] == "LIGHTING" and hdr["detpPhotons"] == 12345 and hdr["detpSeed"] == 7
    assert hdr["detpRadius"] == pytest.approx(0.5)
    # The Blender image holds the same pixels, and Blender reads the file back the same way up.
    assert np.array_equal(U.image_pixels(bpy.data.images["Grad_DETP"]), px)
    loaded = bpy.data.images.load(path)
    assert np.allclose(U.image_pixels(loaded), px)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".detp_")]  # no temporary files left


def test_bake_writes_exr_with_header(tmp_path):
    import OpenEXR

    lit_scene(photons=50_000, res=32, tmp=tmp_path)
    s = bpy.context.scene.detp
    s.seed = 3
    assert bpy.ops.detp.bake() == {"FINISHED"}
    f = OpenEXR.File(str(tmp_path / "Plane.exr"))
    hdr = f.header()
    assert hdr["detpQuantity"] == "LIGHTING" and hdr["detpUnits"].startswith("W/m^2/sr")
    assert hdr["detpPhotons"] == 50_000 and hdr["detpSeed"] == 3 and hdr["detpRadius"] == pytest.approx(0.1)
    assert hdr["detpUVMap"] == "UVMap" and hdr["detpMargin"] == 16
    assert np.allclose(f.channels()["RGB"].pixels[::-1], U.image_pixels(bpy.data.images["Plane_DETP"]))


def _chebyshev_distance(mask):
    """Brute-force Chebyshev distance from every texel to the nearest True texel (small images only)."""
    ys, xs = np.nonzero(mask)
    gy, gx = np.mgrid[:mask.shape[0], :mask.shape[1]]
    return np.min(np.maximum(np.abs(gy[..., None] - ys), np.abs(gx[..., None] - xs)), axis=-1)


def test_margin_fills_exactly_the_margin_without_crossing_islands():
    from detp_bake.detp_addon.texels import fill_margin

    Hh, Ww, m = 40, 48, 5
    lab = np.full((Hh, Ww), -1)
    lab[5:15, 4:20] = 0  # island 0
    lab[5:30, 24:30] = 1  # island 1, 4 texels to the right: the gap is contested
    lab[33:37, 10:14] = 2  # island 2 near the top edge
    img = np.zeros((Hh, Ww, 3))
    for k in range(3):
        img[lab == k] = 10.0 ** k  # each island one value: a mixed value would show any bleeding
    out, olab = fill_margin(img, lab, m)
    covered = lab >= 0
    assert np.array_equal(out[covered], img[covered]) and np.array_equal(olab[covered], lab[covered])
    dist = _chebyshev_distance(covered)
    filled = olab >= 0
    assert np.array_equal(filled, dist <= m)  # exactly the margin, no more, no less
    # Each filled texel belongs to an island at the least distance, and carries only that island's value.
    per_island = np.stack([_chebyshev_distance(lab == k) for k in range(3)])
    f = filled & ~covered
    assert np.all(per_island[olab[f], np.nonzero(f)[0], np.nonzero(f)[1]] == dist[f])
    assert np.all(out[f, 0] == 10.0 ** olab[f])


def test_seam_and_margin_in_a_bake(tmp_path):
    """A plane in two UV islands split at x = 0 under the light: no jump at the seam, margins stay apart."""
    lit_scene(split=True, photons=300_000, radius=0.1, tmp=tmp_path, denoise="ON")  # the seam, denoised
    job, report = bake_job_run()
    td = job.texels[0]
    assert td.n_islands == 2
    val = report.values[0][:, 0]
    noise = report.noise[0]
    cen = td.discs.centers
    isl = td.island[td.covered]
    # Texels sampled on the seam (x = 0 exactly: conservative texels at the island border) on both sides.
    spacing = td.stats["texel_spacing_median"]
    a = (isl == 0) & (np.abs(cen[:, 0]) < 0.5 * spacing)
    b = (isl == 1) & (np.abs(cen[:, 0]) < 0.5 * spacing)
    assert a.sum() > 20 and b.sum() > 20
    ia, ib = np.nonzero(a)[0], np.nonzero(b)[0]
    match = ib[np.argmin(np.abs(cen[ia, 1][:, None] - cen[ib, 1][None]), axis=1)]
    dy = np.abs(cen[ia, 1] - cen[match, 1])
    assert dy.max() < spacing  # both islands sample the seam at the same texel rows
    # Jump across the seam against the two texels' noise (engine estimate, per texel), RMS z below 1.5:
    # matched texels a texel apart share most of their crossings, so the true spread is below sqrt(2) sigma.
    diff = val[ia] - val[match]
    sig = np.sqrt((noise[ia] * val[ia]) ** 2 + (noise[match] * val[match]) ** 2)
    z = diff / sig
    assert np.sqrt(np.mean(z ** 2)) < 1.5 and abs(z.mean()) < 4 / np.sqrt(len(z)) * 1.5
    # And the seam texels agree with the closed form like any other (no seam artefact, mean within 4 sigma).
    e = disc_mean(cen[ia, :2], 0.1)
    assert abs(np.mean(val[ia] / e - 1)) < 4 * np.sqrt(np.mean(noise[ia] ** 2) / (len(ia) / 3))
    # Margin in the image: the 6-texel gap between the islands (u 0.45..0.55) holds only each side's values.
    img = U.image_pixels(bpy.data.images["Plane_DETP"])[..., 0]
    lab = td.island.reshape(64, 64)
    left_edge = max(x for x in range(64) if (lab[:, x] == 0).any())
    right_edge = min(x for x in range(64) if (lab[:, x] == 1).any())
    assert right_edge - left_edge - 1 >= 4
    rows = np.nonzero((lab[:, left_edge] == 0) & (lab[:, right_edge] == 1))[0]
    gap = range(left_edge + 1, right_edge)
    nearer_left = [x for x in gap if x - left_edge < right_edge - x]
    nearer_right = [x for x in gap if x - left_edge > right_edge - x]
    for x in nearer_left:
        assert np.allclose(img[rows, x], img[rows, left_edge], rtol=1e-5)
    for x in nearer_right:
        assert np.allclose(img[rows, x], img[rows, right_edge], rtol=1e-5)


def test_object_without_uvs_gets_a_lightmap_uv(tmp_path):
    U.reset()
    plane = U.grid_plane(size=4.0, cuts=8, color=(0.0, 0.0, 0.0))
    assert len(plane.data.uv_layers) == 0
    U.add_light("POINT", location=(LX, LY, H), energy=P_LIGHT, shadow_soft_size=0.0)
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.radius, s.backend = "IMAGE_TEXTURES", 48, 200_000, 0.12, "CPU"
    s.sampler, s.direct, s.denoise = "RANDOM", "PHOTONS", "OFF"  # Poisson z-scores of the disc estimator below
    s.output_dir = str(tmp_path) + os.sep
    job, report = bake_job_run()
    assert [u.name for u in plane.data.uv_layers] == ["DETP_Lightmap"]
    assert job.uv_maps == ["DETP_Lightmap"] and any("DETP_Lightmap" in n for n in job.notes)
    td = job.texels[0]
    assert td.stats["texels"] > 0.8 * 48 * 48  # Smart UV Project fills most of the square with one plane
    cen = td.discs.centers
    e = disc_mean(cen[:, :2], 0.12)
    K = 200_000 * e * math.pi * math.pi * 0.12 ** 2 / P_LIGHT
    z = (report.values[0][:, 0] / e - 1) * np.sqrt(K)
    assert 0.8 < np.sqrt(np.mean(z ** 2)) < 1.25
    # With a UV map already there, a second bake uses it and adds none.
    s.photons = 20_000
    assert bpy.ops.detp.bake() == {"FINISHED"}
    assert [u.name for u in plane.data.uv_layers] == ["DETP_Lightmap"]


def test_zero_area_and_overlapping_uvs_warn(tmp_path):
    lit_scene(photons=30_000, res=32, tmp=tmp_path)
    plane = bpy.data.objects["Plane"]

    def squash(co, fc):
        uv = co[:, :2] / 4 + 0.5
        first = (fc[:, 0] < -1.4) & (fc[:, 1] < -1.4)  # one face collapsed to a point: zero UV area
        uv[first] = 0.01
        right = fc[:, 0] > 1.0  # the right quarter folded on top of the left: overlapping islands
        uv[right, 0] -= 0.7
        return uv

    U.set_uvs(plane, squash)
    assert bpy.ops.detp.bake() == {"FINISHED"}
    warnings = json.loads(bpy.context.scene.detp.last_bake_json)["warnings"]
    assert any("zero UV area" in w for w in warnings), warnings
    assert any("more than one triangle" in w for w in warnings), warnings


def test_against_cycles_image_bake(tmp_path):
    """A white plane with a grey box under an area light: DETP texels vs Cycles texels, both noises measured."""
    U.reset()
    plane = U.grid_plane(size=3.0, cuts=6, color=(0.8, 0.8, 0.8))
    U.set_uvs(plane, lambda co, fc: co[:, :2] / 3 + 0.5)
    bpy.ops.mesh.primitive_cube_add(size=0.6, location=(0.3, 0.2, 0.3))
    box = bpy.context.active_object
    box.data.materials.append(U.diffuse_material("BoxMat", (0.5, 0.5, 0.5)))
    U.add_light("AREA", location=(-0.3, 0, 1.2), rotation=(0.3, 0, 0), energy=150.0, size=0.6)
    res = 48
    cyc = [U.cycles_image_bake(plane, res, samples=32, seed=sd)[..., 0] for sd in (1, 2)]
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.radius, s.backend = "IMAGE_TEXTURES", res, 300_000, 0.08, "CPU"
    s.output_dir = str(tmp_path) + os.sep
    det = []
    for seed in (1, 2):
        s.seed = seed
        assert bpy.ops.detp.bake() == {"FINISHED"}
        det.append(U.image_pixels(bpy.data.images["Plane_DETP"])[..., 0])
    # A second bake updates the same image in place (materials using it see the new bake).
    assert "Plane_DETP.001" not in bpy.data.images and not np.array_equal(det[0], det[1])
    c, d = np.mean(cyc, axis=0), np.mean(det, axis=0)
    # Compare where the disc (r = 0.08 = 1.3 texels) does not straddle the box's contact shadow edge or the
    # plane's border, and where it is lit: the disc average of a sharp edge is a real difference, not noise.
    cc = (np.arange(res) + 0.5) / res * 3 - 1.5
    X, Y = np.meshgrid(cc, cc)
    in_box = (np.abs(X - 0.3) < 0.3 + 0.12) & (np.abs(Y - 0.2) < 0.3 + 0.12)
    lit = (c > 0.2 * c.max()) & ~in_box
    # Noise of each mean of two runs, per texel, from the spread between the runs.
    var_c = ((cyc[0] - cyc[1]) / 2) ** 2
    var_d = ((det[0] - det[1]) / 2) ** 2
    sigma = np.sqrt(np.mean((var_c + var_d)[lit]))
    diff = (d - c)[lit]
    # RMS difference within 1.6 x the combined noise plus 2% of the signal for the disc-average blur (as the
    # vertex comparison), and the means within 2%.
    assert np.sqrt(np.mean(diff ** 2)) < 1.6 * sigma + 0.02 * c[lit].mean(), (np.sqrt(np.mean(diff ** 2)), sigma)
    assert abs(d[lit].mean() / c[lit].mean() - 1) < 0.02, d[lit].mean() / c[lit].mean()


def test_failed_bake_leaves_nothing_behind(tmp_path):
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=4)
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.backend = "IMAGE_TEXTURES", 32, 10_000, "CPU"
    s.output_dir = str(tmp_path / "lm") + os.sep
    n_images = len(bpy.data.images)
    with pytest.raises(RuntimeError, match="no light"):
        bpy.ops.detp.bake()
    assert len(plane.data.uv_layers) == 0 and len(bpy.data.images) == n_images
    assert not os.path.exists(tmp_path / "lm")
    # A failure while writing (the output folder is a file): the UV map it created and the images go again.
    U.add_light("POINT", location=(0, 0, 1), energy=10.0)
    U.select_only([plane])
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    s.output_dir = str(blocker) + os.sep
    with pytest.raises(RuntimeError, match="Bake failed"):
        bpy.ops.detp.bake()
    assert len(plane.data.uv_layers) == 0 and len(bpy.data.images) == n_images
    assert sorted(os.listdir(tmp_path)) == ["blocker"]
    # An existing EXR is not touched by a failed bake.
    s.output_dir = str(tmp_path / "lm") + os.sep
    assert bpy.ops.detp.bake() == {"FINISHED"}
    before = (tmp_path / "lm" / "Plane.exr").read_bytes()
    bpy.data.objects.remove(bpy.data.objects["Point"])
    with pytest.raises(RuntimeError, match="no light"):
        bpy.ops.detp.bake()
    assert (tmp_path / "lm" / "Plane.exr").read_bytes() == before
    assert sorted(os.listdir(tmp_path / "lm")) == ["Plane.exr"]


def _run_cli(pkg_path, *args):
    env = dict(os.environ, PYTHONPATH=pkg_path)
    return subprocess.run([sys.executable, "-m", "detp_bake", *args], capture_output=True, text=True, env=env,
                          timeout=600)


def test_command_line_image_target(pkg_path, tmp_path):
    lit_scene(photons=20_000, res=16)
    src = str(tmp_path / "in.blend")
    bpy.ops.wm.save_as_mainfile(filepath=src)
    out = str(tmp_path / "out.blend")
    lm = tmp_path / "maps"
    r = _run_cli(pkg_path, "bake", src, "--out", out, "--photons", "30000", "--backend", "CPU",
                 "--target", "IMAGE_TEXTURES", "--resolution", "24", "--output-dir", str(lm))
    assert r.returncode == 0, r.stdout + r.stderr
    import OpenEXR

    px = OpenEXR.File(str(lm / "Plane.exr")).channels()["RGB"].pixels
    assert px.shape == (24, 24, 3) and px.max() > 0.5
    bpy.ops.wm.open_mainfile(filepath=out)
    img = bpy.data.images["Plane_DETP"]
    assert tuple(img.size) == (24, 24) and np.allclose(U.image_pixels(img), px[::-1], rtol=1e-3, atol=1e-4)


def test_preview_renderer_tone_maps_and_depth_tests(tmp_path):
    """gpu/preview.py alone: a near red triangle drawn before a far green one hides it; c=1 at exposure 1 is
    Reinhard 0.5, sRGB 0.7354 -> 188/255."""
    from detp_bake.gpu import preview

    try:
        ctx = preview.create_context()
    except preview.PreviewUnavailable as exc:
        pytest.skip(str(exc))
    tri = np.array([[-1, -1, 0], [3, -1, 0], [-1, 3, 0]], dtype=np.float64)
    near, far = tri + [0, 0, -0.5], tri + [0, 0, 0.5]  # identity mvp: clip z = world z, smaller is nearer
    pos = np.concatenate([near, far, tri * 0.2 + [0.5, 0.5, -0.9]])
    col = np.concatenate([np.tile([1.0, 0, 0], (3, 1)), np.tile([0, 1.0, 0], (3, 1)), np.tile([0, 0, 1.0], (3, 1))])
    try:
        img = preview.render(pos, col, np.eye(4), 32, 24, exposure=1.0, ctx=ctx)
    finally:
        ctx.release()
    assert img.shape == (24, 32, 3)
    assert tuple(img[12, 8]) == (188, 0, 0)  # red in front of green
    # The small blue triangle sits at x, y in 0.3..0.9 of clip space, i.e. upper right: top rows come first.
    assert img[24 - 1 - int((0.55 + 1) / 2 * 24), int((0.55 + 1) / 2 * 32), 2] == 188
    assert img[1, 1, 2] == 0 and img[22, 30, 2] == 0
    path = str(tmp_path / "p.png")
    preview.write_png(path, img)
    loaded = bpy.data.images.load(path)
    px = np.array(loaded.pixels[:]).reshape(24, 32, 4)[::-1, :, :3]
    assert np.array_equal(np.round(px * 255).astype(np.uint8), img)


def test_demo_writes_a_preview(pkg_path, tmp_path):
    r = _run_cli(pkg_path, "demo", "--out", str(tmp_path / "o"), "--photons", "30000", "--backend", "CPU")
    assert r.returncode == 0, r.stdout + r.stderr
    path = tmp_path / "o" / "preview.png"
    if not path.exists():
        assert "no preview picture" in r.stderr  # no GL here: a warning, not a crash
        pytest.skip("no OpenGL context for the preview")
    img = bpy.data.images.load(str(path))
    assert tuple(img.size) == (640, 480)
    px = np.array(img.pixels[:]).reshape(480, 640, 4)[::-1, :, :3]  # top row first, as in the file
    left, right = px[200:280, 120:180].mean(axis=(0, 1)), px[200:280, 460:520].mean(axis=(0, 1))
    # Red wall left, green wall right (tone mapping and sRGB compress the saturation: 0.78/0.37 and 0.53/0.73
    # measured for R/G).
    assert left[0] - left[1] > 0.1 and right[1] - right[0] > 0.1
    light = px[77:88, 295:345].mean(axis=(0, 1))
    assert light.min() > 0.95  # the area light on the ceiling


def test_thin_triangles_get_texels_and_density_sets_resolution():
    from detp_bake.detp_addon import texels as tx

    # A sliver 0.2 texel wide along a row of a 32 x 32 grid, between texel centres: centre sampling alone
    # would give it no texel; conservative coverage gives it every texel its square touches, sampled on it.
    W = 32
    uv = np.array([[[2.0, 10.1], [30.0, 10.1], [30.0, 10.3]]]) / W
    P = np.concatenate([uv[0] * 4.0, np.zeros((3, 1))], axis=1)[None]  # world = 4 x UV
    N = np.tile([0.0, 0.0, 1.0], (1, 3, 1))
    td = tx.texel_discs("sliver", P, N, uv, np.full((1, 3), 0.5), W, W)
    rows = np.nonzero(td.covered.reshape(W, W).any(axis=1))[0]
    assert list(rows) == [10] and 27 <= td.stats["texels"] <= 29
    c = td.discs.centers[:, :2] / 4.0 * W  # back to texel units: every sample lies on the triangle
    assert np.all((c[:, 1] >= 10.1 - 1e-9) & (c[:, 1] <= 10.3 + 1e-9) & (c[:, 0] >= 2 - 1e-9))
    # Radius rule: sqrt(world area per texel) = 4 m / 32 texels = 0.125 m, or the floor if larger.
    assert td.discs.radii == pytest.approx(np.full(len(td.discs.radii), 0.125))
    td2 = tx.texel_discs("sliver", P, N, uv, np.full((1, 3), 0.5), W, W, min_radius=0.3)
    assert np.all(td2.discs.radii == 0.3)
    # Texels per metre: a 4 m plane mapped onto the whole UV square at 16 texels/m is 64 x 64.
    sq = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float64)
    Pw = np.concatenate([sq * 4.0, np.zeros((2, 3, 1))], axis=2)
    assert tx.resolution_for(Pw, sq, 16.0) == 64


def test_named_uv_map_is_used_and_others_untouched(tmp_path):
    lit_scene(photons=20_000, res=24, tmp=tmp_path)
    plane = bpy.data.objects["Plane"]
    before = np.empty(len(plane.data.loops) * 2, dtype=np.float32)
    plane.data.uv_layers["UVMap"].data.foreach_get("uv", before)
    U.set_uvs(plane, lambda co, fc: np.column_stack([np.where(fc[:, 0] < 0, 0.05 + (co[:, 0] + 2) * 0.2,
                                                               0.55 + co[:, 0] * 0.2),
                                                      co[:, 1] / 4 + 0.5]), name="Second")  # two islands
    plane.data.uv_layers.active = plane.data.uv_layers["UVMap"]
    s = bpy.context.scene.detp
    s.uv_map = "Nope"
    with pytest.raises(RuntimeError, match="no UV map named 'Nope'"):
        bpy.ops.detp.bake()
    s.uv_map = "Second"
    job, _ = bake_job_run()
    assert job.uv_maps == ["Second"] and job.texels[0].n_islands == 2
    assert [u.name for u in plane.data.uv_layers] == ["UVMap", "Second"]
    assert plane.data.uv_layers.active.name == "UVMap"
    after = np.empty(len(plane.data.loops) * 2, dtype=np.float32)
    plane.data.uv_layers["UVMap"].data.foreach_get("uv", after)
    assert np.array_equal(before, after)


def test_disc_clipping_at_a_wall_matches_the_chord_formula():
    """A disc at distance q r from a 90 degree wall: the clipped disc keeps 1 - [acos q - q sqrt(1-q^2)]/pi of
    its area (docs/reference.md); the chord is the wall's own plane, so the area is exact. Texel and vertex discs
    share this clipping (detp_addon/clipping.py)."""
    from detp_bake.detp_addon.clipping import clip_discs
    from detp_bake.detp_addon.photons import EmbreeTracer
    from detp_bake.detp_addon.scene import Scene

    wall = np.array([[[1, -5, -1], [1, 5, -1], [1, 5, 1]], [[1, -5, -1], [1, 5, 1], [1, -5, 1]]], dtype=np.float64)
    scene = Scene(wall, np.zeros((2, 3)), np.zeros((2, 3)))
    r = 0.1
    q = np.array([0.0, 0.25, 0.5, 0.75, 1.0, 2.0])
    centers = np.column_stack([1 - q * r - 1e-9, np.zeros_like(q), np.zeros_like(q)])
    normals = np.tile([0.0, 0.0, 1.0], (len(q), 1))
    inward = np.tile([-1.0, 0.0, 0.0], (len(q), 1))  # their surface lies on the x < 1 side
    clip, radii, area = clip_discs(centers, normals, np.full(len(q), r), None, EmbreeTracer(scene).intersect,
                                   scene.face_normals, inward)
    qq = np.minimum(q, 1.0)
    exact = 1 - (np.arccos(qq) - qq * np.sqrt(1 - qq * qq)) / np.pi
    np.testing.assert_allclose(area / (np.pi * r * r), exact, atol=1e-3)  # float32 hit distances
    assert np.all(radii == r)


def test_floor_texels_next_to_a_wall_read_E(tmp_path):
    """Floor under a point light with a wall at x = 1: texels within r of the wall read E, not 0.5-0.9 E."""
    U.reset()
    floor = uv_plane(size=2.0, cuts=4)
    wall = U.grid_plane("Wall", size=2.0, cuts=2, location=(1, 0, 1), rotation=(0, -math.pi / 2, 0))
    U.add_light("POINT", location=(0.0, 0.0, H), energy=P_LIGHT, shadow_soft_size=0.0)
    U.select_only([floor])
    s = bpy.context.scene.detp
    r = 0.1
    s.target, s.resolution, s.photons, s.radius, s.backend = "IMAGE_TEXTURES", 64, 1_000_000, r, "CPU"
    # All the light from photons (random: the Poisson noise model below): with shadow rays, the default,
    # the direct light is taken at the texel and the disc's clipping would not be tested at all.
    s.direct, s.sampler = "PHOTONS", "RANDOM"
    s.output_dir = str(tmp_path) + os.sep
    job, report = bake_job_run()
    td = job.texels[0]
    cen, v = td.discs.centers, report.values[0][:, 0]
    near = (cen[:, 0] > 1 - 0.75 * r) & (np.abs(cen[:, 1]) < 0.85)
    # Expected: the mean of E/pi over the reachable part of the disc (x < 1), by a polar quadrature that
    # knows nothing of the code under test (that part lies towards the light, so it reads a few percent
    # above E at the centre). Noise: 1/sqrt(K) per texel with K from the reachable area; texels overlap
    # pi r^2 / s^2 ~ 32 times, so the mean has ~near/32 independent ones (4 seeds gave -8.5% .. +1.8% at
    # 300k photons, consistent); within 4 sigma, plus 2% for E not being uniform across the clipped disc.
    I = P_LIGHT / (4 * math.pi)
    rr = (np.arange(64) + 0.5) / 64 * r
    aa = (np.arange(256) + 0.5) / 256 * 2 * math.pi
    R, A = np.meshgrid(rr, aa, indexing="ij")
    px = cen[near, :1] + (R * np.cos(A)).ravel()[None]
    py = cen[near, 1:2] + (R * np.sin(A)).ravel()[None]
    w = np.where(px < 1.0, R.ravel()[None], 0.0)
    frac = w.sum(axis=1) / R.sum()  # the share of the disc the wall leaves
    # The quadrature's share against docs/reference.md's closed form 1 - [acos q - q sqrt(1 - q^2)] / pi.
    q = np.minimum((1.0 - cen[near, 0]) / r, 1.0)
    np.testing.assert_allclose(frac, 1 - (np.arccos(q) - q * np.sqrt(1 - q * q)) / math.pi, atol=5e-3)
    assert near.sum() >= 60 and frac.max() < 0.95
    E = I * H / (H * H + px ** 2 + py ** 2) ** 1.5 / math.pi
    expect = (E * w).sum(axis=1) / w.sum(axis=1)
    K = 1_000_000 * expect * math.pi * math.pi * r * r * frac / P_LIGHT
    rel = v[near] / expect - 1
    sigma = np.sqrt(np.mean(1 / K) / (near.sum() / (math.pi * r * r / (2.0 / 64) ** 2)))
    assert abs(rel.mean()) < 4 * sigma + 0.02, (rel.mean(), sigma)
    # Without the correction these texels would read the reachable share of E: far outside that band.
    assert 1 - frac.mean() > 2 * (4 * sigma + 0.02)


def test_cancelled_bake_removes_the_created_uv_map(tmp_path):
    from detp_bake.detp_addon.photons import Cancelled
    from detp_bake.operators import bake_job

    plane, s = U.lit_lightmap_plane(tmp_path / "lm")
    job = bake_job.prepare(bpy.context)
    assert [u.name for u in plane.data.uv_layers] == ["DETP_Lightmap"]  # prepare made it
    with pytest.raises(Cancelled):
        bake_job.run(job, should_cancel=lambda: True)
    bake_job.discard(job)
    assert len(plane.data.uv_layers) == 0 and not os.path.exists(tmp_path / "lm")
