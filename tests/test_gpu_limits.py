"""The GPU backend within the context's limits (issue 13): read from the context, paged past them, exact.

The limits are lowered through the documented override (the GPU option ``limits``, see gpu/limits.py) so
that small cases page like the 512^2 lightmap does at llvmpipe's real 128 MiB storage-buffer limit. Results
are checked against brute force with test_gpu_estimate.check: the GPU's flux must lie between the pairs
that pass the predicate by more than a float32 error bound and those that pass it or are within that
bound (see that module's docstring); paging changes which rays and discs go to a dispatch, never the
predicate, so the same bound holds.
"""
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from detp_bake.detp_addon.backends import gpu_disc_flux
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import PointLight, Scene
from detp_bake.detp_addon.inputs import Targets
from detp_bake.detp_addon import texels as tx
from detp_bake.gpu import compute, limits as gl_limits
from detp_bake.gpu import context as gpu_context
from detp_bake.gpu import estimate as gpu_estimate

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_gpu_estimate import check, random_volume, reach_clip_scene  # noqa: E402


@pytest.fixture(scope="module")
def gc():
    try:
        g = gpu_context.GPUContext.get()
    except gpu_context.GPUUnavailable as e:
        pytest.skip(f"no GL context: {e}")
    if not g.limits.compute:
        pytest.skip(f"no compute mode here: {g.limits.why_no_compute()}")
    return g


def test_limits_are_read_from_the_context(gc):
    info, lim = gc.ctx.info, gc.limits
    assert lim.gl_version == gc.ctx.version_code >= 430
    assert lim.max_ssbo_bytes == int(info["GL_MAX_SHADER_STORAGE_BLOCK_SIZE"]) > 0
    assert lim.max_ssbo_bindings == int(info["GL_MAX_SHADER_STORAGE_BUFFER_BINDINGS"])
    assert lim.max_work_groups == int(info["GL_MAX_COMPUTE_WORK_GROUP_COUNT"][0])
    assert lim.max_texture_size == int(info["GL_MAX_TEXTURE_SIZE"])
    assert lim.max_draw_buffers == min(int(info["GL_MAX_DRAW_BUFFERS"]), int(info["GL_MAX_COLOR_ATTACHMENTS"]))
    assert lim.compute and lim.why_no_compute() == ""


def test_overrides_only_lower_and_bad_ones_are_errors(gc):
    lim = gc.limits
    low = lim.lowered({"max_ssbo_bytes": 4096, "max_texture_size": lim.max_texture_size * 4})
    assert low.max_ssbo_bytes == 4096 and low.max_texture_size == lim.max_texture_size
    assert lim.lowered("gl_version=330, max_work_groups=7").as_dict() == {
        **lim.as_dict(), "gl_version": 330, "max_work_groups": 7}
    assert not lim.lowered({"gl_version": 410}).compute
    assert "4.1" in lim.lowered({"gl_version": 410}).why_no_compute()
    for bad in ({"max_ssbo": 1}, {"max_ssbo_bytes": "lots"}, {"max_ssbo_bytes": -1}, "max_ssbo_bytes"):
        with pytest.raises(gl_limits.LimitError):
            lim.lowered(bad)
    # Through disc_flux, a bad override is a GPUUnavailable (the bake's CPU fallback catches those).
    with pytest.raises(gpu_context.GPUUnavailable, match="unknown GPU limit"):
        gpu_estimate.disc_flux(*random_volume(np.random.default_rng(0), 5, 5), end_tolerance=1e-4,
                               limits={"nope": 1})


def test_environment_override(gc):
    lim = gl_limits.read_limits(gc.ctx, env="max_ssbo_bytes=65536,max_local_size=16")
    assert lim.max_ssbo_bytes == 65536 and lim.max_local_size == 16
    assert gl_limits.read_limits(gc.ctx, env="") == gc.limits


@pytest.mark.parametrize("limit", [64 << 10, 12 << 10])
def test_compute_pages_discs_and_rays_past_the_ssbo_limit(gc, limit):
    """A grid of 28 k entries (1.8 MB) at a 64 KiB or 12 KiB limit: discs in pages, rays in chunks, pieces in
    several dispatches; no buffer past the limit; the same flux as brute force."""
    rng = np.random.default_rng(11)
    args = random_volume(rng, 1500, 10000)
    T0, T = {}, {}
    gpu_disc_flux(*args, mode="compute", timings=T0)
    assert T0["disc_pages"] == 1 and T0["cell_entries"] * compute.ENTRY_BYTES > 64 << 10
    g = gpu_disc_flux(*args, mode="compute", limits={"max_ssbo_bytes": limit}, timings=T)
    check(g, *args)
    assert T["disc_pages"] > 1 and T["dispatches"] >= T["ray_chunks"] >= T["disc_pages"]
    if limit < 16 << 10:  # 10,000 rays' origins alone take 160 KB: several chunks per page
        assert T["ray_chunks"] > T["disc_pages"]
    assert T["max_buffer_bytes"] <= limit


