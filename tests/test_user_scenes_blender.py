"""Issue 23 through bpy: scenes as users build them (far from the origin, zero and negative scales, odd
lights), each baked right or refused by name, never an internal error."""
import json
import math
import tracemalloc

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")


def open_box(off, cuts=10, photons=50_000):
    """The issue's case 1 in Blender: floor and four walls of a 2 m box (grey 0.8, each its own object,
    rotated into place), a 60 W point light, moved by (off, off, 0); all five selected, CPU backend."""
    U.reset()
    objs = U.open_box_walls(off, cuts)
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


def _lit_plane(scale, photons=20_000):
    """A black 2 m grid (10 x 10 faces) under a 50 W point light of radius 0 at (0.3, 0.2, 1), scaled by
    ``scale``, shadow rays (its direct light exactly: no photons reach a black plane's bake), CPU."""
    U.reset()
    plane = U.grid_plane("Plane", size=2.0, cuts=10)
    plane.scale = scale
    U.add_light("POINT", location=(0.3, 0.2, 1.0), energy=50.0, shadow_soft_size=0.0)
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.photons, s.backend = photons, "CPU"
    return plane


def _point_truth(P):
    """E/pi at points P of the z = 0 plane facing up under that light (unoccluded)."""
    d = np.array([0.3, 0.2, 1.0]) - P
    dist = np.linalg.norm(d, axis=1)
    return 50.0 / (4 * math.pi) * d[:, 2] / dist ** 3 / math.pi


@pytest.mark.parametrize("scale", [(1, 1, 0), (-1, 1, 1), (1, -1, -1), (-1, -1, -1), (-1.5, 1, 0)])
def test_zero_and_negative_scales_bake_with_the_normals_they_show(scale):
    """Issue 23, case 6: a zero scale component aborted the bake ("Internal error (LinAlgError: Singular
    matrix)" in world_corner_normals). A flat grid at scale z = 0 bakes as the grid; a mirrored one
    (negative scale) keeps its outside. Where the world normal is +z (z scale >= 0 here, or the flip of
    (1, -1, -1) and (-1, -1, -1): Blender's normal of a mirrored object is the inverse transpose's) the
    plane's direct light is the closed form at each vertex, to float precision (shadow rays of a radius-0
    point light are exact, and the black plane takes no photons); a normal flipped the wrong way reads 0."""
    plane = _lit_plane(scale)
    assert bpy.ops.detp.bake() == {"FINISHED"}
    P = U.world_vertices(plane)
    v = U.point_values(plane, "DETP_Lighting")[:, 0]
    # The world normal's z: cof(A) z = sx sy z, times sign(det A) where det A = sx sy sz is not 0.
    n_z = scale[0] * scale[1] * (np.sign(np.prod(scale)) if np.prod(scale) != 0 else 1)
    truth = _point_truth(P) if n_z > 0 else np.zeros(len(P))
    np.testing.assert_allclose(v, truth, rtol=1e-5, atol=1e-7 * _point_truth(P).max())


@pytest.mark.parametrize("scale", [(0, 0, 0), (1, 1, 0), (0, 1, 1)])
def test_a_collapsed_cube_among_the_baked_objects_is_baked_or_named(scale):
    """A cube scaled to zero along some axes, baked with a lit plane (as a file baked with nothing selected
    bakes every mesh): the bake finishes; faces collapsed to lines or points have no normal and are
    written as 0 with a warning naming the cube; the plane, above the cube and lit from above, is its
    closed form (the cube's faces that are left are under it and cast nothing on it)."""
    plane = _lit_plane((1, 1, 1))
    bpy.ops.mesh.primitive_cube_add(size=0.4, location=(-0.6, -0.6, -0.5))
    cube = bpy.context.active_object
    cube.scale = scale
    U.select_only([plane, cube])
    assert bpy.ops.detp.bake() == {"FINISHED"}
    report = json.loads(bpy.context.scene.detp.last_bake_json)
    assert any("Cube" in w and "no usable normal" in w for w in report["warnings"]), report["warnings"]
    c = U.point_values(cube, "DETP_Lighting")
    assert np.all(np.isfinite(c))
    P = U.world_vertices(plane)
    v = U.point_values(plane, "DETP_Lighting")[:, 0]
    np.testing.assert_allclose(v, _point_truth(P), rtol=1e-5)


def test_a_lightmap_of_a_cube_scaled_to_a_point_is_refused_by_name(tmp_path):
    """Its faces have no area, so no texel: refused naming the cube and why (it said "check its UVs")."""
    plane, s = U.lit_lightmap_plane(tmp_path)
    bpy.ops.mesh.primitive_cube_add(size=0.4, location=(-0.6, -0.6, -0.5))
    cube = bpy.context.active_object
    cube.scale = (0, 0, 0)
    U.select_only([plane, cube])
    with pytest.raises(RuntimeError, match="'Cube' has zero area in the world"):
        bpy.ops.detp.bake()


def test_a_negative_light_is_refused_naming_it_and_nothing_is_written():
    """Issue 23, case 5: a -30 W and a +60 W point light at one spot baked as the +60 W alone (2x Cycles,
    no note). Cycles subtracts; the bake refuses, naming the light (tests/test_lights_cycles.py)."""
    plane = _lit_plane((1, 1, 1))
    U.add_light("POINT", location=(0.3, 0.2, 1.0), energy=-30.0, shadow_soft_size=0.0).name = "Minus"
    U.select_only([plane])
    with pytest.raises(RuntimeError, match="light 'Minus' has a negative power"):
        bpy.ops.detp.bake()
    assert "DETP_Lighting" not in plane.data.attributes


