"""Light leaks in interiors (issue 11): shadow rays at contact lines, and discs near corners and thin walls.

Array scenes (no Blender). Rooms are boxes of single-sided planes: an inner face per wall, floor and ceiling
(normals into the room), and an outer face per wall ``thick`` outside it. Where the truth is 0 the test asks
for exactly 0: a leak is a count of a segment that should not be counted, and no noise can hide it. Where
the truth is a sun's closed form, the shadow ray is a single ray per point, so the value is exact to float
rounding (1e-9 relative), as in test_direct.py.
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene, SpotLight, SunLight

from test_failure_cases import grid, mesh_from


def _quads_outside(P, quads, lo, hi):
    """The quads whose centre is outside the axis-aligned box [lo, hi] (x, y): a grid with an opening."""
    cen = P[quads].mean(axis=1)[:, :2]
    inside = np.all((cen > np.asarray(lo)) & (cen < np.asarray(hi)), axis=1)
    return quads[~inside]


def room(x0, W, H, n, thick, opening=None, albedo=0.0, bake_names=("floor",)):
    """A closed box room over [x0, x0 + W] x [0, W] x [0, H], a grid of n cells per W (walls: per side).

    Returns (parts to bake {name: MeshArrays}, triangles of the whole room). ``opening`` ((lo, hi) in
    x, y) cuts a hole in the ceiling, a plane of no thickness; walls have an outer face ``thick`` out.
    """
    m = max(1, round(n * H / W))
    X, Y, Z = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    o = np.array([x0, 0.0, 0.0])
    spec = {  # origin, u, v (normal u x v into the room), cells
        "floor": (o, W * X, W * Y, n, n),
        "ceiling": (o + H * Z, W * Y, W * X, n, n),
        "wall_x0": (o, W * Y, H * Z, n, m),
        "wall_x1": (o + W * X, H * Z, W * Y, m, n),
        "wall_y0": (o, H * Z, W * X, m, n),
        "wall_y1": (o + W * Y, W * X, H * Z, n, m),
    }
    parts, tris = {}, []
    for name, (org, u, v, nu, nv) in spec.items():
        P, quads = grid(org, u, v, nu, nv)
        if name == "ceiling" and opening is not None:
            quads = _quads_outside(P, quads, *opening)
        mesh, t = mesh_from(name, P, quads, albedo)
        tris.append(t)
        if name in bake_names:
            parts[name] = mesh
    # Outer faces of the walls (facing out), spanning the wall's height; none for walls of no thickness.
    for org, u, v in () if thick <= 0 else (
        (o - thick * X - thick * Y, H * Z, (W + 2 * thick) * Y),
        (o + (W + thick) * X - thick * Y, (W + 2 * thick) * Y, H * Z),
        (o - thick * X - thick * Y, (W + 2 * thick) * X, H * Z),
        (o - thick * X + (W + thick) * Y, H * Z, (W + 2 * thick) * X),
    ):
        tris.append(mesh_from("outer", *grid(org, u, v, 1, 1), albedo)[1])
    return parts, np.concatenate(tris)


def _scene(tris, lights, albedo=0.0):
    T = len(tris)
    return Scene(tris, np.full((T, 3), albedo), np.zeros((T, 3)), lights=lights)


# The sunlit room: 2 m x 2 m x 1.5 m, a 0.6 m opening in the ceiling, a sun at 60 degrees elevation.
W, H, OPEN = 2.0, 1.5, ((0.4, 0.5), (1.0, 1.1))
ELEV, AZIM, STRENGTH = math.radians(60.0), math.radians(30.0), 3.0
TO_SUN = np.array([math.cos(ELEV) * math.cos(AZIM), math.cos(ELEV) * math.sin(AZIM), math.sin(ELEV)])


def _sun_truth(P, normal):
    """E / pi of the sun at points P facing ``normal``: lit where the ray to the sun leaves through the
    opening. The room is convex, so a ray from inside (or from its boundary, as the limit from inside)
    that meets the ceiling's plane inside the opening stays inside the room until then; any other ray
    meets a wall or the ceiling first."""
    t = (H - P[:, 2]) / TO_SUN[2]
    q = P[:, :2] + t[:, None] * TO_SUN[:2]
    (lx, ly), (hx, hy) = OPEN
    lit = (q[:, 0] > lx) & (q[:, 0] < hx) & (q[:, 1] > ly) & (q[:, 1] < hy)
    margin = np.minimum.reduce([q[:, 0] - lx, hx - q[:, 0], q[:, 1] - ly, hy - q[:, 1]])
    return STRENGTH * max(float(normal @ TO_SUN), 0.0) * lit / math.pi, np.abs(margin)


def test_sun_outside_a_room_does_not_reach_its_contact_lines():
    """A closed room lit only through a ceiling opening, the sun's direct light by shadow rays. The floor's
    vertices at the foot of the walls the sun shines through from outside (x = W, y = W), and the top rows
    of the walls facing the sun (at the ceiling), have a ray to the sun that enters the wall or ceiling
    through them: their light is the limit from inside the room, 0. The lit patches (on the floor, and on
    the x = 0 wall) read the closed form. Walls and ceiling are planes of no thickness (as a room made of
    planes is): nothing behind them stops a ray that was let through."""
    parts, tris = room(0.0, W, H, 20, 0.0, OPEN, bake_names=("floor", "wall_x0", "wall_y0"))
    sun = SunLight(-TO_SUN, np.full(3, STRENGTH))
    names = list(parts)
    rep = bake(_scene(tris, [sun]), [parts[k] for k in names],
               BakeSettings(photons=2_000, backend="CPU", direct="shadow_rays", max_bounces=0, radius=0.1))
    normals = {"floor": np.array([0, 0, 1.0]), "wall_x0": np.array([1.0, 0, 0]), "wall_y0": np.array([0, 1.0, 0])}
    for k, name in enumerate(names):
        ds = rep.discs[k]
        v = rep.values[k][:, 0]
        truth, margin = _sun_truth(ds.centers, normals[name])
        clear = margin > 1e-6  # not on the edge of a lit patch, where the opening's edge passes the ray
        assert np.allclose(v[clear], truth[clear], rtol=1e-9, atol=0), name
        if name != "wall_y0":  # the y = 0 wall has no lit patch
            assert (truth[clear] > 0).sum() >= 12, name  # the lit patch is there, and read
    # The vertices this is about: the floor's along x = W and y = W, the y = 0 wall's top row.
    c = rep.discs[0].centers
    edge = (np.abs(c[:, 0] - W) < 1e-9) | (np.abs(c[:, 1] - W) < 1e-9)
    assert edge.sum() == 41 and np.all(rep.values[0][edge] == 0)
    top = np.abs(rep.discs[2].centers[:, 2] - H) < 1e-9
    assert top.sum() == 21 and np.all(rep.values[2][top] == 0)


def _floor_texels(floor, res):
    """Lightmap texel discs of the floor mesh, its UVs the floor's (x, y) over W x 0.95: the texels past the
    island's edge (centres outside it) are sampled on that edge, on the walls' contact lines."""
    from detp_bake.detp_addon.texels import texel_discs

    tri = np.concatenate([floor.corner_verts.reshape(-1, 4)[:, [0, 1, 2]], floor.corner_verts.reshape(-1, 4)[:, [0, 2, 3]]])
    pos = floor.positions[tri]
    return texel_discs("floor", pos, np.tile([0, 0, 1.0], (len(tri), 3, 1)), pos[:, :, :2] * (0.95 / W),
                       np.zeros((len(tri), 3)), res, res, tri_verts=tri).discs


OUTSIDE = np.array([W + 1.0, 1.0, 2.5])  # a lamp outside the room, beyond its x = W wall, above its ceiling


def _lamp_truth(P, normal, pos, power, cone=None):
    """E / pi at P from a point lamp at ``pos`` above the ceiling: lit where the segment to it crosses the
    ceiling's plane inside the opening (see _sun_truth). ``cone`` (axis, cos of half-angle): a spot's."""
    w = pos - P
    t = (H - P[:, 2]) / w[:, 2]
    q = P[:, :2] + t[:, None] * w[:, :2]
    (lx, ly), (hx, hy) = OPEN
    lit = (q[:, 0] > lx) & (q[:, 0] < hx) & (q[:, 1] > ly) & (q[:, 1] < hy)
    d = np.linalg.norm(w, axis=1)
    E = power / (4 * math.pi) * np.maximum(w @ normal, 0.0) / d ** 3
    if cone is not None:
        lit &= (-(w / d[:, None]) @ cone[0]) > cone[1]
    return E * lit / math.pi


@pytest.mark.parametrize("light", ["sun", "point", "spot", "area"])
@pytest.mark.parametrize("target", ["vertices", "texels"])
def test_lamps_outside_a_room_do_not_reach_its_floor(light, target):
    """Each shadow-rayed light kind outside the room of the test above, vertices and lightmap texels of its
    floor. The sun is the one above; the lamps stand beyond the x = W wall, where no floor point sees them
    (the segment to them meets the ceiling outside the opening, or the wall): the floor reads exactly 0,
    and today's retry let the floor's row on x = W (vertices, and texels sampled on that edge) see them."""
    parts, tris = room(0.0, W, H, 20, 0.0, OPEN)
    floor = parts["floor"]
    target_ds = floor if target == "vertices" else _floor_texels(floor, 32)
    P = 40.0
    axis = (np.array([1.0, 1.0, 1.0]) - OUTSIDE) / np.linalg.norm(np.array([1.0, 1.0, 1.0]) - OUTSIDE)
    lamp = {
        "sun": SunLight(-TO_SUN, np.full(3, STRENGTH)),
        "point": PointLight(OUTSIDE, np.full(3, P)),
        "spot": SpotLight(OUTSIDE, axis, np.full(3, P), spot_size=math.radians(150), blend=0.0),
        "area": AreaLight(OUTSIDE, np.array([0, 0.1, 0]), np.cross(axis, [0, 0.1, 0]), axis, np.full(3, P)),
    }[light]
    rep = bake(_scene(tris, [lamp]), [target_ds],
               BakeSettings(photons=2_000, backend="CPU", direct="shadow_rays", max_bounces=0, radius=0.1))
    c, v = rep.discs[0].centers, rep.values[0][:, 0]
    if light == "sun":
        truth, margin = _sun_truth(c, np.array([0, 0, 1.0]))
        assert np.allclose(v[margin > 1e-6], truth[margin > 1e-6], rtol=1e-9, atol=0)
        assert (truth[margin > 1e-6] > 0).sum() >= 12
    else:
        assert np.all(_lamp_truth(c, np.array([0, 0, 1.0]), OUTSIDE, P) == 0)  # the closed form: dark
        assert np.all(v == 0)
    edge = np.abs(c[:, 0] - W) < 1e-9
    assert edge.sum() >= 21 and np.all(v[edge] == 0)