def test_compute_pages_with_reach_and_clip(gc):
    args, reach, clip = reach_clip_scene(np.random.default_rng(21))
    T = {}
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="compute", reach=reach, clip=clip,
                               limits={"max_ssbo_bytes": 16 << 10}, timings=T)
    check(g, *args, reach=reach, clip=clip)
    assert T["disc_pages"] > 1


def test_compute_tables_within_the_texture_size(gc):
    """The walk's entry and cell tables are textures: at a 64-texel texture size a table holds 2,048 entries
    or cells, so the grid of 28 k entries is paged by that limit alone; no table past it; exact."""
    args = random_volume(np.random.default_rng(14), 1500, 10000)
    T = {}
    g = gpu_disc_flux(*args, mode="compute", limits={"max_texture_size": 64}, timings=T)
    check(g, *args)
    assert T["disc_pages"] > 1 and 0 < T["max_table_rows"] <= 64


def test_plane_gather_chunks_its_rows_within_the_texture_size(gc):
    """The gathers' rows are a texture table (4 texels a row at 5 power channels: the power in two): at a
    64-texel texture size 1,024 rows a chunk, so the plane gather's rows go in several chunks; within the
    float32 bounds of brute force. (The end-point gather's chunks: test_gpu_estimate's flush test.)"""
    import test_planes as TP
    from detp_bake.detp_addon import planes as PL

    rng = np.random.default_rng(29)
    c, n, r = TP.coplanar_discs(rng, 300)
    o, d, L, _ = TP.adversarial_segments(rng, c, n, r, k=500)
    steep = (np.abs(d @ n.T) > 1e-3).all(axis=1)  # as test_compute_plane_gather_matches_the_reference
    o, d, L = o[steep], d[steep], L[steep]
    P = rng.random((len(o), 5))
    T = {}
    g = gpu_disc_flux(o, d, L, P, c, n, r, mode="compute", limits={"max_texture_size": 64}, timings=T,
                      lattice=False, plane=PL.plane_groups(c, n, r))
    check(g, o, d, L, P, c, n, r, max_amb_frac=0.12)
    assert T["gather_row_chunks"] > 1 and "walk_s" not in T


def test_work_group_count_and_size_limits(gc):
    """Dispatches of at most 2 groups of at most 8 invocations (local_size asks for 64): still exact."""
    rng = np.random.default_rng(12)
    args = random_volume(rng, 300, 3000)
    T = {}
    g = gpu_disc_flux(*args, mode="compute", limits={"max_work_groups": 2, "max_local_size": 8},
                           timings=T)
    check(g, *args)
    assert T["dispatches"] >= T["pieces"] / 16


def test_a_disc_past_the_limit_is_an_error_with_a_reason(gc):
    """At 64 bytes not even one disc's grid entry and accumulators fit: no split helps."""
    args = random_volume(np.random.default_rng(1), 20, 100)
    with pytest.raises(gpu_context.GPUUnavailable, match="cannot be split"):
        gpu_disc_flux(*args, mode="compute", limits={"max_ssbo_bytes": 64})


def box_lightmap(res, photons):
    """The five-wall open Cornell box (2 m walls, 100 W point light at 1.5 m) as texel discs, res^2 per wall."""
    def quad(o, u, v):
        o, u, v = (np.asarray(x, float) for x in (o, u, v))
        return np.array([[o, o + u, o + u + v], [o, o + u + v, o + v]])

    walls = [quad([-1, -1, 0], [2, 0, 0], [0, 2, 0]), quad([-1, -1, 2], [0, 2, 0], [2, 0, 0]),
             quad([-1, 1, 0], [2, 0, 0], [0, 0, 2]), quad([-1, -1, 0], [0, 2, 0], [0, 0, 2]),
             quad([1, -1, 0], [0, 0, 2], [0, 2, 0])]
    cols = [(0.8, 0.8, 0.8)] * 3 + [(0.8, 0.1, 0.1), (0.1, 0.8, 0.1)]
    tris = np.concatenate(walls)
    alb = np.repeat(np.array(cols), 2, axis=0)
    scene = Scene(tris, alb, np.zeros_like(alb), lights=[PointLight(np.array([0, 0, 1.5]), np.full(3, 100.0))])
    r_min = tx.noise_floor_radius(float(scene.areas.sum()), photons)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    meshes = []
    for k, T in enumerate(walls):
        nrm = np.repeat(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])[:, None, :], 3, axis=1)
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
        meshes.append(tx.texel_discs(f"wall{k}", T, nrm, uv, alb[2 * k:2 * k + 2], res, res,
                                     tri_verts=np.array([[0, 1, 2], [0, 2, 3]]), min_radius=r_min).discs)
    return scene, meshes


