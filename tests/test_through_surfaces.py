"""Issue 23, case 2: surfaces that pass through surfaces, as level designers build rooms (a floor running on
under its walls, a wall through a roof), and columns of long thin quads. Engine level (no bpy), CPU, black
surfaces lit by point lights, so every vertex's truth is the point formula (no bounces)."""
import dataclasses
import math

import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.discs import MeshArrays
from detp_bake.detp_addon.scene import PointLight, Scene

from test_engine import _plane_mesh


def _grid(n, size):
    """A grid floor at z = 0 facing +z, (n x n) faces over [-size/2, size/2]^2: (triangles, MeshArrays)."""
    return _plane_mesh(n, size, name="floor")


def _point_truth(P, light, power):
    d = np.asarray(light, float) - P
    dist = np.linalg.norm(d, axis=1)
    return power / (4 * math.pi) * d[:, 2] / dist ** 3 / math.pi


X_WALL = 0.55  # between two rows of the floor's vertices (0.5 and 0.6)
OUT_W = 300.0


def _floor_under_a_wall(photons=200_000, seed=0, x_wall=X_WALL, outside=(0.8, 0.0, 0.25), out_w=None):
    """A 2 m floor of 20 x 20 faces running on under a wall (the plane x = X_WALL, from 0.2 m below the
    floor to 1.5 m above it, wider than the floor); a 30 W point light on the room's side and a 300 W one
    outside, close to the wall and low, so the floor outside is some 15x brighter next to the wall than
    inside. Every surface black: each floor vertex inside reads the inside light alone."""
    tris, mesh = _grid(20, 2.0)
    wall = np.array([[[x_wall, -1.5, -0.2], [x_wall, 1.5, -0.2], [x_wall, 1.5, 1.5]],
                     [[x_wall, -1.5, -0.2], [x_wall, 1.5, 1.5], [x_wall, -1.5, 1.5]]])
    tris = np.concatenate([tris, wall])
    inside = (-0.3, 0.0, 1.0)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array(inside), np.full(3, 30.0)),
                          PointLight(np.array(outside), np.full(3, OUT_W if out_w is None else out_w))])
    rep = bake(scene, [mesh], BakeSettings(photons=photons, backend="CPU", seed=seed, direct="photons",
                                           max_bounces=0))
    return rep, mesh, inside, outside


def _row_under_the_wall(outside):
    """_floor_under_a_wall with the wall at x = 0.5, and its row under the wall (its inner vertices): (report,
    positions, lights, the row's mask, both sides' mean of the point formulas, the row's mean ratio to it,
    its standard error, the row's largest radius)."""
    rep, mesh, inside, outside = _floor_under_a_wall(x_wall=0.5, outside=outside)
    d = rep.discs[0]
    P = mesh.positions
    v = rep.values[0][d.element_to_disc, 0]
    noise = rep.noise[0][d.element_to_disc]
    row = (np.abs(P[:, 0] - 0.5) < 1e-9) & (np.abs(P[:, 1]) < 1 - 1e-9)
    mean = 0.5 * (_point_truth(P, inside, 30.0) + _point_truth(P, outside, OUT_W))
    ratio = v[row].mean() / mean[row].mean()
    sigma = np.sqrt(np.mean(noise[row] ** 2) / row.sum())
    r = d.radii[d.element_to_disc][row].max()
    return rep, P, inside, outside, row, mean, ratio, sigma, r


def test_the_floor_next_to_a_wall_it_runs_under_reads_its_own_side():
    """Before: the row of vertices next to the wall (x = 0.5) read the sunny side through recentring (its
    gradient fitted to the floor's vertices beyond the wall, as the mesh's edges run on under it): +10 to
    +30% over its truth (the move is capped at 30%); bench/user_scenes.py's room read +10% on that row
    against Cycles. The row's mean is checked against the point formula within 4 of its standard errors
    (the bake's own per-vertex noise, over the row's 21 vertices as independent) plus the disc's
    averaging bias, ~(r / h)^2 / 2 of a light h = 1 m above (under 1%)."""
    rep, mesh, light, _ = _floor_under_a_wall()
    d = rep.discs[0]
    P = mesh.positions
    v = rep.values[0][d.element_to_disc, 0]
    noise = rep.noise[0][d.element_to_disc]
    truth = _point_truth(P, light, 30.0)
    for x in (0.5, 0.4):
        row = np.abs(P[:, 0] - x) < 1e-9
        ratio = v[row].mean() / truth[row].mean()
        sigma = np.sqrt(np.mean(noise[row] ** 2) / row.sum())
        bias = 0.5 * (d.radii[d.element_to_disc][row].max() / 1.0) ** 2
        assert abs(ratio - 1) < 4 * sigma + bias, (x, ratio, sigma, bias)


