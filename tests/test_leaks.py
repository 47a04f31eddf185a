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
    x, y) cuts a hole in the ceiling. Walls and ceiling have an outer face ``thick`` out (none for 0: a
    room of planes), the ceiling's covering the walls' tops, and the opening then has four sides; the
    floor is a plane, with nothing under it.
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
    if thick > 0:
        T, S = thick, W + 2 * thick
        b = o - T * X - T * Y
        outer = [  # facing out
            (b, H * Z, S * Y), (b + S * X, S * Y, H * Z), (b, S * X, H * Z), (b + S * Y, H * Z, S * X),
        ]
        for org, u, v in outer:
            tris.append(mesh_from("outer", *grid(org, u, v, 1, 1), albedo)[1])
        # The ceiling's top (facing up), over the walls' tops: a 3 x 3 grid of rectangles around the opening.
        (lx, ly), (hx, hy) = opening if opening is not None else ((W / 3, W / 3), (2 * W / 3, 2 * W / 3))
        xs, ys = x0 + np.array([-T, lx, hx, W + T]), np.array([-T, ly, hy, W + T])
        X2, Y2 = np.meshgrid(xs, ys, indexing="ij")
        P = np.column_stack([X2.ravel(), Y2.ravel(), np.full(16, H + T)])
        idx = np.arange(16).reshape(4, 4)
        quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
        if opening is not None:
            quads = np.delete(quads, 4, axis=0)  # the middle one
            lo = o + np.array([lx, ly, H])
            for org, u, v in ((lo, T * Z, (hx - lx) * X), (lo, (hy - ly) * Y, T * Z),
                              (lo + (hy - ly) * Y, (hx - lx) * X, T * Z), (lo + (hx - lx) * X, T * Z, (hy - ly) * Y)):
                tris.append(mesh_from("side", *grid(org, u, v, 1, 1), albedo)[1])  # the opening's sides
        tris.append(mesh_from("roof", P, quads, albedo)[1])
    return parts, np.concatenate(tris)


def _scene(tris, lights, albedo=0.0):
    T = len(tris)
    return Scene(tris, np.full((T, 3), albedo), np.zeros((T, 3)), lights=lights)


# The sunlit room: 2 m x 2 m x 1.5 m, a 0.6 m opening in the ceiling, a sun at 60 degrees elevation.
W, H, OPEN = 2.0, 1.5, ((0.4, 0.5), (1.0, 1.1))
ELEV, AZIM, STRENGTH = math.radians(60.0), math.radians(30.0), 3.0
TO_SUN = np.array([math.cos(ELEV) * math.cos(AZIM), math.cos(ELEV) * math.sin(AZIM), math.sin(ELEV)])


