# SPDX-License-Identifier: GPL-3.0-or-later
"""The GPU backend counts the same (ray, disc) pairs as ``backend="brute"``.

Exactness tolerance. The GPU evaluates the crossing predicate in float32
(in a frame centred on the discs, rays clipped to their box, so every value
it sees is of the size S of the scene). A pair is *ambiguous* when its float64
margin on one of the predicate's comparisons is below a bound on the float32
error of that comparison, propagated from u = 2^-24 (unit roundoff) times a
safety factor K = 16:

    d.n < 0          error  dDN = K u                       (|d| = |n| = 1)
    t = num / d.n    error  dT  = (K u S + |t| dDN) / |d.n|
    0 < t <= L(1+e)  error  dT + K u max(S, L)
    |p - c| <= r     error  dT + K u S                      (p = o + t d)

``tight`` counts the pairs that pass every comparison by more than its error,
``loose`` those that pass or are ambiguous on every one (a pair with
|d.n| <= dDN is taken as ambiguous altogether). The GPU's flux must lie in
[tight - slack, loose + slack] per disc and channel (powers are >= 0 here),
with slack = 1e-5 relative (float32 sums in the fragment mode) plus the
fixed-point quantum (max power * 2^-30) per pair (the compute mode). The
tests also check that the ambiguous power is a small fraction of the total,
so the bound is not vacuous.
"""
import importlib
import math
import os
import sys

import numpy as np
import pytest

from detp_bake.detp_addon import estimate
from detp_bake.detp_addon.backends import gpu_disc_flux
from detp_bake.gpu import context as gpu_context
from detp_bake.gpu import estimate as gpu_estimate

U = 2.0 ** -24
K = 16.0


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


REACH_MIN_COS = estimate.REACH_MIN_COS


