"""Disc clipping (clipping.py) against geometry worked out by hand: chords, shrunk radii, centroids, recentring.

``clip_discs`` returns up to MAX_CHORDS chords per disc, clip (M, K, 4); unused slots have D = NO_CLIP and
u = 0. ``active`` below reads the used ones, nearest first, so a test states which walls cut a disc without
depending on the slot order.

Every expectation is a closed form of plane geometry or of a linear field, so the tolerances are float32
hit distances (Embree: 1e-5 relative, so 1e-4 on areas and distances) or float64 rounding (1e-9).
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.clipping import (MAX_CHORDS, NEAR, NO_CLIP, PROBES, centroid_offsets, clip_discs, clipped_area,
                                           recentre)
from detp_bake.detp_addon.photons import EmbreeTracer
from detp_bake.detp_addon.scene import Scene

R = 0.1
UP = np.array([0.0, 0.0, 1.0])


def walls(*quads):
    """A scene of vertical quads, each given as (corner, edge u, edge v)."""
    tris = []
    for p, u, v in quads:
        p, u, v = (np.asarray(x, dtype=np.float64) for x in (p, u, v))
        tris += [[p, p + u, p + u + v], [p, p + u + v, p + v]]
    tris = np.array(tris)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)))
    return scene, EmbreeTracer(scene).intersect


def active(clip_row):
    """The used chords (u.xyz, D) of one disc's (K, 4) clip, nearest first; the unused slots must be empty."""
    assert clip_row.shape == (MAX_CHORDS, 4)
    used = clip_row[:, 3] < NO_CLIP
    assert np.all(clip_row[~used, :3] == 0)
    ch = clip_row[used]
    return ch[np.argsort(ch[:, 3], kind="stable")]


def share(q):
    """Share of a disc kept by a chord at signed q r from its centre (negative: behind it), by hand:
    1 - (acos(q) - q sqrt(1 - q^2)) / pi."""
    return 1 - (math.acos(q) - q * math.sqrt(1 - q * q)) / math.pi


def chord_share(q):
    """Share of a disc kept by a chord at q r from its centre (docs/reference.md)."""
    q = np.minimum(q, 1.0)
    return 1 - (np.arccos(q) - q * np.sqrt(1 - q * q)) / math.pi


def test_clipped_area_by_hand():
    """Chord through the centre: half the disc; at the rim or beyond: all of it; at -r: nothing."""
    r = np.array([2.0, 2.0, 2.0, 2.0, 0.0])
    D = np.array([0.0, 2.0, 5.0, -2.0, 1.0])
    np.testing.assert_allclose(clipped_area(r, D), [2 * math.pi, 4 * math.pi, 4 * math.pi, 0.0, 0.0], atol=1e-12)
    # A disc of radius 0 (a degenerate vertex) has no area whatever its chord, without a 0/0.
    with np.errstate(divide="raise", invalid="raise"):
        assert clipped_area(np.array([0.0, 0.0]), np.array([0.0, -1.0])).tolist() == [0.0, 0.0]
    # q = 1/2: r^2 (pi - pi/3 + sqrt(3)/4).
    assert clipped_area(np.array([1.0]), np.array([0.5]))[0] == pytest.approx(2 * math.pi / 3 + math.sqrt(3) / 4,
                                                                              rel=1e-12)


def test_one_wall_gives_its_chord():
    """A wall at x = 1 facing -x; discs on the floor at x = 1 - q r: chord u = +x at D = q r."""
    scene, hit = walls(((1, -5, -1), (0, 10, 0), (0, 0, 2)))
    q = np.array([0.3, 0.8, 1.5])
    c = np.column_stack([1 - q * R, np.zeros(3), np.zeros(3)])
    clip, radii, area = clip_discs(c, np.tile(UP, (3, 1)), np.full(3, R), None, hit, scene.face_normals)
    for i in range(2):  # one wall, one chord
        ch = active(clip[i])
        assert len(ch) == 1
        np.testing.assert_allclose(ch[0, :3], [1, 0, 0], atol=1e-9)
        assert ch[0, 3] == pytest.approx(q[i] * R, rel=1e-4)
    assert len(active(clip[2])) == 0  # the wall is out of reach: no clip
    np.testing.assert_allclose(area, math.pi * R * R * chord_share(q), rtol=1e-4)
    assert np.all(radii == R)


def test_an_oblique_wall_is_cut_along_its_own_plane():
    """A vertical wall through (1, 0, 0) turned 30 degrees from the y axis: the chord's normal is the wall's
    normal in the floor, and D the centre's distance to the wall's line (0.04 here)."""
    a = math.radians(30)
    t = np.array([math.sin(a), math.cos(a), 0.0])  # along the wall in the floor
    nrm = np.array([math.cos(a), -math.sin(a), 0.0])  # its normal in the floor
    scene, hit = walls((np.array([1.0, 0, -1]) - 5 * t, 10 * t, (0, 0, 2)))
    dist = 0.04
    c = (np.array([1.0, 0, 0]) - dist * nrm)[None]
    clip, radii, area = clip_discs(c, UP[None], np.array([R]), None, hit, scene.face_normals)
    ch = active(clip[0])
    assert len(ch) == 1
    np.testing.assert_allclose(ch[0, :3], nrm, atol=1e-6)
    assert ch[0, 3] == pytest.approx(dist, rel=1e-4)
    assert radii[0] == R
    assert area[0] == pytest.approx(math.pi * R * R * chord_share(dist / R), rel=1e-4)


def test_a_corner_of_two_walls_gives_two_chords():
    """Walls at x = 1 and y = 1.02; a disc at (1 - 0.5 r, 1.02 - 0.6 r). Each wall gives its own chord,
    (+x, 0.5 r) and (+y, 0.6 r), and the radius stays r (the one-chord code shrank it to the second wall
    along the nearest probe, 0.6 r / sin(78.75 degrees), a disc that still reached past that wall between
    the probes). The two chords meet inside the disc (0.5^2 + 0.6^2 < 1), so what is counted is the disc
    less both segments plus their overlap {x > a, y > b, |p| <= r}, by hand:
    overlap = int_a^x1 (sqrt(r^2 - x^2) - b) dx, x1 = sqrt(r^2 - b^2), with
    int sqrt(r^2 - x^2) dx = (x sqrt(r^2 - x^2) + r^2 asin(x / r)) / 2."""
    scene, hit = walls(((1, -5, -1), (0, 10, 0), (0, 0, 2)), ((-5, 1.02, -1), (10, 0, 0), (0, 0, 2)))
    c = np.array([[1 - 0.5 * R, 1.02 - 0.6 * R, 0.0]])
    clip, radii, area = clip_discs(c, UP[None], np.array([R]), None, hit, scene.face_normals)
    np.testing.assert_allclose(active(clip[0]), [[1, 0, 0, 0.5 * R], [0, 1, 0, 0.6 * R]], atol=1e-5)
    assert radii[0] == R
    a, b = 0.5 * R, 0.6 * R

    def prim(x):
        return 0.5 * (x * math.sqrt(R * R - x * x) + R * R * math.asin(x / R))
    x1 = math.sqrt(R * R - b * b)
    overlap = prim(x1) - prim(a) - b * (x1 - a)
    seg_a = math.pi * R * R * (1 - chord_share(a / R))
    seg_b = math.pi * R * R * (1 - chord_share(b / R))
    assert area[0] == pytest.approx(math.pi * R * R - seg_a - seg_b + overlap, rel=1e-4)