def _sun_truth(P, normal, thick=0.0):
    """E / pi of the sun at points P facing ``normal``: lit where the ray to the sun leaves through the
    opening (crossing its bottom, z = H, and top, z = H + thick, inside it). The room is convex, so a ray
    from inside (or from its boundary, as the limit from inside) that passes the opening stays inside the
    room until then; any other ray meets a wall or the ceiling first. Returns (E / pi, the distance of
    the crossings from the opening's edges)."""
    (lx, ly), (hx, hy) = OPEN
    lit, margin = np.ones(len(P), bool), np.full(len(P), np.inf)
    for z in (H, H + thick):
        t = (z - P[:, 2]) / TO_SUN[2]
        q = P[:, :2] + t[:, None] * TO_SUN[:2]
        lit &= (q[:, 0] > lx) & (q[:, 0] < hx) & (q[:, 1] > ly) & (q[:, 1] < hy)
        margin = np.minimum(margin, np.abs(np.minimum.reduce([q[:, 0] - lx, hx - q[:, 0], q[:, 1] - ly, hy - q[:, 1]])))
    return STRENGTH * max(float(normal @ TO_SUN), 0.0) * lit / math.pi, margin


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
    uv = (pos[:, :, :2] - floor.positions[:, :2].min(axis=0)) * (0.95 / W)
    return texel_discs("floor", pos, np.tile([0, 0, 1.0], (len(tri), 3, 1)), uv,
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


def _far_from_light(centers, t1, t2, r, lit):
    """Points whose disc of radius r (in the plane spanned by t1, t2), grown by 5%, holds no lit point
    (``lit(points)`` > 0), on a polar grid of 12 x 48 points per disc."""
    rad = 1.05 * r * np.sqrt((np.arange(12) + 1.0) / 12)
    ang = np.arange(48) * (2 * math.pi / 48)
    a, b = (rad[:, None] * np.cos(ang)).ravel(), (rad[:, None] * np.sin(ang)).ravel()
    pts = centers[:, None, :] + a[None, :, None] * t1 + b[None, :, None] * t2
    return ~(lit(pts.reshape(-1, 3)).reshape(len(centers), -1) > 0).any(axis=1)


def test_sunlit_room_by_photons_reads_no_sun_from_outside():
    """The sunlit room, walls and ceiling 1 cm thick, direct light by photons, no bounces: only the sun's
    first segments count, and inside the room those end on the patches the opening lights (on the floor
    and the x = 0 wall).
    Sun photons that miss the room fly on past it (kept as long segments) and cross the floor's and the
    x = 0 wall's planes outside it. A disc farther than its radius from a lit patch reads exactly 0. At the
    floor's and the wall's corners two walls (or a wall and the ceiling) meet under the disc, and it takes
    both of them cut off: one chord leaves the quarter beyond the other, where the sun shines."""
    thick = 0.01
    parts, tris = room(0.0, W, H, 20, thick, OPEN, bake_names=("floor", "wall_x0"))
    sun = SunLight(-TO_SUN, np.full(3, STRENGTH))
    r = 0.15
    rep = bake(_scene(tris, [sun]), [parts["floor"], parts["wall_x0"]],
               BakeSettings(photons=200_000, backend="CPU", direct="photons", max_bounces=0, radius=r,
                            recentre=False))
    X, Y, Z = np.eye(3)
    for k, (normal, t1, t2) in enumerate(((Z, X, Y), (X, Y, Z))):
        c, v = rep.discs[k].centers, rep.values[k][:, 0]
        far = _far_from_light(c, t1, t2, r, lambda p: _sun_truth(p, normal, thick)[0])
        corner = np.sum(np.minimum(c - 0.0, np.array([W, W, H]) - c) < r, axis=1) >= 3  # two walls and a plane
        assert (far & corner).sum() >= 3 * 4, k
        assert np.all(v[far] == 0), (k, np.count_nonzero(v[far]), v[far].max())
    # The floor's lit patch is read: its closed form, the sun's E / pi, within the noise of ~5,000 crossings.
    # These vertices stand on the x = 0 wall (the patch runs on up it), their discs cut in half, all of the
    # half inside the patch; without recentring (which extrapolates the patch's edge, 0.1 m on, to the
    # centre) the value is the mean over the counted half: it checks that half's area.
    c, v = rep.discs[0].centers, rep.values[0][:, 0]
    off = -H / TO_SUN[2] * TO_SUN[:2]  # the opening's light on the floor: the opening moved along the sun
    lo, hi = np.array(OPEN[0]) + off, np.array(OPEN[1]) + off
    inner = np.all((c[:, :2] > lo + r) & (c[:, :2] < hi - r), axis=1)
    assert inner.sum() >= 3
    assert np.mean(v[inner]) == pytest.approx(STRENGTH * TO_SUN[2] / math.pi, rel=0.05)


def test_dark_room_behind_a_thin_wall_is_exactly_dark():
    """Two closed rooms of planes sharing a 1 cm wall (x = W and x = W + 0.01), a point light in the first,
    grey surfaces, 4 bounces, direct light by shadow rays (the extension's defaults), the automatic
    radius (about 0.2 m here, 20 times the wall): every vertex of the second room, and every texel of
    its floor's lightmap, reads exactly 0. Its
    discs near the shared wall reach through it, and at its corners and next to them they need two cuts:
    the side wall or floor through the vertex, and the shared wall."""
    names = ("floor", "ceiling", "wall_x0", "wall_x1", "wall_y0", "wall_y1")
    lit, tris_a = room(0.0, W, H, 20, 0.0, albedo=0.5, bake_names=("floor",))
    dark, tris_b = room(W + 0.01, W, H, 20, 0.0, albedo=0.5, bake_names=names)
    scene = _scene(np.concatenate([tris_a, tris_b]), [PointLight(np.array([1.0, 1.0, 1.0]), np.full(3, 100.0))],
                   albedo=0.5)
    texels = _floor_texels(dark["floor"], 32)  # the dark floor's lightmap too (texels on its edges included)
    rep = bake(scene, [lit["floor"]] + [dark[k] for k in names] + [texels],
               BakeSettings(photons=100_000, backend="CPU", direct="shadow_rays", max_bounces=4))
    assert rep.values[0].mean() > 0.5  # the lit room is lit
    for k, name in enumerate(names + ("floor texels",)):
        v = rep.values[k + 1]
        assert np.all(v == 0), (name, np.count_nonzero(v.any(axis=1)), v.max())


def test_gpu_compute_counts_every_chord_as_the_reference():
    """Discs cut by up to three chords each (random, some unused): the GPU's compute mode counts the pairs
    the float64 reference counts, within the float32 ambiguity band of test_gpu_estimate (each chord's
    comparison has the radius test's error bound there)."""
    from test_gpu_estimate import check, reach_clip_scene, unit
    from detp_bake.gpu import context as gpu_context
    from detp_bake.gpu import estimate as gpu_estimate

    try:
        gpu_context.GPUContext.get()
    except gpu_context.GPUUnavailable as e:
        pytest.skip(f"no GL 4.3 EGL context: {e}")
    rng = np.random.default_rng(5)
    args, _, _ = reach_clip_scene(rng)
    n, r = args[5], args[6]
    M = len(r)
    u = unit(rng.normal(size=(M, 3, 3)))
    u = unit(u - np.einsum("mkj,mj->mk", u, n)[..., None] * n[:, None])
    D = np.where(rng.random((M, 3)) < 0.7, rng.uniform(0.0, 1.0, (M, 3)) * r[:, None], 1e30)
    clip = np.concatenate([u, D[..., None]], axis=2)
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="compute", clip=clip)
    tight, loose, brute = check(g, *args, clip=clip)
    one = check(gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="compute", clip=clip[:, :1]), *args,
                clip=clip[:, :1])[2]
    assert (brute < one - 1e-9).sum() > 20  # the second and third chords cut what the first kept
    np.testing.assert_allclose(estimate_flux(*args, clip=clip), brute, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(estimate_flux(*args, clip=clip, backend="cpu"), brute, rtol=1e-12, atol=1e-12)


def estimate_flux(*args, clip=None, backend="brute"):
    from detp_bake.detp_addon.estimate import disc_flux

    return disc_flux(*args, backend=backend, clip=clip)


def _walls_case(rng, nwalls, through):
    """A disc of radius 1 at the origin, facing +z, and ``nwalls`` vertical walls (20 m squares) around it:
    ``through`` of them through the centre, the others at a distance in [0.05, 0.97] (the centre on
    their u <= D side). Returns (triangles, face normals, wall (u, D) rows, inward)."""
    ang = rng.uniform(0, 2 * math.pi, nwalls)
    if through == 2:  # two walls through a corner vertex: their normals at least 60 degrees apart
        ang[1] = ang[0] + rng.uniform(math.radians(60), math.radians(150)) * rng.choice([-1, 1])
    u = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(nwalls)])
    D = np.where(np.arange(nwalls) < through, 0.0, rng.uniform(0.05, 0.97, nwalls))
    tris = []
    for k in range(nwalls):
        a = np.cross(u[k], [0, 0, 1.0]) * 10.0
        p0 = D[k] * u[k]
        q = [p0 - a + [0, 0, -5], p0 + a + [0, 0, -5], p0 + a + [0, 0, 5], p0 - a + [0, 0, 5]]
        tris += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
    tris = np.array(tris, float)
    fn = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    inward = -u[:through].sum(axis=0) if through else np.zeros(3)
    return tris, fn, np.column_stack([u, D]), inward