def test_overlapping_coplanar_slabs_carry_the_energy_cycles_carries():
    """The issue's case 4, its mechanism: where two coplanar faces overlap, Cycles' rays from a point of one
    meet the other at distance 0, so the overlap reads 0 and absorbs every path that reaches it. A floor
    under two facing-down slabs that overlap in a 0.4 m strip, a 100 W point light between: Cycles (32 spp,
    4 bounces) read the floor 6.8% under the same slabs apart, and the bake 6.2% over Cycles, because its
    photons bounced off the overlap and its discs read it lit (3.7). Now: the strip 0 exactly, as Cycles,
    and the floor's mean within 2% of Cycles' (measured +0.17%; the two means' noise is about 0.5%: 441
    vertices at 32 spp, and 300,000 photons)."""
    U.reset()
    floor = U.grid_plane("Floor", size=2.0, cuts=20, color=(0.8, 0.8, 0.8))
    a = U.grid_plane("A", size=1.2, cuts=12, location=(-0.4, 0, 1.5), rotation=(math.pi, 0, 0), color=(0.8,) * 3)
    b = U.grid_plane("B", size=1.2, cuts=12, location=(0.4, 0, 1.5), rotation=(math.pi, 0, 0), color=(0.8,) * 3)
    U.add_light("POINT", location=(0, 0, 0.7), energy=100.0, shadow_soft_size=0.0)
    cf, ca, _ = U.cycles_vertex_bake([floor, a, b], samples=32, bounces=4)
    U.select_only([floor, a, b])
    s = bpy.context.scene.detp
    s.photons, s.backend = 300_000, "CPU"
    assert bpy.ops.detp.bake() == {"FINISHED"}
    df, da = U.point_values(floor, "DETP_Lighting"), U.point_values(a, "DETP_Lighting")
    x = U.world_vertices(a)[:, 0]
    strip = (x > -0.15) & (x < 0.15)
    assert np.all(ca[strip] == 0) and np.all(da[strip] == 0)
    assert abs(df.mean() / cf.mean() - 1) < 0.02
    # The slab's mean (its edge at x = 0.2 lies on the other slab, whose faces cover all of that vertex's own:
    # 0 in Cycles; it read half the lit value, +7.5% on the slab, while the cover counted the other slab's
    # points): within 3% (Cycles' 32 spp over 169 vertices, about 1% noise).
    assert abs(da.mean() / ca.mean() - 1) < 0.03


@pytest.mark.parametrize("soft", [True, False])
def test_a_point_light_whose_radius_encloses_the_box_matches_cycles(soft):
    """The issue's case 5: a 60 W point light of radius 3 m over an open 2 m box read 0.19-0.25 of Cycles
    with soft falloff and exactly 0 ("no light reached the baked objects") as a sphere. Against Cycles'
    own bake at 16 spp, 4 bounces: every surface mean within 6% (measured at 1 M photons and 64 spp,
    1.001-1.009 for both). The tolerance is the noise's: over six seeds at these 200 k photons the surface
    means read 0.986-0.993 of Cycles-256 (a common -1.1%), spread 1.2-1.6% (1.0-1.4% before recentring's
    concave-edge term, which moves the 40 of a surface's 121 vertices next to its edges), and Cycles' 16 spp
    over a surface has about 1%: the common 1.1% plus twice the combined spread sqrt(1.6^2 + 1^2) = 1.9% is
    4.9%, three times 6.8%; 6% (the seed is fixed, so the test is deterministic; 4% failed at seed 0's 0.954
    of Cycles-16, 0.965 of Cycles-64). The bug it guards read 0.17-0.25 and 0."""
    objs = open_box(0.0, cuts=10, photons=200_000)
    light = [o for o in bpy.data.objects if o.type == "LIGHT"][0]
    light.data.shadow_soft_size = 3.0
    light.data.use_soft_falloff = soft
    cyc = U.cycles_vertex_bake(objs, samples=16, bounces=4)
    got, _ = _bake_means(objs)
    np.testing.assert_allclose(got, [c.mean() for c in cyc], rtol=0.06)


@pytest.mark.parametrize("radius", [3.0, 0.5])
def test_a_soft_falloff_spot_matches_cycles(radius):
    """A 200 W spot (70 degrees, blend 0.2) 1.5 m up, tilted 0.3 rad, soft falloff on (Blender's default),
    over the open 2 m box. With a radius of 3 m (a disc wider than the box) it read 0.19-0.23 of Cycles per
    surface: its photons left a disc facing their direction into the cone only, while Cycles cuts each of the
    disc's points' light by the cone's mask of its own direction. Against Cycles at 64 spp, 4 bounces: every
    surface mean within 5% (both bakes are deterministic; Cycles' noise over a 121-vertex wall half out of the
    cone is 2-3% here: 0.978-1.037 per surface at R = 3 m, 0.988-1.013 at 0.5 m; 0.985-1.014 and 0.997-1.010
    at 1 M photons against Cycles-64 on the 20 x 20 box: docs/user_scenes.md)."""
    objs = open_box(0.0, cuts=10, photons=200_000)
    for o in [o for o in bpy.data.objects if o.type == "LIGHT"]:
        bpy.data.objects.remove(o)
    spot = U.add_light("SPOT", location=(0, 0, 1.5), rotation=(0, 0.3, 0), energy=200.0,
                       spot_size=math.radians(70), spot_blend=0.2, shadow_soft_size=radius)
    spot.data.use_soft_falloff = True
    cyc = U.cycles_vertex_bake(objs, samples=64, bounces=4)
    got, _ = _bake_means(objs)
    np.testing.assert_allclose(got, [c.mean() for c in cyc], rtol=0.05)