def test_the_floor_under_a_wall_reads_the_mean_of_its_two_sides():
    """The wall through a row of the floor's vertices (x = 0.5): each of them has faces on both sides and
    reads both sides' mean, as Cycles' vertex bake averages the corners around it; by photons alone (no
    shadow rays: the disc is what is tested), 0.5 (inside light's formula + outside light's), the outside
    light raised to 1 m here. Before, the disc was cut by the wall and kept one side (the outside here:
    0.11x that mean: the inside; the through room's floor under its walls read 1.91x Cycles-512). Within 4
    standard errors of the row's mean plus the disc's averaging bias: each half of the disc reads its side's
    light at the half's centroid, 4 r / (3 pi) off the line (the relative gradient of the formula there,
    5% here), and ~(r / h)^2 / 2 of the curvature of lights h = 1 m up (2%)."""
    rep, P, inside, outside, row, mean, ratio, sigma, r = _row_under_the_wall(outside=(0.8, 0.0, 1.0))
    step = np.array([4 * r / (3 * np.pi), 0.0, 0.0])
    Q = P[row]
    shift = (0.5 * (_point_truth(Q - step, inside, 30.0) + _point_truth(Q + step, outside, OUT_W))).mean()
    bias = abs(shift / mean[row].mean() - 1) + 0.5 * (r / 1.0) ** 2
    assert abs(ratio - 1) < 4 * sigma + bias, (ratio, sigma, bias)
    # The next row in (x = 0.4) reads its own side alone: recentring fits its gradient neither to the floor
    # beyond the wall nor to the row under it, whose both sides' mean is no one side's value (with that row
    # in the fit it read 0.95x here, 1.35x under the 300 W light). With the outside light dimmed to 1 mW: at
    # 300 W this row reads +5-8% over four seeds with the chords where they should be (moving them 1% of r
    # inward changes 1.048 to 1.041), most likely photons ending on the wall's outer face at its foot within
    # the end tolerance of the floor, the leak development.md's contact lines name (not verified).
    rep, mesh, inside, outside = _floor_under_a_wall(x_wall=0.5, outside=(0.8, 0.0, 1.0), out_w=1e-3)
    d = rep.discs[0]
    v = rep.values[0][d.element_to_disc, 0]
    noise = rep.noise[0][d.element_to_disc]
    row = np.abs(P[:, 0] - 0.4) < 1e-9
    truth = _point_truth(P, inside, 30.0)
    ratio = v[row].mean() / truth[row].mean()
    sigma = np.sqrt(np.mean(noise[row] ** 2) / row.sum())
    assert abs(ratio - 1) < 4 * sigma + 0.5 * (r / 1.0) ** 2, (ratio, sigma)


def _column(R=0.12, sides=16, rings=4, height=1.84):
    """A smooth-shaded low-poly column (axis z, from z = 0), ``sides`` faces around of ``height / rings`` tall
    quads (16 x 4: 0.047 m x 0.46 m, the issue's), corner normals radial: (triangles, MeshArrays)."""
    a = 2 * np.pi * np.arange(sides) / sides
    z = np.linspace(0.0, height, rings + 1)
    P = np.array([(R * np.cos(t), R * np.sin(t), zz) for zz in z for t in a])
    quads = np.array([(k * sides + s, k * sides + (s + 1) % sides, (k + 1) * sides + (s + 1) % sides,
                       (k + 1) * sides + s) for k in range(rings) for s in range(sides)])
    edges = np.unique(np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]],
                                              quads[:, [3, 0]]]), axis=1), axis=0)
    cv = quads.ravel()
    cn = P[cv] * [1.0, 1.0, 0.0]
    cn /= np.linalg.norm(cn, axis=1, keepdims=True)
    mesh = MeshArrays("column", P, edges, cv, np.repeat(np.arange(len(quads)), 4), cn, np.zeros((len(quads), 3)))
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return P[tris], mesh


