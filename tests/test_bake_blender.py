"""The vertex bake through bpy: closed forms, Cycles, bad input, the writer, the command line.

Noise model used for tolerances (docs/reference.md): a disc that expects K crossings
has relative standard deviation 1/sqrt(K), with K = photons x (power through
the disc) / (total power). The disc's expected value is the mean of E over the
disc, computed here by quadrature, so what remains is noise.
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


def point_light_plane(cuts=40, size=4.0, photons=1_000_000, radius=0.1, backend="CPU", sampler="RANDOM",
                      direct="PHOTONS", **light):
    """A black plane under a point light. Random photons, all light from them, by default: the tests below
    check the disc estimator's noise against the crossing count's Poisson law, which quasi-random photons
    beat (see test_engine's QMC test), and shadow rays would take the whole (direct) light exactly; not
    denoised (the estimator's own noise)."""
    U.reset()
    plane = U.grid_plane(size=size, cuts=cuts, color=(0.0, 0.0, 0.0))
    U.add_light("POINT", location=(0, 0, H), energy=P_LIGHT, shadow_soft_size=0.0, **light)
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.photons, s.radius, s.backend, s.sampler, s.direct = photons, radius, backend, sampler, direct
    s.denoise = "OFF"
    return plane


def disc_mean_point_light(xy, r, h=H, nr=24, na=48):
    """Mean over the disc of radius r (in the plane) of E/pi under a point light of power P_LIGHT at height h."""
    I = P_LIGHT / (4 * math.pi)
    rr = (np.arange(nr) + 0.5) / nr * r
    aa = (np.arange(na) + 0.5) / na * 2 * math.pi
    R, A = np.meshgrid(rr, aa, indexing="ij")
    w = (R / R.sum()).ravel()
    px = xy[:, :1] + (R * np.cos(A)).ravel()[None]
    py = xy[:, 1:2] + (R * np.sin(A)).ravel()[None]
    E = I * h / (h * h + px ** 2 + py ** 2) ** 1.5
    return (E * w).sum(axis=1) / math.pi


def test_point_light_over_black_plane_matches_closed_form():
    plane = point_light_plane()
    assert bpy.ops.detp.bake() == {"FINISHED"}
    v = U.point_values(plane, "DETP_Lighting")
    assert np.allclose(v[:, 0], v[:, 1]) and np.allclose(v[:, 0], v[:, 2])
    xy = U.world_vertices(plane)[:, :2]
    r = 0.1
    expect = disc_mean_point_light(xy, r)
    # Expected crossings per disc: photons x (flux through it)/(light power).
    K = 1_000_000 * expect * math.pi * math.pi * r * r / P_LIGHT
    rel = v[:, 0] / expect - 1
    z = rel * np.sqrt(K)
    assert 0.8 < np.sqrt(np.mean(z ** 2)) < 1.25  # the noise is what the crossing count predicts, not more
    assert abs(rel.mean()) < 4 / np.sqrt(len(rel) / 4)  * np.sqrt(np.mean(1 / K))  # no bias (discs overlap ~4x)
    # Against the point value (not the disc mean): within a few percent where a disc sees over ~600
    # crossings (s < 1 m, noise 2-4%): the noise model's RMS plus 1% for the (r/h)^2 bias (0.3% here).
    # Further out the crossings are fewer and the z-scores above cover it.
    s2 = (xy ** 2).sum(axis=1)
    point = P_LIGHT / (4 * math.pi) * H / (H * H + s2) ** 1.5 / math.pi
    near = s2 < 1.0
    assert K[near].min() > 600
    rms = np.sqrt(np.mean((v[near, 0] / point[near] - 1) ** 2))
    assert rms < min(0.05, 1.3 * np.sqrt(np.mean(1 / K[near])) + 0.01)
    # Open edge and corners: counting crossings of long segments reads E there, not 0.5 E or 0.25 E.
    edge = np.abs(xy).max(axis=1) > 1.99
    ratio = v[edge, 0] / expect[edge]
    assert abs(ratio.mean() - 1) < 4 * np.sqrt(np.mean(1 / K[edge]) / edge.sum()) * 2
    corners = (np.abs(xy) > 1.99).all(axis=1)
    assert corners.sum() == 4 and np.all(v[corners, 0] / expect[corners] > 0.75)


def test_inward_sphere_with_central_light():
    """E = P / (4 pi R^2) / (1 - rho) on the inside of a closed sphere; concave discs need their reach."""
    U.reset()
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=4, radius=1.0)
    sphere = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.flip_normals()
    bpy.ops.object.mode_set(mode="OBJECT")
    rho = 0.5
    sphere.data.materials.append(U.diffuse_material("Grey", (rho, rho, rho)))
    U.add_light("POINT", location=(0, 0, 0), energy=P_LIGHT, shadow_soft_size=0.0)
    U.select_only([sphere])
    s = bpy.context.scene.detp
    s.photons, s.max_bounces, s.backend = 400_000, 40, "CPU"
    assert bpy.ops.detp.bake() == {"FINISHED"}
    v = U.point_values(sphere, "DETP_Lighting")[:, 0]
    exact = P_LIGHT / (4 * math.pi) / (1 - rho) / math.pi
    # Expected bias: about -0.75 (r/R)^2 for both the direct and the indirect part (the tangent disc against a
    # curved surface), -1.7% at the automatic r ~ 0.15 here; -2.4% was measured. Noise of the mean over 642
    # vertices is ~0.1%. 3% is docs/reference.md's bound for the inside of a sphere. Without the concave reach this
    # reads about -75% (measured), so the test pins the reach.
    assert abs(v.mean() / exact - 1) < 0.03, (v.mean(), exact)
    assert np.sqrt(np.mean((v / exact - 1) ** 2)) < 0.06


def _cycles_compare(light_kind, **light):
    """detp vs Cycles' vertex bake on a white plane with a box on it, both noises measured in the test."""
    U.reset()
    plane = U.grid_plane(size=3.0, cuts=30, color=(0.8, 0.8, 0.8))
    # The box's base edges fall between grid lines: a vertex exactly on a contact line is ill-defined (Cycles
    # reads about half of the outside value there, a clipped disc the outside value).
    bpy.ops.mesh.primitive_cube_add(size=0.6, location=(0.33, 0.22, 0.3))
    box = bpy.context.active_object
    box.data.materials.append(U.diffuse_material("BoxMat", (0.5, 0.5, 0.5)))
    U.add_light(light_kind, **light)
    cyc = [U.cycles_vertex_bake([plane], samples=48, seed=s)[0][:, 0] for s in (1, 2)]
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.photons, s.backend, s.radius = 600_000, "CPU", 0.06
    det = []
    for seed in (1, 2):
        s.seed = seed
        assert bpy.ops.detp.bake() == {"FINISHED"}
        det.append(U.point_values(plane, "DETP_Lighting")[:, 0])
    c, d = np.mean(cyc, axis=0), np.mean(det, axis=0)
    lit = c > 0.2 * c.max()
    # Per-vertex noise of each mean of two runs, from the spread between the runs.
    var_c = ((cyc[0] - cyc[1]) / 2) ** 2
    var_d = ((det[0] - det[1]) / 2) ** 2
    sigma = np.sqrt(np.mean((var_c + var_d)[lit]))
    diff = (d - c)[lit]
    assert np.sqrt(np.mean(diff ** 2)) < 1.6 * sigma + 0.02 * c[lit].mean(), (np.sqrt(np.mean(diff ** 2)), sigma)
    assert abs(d[lit].mean() / c[lit].mean() - 1) < 0.02


def test_sun_against_cycles():
    _cycles_compare("SUN", location=(0, 0, 3), rotation=(0.5, 0.3, 0), energy=3.0, angle=0.05)


def test_area_light_against_cycles():
    _cycles_compare("AREA", location=(-0.3, 0, 1.2), rotation=(0.3, 0, 0), energy=150.0, size=0.6)


def test_flat_shaded_cube_bakes_to_corners():
    U.reset()
    import bmesh

    me = bpy.data.meshes.new("Cube")
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=3, use_grid_fill=True)
    bm.to_mesh(me)
    bm.free()
    cube = bpy.data.objects.new("Cube", me)
    bpy.context.scene.collection.objects.link(cube)
    cube.location = (0, 0, 0.5)
    cube.data.shade_flat()
    U.add_light("SUN", rotation=(0, 0, 0), energy=2.0, angle=0.0)
    U.select_only([cube])
    bpy.context.scene.detp.photons = 100_000
    bpy.context.scene.detp.backend = "CPU"
    assert bpy.ops.detp.bake() == {"FINISHED"}
    domain, vals = U.read_attribute(cube, "DETP_Lighting")
    assert domain == "CORNER"
    # Top corners see the sun head on (E = 2, E/pi = 0.64); side corners see none of it directly.
    cn = np.empty(len(cube.data.loops) * 3, dtype=np.float32)
    cube.data.corner_normals.foreach_get("vector", cn)
    up = cn.reshape(-1, 3)[:, 2] > 0.99
    assert vals[up, 0].mean() == pytest.approx(2.0 / math.pi, rel=0.05)
    assert vals[~up, 0].max() < 0.05