def _counted(p, clip, r):
    """The estimator's clip predicate at in-plane points p (from the centre) of one disc."""
    from detp_bake.detp_addon.estimate import crossing_mask

    o = p + np.array([0, 0, 1.0])
    dn = np.tile([0, 0, -1.0], (len(p), 1))
    return crossing_mask(o, dn, 2.0, np.zeros(3), np.array([0, 0, 1.0]), r, clip=clip[None])


def test_corner_clipping_is_exact_against_visibility_from_the_centre():
    """Random plane walls around a disc, 1 to 4 of them, none, one or two through its centre (a vertex at
    the foot of a wall, or in a corner), 264 cases: a crossing point is counted iff it is within r and
    visible from the centre, seen from the disc's own side (the brute-force predicate: a ray to the point
    from the centre nudged 1e-3 into its own faces, that nothing stops). Points within 2e-3 of a wall
    are left out (the nudge, float32 hits). Without the check of the region's corners (clipping.py) 18 of 400
    such cases leaked (here case 17 fails), a wall that meets another at a small angle slipping between
    the probes.

    The area the estimate divides by is the counted area, and the centroid recentring uses is the
    counted region's, in the first 22 cases: midpoint quadrature on a 700 x 700 grid (h = 0.003), whose
    error on a curved boundary is a lattice-count error of about (r / h)^(2/3) cells, ~4e-4 here:
    within 1e-3."""
    from detp_bake.detp_addon.clipping import centroid_offsets, clip_discs
    from detp_bake.detp_addon.photons import EmbreeTracer

    rng = np.random.default_rng(11)
    h = 2.0 / 700
    g = (np.arange(700) + 0.5) * h - 1.0
    GX, GY = np.meshgrid(g, g, indexing="ij")
    grid_pts = np.column_stack([GX.ravel(), GY.ravel(), np.zeros(GX.size)])
    combos = [(nw, th) for nw in (1, 2, 3, 4) for th in (0, 1, 2) if th <= nw]
    for case in range(24 * len(combos)):
        nwalls, through = combos[case % len(combos)]
        tris, fn, walls, inward = _walls_case(rng, nwalls, through)
        tracer = EmbreeTracer(Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3))))
        clip, rad, area = clip_discs(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.ones(1), None,
                                     tracer.intersect, fn, inward[None] if through else None)
        assert rad[0] == 1.0, case  # every wall found: no fallback shrink
        p = np.column_stack([rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)])
        dist_wall = np.abs(p @ walls[:, :3].T - walls[:, 3]).min(axis=1)
        p = p[(dist_wall > 2e-3) & (np.abs(np.linalg.norm(p, axis=1) - 1) > 1e-4)]
        o = 1e-3 * inward / max(np.linalg.norm(inward), 1e-300)
        w = p - o
        L = np.linalg.norm(w, axis=1)
        t, prim = tracer.intersect(np.broadcast_to(o, p.shape).copy(), w / L[:, None])
        visible = (np.linalg.norm(p, axis=1) <= 1.0) & ((prim < 0) | (t >= L))
        counted = _counted(p, clip[0], 1.0)
        assert np.array_equal(counted, visible), (case, nwalls, through, int((counted != visible).sum()))
        if case < len(combos) * 2:
            inside = _counted(grid_pts, clip[0], 1.0)
            quad = inside.sum() * h * h
            assert abs(quad - area[0]) < 1e-3, (nwalls, through, quad, area[0])
            cen = grid_pts[inside].mean(axis=0)
            off = centroid_offsets(clip, rad, np.array([[0, 0, 1.0]]))[0]
            assert np.abs(cen - off).max() < 1e-3, (nwalls, through, cen, off)