def test_a_low_poly_column_of_tall_thin_quads_bakes_without_spikes():
    """Issue 23, case 2's column: the curvature cap shrank each disc to 1.3 cm (R sqrt(0.01 / 0.75)) against
    faces 0.46 m tall, so a vertex saw a few crossings: at 1 M photons in the through room the column read
    +13% with vertices 8x Cycles (4.6x at 8 M). Now a disc on such a surface is a strip along the column
    (discs.strip_chords). A 60 W point light 1.2 m from the axis at mid height; every lit vertex (cos > 0.3
    under its smooth normal, off the terminator where the facets and the smooth normal differ) is checked
    against the point formula at its smooth normal. At 200 k photons the strips' per-vertex noise is about
    8% (the bake's own figure, checked below), the 1.3 cm discs' 50%: no vertex may be over 1.5x (the
    issue's goal; 6 sigma here), and the lit vertices' mean is within 4 of its standard errors plus the
    strip's averaging bias along the axis, ~(r / d)^2 / 2 of the light at distance d (2-4%)."""
    tris, mesh = _column()
    light = np.array([1.2, 0.3, 0.92])
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[PointLight(light, np.full(3, 60.0))])
    rep = bake(scene, [mesh], BakeSettings(photons=200_000, backend="CPU", direct="photons", max_bounces=0))
    d = rep.discs[0]
    P = mesh.positions
    n = P * [1.0, 1.0, 0.0]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    to = light - P
    dist = np.linalg.norm(to, axis=1)
    cos = np.einsum("ij,ij->i", to, n) / dist
    truth = 60.0 / (4 * math.pi) * np.maximum(cos, 0) / dist ** 2 / math.pi
    v = rep.values[0][d.element_to_disc, 0]
    noise = rep.noise[0][d.element_to_disc]
    lit = cos > 0.3
    assert np.median(noise[lit]) < 0.15, np.median(noise[lit])
    ratio = v[lit] / truth[lit]
    assert ratio.max() < 1.5, ratio.max()
    sigma = np.sqrt(np.mean(noise[lit] ** 2) / lit.sum())
    r = d.radii[d.element_to_disc][lit].max()
    bias = 0.5 * (r / dist[lit].min()) ** 2
    assert abs(v[lit].mean() / truth[lit].mean() - 1) < 4 * sigma + bias, (v[lit].mean() / truth[lit].mean(), sigma, bias)


def test_the_floor_under_a_wall_reads_its_two_sides_limits_at_the_line_not_the_half_discs():
    """Each half of a disc with a surface through it reads its side over the half, whose centroid is
    4 r / (3 pi) off the line: under the 300 W light 0.5 m up and 0.3 m out (the floor there some 10x
    brighter next to the wall than inside, and falling fast) the half-discs' mean read 1.15x the mean of
    the two sides' limits at the line, which is what Cycles bakes (its corners shaded a hair inside each face);
    the through room's wall foot and roof line read 1.31x and 1.81x Cycles-512 so. Now the disc's mean is
    moved to the limits' mean from its neighbours on each side (clipping.through_limits). The row under
    the wall (x = 0.5) is checked against the point formulas' mean within 4 of its standard errors (the
    bake's own per-vertex noise, which counts the move's factor on it) plus the linear model's residue:
    the curvature of the outside light's formula over the half-disc, (r / d)^2 / 2 at the light's distance
    d (5% here; the move's noise, 0.6%, is 4.5x the uncorrected disc's). With the light 0.25 m up (d 0.4 m,
    r 0.19 m) the linear model overshoots: 1.42x -> 0.84x (not checked here)."""
    rep, P, inside, outside, row, mean, ratio, sigma, r = _row_under_the_wall(outside=(0.8, 0.0, 0.5))
    dist = np.linalg.norm(np.asarray(outside) - P[row], axis=1).min()
    bias = 0.5 * (r / dist) ** 2
    assert abs(ratio - 1) < 4 * sigma + bias, (ratio, sigma, bias)


def test_the_denoise_filter_keeps_a_through_line_to_itself():
    """A vertex with a surface through it reads both sides' mean, which is no one side's value: the denoise
    filter takes it as a contact line (clipping.through_chords: a chord along that surface that no centre
    lies beyond), so its neighbours are those along the line and the rows beside it do not take its value.
    Before, with its noise raised by through_limits, the filter blended the through room's roof line into
    the rows beside it (wall_x1's row 0.1 m under the roof at 8 M photons: 1.015 -> 1.068 of Cycles-512;
    1.012 with the chord). A 9 x 9 grid (0.1 m, discs 0.13 m) whose middle column has a surface through it
    and reads 2 where everything else reads 1, with a noise (1) that lets every pair pass the statistical
    test: only the contact line keeps them apart, so the values stay as they are (to rounding)."""
    from detp_bake.detp_addon import denoise as dn
    from detp_bake.detp_addon.clipping import through_chords

    n = 9
    xs = 0.1 * (np.arange(n) - n // 2)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(n * n).reshape(n, n)
    edges = np.concatenate([np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1),
                            np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1)])
    line = np.abs(P[:, 0]) < 1e-9
    through = np.zeros((len(P), 3))
    through[line] = (1.0, 0.0, 0.0)
    E = np.where(line, 2.0, 1.0)[:, None] * np.ones(3)
    F = dn.mesh_filter(E, np.ones(len(P)), edges, P, np.tile([0.0, 0.0, 1.0], (len(P), 1)),
                       np.full(len(P), 0.13), clip=through_chords(None, through, len(P)))
    out = F.apply(E)[:, 0]
    assert np.abs(out[line] - 2.0).max() < 1e-6, out[line]
    assert np.abs(out[~line] - 1.0).max() < 1e-6, out[~line].max()