def flux_bounds(o, d, L, P, c, n, r, end_tolerance=estimate.DEFAULT_END_TOLERANCE, reach=None, clip=None):
    """(tight, loose, brute) flux, (M, C), with the float32 error model above."""
    # S: the size of the values the GPU sees (discs' box, rays clipped to it), at least 1.
    S = max(float(np.ptp(c, axis=0).max() + 2 * r.max()), 1.0)
    Lp = L * (1 + end_tolerance)
    M, C = len(c), P.shape[1]
    tight = np.zeros((M, C))
    loose = np.zeros((M, C))
    brute = np.zeros((M, C))
    step = max(1, 200000 // max(M, 1))
    for s in range(0, len(o), step):
        oo, dd, LL = o[s:s + step, None], d[s:s + step, None], Lp[s:s + step, None]
        dn = np.einsum("ijk,jk->ij", dd, n)
        num = np.einsum("ijk,jk->ij", c[None] - oo, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dn != 0, num / np.where(dn != 0, dn, 1.0), np.inf)
        ddn = K * U
        with np.errstate(invalid="ignore", over="ignore"):
            dt = (K * U * S + np.abs(t) * ddn) / np.maximum(np.abs(dn), 1e-300)
            p = oo + np.where(np.isfinite(t), t, 0)[..., None] * dd - c[None]
        q = np.sqrt(np.einsum("ijk,ijk->ij", p, p))
        de = dt + K * U * np.maximum(S, LL)
        if reach is not None:
            cosr = np.maximum(-np.where(dn < 0, dn, -1.0), REACH_MIN_COS)
            LL = LL + reach[None] / cosr
            de = de + K * U * LL + reach[None] * ddn / cosr ** 2
        dq = dt + K * U * S
        rr = r[None]
        with np.errstate(invalid="ignore"):
            tight_m = (dn < -ddn) & (t > dt + K * U * S) & (t <= LL - de) & (q <= rr - dq)
            amb_dn = np.abs(dn) <= ddn
            loose_m = amb_dn | ((dn < 0) & (t > -(dt + K * U * S)) & (t <= LL + de) & (q <= rr + dq))
            if clip is not None:
                ch = clip if clip.ndim == 3 else clip[:, None]  # (M, K, 4): every chord must pass
                cl = (np.einsum("ijk,jmk->ijm", p, ch[..., :3]) - ch[None, :, :, 3]).max(axis=2)
                tight_m &= cl <= -dq
                loose_m &= amb_dn | (cl <= dq)
        exact = estimate.crossing_mask(oo, dd, L[s:s + step, None], c[None], n[None], rr, end_tolerance,
                                       None if reach is None else reach[None], None if clip is None else clip[None])
        assert not np.any(tight_m & ~exact) and not np.any(exact & ~loose_m)
        Ps = P[s:s + step]
        tight += tight_m.T.astype(float) @ Ps
        loose += loose_m.T.astype(float) @ Ps
        brute += exact.T.astype(float) @ Ps
    return tight, loose, brute


def check(g, o, d, L, P, c, n, r, max_amb_frac=0.02, reach=None, clip=None, bounds=None):
    """g within the float32 bounds of brute force. ``bounds``: flux_bounds' (tight, loose, brute) of these same
    arguments, computed once by a caller that checks several results of one input."""
    tight, loose, brute = bounds if bounds is not None else flux_bounds(o, d, L, P, c, n, r, reach=reach, clip=clip)
    if reach is None and clip is None:
        np.testing.assert_allclose(
            brute, estimate.disc_flux(o, d, L, P, c, n, r, backend="brute"), rtol=1e-12, atol=1e-12)
    pmax = float(np.abs(P).max()) if P.size else 0.0
    # An upper bound on the pairs counted per disc (flux / smallest positive power), times the
    # fixed-point quantum pmax * 2^-30 of the compute mode.
    npairs = loose / max(float(P[P > 0].min()) if (P > 0).any() else 1.0, 1e-300)
    slack = 1e-5 * loose + 1e-9 + pmax * 2.0 ** -30 * (np.ceil(npairs) + 1)
    assert g.shape == brute.shape and g.dtype == np.float64
    low = g < tight - slack
    high = g > loose + slack
    assert not low.any(), f"{low.sum()} entries below the tight bound; worst {np.max(tight - g)}"
    assert not high.any(), f"{high.sum()} entries above the loose bound; worst {np.max(g - loose)}"
    total = brute.sum()
    if total > 0:
        assert (loose - tight).sum() <= max_amb_frac * total, "ambiguity band too wide to mean anything"
    return tight, loose, brute


def random_volume(rng, M, N, rmin=0.02, rmax=0.08, C=3):
    c = rng.random((M, 3))
    n = unit(rng.normal(size=(M, 3)))
    r = rng.uniform(rmin, rmax, M)
    o = rng.random((N, 3))
    d = unit(rng.normal(size=(N, 3)))
    L = rng.uniform(0.1, 1.0, N)
    P = rng.random((N, C))
    return o, d, L, P, c, n, r


def adversarial(rng, M=300, C=3):
    """Random discs plus rays aimed at them: rim, grazing, from behind, long, ending on the plane."""
    c = rng.random((M, 3))
    n = unit(rng.normal(size=(M, 3)))
    # Some discs centred exactly on dyadic planes (octree split planes of the unit box).
    c[:40, 0] = 0.5
    c[40:60, 1] = 0.25
    c[60:70] = 0.5
    r = rng.uniform(0.02, 0.1, M)
    rays = []

    def tangent(nj):
        a = unit(np.cross(nj, unit(rng.normal(size=nj.shape))))
        return a

    def aim(j, frac, dn_target, dist, ends=None):
        nj = n[j]
        a = tangent(nj)
        target = c[j] + a * (r[j] * frac)[:, None]
        # Direction with d.n = dn_target (negative: from the front), else in-plane.
        b = unit(np.cross(nj, unit(rng.normal(size=nj.shape))))
        s = np.sqrt(np.clip(1 - dn_target ** 2, 0, 1))
        dd = unit(b * s[:, None] + nj * dn_target[:, None])
        o = target - dd * dist[:, None]
        L = dist * 2 if ends is None else ends
        rays.append((o, dd, L))

    k = 600
    j = rng.integers(0, M, k)
    # Near the rim, from the front.
    aim(j, rng.uniform(0.99, 1.01, k), -rng.uniform(0.05, 1, k), rng.uniform(0.05, 0.5, k))
    # Inside, from behind.
    j = rng.integers(0, M, k)
    aim(j, rng.uniform(0, 0.9, k), rng.uniform(0.05, 1, k), rng.uniform(0.05, 0.5, k))
    # Grazing: d.n from -1e-2 down to -1e-9, and exactly 0 (in float64).
    j = rng.integers(0, M, k)
    dn = -np.logspace(-9, -2, k)
    dn[::10] = 0.0
    aim(j, rng.uniform(0, 0.9, k), dn, rng.uniform(0.001, 0.05, k))
    # Ending exactly on the disc's plane, or just before / after it (relative 1e-5, within end_tolerance).
    j = rng.integers(0, M, k)
    dist = rng.uniform(0.05, 0.5, k)
    aim(j, rng.uniform(0, 0.9, k), -rng.uniform(0.1, 1, k), dist,
        ends=dist * rng.choice([1.0, 1 - 1e-5, 1 + 1e-5, 1 - 1e-3], k))
    # Longer than the scene: start far away, length 50.
    j = rng.integers(0, M, k)
    aim(j, rng.uniform(0, 1.0, k), -rng.uniform(0.05, 1, k), rng.uniform(3, 10, k), ends=np.full(k, 50.0))
    # And plain random rays, some of them long.
    N0 = 3000
    o0 = rng.uniform(-0.5, 1.5, (N0, 3))
    d0 = unit(rng.normal(size=(N0, 3)))
    L0 = rng.uniform(0.01, 3.0, N0)
    rays.append((o0, d0, L0))
    o = np.concatenate([x[0] for x in rays])
    d = unit(np.concatenate([x[1] for x in rays]))
    L = np.concatenate([x[2] for x in rays])
    # Recompute exact-in-plane rays after normalisation: d.n exactly zero is still possible in float64.
    P = rng.random((len(o), C))
    return o, d, L, P, c, n, r


MODES = gpu_estimate.MODES


@pytest.mark.parametrize("mode", MODES)
def test_random_volume_matches_brute(gc, mode):
    rng = np.random.default_rng(11)
    args = random_volume(rng, 500, 4000)
    g = gpu_disc_flux(*args, mode=mode)
    tight, loose, brute = check(g, *args)
    assert brute.sum() > 0


@pytest.mark.parametrize("mode", MODES)
def test_adversarial_rays_match_brute(gc, mode):
    rng = np.random.default_rng(5)
    args = adversarial(rng)
    g = gpu_disc_flux(*args, mode=mode)
    # The grazing rays (|d.n| down to 1e-9) are ambiguous by construction: in float32
    # their t is uncertain by ~1e-6 / |d.n|. They are ~13% of the crossed power here.
    tight, loose, brute = check(g, *args, max_amb_frac=0.2)
    assert (brute > 0).sum() > 100


@pytest.mark.parametrize("factor", [2, 4, 16])
def test_fragment_deep_octree_and_pass_splitting(gc, factor):
    rng = np.random.default_rng(9)
    args = random_volume(rng, 800, 3000, rmin=0.01, rmax=0.06)
    T = {}
    g = gpu_disc_flux(*args, mode="fragment", leaf_size=16, rays_per_slice=64,
                           rows_per_pass=2, list_width=32, reduce_factor=factor, timings=T)
    check(g, *args)
    assert T["max_depth"] >= 3 and T["ray_disc_passes"] > T["leaves"]
    # Each pair is tested in one leaf only: fewer tests than all pairs.
    assert 0 < T["pair_tests"] < 800 * 3000


@pytest.mark.parametrize("dpf", [1, 3, 4])
def test_fragment_leaf_chunks_and_discs_per_fragment(gc, dpf):
    """One leaf holding every disc (max_depth=0), cut into chunks of dpf * 64 * rows_per_pass discs, groups
    two rows high per slice, one slice per pass: the same pairs as brute force for any discs per fragment."""
    rng = np.random.default_rng(12)
    args = random_volume(rng, 800, 1500, rmin=0.01, rmax=0.06)
    T = {}
    g = gpu_disc_flux(*args, mode="fragment", max_depth=0, rows_per_pass=2,
                           discs_per_fragment=dpf, timings=T)
    check(g, *args)
    assert T["leaves"] == 1 and T["ray_disc_passes"] >= math.ceil(800 / (dpf * 64 * 2))


def test_fragment_partial_splits_count_every_pair_once(gc):
    """Partial splits (one or two axes at the bottom of the tree) leave children empty and boxes unsplit
    along the other axes: the same pairs as brute force, with leaves nearer leaf_size than a full split's."""
    rng = np.random.default_rng(11)
    args = random_volume(rng, 900, 2500, rmin=0.01, rmax=0.06)
    full, part = {}, {}
    g0 = gpu_disc_flux(*args, mode="fragment", leaf_size=40, timings=full)
    g1 = gpu_disc_flux(*args, mode="fragment", leaf_size=40, partial_splits=True, timings=part)
    check(g0, *args)
    check(g1, *args)
    assert part["leaves"] < full["leaves"] and part["pair_tests"] != full["pair_tests"]


def test_compute_grid_variants(gc):
    """Grids from 4 cells a side to 64, pieces of 1 and 3 cells and whole rays; the walk's two builds: hits
    marked per cell and processed after its tests (where no cell lists more than 32 discs) and processed
    where found (coarse cells here list more than 32, and mark_hits=False forces it)."""
    rng = np.random.default_rng(10)
    args = adversarial(rng, M=200)
    marks = set()
    for cpd, res, pcs, mark in ((0.1, 4, 1, True), (8.0, 64, 3, True), (2.0, 32, 0, True), (8.0, 64, 3, False)):
        T = {}
        g = gpu_disc_flux(*args, mode="compute", cells_per_disc=cpd, max_res=res, piece_cells=pcs,
                          pieces_per_dispatch=1000, mark_hits=mark, timings=T)
        check(g, *args, max_amb_frac=0.2)
        marks.add((T["walk_marks"], mark))
    assert marks == {(0, True), (1, True), (0, False)}, marks


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("C", [1, 5])
def test_channel_counts(gc, mode, C):
    rng = np.random.default_rng(100 + C)
    args = random_volume(rng, 200, 2000, C=C)
    g = gpu_disc_flux(*args, mode=mode)
    assert g.shape == (200, C)
    check(g, *args)


@pytest.mark.parametrize("mode", MODES)
def test_one_dimensional_power(gc, mode):
    rng = np.random.default_rng(3)
    o, d, L, P, c, n, r = random_volume(rng, 100, 1000)
    g = gpu_disc_flux(o, d, L, P[:, 0], c, n, r, mode=mode)
    assert g.shape == (100, 1)
    check(g, o, d, L, P[:, :1], c, n, r)


@pytest.mark.parametrize("mode", MODES)
def test_empty_inputs(gc, mode):
    rng = np.random.default_rng(4)
    o, d, L, P, c, n, r = random_volume(rng, 50, 100)
    g = gpu_disc_flux(o[:0], d[:0], L[:0], P[:0], c, n, r, mode=mode)
    assert g.shape == (50, 3) and not g.any()
    g = gpu_disc_flux(o, d, L, P, c[:0], n[:0], r[:0], mode=mode)
    assert g.shape == (0, 3)
    # Every ray misses the discs' box.
    g = gpu_disc_flux(o + 10.0, d, L, P, c, n, r, mode=mode)
    assert g.shape == (50, 3) and not g.any()


@pytest.mark.parametrize("mode", MODES)
def test_single_disc_known_hits(gc, mode):
    # Rays straight down onto a disc in the plane z = 0, one from behind.
    c = np.array([[0.0, 0.0, 0.0]])
    n = np.array([[0.0, 0.0, 1.0]])
    r = np.array([1.0])
    o = np.array([[0.5, 0, 1], [0, 0.5, 1], [2, 0, 1], [0, 0, -1], [0, 0, 1]])
    d = np.array([[0, 0, -1.0]] * 3 + [[0, 0, 1.0], [0, 0, -1.0]])
    L = np.array([2.0, 1.0, 2.0, 2.0, 0.5])  # the 2nd ends exactly on the plane; the 5th stops short
    P = np.array([[1.0, 2, 3], [10, 20, 30], [100, 0, 0], [1000, 0, 0], [5, 5, 5]])
    g = gpu_disc_flux(o, d, L, P, c, n, r, mode=mode)
    np.testing.assert_allclose(g, [[11.0, 22.0, 33.0]], rtol=1e-6)


def test_unknown_mode(gc):
    with pytest.raises(gpu_context.GPUUnavailable):
        gpu_disc_flux(np.zeros((1, 3)), [[0, 0, 1.0]], [1.0], [1.0], np.zeros((1, 3)), [[0, 0, 1.0]],
                      [1.0], mode="nope")


def test_context_reports_renderer(gc):
    assert gc.renderer and gc.renderer != "unknown"
    assert gpu_estimate.gpu_info()["renderer"] == gc.renderer == gpu_estimate.renderer()


def reach_clip_scene(rng, M=300, N=4000):
    o, d, L, P, c, n, r = random_volume(rng, M, N)
    reach = np.where(rng.random(M) < 0.5, rng.uniform(0, 0.05, M), 0.0)
    u = unit(rng.normal(size=(M, 3)))
    u = unit(u - np.einsum("ij,ij->i", u, n)[:, None] * n)      # a chord direction in the disc's plane
    D = np.where(rng.random(M) < 0.5, rng.uniform(-0.5, 1.0, M) * r, 1e30)
    clip = np.concatenate([u, D[:, None]], axis=1)
    # Rays aimed at discs that stop short of the plane, so the reach carry-on matters.
    k = 1500
    j = rng.integers(0, M, k)
    a = unit(np.cross(n[j], unit(rng.normal(size=(k, 3)))))
    target = c[j] + a * (r[j] * rng.uniform(0, 1, k))[:, None]
    dd = unit(-n[j] * rng.uniform(0.05, 1, k)[:, None] + unit(rng.normal(size=(k, 3))) * 0.5)
    dd = np.where((np.einsum("ij,ij->i", dd, n[j]) < 0)[:, None], dd, -dd)
    dist = rng.uniform(0.05, 0.4, k)
    oo = target - dd * dist[:, None]
    LL = np.maximum(dist - rng.uniform(0, 0.06, k), 0.0)
    return (np.concatenate([o, oo]), np.concatenate([d, dd]), np.concatenate([L, LL]),
            np.concatenate([P, rng.random((k, 3))]), c, n, r), reach, clip


@pytest.mark.parametrize("mode", MODES)
def test_reach_and_clip_match_the_reference(gc, mode):
    rng = np.random.default_rng(21)
    args, reach, clip = reach_clip_scene(rng)
    base = check(gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode), *args)[2]
    for kw in ({"reach": reach}, {"clip": clip}, {"reach": reach, "clip": clip}):
        g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode, **kw)
        tight, loose, brute = check(g, *args, **kw)
        assert not np.allclose(brute, base), f"{kw.keys()} changed nothing: the test is vacuous"
    import inspect

    if "reach" not in inspect.signature(estimate.disc_flux).parameters:
        return  # the public API takes reach and clip on the main branch only
    g2 = gpu_disc_flux(*args, reach=reach, clip=clip)
    b2 = estimate.disc_flux(*args, backend="brute", reach=reach, clip=clip)
    check(g2, *args, reach=reach, clip=clip)
    tight, loose, brute = flux_bounds(*args, reach=reach, clip=clip)
    np.testing.assert_allclose(b2, brute, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dpf", [1, 4])
def test_fragment_reach_and_clip_in_a_deep_octree(gc, dpf):
    """Reach carries rays past their end into children whose box they reach only so (the ray split tests
    t_end + the largest carry-on); small leaves and several discs per fragment: still brute force's pairs."""
    args, reach, clip = reach_clip_scene(np.random.default_rng(22), 600, 3000)
    T = {}
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", reach=reach, clip=clip, leaf_size=16,
                               discs_per_fragment=dpf, timings=T)
    check(g, *args, reach=reach, clip=clip)
    assert T["max_depth"] >= 3