def test_wall_through_the_vertex_keeps_the_discs_own_side():
    """A wall through the disc's centre (a contact line): hit at ~0 from both sides; ``inward`` says where
    the disc's own faces are. Towards -x: keep x < 1 (u = +x); towards +x: keep x > 1 (u = -x). Half each."""
    scene, hit = walls(((1, -5, -1), (0, 10, 0), (0, 0, 2)))
    c = np.array([[1.0, 0, 0], [1.0, 0, 0]])
    inward = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    clip, radii, area = clip_discs(c, np.tile(UP, (2, 1)), np.full(2, R), None, hit, scene.face_normals, inward)
    for i, u in enumerate(([1, 0, 0], [-1, 0, 0])):
        ch = active(clip[i])
        assert len(ch) == 1
        np.testing.assert_allclose(ch[0, :3], u, atol=1e-6)
        assert abs(ch[0, 3]) < 1e-4 * R
    np.testing.assert_allclose(area, 0.5 * math.pi * R * R, rtol=1e-3)


def test_a_wall_above_the_disc_does_not_clip():
    """A wall hanging above the floor (its bottom edge 0.05 up) does not meet the disc's plane: the probes
    run just above the surface, under it."""
    scene, hit = walls(((1, -5, 0.05), (0, 10, 0), (0, 0, 2)))
    clip, radii, area = clip_discs(np.array([[1 - 0.5 * R, 0, 0]]), UP[None], np.array([R]), None, hit,
                                   scene.face_normals)
    assert len(active(clip[0])) == 0 and radii[0] == R
    assert area[0] == pytest.approx(math.pi * R * R, rel=1e-12)


def test_centroid_offsets_by_hand():
    """A half disc's centroid is 4 r / (3 pi) from the centre, away from the cut; for a chord at D, the
    first moment -(2/3)(r^2 - D^2)^(3/2) over the area, checked here by a polar quadrature."""
    r = np.array([2.0, 2.0, 2.0])
    clip = np.array([[1.0, 0, 0, 0.0], [0, 1.0, 0, 0.8], [1.0, 0, 0, NO_CLIP]])
    off = centroid_offsets(clip, r, np.tile(UP, (3, 1)))
    np.testing.assert_allclose(off[0], [-4 * 2.0 / (3 * math.pi), 0, 0], rtol=1e-12)
    assert np.all(off[2] == 0)
    rr = (np.arange(400) + 0.5) / 400 * 2.0
    aa = (np.arange(800) + 0.5) / 800 * 2 * math.pi
    Rg, A = np.meshgrid(rr, aa, indexing="ij")
    y = Rg * np.sin(A)
    w = np.where(y <= 0.8, Rg, 0.0)
    assert off[1, 1] == pytest.approx((w * y).sum() / w.sum(), rel=1e-3)
    assert off[1, 0] == 0 and off[1, 2] == 0
    # The same at r = 0.5, D = 0.2 (at r = 2, r^2 = 2 r would hide a slip).
    half = centroid_offsets(np.array([[0, 1.0, 0, 0.2]]), np.array([0.5]), UP[None])
    w = np.where(y / 4 <= 0.2, Rg, 0.0)
    assert half[0, 1] == pytest.approx((w * y / 4).sum() / w.sum(), rel=1e-3)


def _grid_discs(n=7, h=0.1):
    xs = (np.arange(n) - n // 2) * h
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    c = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(n * n).reshape(n, n)
    pairs = np.concatenate([np.column_stack([idx[:-1].ravel(), idx[1:].ravel()]),
                            np.column_stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()])])
    return c, pairs


def test_recentre_recovers_a_linear_field_at_the_centres():
    """E = 2 + 3x - 1.5y (three channels scaled 1, 2, 0.5). Cut discs read E at their centroid c + o; after
    recentring they read E(c) exactly (the fitted gradient of a linear field is exact); discs with no
    offset are unchanged."""
    c, pairs = _grid_discs()
    n = np.tile(UP, (len(c), 1))
    rng = np.random.default_rng(3)
    off = np.zeros_like(c)
    cut = rng.random(len(c)) < 0.4
    off[cut, :2] = rng.uniform(-0.02, 0.02, (cut.sum(), 2))

    def field(p):
        e = 2 + 3 * p[:, 0] - 1.5 * p[:, 1]
        return e[:, None] * np.array([1.0, 2.0, 0.5])
    got = recentre(field(c + off), c, n, off, pairs)
    np.testing.assert_allclose(got, field(c), rtol=1e-9)
    # The move is capped at max_change of the value: with a 0.1 cap and offsets 0.3 (a change of ~0.9 of
    # 2), every cut disc moves by exactly 10% of its value, towards E(c).
    off2 = np.zeros_like(c)
    off2[cut, 0] = 0.3
    before = field(c + off2)
    capped = recentre(before, c, n, off2, pairs, max_change=0.1)
    np.testing.assert_allclose(capped[cut], before[cut] * 0.9, rtol=1e-9)
    np.testing.assert_allclose(capped[~cut], before[~cut], rtol=0)
    # Offsets over max_offset are left alone.
    same = recentre(field(c + off), c, n, off, pairs, max_offset=1e-9)
    np.testing.assert_array_equal(same, field(c + off))


def test_recentre_without_neighbours_changes_nothing():
    E = np.array([[1.0, 2.0, 3.0]])
    off = np.array([[0.01, 0, 0]])
    for pairs in (None, np.zeros((0, 2), dtype=np.int64)):
        np.testing.assert_array_equal(recentre(E, np.zeros((1, 3)), UP[None], off, pairs), E)


def test_recentre_needs_neighbours_that_span_the_plane():
    """Discs in a row (neighbours along x only): no gradient across, so nothing moves."""
    xs = np.arange(5) * 0.1
    c = np.column_stack([xs, np.zeros(5), np.zeros(5)])
    pairs = np.column_stack([np.arange(4), np.arange(1, 5)])
    off = np.zeros_like(c)
    off[2, 1] = 0.01
    E = np.ones((5, 3))
    np.testing.assert_array_equal(recentre(E, c, np.tile(UP, (5, 1)), off, pairs), E)


def test_a_wall_just_off_the_vertex_keeps_the_faces_side_exactly():
    """A wall at x = 0 and a vertex 0.015 r beyond it (x = +0.0015) whose faces lie on the x < 0 side (a
    contact line off by a snapping error): the wall is seen at ~0 towards the disc's own faces, so the kept
    half-plane is the faces' side of the wall, x <= 0: u = +x with D = -0.0015 (the chord 0.0015 behind the
    centre), area r^2 (pi - acos(q) + q sqrt(1 - q^2)) at q = -0.015, 3.8% less than with D = +0.0015."""
    scene, hit = walls(((0, -5, -1), (0, 10, 0), (0, 0, 2)))
    c = np.array([[0.0015, 0.0, 0.0]])
    clip, radii, area = clip_discs(c, UP[None], np.array([R]), None, hit, scene.face_normals,
                                   np.array([[-1.0, 0, 0]]))
    ch = active(clip[0])
    assert len(ch) == 1
    np.testing.assert_allclose(ch[0, :3], [1, 0, 0], atol=1e-6)
    assert ch[0, 3] == pytest.approx(-0.0015, rel=1e-3)
    assert area[0] == pytest.approx(clipped_area(np.array([R]), np.array([-0.0015]))[0], rel=1e-4)


