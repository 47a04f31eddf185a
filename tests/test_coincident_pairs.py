"""coincident.coincident_pairs' shortcuts (issue 26: the check's fixed cost) find exactly what testing every
pair finds.

The search keeps candidates to pairs in one plane (offsets chained by gaps of at most the tolerance) and drops
the pairs whose 2D boxes only touch (a mesh's neighbours) where both triangles are sound (``_sound``: not
slivers, not tiny far from the origin), before the exact overlap test (``_overlap_2d``). The reference here
runs that exact test on every pair of triangles with the same normal key and offsets within the tolerance,
in the same projection: exact geometry, no noise, so the two must give the same pairs.
The scene holds what must be skipped (a floor and a ceiling over it, grids of touching neighbours, parallel
walls) and what must be found (a cube standing flush on the floor, overlapping slabs, a face duplicated
half a tolerance off its plane, a tilted duplicated grid), ~1,100 triangles (about a second).
"""
import numpy as np

from detp_bake.detp_addon import coincident as C

from test_coincident import cube
from test_failure_cases import grid


def _tris(P, q):
    P, q = np.asarray(P, float), np.asarray(q)
    return P[q[:, [0, 1, 2]]] if q.shape[1] == 3 else np.concatenate([P[q[:, [0, 1, 2]]], P[q[:, [0, 2, 3]]]])


def scene():
    g = lambda *a: _tris(*grid(*a))  # noqa: E731
    parts = [g((-1, -1, 0), (2, 0, 0), (0, 2, 0), 10, 10),  # floor
             g((-1, -1, 2), (0, 2, 0), (2, 0, 0), 10, 10),  # ceiling (facing down: the floor's normal group)
             g((-1, -1, 0), (0, 2, 0), (0, 0, 2), 6, 6),  # two parallel walls
             g((1, -1, 0), (0, 0, 2), (0, 2, 0), 6, 6),
             g((-0.9, -0.9, 1.0), (0.8, 0, 0), (0, 0.6, 0), 4, 3),  # two slabs overlapping in one plane
             g((-0.5, -0.9, 1.0), (0.8, 0, 0), (0, 0.6, 0), 4, 3)]
    parts += [_tris(*c) for c in cube((0.3, 0.3, 0.2), 0.4, n=3)]  # standing flush on the floor
    tilt = g((0.2, -0.8, 0.5), (0.5, 0.1, 0.3), (-0.1, 0.5, 0.05), 4, 4)
    parts += [tilt, tilt[5:9]]  # a tilted grid with four of its faces duplicated
    tris = np.concatenate(parts)
    dup = tris[3].copy()
    dup[:, 2] += 1e-6  # half the scene's tolerance (1e-6 x its 2 m) off the floor's plane: still coincident
    return np.concatenate([tris, dup[None]])


def reference_pairs(tri):
    """Every pair of the same normal key with offsets within the tolerance, through _overlap_2d, in the
    projection coincident_pairs uses for the key's group."""
    T = len(tri)
    fn, ok = C._unit_normals(tri)
    tol = C.SCENE_TOL * float(np.ptp(tri.reshape(-1, 3), axis=0).max())
    big = np.argmax(np.abs(fn), axis=1)
    nc = fn * np.where(fn[np.arange(T), big] < 0, -1.0, 1.0)[:, None]
    nkey = np.round(nc / 1e-4).astype(np.int64)
    idx = np.flatnonzero(ok)
    _, g = np.unique(nkey[idx], axis=0, return_inverse=True)
    g = g.reshape(-1)
    out = []
    for gi in np.flatnonzero(np.bincount(g) >= 2):
        m = idx[g == gi]
        nm = nc[m].mean(axis=0)
        nm /= np.linalg.norm(nm)
        a = np.cross(nm, [1.0, 0.0, 0.0] if abs(nm[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(nm, a)
        uv = np.stack([tri[m] @ a, tri[m] @ b], axis=-1)
        off = (tri[m] @ nm).mean(axis=1)
        pi, pj = np.triu_indices(len(m), 1)
        near = np.abs(off[pi] - off[pj]) <= tol
        pi, pj = pi[near], pj[near]
        hit = C._overlap_2d(uv[pi], uv[pj])
        out += zip(m[pi[hit]].tolist(), m[pj[hit]].tolist())
    return sorted(out)


def test_the_shortcuts_find_exactly_the_pairs_every_pair_tested_finds():
    tri = scene()
    I, J = C.coincident_pairs(tri)
    got = sorted(zip(I.tolist(), J.tolist()))
    want = reference_pairs(tri)
    assert len(want) > 40  # the cube on the floor, the slabs, the duplicates: all there to be found
    assert got == want
    # The face half a tolerance off the floor, and the tilted duplicates, among them.
    n = len(tri)
    assert any(j == n - 1 for _, j in got) and (3, n - 1) in got
    tilted = len(tri) - 1 - 4
    assert all((tilted - 32 + 5 + k, tilted + k) in got for k in range(4))


def test_sound_leaves_slivers_and_small_far_faces_to_the_exact_test():
    """Only where _overlap_2d's barycentric tests err by far less than INSIDE_EPS may its answer be assumed
    from the boxes: a 1 x 1 right triangle is sound, a 1 x 1e-3 sliver is not (twice its area over its
    longest edge squared 1e-3 < SOUND_SHAPE), nor the same right triangle 1e4 of its size from the origin
    (> SOUND_REACH), nor a degenerate one; 100 sizes off it is."""
    right = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    sliver = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1e-3, 0]])
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    tri = np.stack([right, sliver, right + [1e4, 0, 0], right + [100, 0, 0], flat])
    fn, _ = C._unit_normals(tri)
    assert C._sound(tri, fn).tolist() == [True, False, False, True, False]


def test_a_bake_finds_the_pairs_once_and_still_warns(monkeypatch):
    """The tracer's cover table and the bake's coincident check read the same pairs: found once a bake (they
    were found twice, 0.25 s each on the Cornell box), and the check still fires on the cube on the floor."""
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from detp_bake.detp_addon.scene import PointLight, Scene
    from test_coincident import floor_and_cube

    calls = []
    real = C.coincident_pairs
    monkeypatch.setattr(C, "coincident_pairs", lambda *a, **k: calls.append(1) or real(*a, **k))
    floor, tris = floor_and_cube(0.0)
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0.1, 0.1, 0.2]), np.full(3, 500.0))])
    rep = bake(scene, [floor], BakeSettings(photons=5_000, backend="CPU"))
    assert len(calls) == 1
    assert any("coincides with their surface" in w and "floor (" in w for w in rep.warnings), rep.warnings