def _attrs(obj):
    return {a.name: (a.domain, a.data_type) for a in obj.data.color_attributes}


def test_bad_inputs_are_refused_and_leave_the_file_unchanged():
    plane = point_light_plane(cuts=4, photons=10_000)
    old = plane.data.color_attributes.new("DETP_Lighting", "FLOAT_COLOR", "POINT")
    old.data.foreach_set("color", np.full(len(old.data) * 4, 0.25, dtype=np.float32))
    before = _attrs(plane)
    # Nothing selected.
    U.select_only([plane])
    plane.select_set(False)
    with pytest.raises(RuntimeError, match="nothing selected"):
        bpy.ops.detp.bake()
    # A light in the selection.
    light = bpy.data.objects["Point"]
    U.select_only([plane, light])
    with pytest.raises(RuntimeError, match="not a mesh"):
        bpy.ops.detp.bake()
    # An empty mesh.
    empty = bpy.data.objects.new("Empty", bpy.data.meshes.new("EmptyMesh"))
    bpy.context.scene.collection.objects.link(empty)
    U.select_only([empty])
    with pytest.raises(RuntimeError, match="no faces"):
        bpy.ops.detp.bake()
    # A topology-changing modifier on a baked object.
    U.select_only([plane])
    mod = plane.modifiers.new("sub", "SUBSURF")
    with pytest.raises(RuntimeError, match="topology"):
        bpy.ops.detp.bake()
    plane.modifiers.remove(mod)
    # No light: remove it.
    bpy.data.objects.remove(light)
    with pytest.raises(RuntimeError, match="no light"):
        bpy.ops.detp.bake()
    assert _attrs(plane) == before
    buf = np.empty(len(plane.data.vertices) * 4, dtype=np.float32)
    plane.data.color_attributes["DETP_Lighting"].data.foreach_get("color", buf)
    assert np.all(buf == 0.25)


