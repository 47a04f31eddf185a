# SPDX-License-Identifier: GPL-3.0-or-later
"""The segments' end faces (predicate.crossing_mask's end_face, faces): a crossing past a segment's end, within
the end tolerance, counts only for the discs whose plane holds the face it ended on (docs/leaks.md).

A floor (z = 0) of 400 flat discs and a wall of no thickness (x = 0) standing on it. A segment that ends on the
wall's inside 1e-6 above the floor crosses the floor's plane 1.4e-6 past its end, well inside L (1 + 1e-4), just
outside the wall: the floor discs there counted it (the leak of a lamp in a closed box standing on a floor). A
segment that ends on the floor with its length a few ulps short of the plane is the case the tolerance is for:
it counts, once per disc that holds its point. Each path the CPU bake takes is checked: the brute force, the
grid walk, the end-point gather (flush discs), the plane gather with and without the lattice's sure rows.

Mutants: crossing_mask without the end-face test (the arguments ignored) fails the wall rows on every path;
the lattice's sure rows with the end tolerance for every end face (``tcap`` left at L (1 + tol)) fails the
lattice case; ``on_face`` that rejects every face (the t > L crossings dropped) fails the floor rows.
"""
from __future__ import annotations

import numpy as np
import pytest

from detp_bake.detp_addon import lattice as LA
from detp_bake.detp_addon import planes as PL
from detp_bake.detp_addon.estimate import disc_flux
from detp_bake.detp_addon.predicate import face_table

R = 0.08


def _floor_and_wall(z0=0.0):
    g = (np.arange(20) - 9.5) * 0.1
    X, Y = np.meshgrid(g, g, indexing="ij")
    c = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z0)])
    n = np.tile([0.0, 0.0, 1.0], (len(c), 1))
    r = np.full(len(c), R)
    floor = [[[-1, -1, 0], [1, -1, 0], [1, 1, 0]], [[-1, -1, 0], [1, 1, 0], [-1, 1, 0]]]
    wall = [[[0, -1, 0], [0, 1, 0], [0, 1, 1]], [[0, -1, 0], [0, 1, 1], [0, -1, 1]]]
    return c, n, r, face_table(np.array(floor + wall, np.float64) + [0.0, 0.0, z0])


def _segments(reps=1, z0=0.0):
    """(o, d, L, end_face, expected hits per disc function): rows ending on the wall 1e-6 above the floor (face
    2) and rows ending on the floor a few ulps short of its plane (face 0), each repeated ``reps`` times with
    small shifts along y (the lattice's sure rows need many)."""
    o, d, L, f, ends = [], [], [], [], []
    rng = np.random.default_rng(5)
    for k in range(reps):
        y = rng.uniform(-0.6, 0.6)
        # On the wall's inside (x = 0, from x < 0), 1e-6 above the floor, heading down and out at 45 degrees.
        e = np.array([0.0, y, z0 + 1e-6])
        s = e + np.array([-0.5, 0.1, 0.5])
        dd = (e - s) / np.linalg.norm(e - s)
        o.append(s), d.append(dd), L.append(np.linalg.norm(e - s)), f.append(2), ends.append(None)
        # On the floor, its length 4 ulps short of the plane: t = L (1 + ~1e-15) > L.
        p = np.array([rng.uniform(-0.8, 0.8), y, z0])
        s = p + np.array([0.3, -0.2, 0.7])
        dd = (p - s) / np.linalg.norm(p - s)
        t = (z0 - s[2]) / dd[2]
        Lf = t
        for _ in range(4):
            Lf = np.nextafter(Lf, 0.0)
        o.append(s), d.append(dd), L.append(Lf), f.append(0), ends.append(s + t * dd)
    return np.array(o), np.array(d), np.array(L), np.array(f, np.int64), ends


def _expected(c, ends, n_rows):
    """(M, rows) 0/1: the floor rows hit every disc that holds their point, the wall rows none."""
    want = np.zeros((len(c), n_rows))
    for k, p in enumerate(ends):
        if p is not None:
            want[:, k] = np.linalg.norm(c - p, axis=1) <= R
    return want