@pytest.mark.parametrize("faces", [-1.0, 1.0])
def test_a_wall_near_the_vertex_cuts_at_its_own_plane_on_the_faces_side(faces):
    """A wall at x = 0, the vertex at x = d for d = -0.03 r .. +0.03 r, its faces on the `faces` side of
    the wall (x < 0 for -1). Expected, from the wall's plane alone: the kept half-plane is the faces' side
    of x = 0, i.e. chord u = -faces x at D = faces d (the wall's signed distance from the centre along
    u), and the counted area is pi r^2 share(D / r) with share(q) = 1 - (acos(q) - q sqrt(1 - q^2)) / pi
    (docs/reference.md): for d on the faces' side (faces d > 0) an ordinary wall, for d off it by less than
    NEAR r (0.02 r: by design "a wall at the vertex") the chord behind the centre. Beyond NEAR r off its
    faces' side the wall is no longer at the vertex and the centre's side is kept (u = faces x, D = |d|);
    the offset at NEAR r itself is left out (the threshold). The geometry is exact for a plane wall (no
    noise): the tolerances are Embree's single-precision rounding (1e-5 r on D, 1e-5 relative on the area)."""
    scene, hit = walls(((0, -5, -1), (0, 10, 0), (0, 0, 2)))
    # Steps of 0.00125 r, and offsets under the probes' 0.001 r start behind the centre (a wall between the
    # start and the centre is met behind it).
    tiny = np.array([-8e-4, -5e-4, -2e-4, 2e-4, 5e-4, 8e-4])
    for d in np.concatenate([np.linspace(-0.03, 0.03, 49), tiny]) * R:
        off = -faces * d  # how far the vertex is off its faces' side of the wall
        if abs(off - NEAR * R) < 1e-3 * R:
            continue
        u_exp, D_exp = (-faces, faces * d) if off < NEAR * R else (faces, off)
        c = np.array([[d, 0.0, 0.0]])
        clip, radii, area = clip_discs(c, UP[None], np.array([R]), None, hit, scene.face_normals,
                                       np.array([[faces, 0, 0]]))
        ch = active(clip[0])
        assert len(ch) == 1, d
        np.testing.assert_allclose(ch[0, :3], [u_exp, 0, 0], atol=1e-6, err_msg=str(d))
        assert ch[0, 3] == pytest.approx(D_exp, abs=1e-5 * R), d
        assert radii[0] == R
        assert area[0] == pytest.approx(math.pi * R * R * share(D_exp / R), rel=1e-5), d


def test_a_wall_on_the_faces_side_and_a_farther_one_outside_both_cut():
    """A vertex on the open edge of a floor (its faces towards -x) with a wall standing on the floor at
    x = -0.3 r (towards its faces, but not through the vertex) and another beyond the edge at x = +0.6 r:
    each gives its chord, the nearer first in the faces' direction (u = -x, D = 0.3 r) and the other
    (u = +x, D = 0.6 r), and the radius stays r (the one-chord code shrank it to 0.6 r / cos(11.25 degrees),
    past the second wall). The chords are parallel and do not meet inside the disc, so the counted share is
    the two chords' shares less one: pi r^2 (share(0.3) + share(0.6) - 1)."""
    scene, hit = walls(((-0.3 * R, -5, -1), (0, 10, 0), (0, 0, 2)), ((0.6 * R, -5, -1), (0, 10, 0), (0, 0, 2)))
    clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([R]), None, hit, scene.face_normals,
                                   np.array([[-1.0, 0, 0]]))
    np.testing.assert_allclose(active(clip[0]), [[-1, 0, 0, 0.3 * R], [1, 0, 0, 0.6 * R]], atol=1e-6)
    assert radii[0] == R
    assert area[0] == pytest.approx(math.pi * R * R * (chord_share(0.3) + chord_share(0.6) - 1), rel=1e-4)


def test_probes_go_on_past_a_wall_through_the_vertex():
    """Vertices on a wall at x = 0 (their faces towards -x), each with a second wall on the faces' side: a
    corridor. The probes towards the faces start 1e-3 r behind the centre, meet the first wall there and go
    on from just past it (a second layer), so they also meet the second wall: two chords, the wall at the
    vertex keeping the faces' side (u = +x, D = 0) and the other (u = -x, D = q r), and the counted share is
    what lies between them: pi r^2 (share(0) + share(q) - 1). Two discs in one call, of radii R (second wall
    at 0.5 R, q = 0.5) and 2 R (second wall at 1.5 R, q = 0.75), each wall along only its disc's stretch of
    the first, so each disc's second layer is decided with its own radius."""
    scene, hit = walls(((0, -5, -1), (0, 10, 0), (0, 0, 2)), ((-0.5 * R, -5, -1), (0, 5.5, 0), (0, 0, 2)),
                       ((-1.5 * R, 0.5, -1), (0, 4.5, 0), (0, 0, 2)))
    c = np.array([[0.0, -0.25, 0.0], [0.0, 2.5, 0.0]])
    clip, radii, area = clip_discs(c, np.tile(UP, (2, 1)), np.array([R, 2 * R]), None, hit, scene.face_normals,
                                   np.tile([-1.0, 0, 0], (2, 1)))
    for k, (rk, q) in enumerate(((R, 0.5), (2 * R, 0.75))):
        np.testing.assert_allclose(active(clip[k]), [[1, 0, 0, 0.0], [-1, 0, 0, q * rk]], atol=1e-5 * rk)
        assert radii[k] == rk
        assert area[k] == pytest.approx(math.pi * rk * rk * (chord_share(0.0) + chord_share(q) - 1), rel=1e-4)


def test_a_wall_hanging_just_above_the_floor_does_not_clip():
    """A wall whose bottom edge is 0.05 r (5 mm) above the floor: the probes run 1e-3 r above the surface,
    under it, so the disc is whole (light passes under such a wall)."""
    scene, hit = walls(((1, -5, 0.05 * R), (0, 10, 0), (0, 0, 2)))
    clip, radii, area = clip_discs(np.array([[1 - 0.5 * R, 0, 0]]), UP[None], np.array([R]), None, hit,
                                   scene.face_normals)
    assert len(active(clip[0])) == 0 and radii[0] == R and area[0] == pytest.approx(math.pi * R * R, rel=1e-12)


def test_a_wall_close_behind_the_centre_is_cut_on_its_own_side():
    """A wall at x = 0 and a disc centred 0.05 r in front of it (x = +0.005): the chord is the wall's
    plane, u = -x at D = 0.05 r, keeping the side the centre is on. The probes start 1e-3 r behind the
    centre: one starting beyond the wall would see it from the wrong side."""
    scene, hit = walls(((0, -5, -1), (0, 10, 0), (0, 0, 2)))
    clip, radii, area = clip_discs(np.array([[0.05 * R, 0, 0]]), UP[None], np.array([R]), None, hit,
                                   scene.face_normals)
    np.testing.assert_allclose(active(clip[0]), [[-1, 0, 0, 0.05 * R]], atol=1e-6)
    assert area[0] == pytest.approx(math.pi * R * R * chord_share(0.05), rel=1e-4)