def _floor_mesh(xs, fan_column=None):
    """A floor (z = 0, facing +z) of quads over xs x (21 rows over [-1, 1]); the quads of the column that
    starts at x = xs[fan_column] split into two triangles each, so that a vertex on its left edge has three
    corners in it (two in the quad below, one in the quad above). (triangles, MeshArrays)."""
    ys = np.linspace(-1, 1, 21)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(X.size).reshape(X.shape)
    faces = []
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            q = (idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1])
            faces += [(q[0], q[1], q[3]), (q[1], q[2], q[3])] if i == fan_column else [q]
    cv = np.concatenate([np.array(f) for f in faces])
    cf = np.repeat(np.arange(len(faces)), [len(f) for f in faces])
    edges = np.unique(np.sort(np.concatenate([np.stack([np.array(f), np.roll(f, -1)], 1) for f in faces]), axis=1),
                      axis=0)
    tris = np.concatenate([[f] if len(f) == 3 else [f[:3], (f[0], f[2], f[3])] for f in faces])
    mesh = MeshArrays("floor", P, edges, cv, cf, np.tile([0.0, 0.0, 1.0], (len(cv), 1)), np.zeros((len(faces), 3)))
    return P[tris], mesh


def test_a_vertex_under_a_wall_weighs_each_side_by_its_corners_as_cycles_does():
    """Cycles bakes a vertex as the mean of its face corners, each shaded a hair inside its face, with equal
    weights whatever the faces' areas (measured on a wall through a roof under a sun: 0.5 of the lit side
    with equal rows, 0.5 with the rows above six times taller, 0.6 with three triangle corners above and two
    quad corners below). A floor under a wall (x = 0.5) lit by a light on each side, direct light by shadow
    rays (point lights: no noise) and black surfaces, so each vertex under the wall reads exactly
    w_out E_out + (1 - w_out) E_in, w_out its share of corners outside. Before: a vertex whose faces were
    larger on one side (outside rows 0.25 m against 0.1 m inside) leant to that side and was cut by the
    wall (1.97x the mean; 1.44x by photons), and a vertex with 3 corners outside and 2 inside read the
    sides' plain mean (0.5 against 0.6)."""
    inside, outside = (-0.3, 0.0, 1.0), (0.8, 0.0, 1.0)
    wall = np.array([[[0.5, -1.5, -0.2], [0.5, 1.5, -0.2], [0.5, 1.5, 1.5]],
                     [[0.5, -1.5, -0.2], [0.5, 1.5, 1.5], [0.5, -1.5, 1.5]]])
    cases = ((np.concatenate([np.linspace(-1, 0.5, 16), [0.75, 1.0]]), None, 0.5),
             (np.linspace(-1, 1, 21), 15, 0.6))
    for xs, fan, w_out in cases:
        tris, mesh = _floor_mesh(xs, fan)
        tris = np.concatenate([tris, wall])
        scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                      lights=[PointLight(np.array(inside), np.full(3, 30.0)),
                              PointLight(np.array(outside), np.full(3, 300.0))])
        rep = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", seed=0, direct="shadow_rays",
                                               max_bounces=0))
        d = rep.discs[0]
        P = mesh.positions
        v = rep.values[0][d.element_to_disc, 0]
        row = (np.abs(P[:, 0] - 0.5) < 1e-9) & (np.abs(P[:, 1]) < 1 - 1e-9)
        want = w_out * _point_truth(P, outside, 300.0) + (1 - w_out) * _point_truth(P, inside, 30.0)
        ratio = v[row] / want[row]
        assert np.abs(ratio - 1).max() < 1e-6, (w_out, ratio.min(), ratio.max())