def _bake(scene, meshes, backend, **gpu_options):
    """(report, values, log lines); the meshes' DiscSets are copied (a bake writes its radii into them)."""
    import copy

    meshes = copy.deepcopy(meshes)
    lines = []
    s = BakeSettings(photons=20_000, backend=backend, batch_size=10_000, gpu_options=gpu_options)
    rep = bake(scene, meshes, s, log=lines.append)
    return rep, np.concatenate(rep.values), lines


def test_lightmap_bake_past_the_ssbo_limit_finishes_on_the_gpu_and_agrees_with_the_cpu(gc):
    """The 512^2 crash in small: 32^2 texels per wall (5,120 discs, clipped at the corners), the limit at
    256 KiB so the grid (about 1.3 MB of entries here) is paged as llvmpipe's 128 MiB pages 512^2.

    Same seed, same photons: the backends differ only in float32 against float64 on pairs within
    rounding of the predicate's edges (a photon ending on the disc's plane, a ray through its rim), so a
    texel differs by a photon or two where it differs at all: 1/K of its value for K crossings, while
    its noise is 1/sqrt(K). So each texel agrees within half its own noise, most exactly, and the totals
    to 1e-5.
    """
    scene, meshes = box_lightmap(32, 20_000)
    cpu, v_cpu, _ = _bake(scene, meshes, "CPU")
    gpu, v_gpu, lines = _bake(scene, meshes, "GPU", limits={"max_ssbo_bytes": 256 << 10}, mode="compute")
    assert gpu.backend == "GPU" and not gpu.warnings, gpu.warnings
    assert any("GPU compute mode" in x for x in lines)
    assert v_gpu.sum() == pytest.approx(v_cpu.sum(), rel=1e-5)
    rel = np.abs(v_gpu - v_cpu) / np.maximum(np.abs(v_cpu), 1e-12)
    noise = np.concatenate(cpu.noise)[:, None]
    assert np.all(rel <= 0.5 * noise) and np.quantile(rel, 0.99) < 1e-5
    assert np.median(noise) > 0.02  # the bound is not vacuous: a photon's share is below the noise, not 0
    # The same bake at the real limit runs in one page; the small limit really paged.
    discs = Targets(np.concatenate([m.centers for m in meshes]), np.concatenate([m.normals for m in meshes]),
                    np.concatenate([m.radii for m in meshes]))
    pages = compute.plan_pages(discs, 4, gc.limits.lowered({"max_ssbo_bytes": 256 << 10}))
    assert len(pages) > 1 and len(compute.plan_pages(discs, 4, gc.limits)) == 1


def test_a_bake_past_what_can_be_split_finishes_on_the_cpu_with_a_warning(gc):
    scene, meshes = box_lightmap(8, 20_000)
    rep, v, lines = _bake(scene, meshes, "GPU", limits={"max_ssbo_bytes": 64}, mode="compute")
    assert rep.backend == "CPU"
    assert any("cannot be split" in w and "CPU" in w for w in rep.warnings), rep.warnings
    cpu, v_cpu, _ = _bake(scene, meshes, "CPU")
    np.testing.assert_allclose(v, v_cpu, rtol=1e-12)


@pytest.mark.parametrize("reach_clip", [False, True])
def test_fragment_pages_past_the_texture_size(gc, reach_clip):
    """Textures of at most 32 x 32 texels (rays and discs 1,024 per page) and a 32-texel viewport: the
    kernel's tile, the lists and the data textures all shrink, rays and discs are paged; exact."""
    if reach_clip:
        args, reach, clip = reach_clip_scene(np.random.default_rng(23), 1500, 2500)
        kw = {"reach": reach, "clip": clip}
    else:
        args, kw = random_volume(np.random.default_rng(13), 1500, 2500), {}
    T = {}
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", timings=T,
                               limits={"max_texture_size": 32, "max_viewport": 40}, **kw)
    check(g, *args, **kw)
    assert T["texture_pages"] == 2 * 4 if reach_clip else 2 * 3