def test_centroid_offsets_without_clips_are_zero():
    n = np.tile(UP, (3, 1))
    assert np.array_equal(centroid_offsets(None, np.full(3, R), n), np.zeros((3, 3)))
    assert centroid_offsets(np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3))).shape == (0, 3)
    assert centroid_offsets(np.zeros((0, MAX_CHORDS, 4)), np.zeros(0), np.zeros((0, 3))).shape == (0, 3)


def test_a_leaning_wall_is_cut_where_it_meets_the_floor():
    """A wall leaning 30 degrees over the disc, meeting the floor along x = 1: the chord is that line (the
    wall's normal projected into the floor, made unit), D = 1 - x_c, and the area the chord formula's."""
    lean = math.radians(30)
    up = np.array([-math.sin(lean), 0.0, math.cos(lean)])  # up the wall, leaning towards -x
    scene, hit = walls(((1, -5, 0), (0, 10, 0), 2 * up))
    q = 0.6
    clip, radii, area = clip_discs(np.array([[1 - q * R, 0, 0]]), UP[None], np.array([R]), None, hit,
                                   scene.face_normals)
    ch = active(clip[0])
    assert len(ch) == 1 and radii[0] == R
    np.testing.assert_allclose(ch[0, :3], [1, 0, 0], atol=1e-6)
    assert ch[0, 3] == pytest.approx(q * R, rel=1e-3)
    assert area[0] == pytest.approx(math.pi * R * R * chord_share(q), rel=1e-3)


def test_recentre_reaches_the_second_ring():
    """Discs A - B along x and B - C along y (an L): A's own neighbours (B) do not span the plane, its
    second ring (B, C) does, so A is recentred exactly in a linear field."""
    c = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]])
    pairs = np.array([[0, 1], [1, 2]])
    off = np.zeros_like(c)
    off[0] = [0.01, -0.02, 0]  # E changes by 0.06 across it

    def field(p):
        return (2 + 3 * p[:, 0] - 1.5 * p[:, 1])[:, None] * np.ones(3)
    got = recentre(field(c + off), c, np.tile(UP, (3, 1)), off, pairs)
    np.testing.assert_allclose(got, field(c), rtol=1e-9)
    one_ring = recentre(field(c + off), c, np.tile(UP, (3, 1)), off, pairs, rings=1)
    np.testing.assert_array_equal(one_ring, field(c + off))  # B alone cannot give a gradient: unchanged


def _wall_at(phi_deg, D):
    """A vertical wall (20 m wide) whose in-plane normal is at phi degrees from +x, D from the origin."""
    ph = math.radians(phi_deg)
    u = np.array([math.cos(ph), math.sin(ph), 0.0])
    a = np.array([-u[1], u[0], 0.0])
    return (D * u - 10 * a + [0, 0, -1], 20 * a, (0, 0, 2)), np.array([*u, D])


# Walls (phi degrees, D in r) around a disc at the origin. The first two of each case meet at a small angle
# inside the disc, so the second shows only as a sliver past their meeting point that the fan of 16 probes
# (22.5 degrees apart) passes between: only the probes towards the region's corners find it.
SLIVERS = [
    [(0.0, 0.3), (10.0, 0.3 * math.cos(math.radians(10)) + 0.6 * math.sin(math.radians(10)))],
    [(37.0, 0.25), (49.0, 0.25 * math.cos(math.radians(12)) + 0.55 * math.sin(math.radians(12)))],
    [(0.0, 0.3), (10.0, 0.3 * math.cos(math.radians(10)) + 0.6 * math.sin(math.radians(10))), (200.0, 0.45)],
    [(-20.0, 0.35), (-32.0, 0.35 * math.cos(math.radians(12)) - 0.5 * math.sin(math.radians(12))), (100.0, 0.5)],
    # The first wall close to the centre: the corner probes' start (half way to the centroid, which lies well
    # to the other side) must stay inside the region.
    [(0.0, 0.05), (10.0, 0.05 * math.cos(math.radians(10)) + 0.6 * math.sin(math.radians(10)))],
]


def _sliver_chords(case, lift=0.0):
    """SLIVERS' walls (raised by ``lift``) clipping one disc of radius R at the origin: the chords written are
    the walls', nearest first, and the radius kept. Returns (the walls' chords, clip, radii, area, hit)."""
    quads, truth = zip(*(_wall_at(p, D * R) for p, D in SLIVERS[case]))
    quads = [(np.asarray(p) + (0, 0, lift), u, v) for p, u, v in quads]
    truth = np.array(truth)
    scene, hit = walls(*quads)
    clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([R]), None, hit, scene.face_normals)
    got = active(clip[0])
    assert len(got) == len(truth)
    np.testing.assert_allclose(got, truth[np.argsort(truth[:, 3])], atol=1e-5 * R)
    assert radii[0] == R
    return truth, clip, radii, area, hit


@pytest.mark.parametrize("case", range(len(SLIVERS)))
def test_multi_chord_clipping_writes_every_walls_chord_and_the_regions_centroid(case):
    """A disc (r = R) among 2 or 3 plane walls, one of them seen only past another (SLIVERS): the chords
    written are the walls' own (u, D) (1e-5 r: float32 hits), the radius is kept, a point of the disc is
    counted (the estimator's predicate with those chords) exactly when it is visible from the centre (traced:
    points within 2e-3 r of a wall are left out), and the area and centroid offset (region_moments, used for
    E = flux / area and by recentre) are the visible region's, by a midpoint quadrature on a 600 x 600 grid
    over the disc (a curved boundary's lattice error, about (600)^(2/3) cells of (2 r / 600)^2: 1e-3 r^2 on
    the area, 1e-3 r on the centroid)."""
    from detp_bake.detp_addon.predicate import crossing_mask

    truth, clip, radii, area, hit = _sliver_chords(case)

    def counted(p):
        return crossing_mask(p + [0, 0, 1.0], np.array([0, 0, -1.0]), 2.0, np.zeros(3), UP, R, clip=clip[0][None])

    rng = np.random.default_rng(case)
    p = np.column_stack([rng.uniform(-R, R, (20000, 2)), np.zeros(20000)])
    p = p[(np.abs(p @ truth[:, :3].T - truth[:, 3]).min(axis=1) > 2e-3 * R)
          & (np.abs(np.linalg.norm(p, axis=1) - R) > 1e-4 * R)]
    L = np.linalg.norm(p, axis=1)
    t, prim = hit(np.zeros_like(p), p / L[:, None])
    visible = (L <= R) & ((prim < 0) | (t >= L))
    sliver = (L <= R) & (p @ truth[0, :3] <= truth[0, 3]) & (p @ truth[1, :3] > truth[1, 3])
    assert sliver.sum() > 20  # the second wall's sliver is in the sample
    assert np.array_equal(counted(p), visible), int((counted(p) != visible).sum())
    h = 2 * R / 600
    g = (np.arange(600) + 0.5) * h - R
    GX, GY = np.meshgrid(g, g, indexing="ij")
    q = np.column_stack([GX.ravel(), GY.ravel(), np.zeros(GX.size)])
    inside = (np.linalg.norm(q, axis=1) <= R) & np.all(q @ truth[:, :3].T <= truth[:, 3], axis=1)
    assert abs(inside.sum() * h * h - area[0]) < 1e-3 * R * R
    off = centroid_offsets(clip, radii, UP[None])[0]
    np.testing.assert_allclose(off, q[inside].mean(axis=0), atol=1e-3 * R)
    assert np.linalg.norm(off) > 0.05 * R  # far enough off the centre for a sign to show


