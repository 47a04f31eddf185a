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

from detp_bake.detp_addon import estimate
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import PointLight, Scene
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
    """A grid of 55 k entries (3.5 MB) at a 64 KiB or 12 KiB limit: discs in pages, rays in chunks, pieces in
    several dispatches; no buffer past the limit; the same flux as brute force."""
    rng = np.random.default_rng(11)
    args = random_volume(rng, 3000, 20000)
    T0, T = {}, {}
    estimate.disc_flux(*args, backend="gpu", mode="compute", timings=T0)
    assert T0["disc_pages"] == 1 and T0["cell_entries"] * compute.ENTRY_BYTES > 64 << 10
    g = estimate.disc_flux(*args, backend="gpu", mode="compute", limits={"max_ssbo_bytes": limit}, timings=T)
    check(g, *args)
    assert T["disc_pages"] > 1 and T["dispatches"] >= T["ray_chunks"] >= T["disc_pages"]
    if limit < 16 << 10:  # 20,000 rays' origins alone take 320 KB: several chunks per page
        assert T["ray_chunks"] > T["disc_pages"]
    assert T["max_buffer_bytes"] <= limit


def test_compute_pages_with_reach_and_clip(gc):
    args, reach, clip = reach_clip_scene(np.random.default_rng(21))
    T = {}
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="compute", reach=reach, clip=clip,
                               limits={"max_ssbo_bytes": 16 << 10}, timings=T)
    check(g, *args, reach=reach, clip=clip)
    assert T["disc_pages"] > 1


def test_work_group_count_and_size_limits(gc):
    """Dispatches of at most 2 groups of at most 8 invocations (local_size asks for 64): still exact."""
    rng = np.random.default_rng(12)
    args = random_volume(rng, 300, 3000)
    T = {}
    g = estimate.disc_flux(*args, backend="gpu", mode="compute", limits={"max_work_groups": 2, "max_local_size": 8},
                           timings=T)
    check(g, *args)
    assert T["dispatches"] >= T["pieces"] / 16


def test_a_disc_past_the_limit_is_an_error_with_a_reason(gc):
    """At 64 bytes not even one disc's grid entry and accumulators fit: no split helps."""
    args = random_volume(np.random.default_rng(1), 20, 100)
    with pytest.raises(gpu_context.GPUUnavailable, match="cannot be split"):
        estimate.disc_flux(*args, backend="gpu", mode="compute", limits={"max_ssbo_bytes": 64})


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
    discs = np.concatenate([m.centers for m in meshes]), np.concatenate([m.normals for m in meshes])
    r = np.concatenate([m.radii for m in meshes])
    pages = compute.plan_pages(discs[0], discs[1], r, 4, gc.limits.lowered({"max_ssbo_bytes": 256 << 10}))
    assert len(pages) > 1 and len(compute.plan_pages(discs[0], discs[1], r, 4, gc.limits)) == 1


def test_a_bake_past_what_can_be_split_finishes_on_the_cpu_with_a_warning(gc):
    scene, meshes = box_lightmap(8, 20_000)
    rep, v, lines = _bake(scene, meshes, "GPU", limits={"max_ssbo_bytes": 64}, mode="compute")
    assert rep.backend == "CPU"
    assert any("cannot be split" in w and "CPU" in w for w in rep.warnings), rep.warnings
    cpu, v_cpu, _ = _bake(scene, meshes, "CPU")
    np.testing.assert_allclose(v, v_cpu, rtol=1e-12)