def test_writer_rolls_back_on_failure():
    from detp_bake.operators import write as W

    U.reset()
    a = U.grid_plane("A", cuts=2)
    b = U.grid_plane("B", cuts=2, location=(5, 0, 0))
    prev = a.data.color_attributes.new("X", "FLOAT_COLOR", "POINT")
    prev.data.foreach_set("color", np.full(len(prev.data) * 4, 0.5, dtype=np.float32))
    w = W.ColorAttributeWriter("X")
    w.stage(a.data, "POINT", np.ones((len(a.data.vertices), 3)))
    w.stage(b.data, "CORNER", np.ones((len(b.data.loops), 3)))
    w.staged[1] = (b.data, "CORNER", "not an array")  # writing B fails half way through the commit
    with pytest.raises(Exception):
        w.commit()
    buf = np.empty(len(a.data.vertices) * 4, dtype=np.float32)
    a.data.color_attributes["X"].data.foreach_get("color", buf)
    assert np.all(buf == 0.5) and "X" not in b.data.color_attributes


def test_register_unregister_register():
    import detp_bake

    detp_bake.unregister()
    assert not hasattr(bpy.types.Scene, "detp")
    with pytest.raises(AttributeError):
        bpy.context.scene.detp
    detp_bake.register()
    detp_bake.unregister()
    detp_bake.register()
    assert bpy.context.scene.detp.photons == 1_000_000