def test_context_failure_is_gpu_unavailable():
    with pytest.raises(gpu_context.GPUUnavailable) as e:
        gpu_context.GPUContext(backend="no-such-backend")
    assert "no-such-backend" in str(e.value)
    assert gpu_estimate.GPUUnavailable is gpu_context.GPUUnavailable


def test_shaders_found_under_another_package_name(gc, tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    pkg = tmp_path / "bl_ext" / "user_default"
    pkg.mkdir(parents=True)
    (tmp_path / "bl_ext" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    os.symlink(root, pkg / "detp_bake")
    # Another test may have imported a (fake) bl_ext already: set it aside.
    saved = {k: sys.modules.pop(k) for k in list(sys.modules) if k == "bl_ext" or k.startswith("bl_ext.")}
    sys.path.insert(0, str(tmp_path))
    try:
        est = importlib.import_module("bl_ext.user_default.detp_bake.detp_addon.backends")
        ctxmod = importlib.import_module("bl_ext.user_default.detp_bake.gpu.context")
        assert os.path.isdir(ctxmod.SHADER_DIR)
        assert all(name.endswith(".glsl") for name in os.listdir(ctxmod.SHADER_DIR))
        rng = np.random.default_rng(8)
        args = random_volume(rng, 50, 300)
        for mode in MODES:
            g = est.gpu_disc_flux(*args, mode=mode)
            check(g, *args)
    finally:
        sys.path.remove(str(tmp_path))
        for name in list(sys.modules):
            if name == "bl_ext" or name.startswith("bl_ext."):
                del sys.modules[name]
        sys.modules.update(saved)


def test_no_shader_source_in_python():
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "gpu")
    for name in os.listdir(root):
        if name.endswith(".py"):
            with open(os.path.join(root, name)) as f:
                text = f.read()
            assert "#version" not in text and "void main" not in text, name
            assert "import bpy" not in text, name


@pytest.mark.parametrize("mode", MODES)
def test_every_clip_chord_counts_as_the_reference(gc, mode):
    """Discs cut by up to three chords each (random, some slots unused), with reach: each mode counts the
    pairs the float64 reference counts (the ambiguity band of each chord's comparison is the radius
    test's); the second and third chords cut what the first kept, so the test is not vacuous."""
    rng = np.random.default_rng(5)
    args, reach, _ = reach_clip_scene(rng)
    n, r = args[5], args[6]
    M = len(r)
    u = unit(rng.normal(size=(M, 3, 3)))
    u = unit(u - np.einsum("mkj,mj->mk", u, n)[..., None] * n[:, None])
    D = np.where(rng.random((M, 3)) < 0.7, rng.uniform(0.0, 1.0, (M, 3)) * r[:, None], 1e30)
    clip = np.concatenate([u, D[..., None]], axis=2)
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode, clip=clip, reach=reach)
    brute = check(g, *args, clip=clip, reach=reach)[2]
    one = check(gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode=mode, clip=clip[:, :1], reach=reach),
                *args, clip=clip[:, :1], reach=reach)[2]
    assert (brute < one - 1e-9).sum() > 20


