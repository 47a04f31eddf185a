"""The bake's core (batches.py, backends.py): batches traced alone, their fixed-tree sum, the flux backends.

Every check here is exact (bits), not statistical: the core's promise is that batch i depends on
(seed, stream, i) only and that sums do not depend on who adds them.
"""
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from detp_bake.detp_addon import backends as B
from detp_bake.detp_addon import estimate
from detp_bake.detp_addon import sampling as S
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.batches import (BatchFlux, FluxSum, PhotonPlan, Targets, batch_flux, combine,
                                          tree_sum)
from detp_bake.detp_addon.photons import EMIT_DIMS, PhotonTracer
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene, SunLight

from test_engine import _plane_mesh, box_triangles


def _scene(albedo=0.5):
    """An open box (top removed) of grey walls with a point, an area and a sun light: three emitters of
    different samplers, photons that bounce and photons that escape."""
    tris = box_triangles()[:-2]
    lights = [PointLight(np.array([0.1, -0.2, 0.3]), np.array([50.0, 20.0, 10.0])),
              AreaLight(np.array([0, 0, 0.9]), np.array([0.2, 0, 0]), np.array([0, 0.2, 0]),
                        np.array([0, 0, -1.0]), np.array([30.0, 30.0, 30.0])),
              SunLight(np.array([0.3, 0.1, -1.0]) / np.linalg.norm([0.3, 0.1, -1.0]), np.array([2.0] * 3), 0.05)]
    return Scene(tris, np.full((len(tris), 3), albedo), np.zeros((len(tris), 3)), lights=lights)