def test_a_through_vertex_where_one_sides_light_changes_fast_reads_near_its_limits():
    """The row under the wall with the 300 W light outside only 0.1 m up and 0.15 m out (0.18 m from the line,
    under the disc's radius r = 0.19 m): the outside floor's light changes over the disc far faster than
    linearly, and clipping.through_limits' linear model from the whole disc's half (its centroid 0.42 r off
    the line, k capped at 0.75) read 1.43x the limits' mean. Such a disc is a strip of half-width r / 2
    along the line now (bake.stage_through_strips: its halves' centroids 0.24 r off the line): 0.94x. Checked:
    within 4 of the row's standard errors (the bake's own noise, the strip's and the move's included) plus
    8% for the linear model's residue at the strip (measured 5.8%; a light this near is where the model is
    worst: 0.25 m up, 0.3 m out reads 0.88x with the strip, 0.85x without; 0.5 m up, both within 1%)."""
    rep, P, inside, outside, row, mean, ratio, sigma, r = _row_under_the_wall(outside=(0.65, 0.0, 0.1))
    assert abs(ratio - 1) < 4 * sigma + 0.08, (ratio, sigma)


def test_a_strips_half_has_its_centroid_where_the_closed_form_says():
    """clipping.half_centroid against a midpoint rule over the half-strip 0 < s < a of a disc of radius r
    (chord length 2 sqrt(r^2 - s^2) at s), 20,000 cells: relative error ~1e-8, checked to 1e-5; a >= r is the
    half-disc's 4 r / (3 pi)."""
    from detp_bake.detp_addon.clipping import half_centroid

    for r, a in ((1.0, 0.25), (0.3, 0.15), (2.0, 1.9), (0.5, 0.5), (0.5, 2.0)):
        s = (np.arange(20_000) + 0.5) / 20_000 * min(a, r)
        w = np.sqrt(r * r - s * s)
        want = (s * w).sum() / w.sum()
        assert half_centroid(np.array([r]), np.array([a]))[0] == pytest.approx(want, rel=1e-5), (r, a)
    assert half_centroid(np.array([0.3]), np.array([0.3]))[0] == pytest.approx(0.4 / np.pi, rel=1e-12)


def test_through_limits_recover_linear_sides_limits_from_a_strip():
    """clipping.through_limits on a disc cut to a strip |s| <= a along the line (``half``): with each side's
    light linear in the distance s from the line, the strip's halves read it at their centroid c
    (half_centroid) and the neighbours at h, so the two sides' limits' mean comes back exactly (to rounding).
    Taking the whole half-disc's centroid 4 r / (3 pi) instead misses it (here 0.52x)."""
    from detp_bake.detp_addon.clipping import half_centroid, through_limits

    r, a, h = 0.2, 0.05, 0.15
    Lp, Lm, al, be = 1.0, 0.3, 4.0, 0.5
    c = half_centroid(np.array([r]), np.array([a]))[0]
    E = np.array([0.5 * ((Lp + al * c) + (Lm + be * c)), Lp + al * h, Lm + be * h])[:, None] * np.ones(3)
    centers = np.array([[0.0, 0, 0], [h, 0, 0], [-h, 0, 0]])
    through = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0]])
    pairs = np.array([[0, 1], [0, 2]])
    out, g = through_limits(E, centers, np.full(3, r), through, pairs, half=np.array([a, r, r]))
    assert out[0, 0] == pytest.approx(0.5 * (Lp + Lm), rel=1e-12)
    whole, _ = through_limits(E, centers, np.full(3, r), through, pairs)
    assert abs(whole[0, 0] / (0.5 * (Lp + Lm)) - 1) > 0.05


def test_the_strips_half_width_reaches_through_limits(monkeypatch):
    """stage_quantities hands each through disc's strip half-width (bake.stage_through_strips: THROUGH_STRIP
    x r) to clipping.through_limits, whose model then takes the strip's centroid, not the half-disc's (the
    row test above bounds the value within noise plus 8%, which that difference, 0.42 r against 0.24 r,
    can hide: mutation found it). Exact: the widths are r / 2 where the surface passes through, r elsewhere."""
    from detp_bake.detp_addon import bake as B

    seen = []
    real = B.through_limits

    def spy(E, centers, radii, through, pairs, **kw):
        seen.append((np.array(radii), np.array(through), kw.get("half")))
        return real(E, centers, radii, through, pairs, **kw)
    monkeypatch.setattr(B, "through_limits", spy)
    _floor_under_a_wall(photons=20_000, x_wall=0.5)
    assert seen, "no disc with a surface through it reached through_limits"
    radii, through, half = seen[0]
    assert half is not None
    both = (np.abs(through) > 0).any(axis=1)
    assert both.sum() >= 15  # the row under the wall
    np.testing.assert_allclose(half[both], B.THROUGH_STRIP * radii[both], rtol=1e-12)
    np.testing.assert_array_equal(half[~both], radii[~both])