@pytest.mark.parametrize("case", [0, 1])
def test_walls_standing_on_the_floor_are_found_by_the_corner_probes_too(case):
    """SLIVERS' walls standing on the disc's plane (from z = 0 up, as a room's walls on its floor) instead of
    running on under it: the second wall, which only the probes towards the region's corners see, is still
    found, its chord written (the corner probes leave from the disc's lifted centre, as the fan does; mutant:
    their origin lifted below the plane, under the walls' foot, so they passed beneath the sliver's wall)."""
    _sliver_chords(case, lift=1.0)  # bottom at z = 0


@pytest.mark.parametrize("r, case", [
    (0.1, [(0.0, 0.0), (10.0, 0.6 * math.sin(math.radians(10)))]),  # the first wall through the centre
    (3.0, SLIVERS[0]),  # a disc of 3 m
    (3.0, SLIVERS[3])])
def test_the_corner_probes_find_a_sliver_past_a_wall_through_the_centre_and_at_any_scale(r, case):
    """SLIVERS' kind of case (walls' D in r) where the probes towards the region's corners must start from
    inside it at every scale: past a wall through the vertex (a corner on it), and on a disc of 3 m. The
    chords are the walls' own (1e-5 r) and the radius is kept (mutant: the start q0 = mom / 2 area made
    mom area / 2, which is the centre on a small disc (a corner probe from it runs along the wall through
    it: the sliver's wall was missed) and far outside a large one (chords 115 r behind the centre))."""
    quads, truth = zip(*(_wall_at(p, D * r) for p, D in case))
    truth = np.array(truth)
    scene, hit = walls(*quads)
    clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([r]), None, hit, scene.face_normals)
    got = active(clip[0])
    assert len(got) == len(truth), got
    np.testing.assert_allclose(got, truth[np.argsort(truth[:, 3])], atol=1e-5 * r)
    assert radii[0] == r


def test_a_vertex_of_long_thin_faces_under_a_wall_along_them_is_on_both_sides():
    """A floor vertex of four long thin quads (1 cm across the wall, 30 cm along it) with a wall through it
    along their length (the plane x = 0): its corners' shading points (a hair of 1e-4 towards each face's
    centroid, 0.5 cm, 15 cm off) lie 3.3e-6 either side of the wall, so the vertex is on both sides: nothing
    cut, the wall's normal kept as ``through``, each side half the corners. The side test's tolerance is
    1e-6 r = 1e-7 here (mutant: 1e-6 / r = 1e-5, under which every corner lay on the wall, and the wall cut
    the disc in half)."""
    r = 0.1
    through_wall = ((0.0, -10.0, -1.0), (0.0, 20.0, 0.0), (0.0, 0.0, 2.0))
    scene, hit = walls(through_wall)
    offsets = np.array([[[sx * 0.005, sy * 0.15, 0.0] for sx in (1, -1) for sy in (1, -1)]])
    through, tw = np.zeros((1, 3)), np.zeros(1)
    clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([r]), None, hit, scene.face_normals,
                                   inward=np.zeros((1, 3)), through=through, offsets=offsets, through_w=tw)
    assert len(active(clip[0])) == 0
    assert radii[0] == r and area[0] == pytest.approx(math.pi * r * r, rel=1e-12)
    np.testing.assert_allclose(np.abs(through[0]), [1.0, 0.0, 0.0], atol=1e-6)
    assert tw[0] == 0.5


def _octagon(a, N=8):
    """N vertical walls round the origin, each at a from it (a regular N-gon, 2 m tall about z = 0)."""
    quads = []
    for k in range(N):
        th = 2 * math.pi * k / N
        n, along = np.array([math.cos(th), math.sin(th), 0.0]), np.array([-math.sin(th), math.cos(th), 0.0])
        half = 1.001 * a * math.tan(math.pi / N)  # (a hair wider than the N-gon's side: no gap at a corner)
        quads.append((a * n - half * along - (0, 0, 1), 2 * half * along, (0, 0, 2)))
    return quads


@pytest.mark.parametrize("r", [0.02, 0.1, 1.0])
def test_a_disc_ringed_by_more_walls_than_chords_shrinks_to_the_nearest_probe_hit_left_unexplained(r):
    """Eight walls round the centre, each at a = r / 2 (a regular octagon), more than MAX_CHORDS = 4: four
    become chords (each at a), and the radius shrinks to the nearest probe hit they do not explain. The 16
    probes leave at (k + 1/2) 22.5 degrees, so each meets the wall 11.25 degrees off its normal, at
    a / cos(11.25 degrees) = 0.5098 r, at every scale (mutants: the shrunk radius' floor 1e-3 ** r, which is
    0.5 for r = 0.1 and so kept the radius; the probes' angles 2 ** pi / PROBES apart)."""
    a = 0.5 * r
    scene, hit = walls(*_octagon(a))
    clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([r]), None, hit, scene.face_normals)
    np.testing.assert_allclose(active(clip[0])[:, 3], [a] * MAX_CHORDS, rtol=1e-5)
    # The nearest hit left unexplained is a fan probe's, a / cos(11.25 deg), or, where the four chords kept
    # are every other wall (a square, a tie the float noise breaks at some scales), the corner probe's, which
    # meets the diagonal wall square on at a: one of the two, to the float32 hits' 1e-5.
    got = radii[0] / a
    assert got == pytest.approx(1.0, rel=1e-5) or got == pytest.approx(1 / math.cos(math.pi / PROBES), rel=1e-5)


def test_a_ring_of_walls_behind_a_surface_through_the_vertex_still_cuts_the_disc():
    """A disc on both sides of a wall through its centre (inward 0: the floor runs on under it), ringed by
    eight walls at a = r / 2 as above. Every probe meets the wall through the centre first, which cuts
    nothing (its normal is kept as ``through``), and the ring second: the probes' second layer of hits, read
    although every probe has one (the mutant ``used = prim <= 0``, which kept only the layers with a miss or
    triangle 0, dropped it, and the disc kept its whole radius, reading the floor past the ring). The wall
    through the centre is triangles 0 and 1, so the ring's hits are none of triangle 0."""
    r, a = R, 0.5 * R
    through_wall = ((0.0, -10.0, -1.0), (0.0, 20.0, 0.0), (0.0, 0.0, 2.0))  # the plane x = 0
    scene, hit = walls(through_wall, *_octagon(a))
    through = np.zeros((1, 3))
    clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([r]), None, hit, scene.face_normals,
                                   inward=np.zeros((1, 3)), through=through)
    np.testing.assert_allclose(np.abs(through[0]), [1.0, 0.0, 0.0], atol=1e-6)
    got = active(clip[0])
    np.testing.assert_allclose(got[:, 3], [a] * MAX_CHORDS, rtol=1e-5)
    assert radii[0] < 0.52 * r  # a, or a / cos(11.25 deg) (the test above)