def _reference_batches(tracer, n_photons, batch_size, stream):
    """PhotonTracer.batches() as it was before trace_batch (the QMC offsets carried from batch to batch,
    the rng seeds spawned up front): the bits trace_batch must reproduce. Yields (Segments, emitted)."""
    weights = tracer.weights
    n_batches = max(1, -(-int(n_photons) // int(batch_size)))
    sizes = S.allocate(int(n_photons), np.ones(n_batches))
    per_batch = np.array([S.allocate(int(k), weights) for k in sizes])
    totals = per_batch.sum(axis=0)
    seeds = np.random.SeedSequence([tracer.seed, int(stream)]).spawn(n_batches)
    first = np.zeros(len(tracer.emitters), dtype=np.int64)
    for bi in range(n_batches):
        rng = np.random.default_rng(seeds[bi])
        active = [(e, int(k), int(totals[ei])) for ei, (e, k) in enumerate(zip(tracer.emitters, per_batch[bi]))
                  if k > 0]
        if tracer.sampler == "qmc":
            parts, index = [], []
            for ei, k in enumerate(per_batch[bi]):
                if k > 0:
                    idx = first[ei] + np.arange(int(k))
                    qs = S.HaltonStream((tracer.seed, int(stream), ei), idx)
                    parts.append(tracer.emitters[ei].sample(qs, int(k), int(totals[ei])))
                    assert qs.dim <= EMIT_DIMS
                    index.append(np.stack([np.full(int(k), ei), idx], axis=1))
                    first[ei] += int(k)
            paths = np.concatenate(index)
        else:
            parts = [e.sample(rng, k, tot) for e, k, tot in active]
            paths = None
        o = np.concatenate([p[0] for p in parts])
        d = S.normalize(np.concatenate([p[1] for p in parts]))
        phi = np.concatenate([p[2] for p in parts])
        first_seg = None
        if tracer.direct_lights:
            first_seg = np.concatenate([np.full(int(k), ei in tracer.direct_lights)
                                        for ei, k in enumerate(per_batch[bi]) if k > 0])
        yield tracer._trace(rng, o, d, phi, paths, int(stream), first_seg), phi.sum(axis=0)


def _same_segments(a, b):
    for f in ("origins", "directions", "lengths", "power", "bounce", "hit", "direct"):
        x, y = getattr(a, f), getattr(b, f)
        if x is None or y is None:
            assert x is None and y is None, f
        else:
            assert np.array_equal(x, y), f


@pytest.mark.parametrize("sampler", ["qmc", "random"])
def test_a_batch_traced_alone_is_the_batch_of_the_whole_run(sampler):
    scene = _scene()
    weights = [0.5, 0.3, 0.2]
    ref = PhotonTracer(scene, max_bounces=3, seed=5, sampler=sampler, weights=weights, direct_lights=[1])
    expected = list(_reference_batches(ref, 10_001, 2_000, stream=3))
    assert len(expected) == 6
    # Alone, out of order, on a fresh tracer: the same bits, and the same emitted power.
    tracer = PhotonTracer(scene, max_bounces=3, seed=5, sampler=sampler, weights=weights, direct_lights=[1])
    plan = tracer.plan(10_001, 2_000, 3)
    assert plan.n_batches == 6
    for i in (4, 0, 5, 2, 1, 3):
        seg, emitted = tracer.trace_batch(plan, i)
        _same_segments(seg, expected[i][0])
        assert np.array_equal(emitted, expected[i][1])
    assert not tracer.emitted_power.any()  # a batch alone changes nothing on the tracer
    # batches() is trace_batch in turn, adding the emitted power as before.
    for seg, (want, _) in zip(tracer.batches(10_001, 2_000, stream=3), expected):
        _same_segments(seg, want)
    np.testing.assert_allclose(tracer.emitted_power, sum(e for _, e in expected), rtol=1e-12)


def test_plan_counts_offsets_and_seeds():
    plan = PhotonPlan(1_003, 250, 2, (3.0, 1.0, 0.0))
    assert plan.n_batches == 5
    assert plan.sizes.tolist() == S.allocate(1_003, np.ones(5)).tolist()
    assert plan.per_batch.sum() == 1_003 and not plan.per_batch[:, 2].any()
    np.testing.assert_array_equal(plan.offsets(0), [0, 0, 0])
    for i in range(1, 5):
        np.testing.assert_array_equal(plan.offsets(i), plan.per_batch[:i].sum(axis=0))
    spawned = np.random.SeedSequence([9, 2]).spawn(5)
    for i in range(5):
        a = np.random.default_rng(plan.seed_sequence(9, i)).random(4)
        assert np.array_equal(a, np.random.default_rng(spawned[i]).random(4))
    with pytest.raises(IndexError):
        plan.counts(5)
    for bad in [dict(n_photons=0), dict(batch_size=0), dict(weights=(0.0, 0.0)), dict(weights=(1.0, np.nan))]:
        kw = dict(n_photons=10, batch_size=4, stream=0, weights=(1.0, 1.0)) | bad
        with pytest.raises(ValueError):
            PhotonPlan(**kw)
    assert pickle.loads(pickle.dumps(plan)) == plan


def _flux(rng, M=7, scale=1.0, squares=True):
    """A BatchFlux of values spread over many magnitudes, so that the order of additions shows in the bits."""
    mag = 10.0 ** rng.integers(-8, 9, size=(M, 4))
    return BatchFlux(rng.random((M, 4)) * mag * scale, rng.random(3), 100, 250, rng.standard_normal(M) * mag[:, 0],
                     rng.random(M) if squares else None)


def _same_flux(a, b):
    return (np.array_equal(a.acc, b.acc) and np.array_equal(a.emitted, b.emitted) and np.array_equal(a.alt, b.alt)
            and np.array_equal(a.sq, b.sq) and a.photons == b.photons and a.segments == b.segments
            and a.batches == b.batches)


def test_streaming_sum_is_the_tree_sum_bit_for_bit():
    rng = np.random.default_rng(1)
    left_fold_differs = 0
    for n in range(1, 18):
        results = [_flux(rng) for _ in range(n)]
        s = FluxSum()
        for i, r in enumerate(results):
            s.add(i, r)
        streamed, tree = s.total(), tree_sum(results)
        assert _same_flux(streamed, tree), n
        assert streamed.batches == n and streamed.photons == 100 * n
        # The explicit shape for n = 5: ((b0 + b1) + (b2 + b3)) + b4.
        if n == 5:
            b = results
            want = combine(combine(combine(b[0], b[1]), combine(b[2], b[3])), b[4])
            assert _same_flux(tree, want)
        seq = results[0]
        for r in results[1:]:
            seq = combine(seq, r)
        left_fold_differs += not _same_flux(seq, tree)
        # The cluster's reduction: any grouping into the same pairs, level by level, in any order of
        # completion, is these bits; combine is commutative.
        assert _same_flux(combine(results[0], results[-1]), combine(results[-1], results[0]))
    # The data do exercise the association (else the checks above could not fail).
    assert left_fold_differs >= 10
    # Aligned blocks summed elsewhere (a cluster's reduction of 2^k batches) and added as one: the same bits.
    for n in range(1, 18):
        results = [_flux(rng) for _ in range(n)]
        s, i = FluxSum(), 0
        while i < n:
            size = 1
            while i % (2 * size) == 0 and i + 2 * size <= n and rng.random() < 0.7:
                size *= 2
            s.add(i, tree_sum(results[i:i + size]), size)
            i += size
        assert s.n == n and _same_flux(s.total(), tree_sum(results)), n
    s = FluxSum()
    with pytest.raises(ValueError, match="power of two"):
        s.add(0, _flux(rng), 3)
    s.add(0, _flux(rng))
    with pytest.raises(ValueError, match="power of two"):
        s.add(1, _flux(rng), 2)  # not aligned
    with pytest.raises(ValueError, match="in order"):
        s.add(2, _flux(rng))
    with pytest.raises(ValueError):
        combine(_flux(rng), _flux(rng, squares=False))


def _plane_targets():
    tris, mesh = _plane_mesh(n=8, albedo=(0.5, 0.5, 0.5))
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0, 0, 1.0]), np.array([30.0] * 3)),
                          AreaLight(np.array([0.3, 0, 0.8]), np.array([0.2, 0, 0]), np.array([0, 0.2, 0]),
                                    np.array([0, 0, -1.0]), np.array([10.0] * 3))])
    c = mesh.positions
    targets = Targets(c, np.tile([0.0, 0.0, 1.0], (len(c), 1)), np.full(len(c), 0.2))
    return scene, targets