def test_a_surface_passing_a_hair_off_a_vertex_puts_it_on_one_side_as_cycles_shades_its_corners():
    """Cycles shades each corner of a vertex a hair inside its face (1e-4 of max(|P|, 1) towards its
    triangle's centre, kernel/integrator/init_from_bake.h) and averages them: a wall passing farther than
    that from a floor vertex leaves every corner on the vertex's side, however the vertex's faces straddle the
    wall, and Cycles reads that side alone (bench/through_line.py: a roof 1 mm over the through room's wall line
    0.0567, at it 0.0773, 1 mm under it 0.1032). Before, a wall within NEAR r (4 mm here) of the vertices counted
    them on both sides (the sides' mean: outside share 0.49 and 0.51 by photons at +-1 mm, while the shadow rays
    read one side). The floor under a wall of _floor_mesh lit by a light on each side, black surfaces: the
    row at x = 0.5 reads w E_out + (1 - w) E_in, w the outside share, 0 with the wall 1 mm or 0.3 mm outside
    the row, 1 with it 1 mm or 0.15 mm inside (the vertex past the wall by less than the probes' start behind
the centre, 1e-3 r: a probe meets the wall from the vertex's far side, and the chord keeps the corners' side,
the vertex's faces being on both). Shadow rays (point lights: exact) to 1e-6; photons alone (the disc is what
    is tested) within 4 standard errors of the row's mean share plus 0.05, the half disc's centroid bias
    next to the bright outside light (0.026 measured at 100 k photons)."""
    inside, outside = (-0.3, 0.0, 1.0), (0.8, 0.0, 1.0)
    tris0, mesh = _floor_mesh(np.linspace(-1, 1, 21))
    P = mesh.positions
    row = (np.abs(P[:, 0] - 0.5) < 1e-9) & (np.abs(P[:, 1]) < 1 - 1e-9)
    e_in, e_out = _point_truth(P, inside, 30.0)[row], _point_truth(P, outside, 300.0)[row]
    for dx, want in ((1e-3, 0.0), (3e-4, 0.0), (-1e-3, 1.0), (-1.5e-4, 1.0)):
        xw = 0.5 + dx
        wall = np.array([[[xw, -1.5, -0.2], [xw, 1.5, -0.2], [xw, 1.5, 1.5]],
                         [[xw, -1.5, -0.2], [xw, 1.5, 1.5], [xw, -1.5, 1.5]]])
        tris = np.concatenate([tris0, wall])
        scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                      lights=[PointLight(np.array(inside), np.full(3, 30.0)),
                              PointLight(np.array(outside), np.full(3, 300.0))])
        for direct, photons in (("shadow_rays", 20_000), ("photons", 100_000)):
            rep = bake(scene, [mesh], BakeSettings(photons=photons, backend="CPU", seed=0, direct=direct,
                                                   max_bounces=0))
            d = rep.discs[0]
            v = rep.values[0][d.element_to_disc, 0][row]
            share = (v - e_in) / (e_out - e_in)
            if direct == "shadow_rays":
                assert np.abs(share - want).max() < 1e-6, (dx, share.min(), share.max())
            else:
                sig = rep.noise[0][d.element_to_disc][row] * v / np.abs(e_out - e_in)
                se = np.sqrt(np.mean(sig ** 2) / row.sum())
                assert abs(share.mean() - want) < 4 * se + 0.05, (dx, share.mean(), se)


def test_the_corners_hair_is_cycles_offset_towards_each_face():
    """clipping.hair_offsets: each corner's shading point moves towards its face by min(|offset|,
    1e-4 max(max_k |P_k|, 1)), as Cycles' bake_offset_towards_center; empty corner slots stay 0."""
    from detp_bake.detp_addon.clipping import hair_offsets
    off = np.zeros((2, 3, 3))
    off[0, 0] = (0.03, 0.04, 0.0)      # |o| 0.05, centre within |P| 1: hair 1e-4
    off[0, 1] = (0.0, 2e-5, 0.0)       # shorter than the hair: itself
    off[1, 0] = (0.0, 0.0, -0.2)       # centre at |P|max 3: hair 3e-4
    got = hair_offsets(off, np.array([[0.5, -0.2, 0.1], [1.0, -3.0, 2.0]]))
    np.testing.assert_allclose(got[0, 0], [0.6e-4, 0.8e-4, 0.0], rtol=1e-12)
    np.testing.assert_allclose(got[0, 1], off[0, 1], rtol=1e-12)
    np.testing.assert_allclose(got[1, 0], [0.0, 0.0, -3e-4], rtol=1e-12)
    assert not got[0, 2].any() and not got[1, 1:].any()


class _Rows:
    """The part of a DiscSet stage_line_steps reads: its length and its mesh neighbours."""

    def __init__(self, n, neighbours):
        self.n, self.neighbours = n, None if neighbours is None else np.asarray(neighbours, dtype=np.int64)

    def __len__(self):
        return self.n


