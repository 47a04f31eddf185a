"""Issue 23 through bpy: scenes as users build them (far from the origin, zero and negative scales, odd
lights), each baked right or refused by name, never an internal error."""
import math
import tracemalloc

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")

HALF_PI = 1.5707963  # as a user types it: the walls are tilted by float32 rounding, as in Blender files


def open_box(off, cuts=10, photons=50_000):
    """The issue's case 1 in Blender: floor and four walls of a 2 m box (grey 0.8, each its own object,
    rotated into place), a 60 W point light, moved by (off, off, 0); all five selected, CPU backend."""
    U.reset()
    objs = []
    for name, loc, rot in [("floor", (0, 0, 0), (0, 0, 0)), ("wy0", (0, -1, 1), (-HALF_PI, 0, 0)),
                           ("wy1", (0, 1, 1), (HALF_PI, 0, 0)), ("wx0", (-1, 0, 1), (0, HALF_PI, 0)),
                           ("wx1", (1, 0, 1), (0, -HALF_PI, 0))]:
        objs.append(U.grid_plane(name, size=2.0, cuts=cuts, location=(loc[0] + off, loc[1] + off, loc[2]),
                                 rotation=rot, color=(0.8, 0.8, 0.8)))
    U.add_light("POINT", location=(off, off, 1.5), energy=60.0, shadow_soft_size=0.0)
    U.select_only(objs)
    s = bpy.context.scene.detp
    s.photons, s.backend = photons, "CPU"
    return objs


def _bake_means(objs):
    tracemalloc.start()
    try:
        assert bpy.ops.detp.bake() == {"FINISHED"}
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return np.array([U.point_values(o, "DETP_Lighting")[:, :3].mean() for o in objs]), peak


def test_a_box_10_km_from_the_origin_bakes_as_at_the_origin():
    """Before the local frame this scene's walls read 0.03 of the origin's, and its plane index grew to
    196 M entries (out of memory). Same seed, same photons: a translation changes only rounding (see
    test_far_from_origin.py), so 1% per surface and memory within 10%."""
    ref, peak0 = _bake_means(open_box(0.0))
    got, peak = _bake_means(open_box(1e4))
    np.testing.assert_allclose(got, ref, rtol=0.01)
    assert peak < 1.1 * peak0, (peak, peak0)