def test_batch_flux_is_pure_and_drops_shadow_rayed_first_segments():
    scene, targets = _plane_targets()
    tracer = PhotonTracer(scene, seed=3, direct_lights=[1])
    plan = tracer.plan(6_000, 2_000, 0)
    before = {k: np.array(getattr(targets, k)) for k in ("centers", "normals", "radii")}
    cpu = B.CPUBackend()
    a = batch_flux(tracer, targets, cpu, plan, 1, squares=True)
    b = batch_flux(tracer, targets, cpu, plan, 1, squares=True)
    assert _same_flux(a, b)
    assert not tracer.emitted_power.any()
    for k, v in before.items():
        assert np.array_equal(getattr(targets, k), v)
    # The flux is the estimate of the batch's segments less the area light's first ones, with the squared
    # channel-mean power as the fourth column; odd batches carry -flux in alt.
    seg, emitted = tracer.trace_batch(plan, 1)
    keep = ~seg.direct
    assert seg.direct.any() and keep.any()
    scalar = seg.power[keep].mean(axis=1, keepdims=True)
    want = estimate.disc_flux(seg.origins[keep], seg.directions[keep], seg.lengths[keep],
                              np.concatenate([seg.power[keep], scalar * scalar], axis=1),
                              targets.centers, targets.normals, targets.radii)
    assert np.array_equal(a.acc, want)
    assert np.array_equal(a.alt, -want[:, :3].mean(axis=1)) and np.array_equal(a.sq, a.alt ** 2)
    assert np.array_equal(a.emitted, emitted) and a.segments == len(seg) and a.photons == plan.sizes[1]
    # Traced with drop_direct (as batch_flux traces), the batch is the same segments less the flagged ones, in
    # the same order, the flagged ones counted.
    kept, emitted2 = tracer.trace_batch(plan, 1, drop_direct=True)
    assert kept.direct is None and kept.dropped == int(seg.direct.sum()) > 0
    assert np.array_equal(emitted2, emitted)
    for k in ("origins", "directions", "lengths", "power", "bounce", "hit"):
        assert np.array_equal(getattr(kept, k), getattr(seg, k)[keep]), k
    assert np.array_equal(batch_flux(tracer, targets, cpu, plan, 0).alt,
                          batch_flux(tracer, targets, cpu, plan, 0).acc[:, :3].mean(axis=1))