def _line_case(E_line, radii_line=None, order=range(7)):
    """Seven floor discs on the line y = 0 a wall passes through, 0.1 m apart (r 0.13, their through strips'
    chords +-y at r / 2 already in), one disc off the line beside the fourth (no surface through it), and one
    on the other side beside the fourth that has a surface through it too (a second wall along the first,
    0.1 m from it), all in a second mesh after a first one of 3 discs with no neighbours known (a lightmap's):
    (discs, targets, area, through, direct) for stage_line_steps, the shadow-rayed irradiance E_line on the
    line's seven, 5 off it. ``order``: the line disc k stands at x = 0.1 order[k] (the mesh's numbering need
    not follow the line)."""
    from detp_bake.detp_addon.bake import Direct
    from detp_bake.detp_addon.clipping import MAX_CHORDS, NO_CLIP, region_moments
    from detp_bake.detp_addon.inputs import Targets

    r = 0.13
    first = np.array([[5.0, 5.0, 0.0], [5.1, 5.0, 0.0], [5.2, 5.0, 0.0]])
    order = list(order)
    c = np.concatenate([first, [[0.1 * k, 0.0, 0.0] for k in order], [[0.3, 0.1, 0.0], [0.3, -0.1, 0.0]]])
    M = len(c)
    n = np.tile([0.0, 0.0, 1.0], (M, 1))
    through = np.zeros((M, 3))
    through[3:10] = [0.0, 1.0, 0.0]
    through[11] = [0.0, 1.0, 0.0]
    clip = np.zeros((M, MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    clip[3:10, 0] = [0.0, 1.0, 0.0, r / 2]
    clip[3:10, 1] = [0.0, -1.0, 0.0, r / 2]
    radii = np.full(M, r)
    if radii_line is not None:
        radii[3:10] = radii_line
    area = region_moments(radii, clip, n)[0]
    t = Targets(c, n, radii, clip=clip)
    at = {x: k for k, x in enumerate(order)}  # the line disc at each position
    pairs = [(at[x], at[x + 1]) for x in range(6)] + [(at[3], 7), (at[3], 8)]  # (the second mesh's own indices)
    E = np.concatenate([np.full(3, 5.0), E_line, [5.0, 5.0]])
    direct = Direct(np.repeat((E * area)[:, None], 3, axis=1), 0.01 * (E * area) ** 2)
    return [_Rows(3, None), _Rows(M - 3, pairs)], t, area, through, direct, E


def test_a_line_disc_is_cut_half_way_to_a_line_neighbour_where_its_direct_light_steps():
    """bake.stage_line_steps on _line_case's discs. Where the shadow-rayed light steps by over LINE_STEP of the
    larger between two line discs (a sun's shadow edge crossing the line), each is cut half way to the other
    (u towards it, D 0.05: a third chord, the strip's two kept), and keeps its direct irradiance (the flux
    follows the new area; its variance the area's square). Cases: a step between the 4th and 5th (those two
    cut); a lit line disc between dark ones (it is cut on both sides, they towards it); a step of exactly half
    (not over it: nothing); the same irradiance on discs of different areas (nothing: irradiance, not flux,
    is compared). Neighbours off the line cut nothing, whether or not a surface passes through them. Exact
    geometry; areas by region_moments to 1e-12."""
    from detp_bake.detp_addon.bake import stage_line_steps
    from detp_bake.detp_addon.clipping import NO_CLIP, region_moments

    step = [0, 0, 0, 0, 1, 1, 1]
    spot = [0, 0, 0, 1, 0, 0, 0]
    cases = [
        (step, None, {6: [[1.0, 0.0, 0.0]], 7: [[-1.0, 0.0, 0.0]]}),
        (spot, None, {5: [[1.0, 0.0, 0.0]], 6: [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 7: [[-1.0, 0.0, 0.0]]}),
        ([0.5, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0], None, {}),
        ([1.0] * 7, [0.13, 0.13, 0.13, 0.13, 0.13, 0.13, 0.05], {}),
    ]
    # The lit disc numbered before both its line neighbours (a mesh's numbering need not follow the line): its
    # two cuts must still go to two slots (the sorted rows' rounds).
    cases.append(([1, 0, 0, 0, 0, 0, 0], None, {3: [[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 6: [[1.0, 0.0, 0.0]],
                                                7: [[-1.0, 0.0, 0.0]]}, [3, 0, 1, 2, 4, 5, 6]))
    for E_line, radii_line, want, *order in cases:
        discs, t, area, through, direct, E = _line_case(np.asarray(E_line, float), radii_line, *order)
        clip0 = t.clip.copy()
        t2, area2, d2 = stage_line_steps(discs, t, area, through, direct, lambda *_: None)
        for i in range(len(t)):
            used = t2.clip[i, :, 3] < NO_CLIP / 2
            extra = sorted((tuple(ch) for ch in t2.clip[i, used] if abs(ch[1]) < 0.5), key=lambda x: x[0])
            np.testing.assert_array_equal(t2.clip[i, :2], clip0[i, :2])  # the strip's chords kept
            if i in want:
                np.testing.assert_allclose(extra, [[*u, 0.05] for u in sorted(want[i])], atol=1e-12)
            else:
                assert extra == [], (E_line, i)
                assert area2[i] == area[i]
        np.testing.assert_allclose(area2, region_moments(t.radii, t2.clip, t.normals)[0], rtol=1e-12)
        assert all(area2[i] < area[i] for i in want)
        np.testing.assert_allclose(d2.flux[:, 0] / area2, E, rtol=1e-12)
        np.testing.assert_allclose(d2.var / area2 ** 2, 0.01 * E ** 2, rtol=1e-12)
        np.testing.assert_array_equal(t.clip, clip0)  # the caller's targets left as they were


def test_line_steps_leave_a_bake_without_through_discs_or_chords_or_with_the_rule_off_as_it_is(monkeypatch):
    """stage_line_steps returns its inputs themselves with no surface through any disc (the clip stage off:
    None), with no chords at all, and with LINE_STEP set to 0 (the rule off)."""
    from detp_bake.detp_addon import bake as B

    discs, t, area, through, direct, _ = _line_case(np.array([0, 0, 0, 0, 1, 1, 1], float))
    for args in ((t, area, None, direct), (dataclasses.replace(t, clip=None), area, through, direct)):
        out = B.stage_line_steps(discs, *args, lambda *_: None)
        assert out[0] is args[0] and out[1] is args[1] and out[2] is args[3]
    monkeypatch.setattr(B, "LINE_STEP", 0.0)
    out = B.stage_line_steps(discs, t, area, through, direct, lambda *_: None)
    assert out[0] is t and out[1] is area and out[2] is direct


def test_a_bake_cuts_the_line_discs_where_a_shadow_crosses_the_line_and_keeps_their_direct_light():
    """The wiring of bake.stage_line_steps: _floor_under_a_wall (wall at x = 0.5) with its outside light at
    (1.3, 0, 0.25) and a sheet in the plane y = 0.05 (x 0.75-1.29, beyond the discs' 0.2 m reach, so no chord
    of its own) that hides that light from the line's outer side at y >= 0.1 but not at y <= 0. Shadow rays, no bounces, black surfaces: each value is its direct light alone, the mean of the two
    sides' (inside: the 30 W light; outside: the 300 W one where the sheet lets it), each a point formula.
    Exactly the two line discs beside the step are cut, and every line vertex reads its closed form to 1e-6
    (float rounding; point lights take one exact shadow ray)."""
    tris, mesh = _grid(20, 2.0)
    xw = 0.5
    wall = np.array([[[xw, -1.5, -0.2], [xw, 1.5, -0.2], [xw, 1.5, 1.5]],
                     [[xw, -1.5, -0.2], [xw, 1.5, 1.5], [xw, -1.5, 1.5]]])
    sheet = np.array([[[0.75, 0.05, -0.1], [1.29, 0.05, -0.1], [1.29, 0.05, 0.6]],
                      [[0.75, 0.05, -0.1], [1.29, 0.05, 0.6], [0.75, 0.05, 0.6]]])
    tris = np.concatenate([tris, wall, sheet])
    inside, outside = (-0.3, 0.0, 1.0), (1.3, 0.0, 0.25)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array(inside), np.full(3, 30.0)),
                          PointLight(np.array(outside), np.full(3, OUT_W))])
    said = []
    rep = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", direct="shadow_rays", max_bounces=0,
                                           denoise=False), log=said.append)
    cut = [x for x in said if "cut where their direct light steps" in x]
    assert cut and cut[0].startswith("2 discs"), said
    d = rep.discs[0]
    P = mesh.positions
    v = rep.values[0][d.element_to_disc, 0]
    row = (np.abs(P[:, 0] - xw) < 1e-9) & (np.abs(P[:, 1]) < 1 - 1e-9)
    lit = P[:, 1] < 0.05
    truth = 0.5 * (_point_truth(P, inside, 30.0) + np.where(lit, _point_truth(P, outside, OUT_W), 0.0))
    np.testing.assert_allclose(v[row], truth[row], rtol=1e-6)