def test_without_compute_the_bake_picks_the_fragment_mode_and_says_why(gc):
    """The context treated as GL 3.3 (the documented override): no compute mode, so the bake runs the
    fragment mode, with the default clip, on the GPU, logs why, and agrees with the CPU backend as the
    compute mode does (same photons; per texel within half its noise, see the lightmap test above)."""
    scene, meshes = box_lightmap(24, 20_000)
    cpu, v_cpu, _ = _bake(scene, meshes, "CPU")
    gpu, v_gpu, lines = _bake(scene, meshes, "GPU", limits={"gl_version": 330})
    assert gpu.backend == "GPU" and not gpu.warnings, gpu.warnings
    assert "GPU fragment mode (the GL context is version 3.3, and compute shaders need GL 4.3)" in lines
    assert any("clipped against nearby geometry" in x and not x.startswith("0 ") for x in lines)
    rel = np.abs(v_gpu - v_cpu) / np.maximum(np.abs(v_cpu), 1e-12)
    noise = np.concatenate(cpu.noise)[:, None]
    assert np.all(rel <= 0.5 * noise) and np.quantile(rel, 0.99) < 1e-5
    # The total to a few of its 10^5 crossings (each ~1e-5 of it): the rim and end-plane pairs that
    # float32 decides otherwise.
    assert v_gpu.sum() == pytest.approx(v_cpu.sum(), rel=1e-4)
    # Asking for the compute mode there is an error with the reason, and the bake finishes on the CPU.
    rep, v, _ = _bake(scene, meshes, "GPU", limits={"gl_version": 330}, mode="compute")
    assert rep.backend == "CPU" and any("need GL 4.3" in w for w in rep.warnings), rep.warnings


GL33_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from test_gpu_estimate import check, reach_clip_scene
    from test_gpu_limits import _bake, box_lightmap
    from detp_bake.gpu import context, estimate as ge
    gc = context.GPUContext.get()
    try:
        gc.ctx.compute_shader("#version 430\\nlayout(local_size_x = 1) in;\\nvoid main() {}\\n")
        compiles = True
    except Exception:
        compiles = False
    args, reach, clip = reach_clip_scene(np.random.default_rng(24), 400, 2000)
    T = {}
    g = ge.disc_flux(*args, end_tolerance=1e-4, reach=reach, clip=clip, timings=T)
    check(g, *args, reach=reach, clip=clip)
    scene, meshes = box_lightmap(8, 20_000)
    rep, v, lines = _bake(scene, meshes, "GPU")
    print(json.dumps({"gl": gc.limits.gl_version, "version": gc.gl_version, "compute_compiles": compiles,
                      "mode": ge.choose_mode(gc), "leaves": T.get("leaves", 0), "backend": rep.backend,
                      "warnings": rep.warnings, "lines": lines}))
""")


def test_a_real_gl33_core_context_bakes_on_the_fragment_mode(gc, pkg_path, tmp_path):
    """Mesa made to create a GL 3.3 core context (MESA_GL_VERSION_OVERRIDE=3.3, GLSL 3.30): a GL 4.3 context
    cannot be had there and GLSL 4.30 does not compile, so the backend falls to GL 3.3, the fragment mode's
    GLSL 3.30 shaders, and counts brute force's pairs with reach and clip; a bake runs on the GPU there."""
    if "Mesa" not in gc.gl_version:
        pytest.skip("the GL 3.3 override is Mesa's")
    script = tmp_path / "gl33.py"
    script.write_text(GL33_SCRIPT)
    env = dict(os.environ, MESA_GL_VERSION_OVERRIDE="3.3", MESA_GLSL_VERSION_OVERRIDE="330",
               PYTHONPATH=pkg_path)
    env.pop("DETP_GPU_LIMITS", None)
    here = os.path.dirname(os.path.abspath(__file__))
    p = subprocess.run([sys.executable, str(script), here], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    import json

    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["gl"] == 330 and out["version"].startswith("3.3") and not out["compute_compiles"]
    assert out["mode"][0] == "fragment" and "3.3" in out["mode"][1] and out["leaves"] >= 1
    assert out["backend"] == "GPU" and not out["warnings"], out
    assert any(x.startswith("GPU fragment mode (the GL context is version 3.3") for x in out["lines"])


def test_preview_past_the_framebuffer_limit_is_an_error_with_a_reason(gc):
    from detp_bake.gpu import preview

    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    side = int(gc.ctx.info["GL_MAX_RENDERBUFFER_SIZE"])
    with pytest.raises(preview.PreviewUnavailable, match="past this context's limit"):
        preview.render(tri, np.ones((3, 3)), np.eye(4), width=side, height=8, supersample=2)
    assert preview.render(tri, np.ones((3, 3)), np.eye(4), width=16, height=8).shape == (8, 16, 3)


def test_fragment_within_draw_buffers_and_texture_units(gc):
    """Four draw buffers and 4 vertex texture units: one disc per fragment for 5 channels (two power
    groups), still exact; fewer than the disc split's four outputs is an error with the reason."""
    args = random_volume(np.random.default_rng(14), 300, 2000, C=5)
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", discs_per_fragment=4,
                               limits={"max_draw_buffers": 4, "max_vertex_texture_units": 4})
    check(g, *args)
    with pytest.raises(gpu_context.GPUUnavailable, match="draw buffers"):
        gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", limits={"max_draw_buffers": 3})