class _Broken:
    name, renderer = "GPU", "broken"

    def flux(self, *a, **k):
        raise RuntimeError("driver lost")


def test_fallback_keeps_the_users_end_tolerance(monkeypatch):
    scene, targets = _plane_targets()
    # Discs 0.1 under the plane the photons stop on: the end tolerance decides what they see.
    targets = Targets(targets.centers - [0.0, 0.0, 0.1], targets.normals, targets.radii)
    tracer = PhotonTracer(scene, seed=3)
    plan = tracer.plan(4_000, 4_000, 0)
    seg, _ = tracer.trace_batch(plan, 0)
    P = np.column_stack([seg.power, seg.power[:, :1]])
    # make_backend with a GPU that opens but fails on its first estimate: the fallback is the CPU backend
    # with the settings' end tolerance (the old fallback was BakeSettings(backend="CPU")'s default, 1e-4).
    monkeypatch.setattr(B.GPUBackend, "open", lambda self: self)
    monkeypatch.setattr(B.GPUBackend, "flux", _Broken.flux)
    logged = []
    be = B.make_backend(BakeSettings(backend="GPU", end_tolerance=0.3), logged.append)
    assert isinstance(be, B.FallbackBackend) and be.name == "GPU"
    got = be.flux(seg.origins, seg.directions, seg.lengths, P, targets)
    assert be.name == "CPU" and be.fallback.end_tolerance == 0.3
    assert "driver lost" in be.warnings[0] and "driver lost" in logged[-1] and "Traceback" in logged[-1]
    assert "Traceback" not in be.warnings[0]  # the report says what failed; the log has where
    want = B.CPUBackend(0.3).flux(seg.origins, seg.directions, seg.lengths, P, targets)
    assert np.array_equal(got, want)
    # The tolerance matters here (else the check above could not fail).
    assert not np.array_equal(want, B.CPUBackend().flux(seg.origins, seg.directions, seg.lengths, P, targets))
    # ... and a whole bake that falls back equals the CPU bake with the same settings, warning said.
    tris, mesh = _plane_mesh(n=10)
    sc = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
               lights=[PointLight(np.array([0, 0, 1.0]), np.array([30.0] * 3))])
    kw = dict(photons=20_000, batch_size=8_000, end_tolerance=0.3, clip=False)
    g = bake(sc, [mesh], BakeSettings(backend="GPU", **kw))
    c = bake(sc, [mesh], BakeSettings(backend="CPU", **kw))
    assert g.backend == "CPU" and any("driver lost" in w for w in g.warnings)
    assert np.array_equal(g.values[0], c.values[0])


def test_unopenable_gpu_gives_the_cpu_backend_and_a_warning(monkeypatch):
    def fail(self):
        raise RuntimeError("no GL here")

    monkeypatch.setattr(B.GPUBackend, "open", fail)
    warnings = []
    be = B.make_backend(BakeSettings(backend="GPU", end_tolerance=0.2), warnings=warnings)
    assert isinstance(be, B.CPUBackend) and be.end_tolerance == 0.2
    assert "no GL here" in warnings[0]


def test_backends_pickle_for_a_worker():
    gpu = B.GPUBackend({"mode": "compute"}, 0.01)
    gpu._context = object()  # an opened context does not travel
    fb = B.FallbackBackend(gpu, B.CPUBackend(0.01), log=lambda s: None)
    back = pickle.loads(pickle.dumps(fb))
    assert back.primary._context is None and back.primary.options == {"mode": "compute"}
    assert back.fallback.end_tolerance == 0.01 and back.log is None
    _, targets = _plane_targets()
    t2 = pickle.loads(pickle.dumps(targets))
    assert np.array_equal(t2.centers, targets.centers)


def test_the_engine_estimator_does_not_import_the_gpu_package(pkg_path):
    code = ("import sys; from detp_bake.detp_addon import estimate, bake, batches, backends; "
            "print(any(m.startswith('detp_bake.gpu') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": pkg_path})
    assert out.stdout.strip() == "False"
    with pytest.raises(estimate.EstimatorError, match="GPUBackend"):
        estimate.disc_flux(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), [1.0], [1.0], np.zeros((1, 3)),
                           np.array([[0, 0, 1.0]]), [1.0], backend="gpu")