def test_compute_gather_of_flush_discs_matches_the_reference(gc):
    """The end-point gather of flush discs (gpu/gather.py) within the float32 bounds of brute force, on the
    Embree-traced scene of test_crossings.py, with clip chords and reach on some flush discs, and under a
    storage-buffer limit that splits the flush discs into pages and the segments and work into chunks."""
    import test_crossings as TC
    from detp_bake.detp_addon import crossings as X

    rng = np.random.default_rng(11)
    scene, part, names = TC.synthetic_scene()
    c, n, r, f, kind = TC.surface_discs(scene, part, names, rng, 600)
    o, d, L, P, tracer = TC.trace_paths(scene, rng, 5000)
    S = dict(c=c, r=r, part=part, f=f, names=names, kind=kind)
    clip, on_floor, gap, _ = TC.floor_edge_chords(S, 1e-3)
    # Floor discs clear of the edges get a chord through their middle (0.3 r off the centre, any direction):
    # still flush, and the chord cuts a good part of their crossings.
    mid = on_floor & (gap > r * 1.01)
    ang = rng.uniform(0, 2 * np.pi, mid.sum())
    clip[mid, 0] = np.stack([np.cos(ang), np.sin(ang), 0 * ang, 0.3 * r[mid]], axis=1)
    # A reach of 3 cm on floor discs under the mat (1 cm above the floor): segments ending on the mat count.
    under_mat = on_floor & np.all(np.abs(c[:, :2] + 0.35) < 0.2, axis=1)
    reach = np.where(under_mat, 0.03, 0.0)
    assert np.abs(estimate.disc_flux(o, d, L, P, c, n, r, backend="brute", reach=reach)
                  - estimate.disc_flux(o, d, L, P, c, n, r, backend="brute"))[under_mat].sum() > 0
    flush = X.flush_discs(c, n, r, scene.triangles, tracer.intersect, opaque=~scene.maybe_transparent,
                          clip=clip, reach=reach)
    cut = (clip[..., 3] < 1e29).any(axis=1)
    assert flush.sum() > 150 and (flush & cut & (gap < r)).sum() > 5 and (flush & (reach > 0)).sum() > 3
    assert (flush & mid).sum() > 30
    # The limits: as found; storage buffers of 8 KiB (pages); textures of 64 texels (row chunks of 1,024).
    for lim in (None, {"max_ssbo_bytes": 1 << 13}, {"max_texture_size": 64}):
        T = {}
        g = gpu_disc_flux(o, d, L, P, c, n, r, mode="compute", reach=reach, clip=clip, flush=flush, timings=T,
                          limits=lim)
        # Traced segments start eps off the surfaces the discs lie on and end on them: many pairs sit within
        # the float32 error model's band by construction, so the band may hold up to 6% of the power here.
        check(g, o, d, L, P, c, n, r, reach=reach, clip=clip, max_amb_frac=0.06)
        assert T["gather_pairs"] > 0
        if lim and "max_ssbo_bytes" in lim:
            assert T["gather_pages"] > 1
        if lim and "max_texture_size" in lim:
            assert T["gather_row_chunks"] > 1


