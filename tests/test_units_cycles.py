"""The three quantities against Cycles' own bake of the same scene (docs/reference.md's units, measured here).

A coloured plane under a point light of radius 0: nothing else in the scene, so both renderers' values are
the direct light alone, which is noise-free in both (one shadow ray per vertex here, Cycles' light sampling
of a point light). They must agree to 3e-4 (float32 storage and Cycles' ray offsets: 1.2e-4 measured).
"""
import math

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")

COLOR = (0.8, 0.4, 0.2)


def _scene():
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=8, color=COLOR)
    U.add_light("POINT", location=(0.3, -0.2, 1.2), energy=100.0, shadow_soft_size=0.0)
    return plane


@pytest.mark.parametrize("quantity, with_color", [("LIGHTING", False), ("COMBINED", True)])
def test_quantity_matches_cycles(quantity, with_color):
    plane = _scene()
    cyc = U.cycles_vertex_bake([plane], samples=4, with_color=with_color, bounces=4)[0]
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.photons, s.backend, s.direct, s.quantity, s.attribute = 5_000, "CPU", "SHADOW_RAYS", quantity, quantity
    assert bpy.ops.detp.bake() == {"FINISHED"}
    det = U.point_values(plane, quantity)
    np.testing.assert_allclose(det, cyc, rtol=3e-4, atol=1e-6)
    # And IRRADIANCE is pi times Cycles' LIGHTING.
    if quantity == "LIGHTING":
        s.quantity, s.attribute = "IRRADIANCE", "E"
        assert bpy.ops.detp.bake() == {"FINISHED"}
        np.testing.assert_allclose(U.point_values(plane, "E"), math.pi * cyc, rtol=3e-4, atol=1e-6)