@pytest.mark.parametrize("mode", ["compute", "fragment"])
def test_another_gl_context_made_current_does_not_take_the_backends_calls(gc, mode):
    """A second GL context made after the backend's (a second copy of the package, the host's own) is
    current when it is made; the backend makes its own current for each call, so its cached programs and
    objects are not looked up in the other one (which then gave wrong flux, order-dependently, in the full
    test run). The other context compiles a few programs of its own so its names differ."""
    args = random_volume(np.random.default_rng(15), 300, 2000)
    check(gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode, context=gc), *args)  # programs cached
    other = gpu_context.GPUContext(backend="egl", require=330)
    try:
        for k in range(3):
            other.program("quad.vert.glsl", "scatter.frag.glsl", GROUPS=k + 1)
        check(gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode, context=gc), *args)
    finally:
        other.ctx.release()
    check(gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode, context=gc), *args)


def test_paged_compute_flux_equals_the_unpaged_flux_disc_by_disc(gc):
    """Values, not counts: 2,000 overlapping discs (r 0.05-0.12 in a unit cube, so every piece of every ray
    crosses some) and 3,001 rays (a count no page size divides). Pieces in dispatches of 24 (3 groups of 8):
    the same grid and pairs, and the fixed-point sums are order-free integers, so the flux is the unpaged one
    bit for bit. Discs in pages and rays in chunks (a 4 KiB storage-buffer limit): other grids, so each
    disc may differ by the fixed-point quantum pmax 2^-30 per crossing, plus the pairs whose float32 rim
    decision is ambiguous (check's band, loose - tight); any page, chunk or dispatch left out loses whole
    crossings (P of at least 1e-3 here), far above that."""
    from test_gpu_estimate import flux_bounds

    rng = np.random.default_rng(3)
    args = random_volume(rng, 2000, 3001, rmin=0.05, rmax=0.12)
    args = args[:3] + (0.001 + args[3],) + args[4:]
    T0, T1, T2 = {}, {}, {}
    whole = gpu_disc_flux(*args, mode="compute", timings=T0)
    assert T0["disc_pages"] == 1 and T0["ray_chunks"] == 1 and T0["dispatches"] == 1
    check(whole, *args)
    pieces = gpu_disc_flux(*args, mode="compute", limits={"max_work_groups": 3, "max_local_size": 8}, timings=T1)
    np.testing.assert_array_equal(pieces, whole)
    assert T1["pieces"] == T0["pieces"] and T1["pieces"] % 24 and T1["dispatches"] == -(-T1["pieces"] // 24)
    paged = gpu_disc_flux(*args, mode="compute", limits={"max_ssbo_bytes": 4 << 10}, timings=T2)
    assert T2["disc_pages"] > 1 and T2["ray_chunks"] > T2["disc_pages"]
    tight, loose, _ = flux_bounds(*args)
    counts = estimate_counts(args)
    quantum = float(args[3].max()) * 2.0 ** -30 * (counts + 1)
    bad = np.abs(paged - whole) > (loose - tight) + quantum[:, None]
    assert not bad.any(), f"{int(bad.any(axis=1).sum())} discs differ; worst {np.abs(paged - whole).max()}"
    assert (whole[:, 0] > 0).mean() > 0.95


def estimate_counts(args):
    """Crossings per disc (brute force, power 1)."""
    from detp_bake.detp_addon import estimate

    o, d, L, P, c, n, r = args
    return estimate.disc_flux(o, d, L, np.ones((len(o), 1)), c, n, r, backend="brute")[:, 0]