def _edge_row_means(f, xs, r):
    """Each disc's mean of f(s) (s the distance from the wall's line x = 0, the part of the disc past it cut off),
    by a fine sum over s with the chord-length weight 2 sqrt(r^2 - (s - x)^2): a quadrature independent of the
    code's (Gauss-Legendre in the angle), good to about 1e-6 here."""
    out = []
    for x in xs:
        s = np.linspace(max(x - r, 0.0), x + r, 400001)
        w = 2 * np.sqrt(np.maximum(r * r - (s - x) ** 2, 0.0))
        out.append(float((w * f(s)).sum() / w.sum()))
    return np.array(out)


def _floor_grid(xs, ys, r):
    """Discs of radius r on the floor at the grid xs x ys, their mesh edges along both axes, no chords:
    (centres, pairs, normals, radii, clip)."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    c = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(len(c)).reshape(X.shape)
    pairs = np.concatenate([np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1),
                            np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1)])
    clip = np.zeros((len(c), MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    return c, pairs, np.tile(UP, (len(c), 1)), np.full(len(c), r), clip


def _edge_grid(h, r, beta, base=1.0, slope=0.8):
    """A floor's grid of discs (8 x 13, h apart, radius r) beside a wall at x = 0, each reading the exact mean of
    E = base + slope s + beta s ln(s / 0.3) over its disc as the wall cuts it, in two channels (1x and 2x):
    (E, centres, normals, offsets, pairs, clip, radii, E at the centres)."""
    c, pairs, n, radii, clip = _floor_grid(np.arange(8) * h, (np.arange(13) - 13 // 2) * h, r)
    cut = c[:, 0] < r
    clip[cut, 0, :3] = [-1.0, 0.0, 0.0]  # the region kept: u.(p - c) <= D, i.e. p.x >= 0
    clip[cut, 0, 3] = c[cut, 0]
    off = centroid_offsets(clip, radii, n)

    def f(s):
        return base + slope * s + beta * np.where(s > 0, s * np.log(np.maximum(s, 1e-300) / 0.3), 0.0)
    E = _edge_row_means(f, c[:, 0], r)[:, None] * np.array([1.0, 2.0])
    return E, c, n, off, pairs, clip, radii, f(c[:, 0])[:, None] * np.array([1.0, 2.0])


@pytest.mark.parametrize("beta", [1.5, -1.0])
def test_recentre_takes_the_concave_edges_log_term_out(beta):
    """Next to a concave edge E has a term s ln(s): from a radiance L0 + a z on the other surface,
    E / pi = L0 / 2 + (a / 2) (s ln(2 H / s) - s) at a distance s from the edge (docs/method.md), a slope that
    is log-infinite at the edge. A floor's grid of discs beside a wall at x = 0 (rows 1 h apart, r = 1.265 h as
    the Cornell box's at 1 M photons), each reading the exact mean of E = 1 + 0.8 s + beta s ln(s / 0.3) over
    its disc as the wall cuts it: recentring with the edge term recovers E at the wall's row and the next
    (the field is in the fit's span, so only the two quadratures' error is left: 1e-4 allows it), while the
    gradient fit alone (edge_log=False, the mutant) leaves the wall's row several per cent off (measured
    -6.0% for beta 1.5, +4.0% for -1; unrecentred -6.7% and +8.0%)."""
    h = 0.05
    E, c, n, off, pairs, clip, radii, truth = _edge_grid(h, 1.265 * h, beta)
    cut = clip[:, 0, 3] < NO_CLIP
    inner = np.abs(c[:, 1]) < 3.5 * h  # away from the grid's ends along the edge
    got = recentre(E, c, n, off, pairs, clip=clip, radii=radii)
    for row in (0, 1):
        m = inner & np.isclose(c[:, 0], row * h)
        np.testing.assert_allclose(got[m], truth[m], rtol=1e-4)
    lin = recentre(E, c, n, off, pairs, clip=clip, radii=radii, edge_log=False)
    m = inner & (c[:, 0] == 0)
    assert np.abs(lin[m] / truth[m] - 1).min() > 0.015  # the term is needed at this size
    np.testing.assert_array_equal(got[~cut], E[~cut])  # uncut discs are not moved


def test_the_edge_fit_moves_a_wall_row_up_to_seventy_per_cent_of_its_value():
    """The edge and corner fits' move is capped at EDGE_MAX_CHANGE (0.7) of the value, the linear fit's at 0.3:
    next to a concave edge where the light rises fast off a dim line (the through room's wall under its roof
    top, whose cut discs read 2.2x the line's value), the wall's row needs a move of some 50%. On the edge
    grid with E = 0.06 + s - 0.5 s ln(s / 0.3) (the row's cut discs read 1.94x its E) the fit recovers the row (within the quadratures' 1e-4);
    capped at 0.3 (the mutant: the linear fit's cap on the edge fits) it stops at 0.7 of the cut disc's
    value, 36% over the row's E. (Measured on the through room, 1 M photons: the roof line 1 mm under the
    roof top 1.54x Cycles-256 at a 0.3 cap, 1.09x at 0.7; the Cornell box at 64 bounces unchanged at 20 k,
    250 k, 500 k and 1 M photons, docs/user_scenes.md.)"""
    h = 0.05
    E, c, n, off, pairs, clip, radii, truth = _edge_grid(h, 1.265 * h, -0.5, base=0.06, slope=1.0)
    row = (np.abs(c[:, 1]) < 3.5 * h) & (c[:, 0] == 0)
    need = 1 - truth[row] / E[row]
    assert need.min() > 0.35 and need.max() < 0.65  # the move this field asks for (0.48): past 0.3, within 0.7
    got = recentre(E, c, n, off, pairs, clip=clip, radii=radii)
    np.testing.assert_allclose(got[row], truth[row], rtol=1e-4)
    capped = recentre(E, c, n, off, pairs, clip=clip, radii=radii, edge_max_change=0.3)
    np.testing.assert_allclose(capped[row], 0.7 * E[row], rtol=1e-12)


def test_the_edge_term_is_left_out_where_its_neighbours_reach_too_few_radii():
    """The edge terms are fitted only where EDGE_RINGS edges reach EDGE_MIN_REACH (2.45) of the disc's radii
    (measured on the Cornell box: with wider discs the term's fit added more noise than it took bias). On the
    edge grid with r = 2 h (a reach of 4 h = 2 r, as a 20 k-photon bake's 2.5x radius) recentring is the
    gradient fit's exactly; with r = 1.5 h (2.67 r, as 500 k photons') the term moves the wall's row (mutants:
    the gate dropped, or inverted)."""
    h = 0.05
    for r, used in ((2.0 * h, False), (1.5 * h, True)):
        E, c, n, off, pairs, clip, radii, _ = _edge_grid(h, r, 1.5)
        got = recentre(E, c, n, off, pairs, clip=clip, radii=radii)
        lin = recentre(E, c, n, off, pairs, clip=clip, radii=radii, edge_log=False)
        row = c[:, 0] == 0
        if used:
            assert np.abs(got[row] / lin[row] - 1).max() > 0.01
        else:
            np.testing.assert_array_equal(got, lin)


def _region_means(f, c, r, step=300):
    """Each disc's mean of f(x, y) over its part in the quadrant x, y >= 0, by the midpoint rule on a grid of
    r / step cells (a quadrature independent of the code's 2D one)."""
    g = (np.arange(-step, step) + 0.5) / step
    X, Y = np.meshgrid(g, g, indexing="ij")
    inside = X * X + Y * Y <= 1.0
    X, Y = X[inside] * r, Y[inside] * r
    out = []
    for cx, cy in c[:, :2]:
        x, y = cx + X, cy + Y
        m = (x >= 0) & (y >= 0)
        out.append(float(f(x[m], y[m]).mean()))
    return np.array(out)


@pytest.mark.parametrize("b1,b2", [(1.5, 1.0), (-1.0, -1.0)])
def test_recentre_takes_the_edge_terms_out_at_a_corner(b1, b2):
    """Two walls at x = 0 and y = 0 meet at a floor's corner vertex (a quarter disc there, its centroid 0.6 r
    off: not recentred before). E = 1 + 0.5 x + 0.3 y + b1 psi(x) + b2 psi(y), psi(s) = s ln(s / 0.3), each
    wall's edge term; each disc reads its exact mean over its part of the quadrant (rows 1 h apart, r = 1.265 h
    as the Cornell box's at 1 M photons). The corner takes each wall's coefficient from the edge discs near it
    along that wall, fitted with the other wall's term too, and fits its gradient: it and the discs cut by both
    walls read E at their vertex within 3e-4 (the field is in their fits' span: only the quadratures' error is
    left, measured 4.7e-5 at most). Mutants, each failing it: the terms off (edge_log=False: the corner
    unmoved, -12.6% for (1.5, 1), +13.9% for (-1, -1)); the corner's second coefficient dropped (-5.4%,
    +5.4%); the edge discs' betas fitted without the other wall's term (its curvature along the edge biased
    them 10-25%: the corner -2.2%, +1.7%); the quarter disc left to max_offset (unmoved)."""
    h = 0.05
    r = 1.265 * h
    c, pairs, n, radii, clip = _floor_grid(np.arange(9) * h, np.arange(9) * h, r)
    for k, (axis, u) in enumerate(((0, [-1.0, 0.0, 0.0]), (1, [0.0, -1.0, 0.0]))):
        cut = c[:, axis] < r
        clip[cut, k, :3] = u
        clip[cut, k, 3] = c[cut, axis]
    off = centroid_offsets(clip, radii, n)

    def psi(s):
        return np.where(s > 0, s * np.log(np.maximum(s, 1e-300) / 0.3), 0.0)

    def f(x, y):
        return 1 + 0.5 * x + 0.3 * y + b1 * psi(x) + b2 * psi(y)
    E = _region_means(f, c, r)[:, None]
    truth = f(c[:, 0], c[:, 1])[:, None]
    got = recentre(E, c, n, off, pairs, max_offset=0.45 * radii, clip=clip, radii=radii)
    both = (c[:, 0] < r) & (c[:, 1] < r)  # the corner and the discs cut by both walls
    np.testing.assert_allclose(got[both], truth[both], rtol=3e-4)
    lin = recentre(E, c, n, off, pairs, max_offset=0.45 * radii, clip=clip, radii=radii, edge_log=False)
    assert abs(lin[0, 0] / truth[0, 0] - 1) > 0.05  # the corner (not moved without the terms)
    np.testing.assert_array_equal(got[(c[:, 0] >= r) & (c[:, 1] >= r)], E[(c[:, 0] >= r) & (c[:, 1] >= r)])


def test_corner_psi_means_against_a_grid():
    """clipping._corner_psi_means (the mean of each line's edge term over a disc both lines cut, by a 1D
    quadrature across each line with the chords trimmed by the other) against the midpoint rule on a 1200^2
    grid over the disc: the walls x = 0 and n.p = 0 through the origin (n at 60 and 110 degrees from the x
    axis: corners of 150 and 70 degrees), five discs cut by one line, both or neither. Within 2e-5 where psi
    is of order 0.1 (measured 1e-6 at most). Mutants: the trim's side flipped (0.06 off), the chords not
    trimmed (2e-3), the theta range not split at the trim's kinks (4e-5)."""
    from detp_bake.detp_addon.clipping import _corner_psi_means, edge_term

    r0 = 0.06
    centers = np.array([[0.01, 0.02, 0], [0.05, 0.03, 0], [0.0, 0.08, 0], [0.12, 0.1, 0], [0.03, 0.0, 0]])
    n = len(centers)
    t1, t2 = np.tile([1.0, 0, 0], (n, 1)), np.tile([0, 1.0, 0], (n, 1))
    for deg in (60.0, 110.0):
        b = math.radians(deg)
        n1 = np.array([math.cos(b), math.sin(b), 0.0])
        u = np.zeros((n, 2, 3))
        u[:, 0] = [-1.0, 0.0, 0.0]  # kept: u.(p - c) <= D, i.e. x >= 0 ...
        u[:, 1] = -n1  # ... and n1.p >= 0
        Dk = np.zeros((n, 2))
        Dk[0] = [centers[0, 0], n1 @ centers[0]]  # disc 0's lines, from its centre
        got = _corner_psi_means(np.zeros(n, int), np.arange(n), centers, t1, t2, u, Dk, np.full(n, r0))
        g = (np.arange(-600, 600) + 0.5) / 600
        X, Y = np.meshgrid(g, g, indexing="ij")
        inside = X * X + Y * Y <= 1.0
        X, Y = X[inside] * r0, Y[inside] * r0
        for k in range(n):
            p = np.stack([centers[k, 0] + X, centers[k, 1] + Y], axis=1)
            s = [p[:, 0], p @ n1[:2]]
            m = (s[0] >= 0) & (s[1] >= 0)
            want = [edge_term(s[q][m], r0).mean() for q in range(2)]
            np.testing.assert_allclose(got[k], want, atol=2e-5)


def test_sum_rows_is_add_at_and_takes_no_rows():
    """clipping._sum_rows (the edge fit's pooled normal equations) sums rows as np.add.at does, bit for bit, and
    takes an empty stack (a target with no edge discs near another: it crashed the bake with reshape(0, -1))."""
    from detp_bake.detp_addon.clipping import _sum_rows

    rng = np.random.default_rng(1)
    x, idx = rng.random((200, 4, 3)), rng.integers(0, 17, 200)
    want = np.zeros((17, 4, 3))
    np.add.at(want, idx, x)
    assert np.array_equal(_sum_rows(x, idx, 17), want)
    assert np.array_equal(_sum_rows(np.zeros((0, 4, 4)), np.zeros(0, np.int64), 5), np.zeros((5, 4, 4)))


def test_a_narrow_post_seen_by_one_probe_alone_is_found_in_every_probe_direction():
    """The PROBES probe directions fan evenly round each disc, half a step off its tangent t
    ((k + 1/2) 2 pi / PROBES in the (t, b) basis): a post only 0.2 rad wide from the disc's centre, straight
    along one probe's direction, is met by that probe alone, and each of PROBES discs (1 m apart, one post
    each) finds its own with the post's chord (u its direction, D its distance). Geometry is exact here, so
    the tolerance is Embree's float32 hit (1e-5 relative)."""
    from detp_bake.detp_addon.sampling import orthonormal_basis

    d, half = 0.5 * R, 0.1  # the post at d from the centre, its half-width 0.1 rad as seen from there
    ang = (np.arange(PROBES) + 0.5) * (2 * math.pi / PROBES)
    centers = np.column_stack([1.0 * np.arange(PROBES), np.zeros(PROBES), np.zeros(PROBES)])
    t, b = orthonormal_basis(np.tile(UP, (PROBES, 1)))
    u = np.cos(ang)[:, None] * t + np.sin(ang)[:, None] * b  # each probe's direction
    quads = []
    for c, uk in zip(centers, u):
        side = np.cross(UP, uk) * d * math.tan(half)
        quads.append((c + d * uk - side + (0, 0, -1), 2 * side, (0, 0, 2)))
    scene, hit = walls(*quads)
    clip, radii, area = clip_discs(centers, np.tile(UP, (PROBES, 1)), np.full(PROBES, R), None, hit,
                                   scene.face_normals)
    found = [len(active(clip[i])) for i in range(PROBES)]
    assert found == [1] * PROBES, f"discs whose post no probe met: {[i for i, f in enumerate(found) if f == 0]}"
    for i in range(PROBES):
        ch = active(clip[i])[0]
        np.testing.assert_allclose(ch[:3], u[i], atol=1e-5)
        assert ch[3] == pytest.approx(d, rel=1e-4)


def test_a_vertex_with_a_surface_a_hair_off_it_weighs_its_sides_by_its_real_corners_only():
    """clip_discs' both-sides rule reads each corner's shading point, a hair (1e-4 here, at the origin) from
    the vertex towards its face (``offsets``, 0 in the slots of corners the vertex does not have). A vertex
    with two corners, their faces' centroids at -+0.05 x (K = 8 slots, six empty), and a wall 3e-5 off it at
    x = +3e-5 (inside the hair): one corner's point on each side, so the surface passes through the disc
    (no chord; ``through`` its normal) and each side weighs 1/2 (``through_w``). The empty slots are no corner
    on either side (they lie at the vertex, 3e-5 from the wall: a mutant that took them would weigh 7 : 1).
    A second vertex (1 m along the wall) with no corners known (all slots empty, as a partly covered disc's,
    bake.py) and no side of its own is on both sides too, at 1/2 each. A third (2 m along) has one corner
    beyond the wall and two on its own side: the + through side weighs its share, 1/3 or 2/3 as ``through``
    points. Exact: counts of corners; the wall's hit is float32 (1e-7 of 0.1 m, under the 3e-5 margin)."""
    scene, hit = walls(((3e-5, -5, -1), (0, 10, 0), (0, 0, 2)))
    offsets = np.zeros((3, 8, 3))
    offsets[0, 0] = [-0.05, 0.0, 0.0]
    offsets[0, 1] = [0.05, 0.0, 0.0]
    offsets[2, :3] = [[0.05, 0.0, 0.0], [-0.05, 0.03, 0.0], [-0.05, -0.03, 0.0]]
    through, tw = np.zeros((3, 3)), np.zeros(3)
    c = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0]])
    clip, radii, area = clip_discs(c, np.tile(UP, (3, 1)), np.full(3, R), None, hit, scene.face_normals,
                                   np.zeros((3, 3)), through=through, offsets=offsets, through_w=tw)
    for i in range(3):
        assert len(active(clip[i])) == 0
        np.testing.assert_allclose(np.abs(through[i]), [1.0, 0.0, 0.0], atol=1e-6)
    assert tw[:2].tolist() == [0.5, 0.5]
    assert tw[2] == pytest.approx(1 / 3 if through[2, 0] > 0 else 2 / 3, abs=1e-12)