def _run_cli(pkg_path, *args, cwd=None):
    env = dict(os.environ, PYTHONPATH=pkg_path)
    return subprocess.run([sys.executable, "-m", "detp_bake", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=600)


def test_command_line_bake_and_errors(pkg_path, tmp_path):
    point_light_plane(cuts=10, photons=20_000)
    src = str(tmp_path / "in.blend")
    bpy.ops.wm.save_as_mainfile(filepath=src)
    out = str(tmp_path / "out.blend")
    js = str(tmp_path / "bake.json")
    r = _run_cli(pkg_path, "bake", src, "--out", out, "--photons", "50000", "--backend", "CPU", "--json", js)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "traced and estimated" in r.stdout  # progress lines
    summary = json.load(open(js))
    assert summary["photons"] == 50_000 and summary["timings_s"]["trace"] > 0
    bpy.ops.wm.open_mainfile(filepath=out)
    plane = bpy.data.objects["Plane"]
    v = U.point_values(plane, "DETP_Lighting")[:, 0]
    # What it baked: the file's settings (random photons, all light from them, r = 0.1) with the command
    # line's photon count. Each vertex against the disc mean of the closed form, in units of its Poisson
    # noise 1/sqrt(K): the 121 discs do not overlap (0.4 m apart), so the RMS z-score is 1 +- 0.07.
    xy = U.world_vertices(plane)[:, :2]
    expect = disc_mean_point_light(xy, 0.1)
    K = 50_000 * expect * math.pi * math.pi * 0.1 ** 2 / P_LIGHT
    z = (v / expect - 1) * np.sqrt(K)
    assert 0.7 < np.sqrt(np.mean(z ** 2)) < 1.4, np.sqrt(np.mean(z ** 2))
    # The command line's quantity, light and attribute reach the bake: IRRADIANCE by shadow rays is the
    # closed form E = I h / d^3 exactly (float32 storage: 1e-6).
    out2 = str(tmp_path / "out2.blend")
    r = _run_cli(pkg_path, "bake", src, "--out", out2, "--backend", "CPU", "--direct", "SHADOW_RAYS",
                 "--quantity", "IRRADIANCE", "--attribute", "E", "--photons", "5000")
    assert r.returncode == 0, r.stdout + r.stderr
    bpy.ops.wm.open_mainfile(filepath=out2)
    e = U.point_values(bpy.data.objects["Plane"], "E")[:, 0]
    s2 = (xy ** 2).sum(axis=1)
    np.testing.assert_allclose(e, P_LIGHT / (4 * math.pi) * H / (H * H + s2) ** 1.5, rtol=1e-6)
    assert "DETP_Lighting" not in bpy.data.objects["Plane"].data.color_attributes
    # Bad inputs: a missing file (2), a file with nothing to bake (1, with the reason).
    assert _run_cli(pkg_path, "bake", str(tmp_path / "nope.blend"), "--out", out).returncode == 2
    U.reset()
    U.grid_plane(cuts=2)
    dark = str(tmp_path / "dark.blend")
    bpy.ops.wm.save_as_mainfile(filepath=dark)
    r = _run_cli(pkg_path, "bake", dark, "--out", str(tmp_path / "dark_out.blend"), "--backend", "CPU")
    assert r.returncode == 1 and "no light" in (r.stdout + r.stderr)
    assert not os.path.exists(tmp_path / "dark_out.blend")
    assert _run_cli(pkg_path, "--help").returncode == 0


def test_demo_writes_blend_and_timings(pkg_path, tmp_path):
    r = _run_cli(pkg_path, "demo", "--out", str(tmp_path / "o"), "--photons", "30000", "--backend", "CPU")
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.load(open(tmp_path / "o" / "demo.json"))
    assert summary["vertices"] > 7000 and set(summary["timings_s"]) >= {"extract", "trace", "estimate", "total"}
    assert os.path.getsize(tmp_path / "o" / "cornell.blend") > 100_000
    # What it baked: the saved Cornell box against Cycles' 2048-spp bake of the same scene (4 bounces both;
    # bench/refs, red channel, E/pi). The relative RMSE is what the bake reports as its expected error (its
    # noise) and what that leaves out: the reference's own noise (~1.2-1.5%) and the bias of the wide discs at
    # 30 k photons, together sqrt(err^2 - expected^2) = 3.7% at 61bfe0a (6.05% measured, 4.81% reported, both
    # denoised) and 3.2% since the denoiser takes out more noise (4.96%, 3.81%); so it must lie under
    # sqrt((1.3 x the reported figure)^2 + 3%^2). (Before the denoiser: 9.4% reported, 7.4% measured.) Each object's mean is unbiased: a wall's mean has ~60 independent
    # discs (1,225 vertices, discs overlapping ~20 times) at ~7% each, so ~1%; 4% is 4 of those. The mean
    # over all 7,857 vertices (~390 independent discs): ~0.35%, so within 1.5%.
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "o" / "cornell.blend"))
    ref = np.load(os.path.join(os.path.dirname(os.path.dirname(__file__)), "bench", "refs",
                               "cornell_cycles_2048spp.npz"))
    names = ["Floor", "Ceiling", "BackWall", "LeftWall", "RightWall", "TallBlock", "ShortBlock"]
    assert summary["objects"] == names
    vals = [U.point_values(bpy.data.objects[n], "DETP_Lighting") for n in names]
    refs = [ref[f"o{i}"] for i in range(len(names))]
    v, c = np.concatenate([a[:, 0] for a in vals]), np.concatenate(refs)
    err = np.sqrt(np.mean((v - c) ** 2)) / c.mean()
    assert err < np.hypot(1.3 * summary["expected_relative_rmse"], 0.03), (err, summary["expected_relative_rmse"])
    assert abs(v.mean() / c.mean() - 1) < 0.015
    for n, a, b in zip(names, vals, refs):
        assert abs(a[:, 0].mean() / b.mean() - 1) < 0.04, n
    # Colour bleeding: the floor is redder by the red (left) wall than by the green (right) one.
    floor = vals[0]
    x = U.world_vertices(bpy.data.objects["Floor"])[:, 0]
    rg = floor[:, 0] / np.maximum(floor[:, 1], 1e-9)
    assert rg[x < -0.8].mean() > 1.1 * rg[x > 0.8].mean()


def test_quality_bake_writes_noise_beside_the_result():
    plane = point_light_plane(cuts=20, photons=5_000_000)  # with a quality target, photons is the cap
    s = bpy.context.scene.detp
    s.quality, s.write_noise, s.radius = 0.05, True, 0.15
    try:
        assert bpy.ops.detp.bake() == {"FINISHED"}
        info = json.loads(s.last_bake_json)
        assert info["stop_reason"] == "quality" and info["expected_relative_rmse"] <= 0.05
        assert plane.data.color_attributes.active_color_name == "DETP_Lighting"
        _, noise = U.read_attribute(plane, "DETP_Lighting_noise")
        assert 0 < np.median(noise[:, 0]) < 0.2 and np.allclose(noise[:, 0], noise[:, 1])
    finally:
        s.quality, s.write_noise = 0.0, False