PATHS = {
    "brute": dict(backend="brute"),
    "grid walk": dict(backend="cpu"),
    "end-point gather": dict(backend="cpu", flush="all"),
    "plane gather": dict(backend="cpu", plane="groups"),
}


@pytest.mark.parametrize("z0", [0.0, 0.7])
@pytest.mark.parametrize("path", list(PATHS))
def test_a_crossing_past_the_end_counts_only_on_the_end_faces_plane(path, z0):
    """(z0: the floor 0.7 m up, its plane off the origin; mutant, predicate 41: the face's offset from the disc
    measured by fv + c, which is 0 only on a plane through the origin, lost the floor rows there.)"""
    c, n, r, faces = _floor_and_wall(z0)
    o, d, L, f, ends = _segments(z0=z0)
    kw = dict(PATHS[path])
    if kw.get("flush") == "all":
        kw["flush"] = np.ones(len(c), bool)
    if kw.get("plane") == "groups":
        kw["plane"] = PL.plane_groups(c, n, r)
        assert (kw["plane"] == 0).all()
    P = np.eye(len(o))  # one channel per row: each row's hits seen apart
    got = disc_flux(o, d, L, P, c, n, r, end_face=f, faces=faces, **kw)
    want = _expected(c, ends, len(o))
    assert want[:, 1].sum() >= 1
    np.testing.assert_array_equal(got, want)
    # Without the end faces (today's callers) the wall row reaches the floor discs outside the wall.
    old = disc_flux(o, d, L, P, c, n, r, **kw)
    assert old[:, 0].sum() >= 1 and np.array_equal(old[:, 1], want[:, 1])


def test_the_lattices_sure_rows_keep_the_end_face(monkeypatch):
    """Enough rows for the lattice's sure rows to run (a gather made to take every group, min_ratio 0): the
    wall rows are not sure there (their end face is not the floor's plane) and the pair tests drop them."""
    c, n, r, faces = _floor_and_wall()
    o, d, L, f, ends = _segments(reps=300)
    stats = []

    def gather(*a, **k):
        keep, st = LA.lattice_gather(*a, **dict(k, min_ratio=0.0))
        stats.append(st)
        return keep, st

    monkeypatch.setattr(PL, "lattice_gather", gather)
    labels = PL.plane_groups(c, n, r)
    P = np.column_stack([np.arange(len(o)) % 2 == 0, np.arange(len(o)) % 2 == 1]).astype(np.float64)
    got = disc_flux(o, d, L, P, c, n, r, end_face=f, faces=faces, backend="cpu", plane=labels)
    assert stats and stats[0]["sure_rows"] > 0, stats
    want = _expected(c, ends, len(o)) @ P
    assert want[:, 1].sum() > 100
    np.testing.assert_array_equal(got, want)
    brute = disc_flux(o, d, L, P, c, n, r, end_face=f, faces=faces, backend="brute")
    np.testing.assert_array_equal(brute, want)


@pytest.mark.parametrize("path", ["brute", "plane gather"])
def test_a_rounding_sized_reach_keeps_the_end_face_and_a_concave_one_its_carry(path):
    """Flat discs get a reach of rounding size (1e-24 to 2e-6 r on the Cornell box's walls): the end face
    holds for them. A reach past FACE_PLANE_TOL r (a concave disc's) keeps today's carry past the end.
    Mutant: the exemption for any reach > 0 (as first written) fails the rounding case."""
    c, n, r, faces = _floor_and_wall()
    o, d, L, f, ends = _segments()
    P = np.eye(len(o))
    kw = dict(PATHS[path])
    if kw.get("plane") == "groups":
        kw["plane"] = PL.plane_groups(c, n, r)
    want = _expected(c, ends, len(o))
    tiny = np.full(len(c), 1e-6 * R)
    np.testing.assert_array_equal(disc_flux(o, d, L, P, c, n, r, reach=tiny, end_face=f, faces=faces, **kw), want)
    big = np.full(len(c), 1e-2 * R)
    old = disc_flux(o, d, L, P, c, n, r, reach=big, **kw)
    assert old[:, 0].sum() >= 1
    np.testing.assert_array_equal(disc_flux(o, d, L, P, c, n, r, reach=big, end_face=f, faces=faces, **kw), old)


