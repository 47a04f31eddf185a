"""Issue 23, case 1: a scene far from the origin bakes as it does at the origin (detp_addon/frame.py).

An open 2 m box (floor and four walls, grey 0.8, 4 bounces) under a 60 W point light, shadow rays for the
direct light, baked at the origin and moved by (D, D, 0) for D = 1 km, 10 km and 1000 km, on the CPU and on
the GPU backend. Before the local frame, at 1 km the bounced light was lost (ratio 0.45 here: bounced photons
started inside the surface they left, their float32 offset under the coordinates' rounding) and at 10 km
the walls' direct light too (0.03).

Tolerance: the bakes share the seed and the quasi-random photons, and a translation changes only rounding
(float64 of x + D, then float32 of coordinates of the same size in the local frame), so a disc changes only
where a photon path grazes an edge within rounding and goes the other way. Measured: surface means within
1e-4 and the per-disc RMS difference 4e-4 of the mean (the bake's own expected error is 5%), so the issue's
1% on every surface mean and on the per-disc RMS is far from the noise and far under the failures (-55%).
Memory: the peak of numpy's allocations (tracemalloc) within 10% of the origin's bake (the issue's bound:
at 10 km the old bake grew past 3 GB).
"""
import tracemalloc

import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.frame import local_origin
from detp_bake.detp_addon.scene import PointLight, Scene

from test_failure_cases import grid, mesh_from

OFFSETS = (1e3, 1e4, 1e6)


def open_box(off, n=8, albedo=0.8, power=60.0):
    """Floor (z = 0) and four walls of a 2 m box, all facing in, offset by ``off``; a point light at 1.5 m."""
    off = np.asarray(off, float)
    parts = [grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), n, n), grid((-1, -1, 0), (0, 0, 2), (2, 0, 0), n, n),
             grid((-1, 1, 0), (2, 0, 0), (0, 0, 2), n, n), grid((-1, -1, 0), (0, 2, 0), (0, 0, 2), n, n),
             grid((1, -1, 0), (0, 0, 2), (0, 2, 0), n, n)]
    ms = [mesh_from(f"s{i}", P + off, q, albedo) for i, (P, q) in enumerate(parts)]
    tris = np.concatenate([t for _, t in ms])
    scene = Scene(tris, np.full((len(tris), 3), albedo), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0.0, 0.0, 1.5]) + off, np.full(3, power))])
    return scene, [m for m, _ in ms]


def _bake(off, backend):
    scene, meshes = open_box((off, off, 0.0))
    tracemalloc.start()
    try:
        rep = bake(scene, meshes, BakeSettings(photons=20_000, backend=backend, direct="shadow_rays"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return rep, peak


@pytest.fixture(scope="module", params=["CPU", "GPU"])
def origin_bake(request):
    if request.param == "GPU":
        request.getfixturevalue("gc")  # skipped without a GL context
    return request.param, _bake(0.0, request.param)


@pytest.mark.parametrize("off", OFFSETS)
def test_far_from_the_origin_bakes_as_at_the_origin(origin_bake, off):
    backend, (ref, peak0) = origin_bake
    rep, peak = _bake(off, backend)
    assert rep.backend == backend
    mean0 = np.mean([v.mean() for v in ref.values])
    for v, v0 in zip(rep.values, ref.values):
        assert abs(v.mean() / v0.mean() - 1) < 0.01
        assert np.sqrt(np.mean((v - v0) ** 2)) < 0.01 * mean0
    # The reported disc centres are where the user's vertices are.
    for d, d0 in zip(rep.discs, ref.discs):
        np.testing.assert_allclose(d.centers - [off, off, 0.0], d0.centers, atol=1e-9 * off)
    assert peak < 1.1 * peak0, (peak, peak0)
    far = [w for w in rep.warnings if "from the origin" in w]
    # Blender's float32 there rounds to D x 6e-8: 6 cm at 1000 km (a third of the discs' 0.16 m), under
    # 1% of it at 10 km.
    assert bool(far) == (off >= 1e6)


def test_the_local_frame_leaves_a_scene_near_the_origin_as_it_is():
    scene, _ = open_box((0.0, 0.0, 0.0))
    assert local_origin(scene) is None  # centre (0, 0, 1), radius 1.75: bit for bit the bake it was
    scene, _ = open_box((3.0, 0.0, 0.0))
    np.testing.assert_allclose(local_origin(scene), [3.0, 0.0, 1.0])