def test_a_wall_a_millimetre_off_the_vertex_cuts_on_its_corners_side_even_where_its_faces_lean_across():
    """A wall 1 mm off the vertex (x = +0.001: beyond the corners' hair, 1e-4, within NEAR r): every corner's
    shading point lies on the vertex's side (x < 0.001), though two of its three faces lie mostly across the
    wall (their centroids at x = +0.05, so ``inward``, the faces' pull, points across it too). Cycles shades
    those corners on the vertex's side, so the chord keeps that side: u = +x, D = 0.001. The same with the
    picture mirrored (the wall at x = -0.001). Exact but for the float32 hit (1e-5 of D)."""
    for sgn in (1.0, -1.0):
        scene, hit = walls(((sgn * 0.001, -5, -1), (0, 10, 0), (0, 0, 2)))
        offsets = np.zeros((1, 8, 3))
        offsets[0, :3] = [[sgn * 0.05, 0.02, 0.0], [sgn * 0.05, -0.02, 0.0], [-sgn * 0.05, 0.0, 0.0]]
        through, tw = np.zeros((1, 3)), np.zeros(1)
        clip, radii, area = clip_discs(np.zeros((1, 3)), UP[None], np.array([R]), None, hit, scene.face_normals,
                                       np.array([[sgn, 0.0, 0.0]]), through=through, offsets=offsets,
                                       through_w=tw)
        ch = active(clip[0])
        assert len(ch) == 1 and not through.any()
        np.testing.assert_allclose(ch[0, :3], [sgn, 0, 0], atol=1e-6)
        assert ch[0, 3] == pytest.approx(0.001, rel=1e-4)