@pytest.mark.parametrize("lattice", [False, True])
def test_the_gpu_plane_gather_keeps_the_end_face(lattice):
    """The GPU backend's compute mode, plane gather (gather.run_planes): a row whose end face surely lies in no
    member's plane is cut at L (gather.row_past_end), the rest keep the tolerance. ``lattice`` False: every
    steep row on the GPU; True with 300 repeats: the host lattice's sure rows too. Mutant: run_planes'
    window at L (1 + tol) for every row (row_past_end all True) fails the wall rows."""
    from detp_bake.detp_addon.backends import gpu_disc_flux

    c, n, r, faces = _floor_and_wall()
    o, d, L, f, ends = _segments(reps=300 if lattice else 1)
    labels = PL.plane_groups(c, n, r)
    P = np.column_stack([np.arange(len(o)) % 2 == 0, np.arange(len(o)) % 2 == 1]).astype(np.float64)
    want = _expected(c, ends, len(o)) @ P
    got = gpu_disc_flux(o, d, L, P, c, n, r, plane=labels, end_face=f, faces=faces, mode="compute",
                        lattice=1e-9 if lattice else False)
    assert np.all(got[:, 0] == 0.0), got[:, 0].max()
    np.testing.assert_allclose(got[:, 1], want[:, 1], rtol=1e-6, atol=0)
    old = gpu_disc_flux(o, d, L, P, c, n, r, plane=labels, mode="compute", lattice=1e-9 if lattice else False)
    assert old[:, 0].sum() >= 1


def test_one_pair_at_a_time_keeps_the_end_face():
    """crossing_mask on one (segment, disc) pair (scalars, as a caller checking a single crossing passes them):
    the floor row past its end counts on its own face, the wall row does not, a row ending short of the
    plane counts neither way; with one chord a point on its kept side counts and one beyond does not
    (mutants, predicate 89 and 77: the end-face test inverted on one pair, the chord's test inverted)."""
    from detp_bake.detp_addon.predicate import crossing_mask

    c, n, r, faces = _floor_and_wall()
    o, d, L, f, ends = _segments()
    j = int(np.argmin(np.linalg.norm(c - ends[1], axis=1)))  # the disc under the floor row's end
    k = int(np.argmin(np.linalg.norm(c - (o[0] + L[0] * d[0] + [1e-3, 0, 0]), axis=1)))  # outside the wall
    assert crossing_mask(o[1], d[1], L[1], c[j], n[j], r[j], end_face=int(f[1]), faces=faces)
    assert not crossing_mask(o[0], d[0], L[0], c[k], n[k], r[k], end_face=int(f[0]), faces=faces)
    assert crossing_mask(o[0], d[0], L[0], c[k], n[k], r[k])  # (without the end faces: the leak)
    assert not crossing_mask(o[1], d[1], 0.5 * L[1], c[j], n[j], r[j], end_face=int(f[1]), faces=faces)
    p = ends[1] - c[j]
    u = np.array([p[0], p[1], 0.0]) / np.linalg.norm(p[:2])  # a chord across the disc, the point on its u side
    keep, cut = np.append(u, u @ p + 1e-3), np.append(u, u @ p - 1e-3)
    assert crossing_mask(o[1], d[1], L[1], c[j], n[j], r[j], clip=keep, end_face=int(f[1]), faces=faces)
    assert not crossing_mask(o[1], d[1], L[1], c[j], n[j], r[j], clip=cut, end_face=int(f[1]), faces=faces)
