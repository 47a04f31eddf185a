"""Which attribute domain a bake writes: POINT where a vertex's faces agree on a normal, CORNER where not.

Cycles' own vertex bake writes POINT (docs/reference.md); a CORNER attribute on a smooth mesh is a different file
for the user (four times the data on a grid, and tools that read POINT colours see nothing). Checks are exact
(domain, element count, equal values at the corners of one vertex); the values are checked against a closed
form only where the light is a point light taken by shadow rays (exact to float32).
"""
import math

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")


def _bake(obj, photons=20_000):
    U.add_light("POINT", location=(0.3, 0.2, 3.0), energy=100.0, shadow_soft_size=0.0)
    U.select_only([obj])
    s = bpy.context.scene.detp
    s.photons, s.backend, s.direct = photons, "CPU", "SHADOW_RAYS"
    assert bpy.ops.detp.bake() == {"FINISHED"}
    return obj.data.color_attributes["DETP_Lighting"]


def _corner_vertices(me):
    cv = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", cv)
    return cv


def test_smooth_sphere_gets_a_point_attribute():
    U.reset()
    bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=0.5, location=(0, 0, 0.5))
    sphere = bpy.context.active_object
    sphere.data.shade_smooth()
    sphere.data.materials.append(U.diffuse_material("Black", (0.0, 0.0, 0.0)))
    attr = _bake(sphere)
    assert attr.domain == "POINT" and len(attr.data) == len(sphere.data.vertices)
    # The top of the sphere faces the light: E = I cos / d^2 there, exact with a shadow ray.
    _, v = U.read_attribute(sphere, "DETP_Lighting")
    co = U.world_vertices(sphere)
    top = np.argmax(co[:, 2])
    w = np.array([0.3, 0.2, 3.0]) - co[top]
    n = (co[top] - [0, 0, 0.5]) / 0.5
    expect = 100 / (4 * math.pi) * (w @ n) / np.linalg.norm(w) ** 3 / math.pi
    assert v[top, 0] == pytest.approx(expect, rel=1e-2)  # the vertex normal is the faces' mean, not exact


def test_flat_shaded_plane_is_still_point():
    """Flat shading on a plane: every face has the same normal, so each vertex is one disc."""
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=6)
    plane.data.shade_flat()
    attr = _bake(plane)
    assert attr.domain == "POINT" and len(attr.data) == len(plane.data.vertices)


def test_sharp_edges_give_corners_and_smooth_corners_share_a_value():
    """A cylinder, smooth sides and flat caps: the rim vertices have two normals (CORNER); the corners that
    share a vertex and a normal (a side vertex's four corners) get the same value, the rim's cap and side
    corners different ones."""
    U.reset()
    bpy.ops.mesh.primitive_cylinder_add(vertices=16, radius=0.5, depth=1.0, location=(0, 0, 0.5))
    cyl = bpy.context.active_object
    cyl.data.shade_smooth()
    cyl.data.set_sharp_from_angle(angle=math.radians(30))
    cyl.data.materials.append(U.diffuse_material("Black", (0.0, 0.0, 0.0)))
    attr = _bake(cyl)
    me = cyl.data
    assert attr.domain == "CORNER" and len(attr.data) == len(me.loops)
    _, v = U.read_attribute(cyl, "DETP_Lighting")
    cv = _corner_vertices(me)
    cn = np.empty(len(me.loops) * 3, dtype=np.float32)
    me.corner_normals.foreach_get("vector", cn)
    cn = cn.reshape(-1, 3)
    side = np.abs(cn[:, 2]) < 0.5
    for vert in np.unique(cv[side]):
        sel = (cv == vert) & side
        assert np.ptp(v[sel, 0]) == 0.0  # one disc for the side corners of a vertex
    top_rim = (cv == cv[np.argmax(cn[:, 2])])
    assert np.ptp(v[top_rim, 0]) > 0.1 * v[top_rim, 0].max()  # cap and side corners differ