def test_a_wall_met_only_past_the_wall_through_the_vertex_is_found_when_it_is_the_scenes_first_triangle():
    """test_probes_go_on_past_a_wall_through_the_vertex's first disc, its second wall (x = -0.5 r) one triangle
    and the scene's first: the probes' second layer meets nothing else, and it still counts (layers are kept
    where any probe met a triangle, index 0 included). Chords as there: (+x, 0) and (-x, 0.5 r)."""
    x0 = -0.5 * R
    tris = np.array([[[x0, -10.0, -1.0], [x0, 0.5, -1.0], [x0, 0.5, 10.0]],
                     [[0.0, -5.0, -1.0], [0.0, 5.0, -1.0], [0.0, 5.0, 1.0]],
                     [[0.0, -5.0, -1.0], [0.0, 5.0, 1.0], [0.0, -5.0, 1.0]]])
    scene = Scene(tris, np.zeros((3, 3)), np.zeros((3, 3)))
    hit = EmbreeTracer(scene).intersect
    clip, radii, area = clip_discs(np.array([[0.0, -0.25, 0.0]]), UP[None], np.array([R]), None, hit,
                                   scene.face_normals, np.array([[-1.0, 0, 0]]))
    np.testing.assert_allclose(active(clip[0]), [[1, 0, 0, 0.0], [-1, 0, 0, 0.5 * R]], atol=1e-5 * R)