def test_compute_plane_gather_matches_the_reference(gc):
    """The plane gather (detp_addon/planes.py, gpu/gather.py run_planes) within the float32 bounds of brute
    force: adversarial segments at two planes of perturbed coplanar discs (rim, grazing down to d.n = 1e-12
    and 0, ends on the plane, long) with clip chords and reach on some discs; then under a storage-buffer
    limit that puts the groups in several pages, and one so small that the groups go to the other paths."""
    import test_planes as TP
    from detp_bake.detp_addon import planes as PL

    rng = np.random.default_rng(23)
    c, n, r = TP.coplanar_discs(rng, 300)
    o, d, L, P = TP.adversarial_segments(rng, c, n, r, k=500)
    M = len(c)
    labels = PL.plane_groups(c, n, r)
    assert (labels >= 0).all() and labels.max() == 1
    # One chord 0.4 r off the centre on a third of the discs; a reach of 2 cm on a tenth.
    clip = np.full((M, 1, 4), [0.0, 0.0, 0.0, 1e30])
    cut = rng.random(M) < 0.33
    t1 = unit(np.cross(n[cut], rng.normal(size=(cut.sum(), 3))))
    clip[cut, 0, :3] = t1
    clip[cut, 0, 3] = 0.4 * r[cut]
    reach = np.where(rng.random(M) < 0.1, 0.02, 0.0)
    # The float32 model counts a segment within |d.n| <= 2^-20 of a plane as ambiguous for every disc of it,
    # so with the grazing segments in, the band is the whole plane's: the bounds are checked, the band not.
    check(gpu_disc_flux(o, d, L, P, c, n, r, mode="compute", reach=reach, clip=clip, plane=labels),
          o, d, L, P, c, n, r, reach=reach, clip=clip, max_amb_frac=np.inf)
    # Without them (they are tested in float64 on the CPU, test_planes.py), the band is what the segments
    # aimed at rims and ends (and at |d.n| of 1e-3 to 1e-2) put in it on purpose: 9% of the power here.
    steep = (np.abs(d @ n.T) > 1e-3).all(axis=1)
    o, d, L, P = o[steep], d[steep], L[steep], P[steep]
    for lim, pages in ((None, 1), ({"max_ssbo_bytes": 1 << 15}, 2), ({"max_ssbo_bytes": 1 << 12}, 0)):
        T = {}
        g = gpu_disc_flux(o, d, L, P, c, n, r, mode="compute", reach=reach, clip=clip, plane=labels,
                          timings=T, limits=lim)
        check(g, o, d, L, P, c, n, r, reach=reach, clip=clip, max_amb_frac=0.12)
        if pages:
            assert T["plane_pages"] == pages and T["plane_pairs"] > 0 and "walk_s" not in T
        else:  # each group alone passes the limit: both go to the walk (no flush marks here)
            assert "plane_pages" not in T and T["walk_s"] > 0


def test_trimmed_grid_lists_every_disc_in_each_cell_that_holds_a_point_of_it():
    """The compute mode counts a crossing in the cell that holds it, so after ``trim_to_discs`` every
    cell holding a point of a disc must still list it (needs no GL). Random tilted discs, axis-aligned
    ones centred within 2e-8 of cell corners (their planes on cell boundaries: the tight case for the plane
    test), points on the rim (r(1 - 1e-9)) and inside, each moved off the plane by up to 5e-8 (a float32
    crossing point's rounding at this scale is ~1e-7 relative, which the trim's pad of 1e-6 covers); and
    the trim must drop a good share of the box's listings, or it would not be tested at all."""
    from detp_bake.gpu.grid import UniformGrid

    rng = np.random.default_rng(7)
    M = 3000
    c = rng.random((M, 3))
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[:500] = np.eye(3)[rng.integers(0, 3, 500)]
    r = rng.uniform(0.01, 0.04, M)
    full = UniformGrid(c, n, r, cell_size=0.02, trim=False)
    g = UniformGrid(c, n, r, cell_size=0.02)
    c[:500] = g.bmin + np.round((c[:500] - g.bmin) / g.h) * g.h + rng.uniform(-2e-8, 2e-8, (500, 3))
    g = UniformGrid(c, n, r, cell_size=0.02)
    full = UniformGrid(c, n, r, cell_size=0.02, trim=False)
    assert len(g.cell_discs) < 0.8 * len(full.cell_discs)
    # Points of each disc: its centre and 40 rim and inner points on its plane.
    u = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    a = rng.random((M, 40)) * 2 * np.pi
    rad = np.concatenate([np.full((M, 20), 1 - 1e-9), rng.random((M, 20))], axis=1) * r[:, None]
    pts = c[:, None] + rad[..., None] * (np.cos(a)[..., None] * u[:, None] + np.sin(a)[..., None] * v[:, None])
    pts = np.concatenate([c[:, None], pts], axis=1)
    pts += rng.uniform(-5e-8, 5e-8, pts.shape[:2])[..., None] * n[:, None]
    ijk = np.floor((pts - g.bmin) / g.h).astype(np.int64)
    assert ((ijk >= 0) & (ijk < g.res)).all()
    cid = (ijk[..., 0] * g.res[1] + ijk[..., 1]) * g.res[2] + ijk[..., 2]
    listed = set(zip(np.repeat(np.arange(len(g.cell_start) - 1), np.diff(g.cell_start)).tolist(),
                     g.cell_discs.tolist()))
    missing = [(int(k), j) for j in range(M) for k in np.unique(cid[j]) if (int(k), j) not in listed]
    assert not missing, missing[:5]


def test_the_process_wide_context_keeps_working_after_other_contexts_come_and_go(gc):
    """A bake in a process where something else makes a GL context and releases it (a user's script with its
    own moderngl context, a second GPUContext, a reloaded add-on's) still counts on the process-wide context:
    each mode's flux is the same, bit for bit, before and after (an earlier session saw 0 for every disc
    after such a release; not reproduced since, with moderngl 5.13 and glcontext 3.1; this pins it)."""
    import moderngl

    rng = np.random.default_rng(8)
    args = random_volume(rng, 50, 300)
    before = [gpu_disc_flux(*args, mode=m) for m in MODES]
    assert all(b.sum() > 0 for b in before)
    other = gpu_context.GPUContext(gc.route)
    other.ctx.release()
    own = moderngl.create_standalone_context(backend=gc.route, require=330)
    own.buffer(reserve=1024).release()
    own.release()
    after = [gpu_disc_flux(*args, mode=m) for m in MODES]
    for b, a in zip(before, after):
        np.testing.assert_array_equal(a, b)
