"""Issue 23: discs on coincident surfaces (detp_addon/coincident.py) are found and the bake warns.

Exact cases, no noise: which discs lie where another face lies in their plane over the same place.
- a closed 0.4 m cube standing exactly on a 2 m floor (the issue's case 3): the floor's vertices under the
  cube's bottom face are flagged (the 3 x 3 inside, and the outline ones whose test points fall under it),
  none farther than the outline; the cube 1 mm up: none;
- two coplanar slabs overlapping in a 0.4 m strip: exactly the discs in the strip (and its edges);
- a duplicated face: every disc of it; the open box of test_far_from_origin: none.
"""
import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.coincident import coincident_discs
from detp_bake.detp_addon.scene import PointLight, Scene

from test_failure_cases import grid, mesh_from
import test_far_from_origin as F


def cube(c, s, n=4):
    c = np.asarray(c, float)
    h = s / 2
    return [grid(c + [-h, -h, -h], [0, s, 0], [s, 0, 0], n, n), grid(c + [-h, -h, h], [s, 0, 0], [0, s, 0], n, n),
            grid(c + [-h, -h, -h], [s, 0, 0], [0, 0, s], n, n), grid(c + [-h, h, -h], [0, 0, s], [s, 0, 0], n, n),
            grid(c + [-h, -h, -h], [0, 0, s], [0, s, 0], n, n), grid(c + [h, -h, -h], [0, s, 0], [0, 0, s], n, n)]


def floor_and_cube(z0):
    floor = mesh_from("floor", *grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 20, 20))
    parts = [floor] + [mesh_from(f"cube{i}", P, q) for i, (P, q) in enumerate(cube((0.1, 0.1, 0.2 + z0), 0.4))]
    tris = np.concatenate([t for _, t in parts])
    return floor[0], tris


def _flags(m, tris, radius=0.1):
    P = m.positions
    n = np.tile([0.0, 0.0, 1.0], (len(P), 1)) if np.allclose(m.corner_normals[:, 2], 1) else None
    return coincident_discs(P, n, np.full(len(P), radius), tris)


@pytest.mark.parametrize("z0", [0.0, 1e-3])
def test_a_cube_standing_flush_on_the_floor_is_found(z0):
    floor, tris = floor_and_cube(z0)
    f = _flags(floor, tris)
    d = np.abs(floor.positions[:, :2] - 0.1).max(axis=1)  # Chebyshev distance from the cube's axis
    if z0 > 0:
        assert not f.any()
    else:
        assert f[d < 0.2 - 1e-9].all()  # every vertex strictly under the cube (3 x 3)
        assert not f[d > 0.2 + 1e-9].any()  # none beyond the outline
        assert f.sum() > 9


def test_overlapping_coplanar_slabs_and_duplicates_are_found():
    a = mesh_from("A", *grid((-1.0, -0.5, 1.5), (1.2, 0, 0), (0, 1, 0), 12, 10))
    b = mesh_from("B", *grid((-0.2, -0.5, 1.5), (1.2, 0, 0), (0, 1, 0), 12, 10))
    tris = np.concatenate([a[1], b[1]])
    f = _flags(a[0], tris)
    x = a[0].positions[:, 0]
    assert f[(x > -0.2 + 1e-9) & (x < 0.2 - 1e-9)].all() and not f[x < -0.2 - 1e-9].any()
    assert _flags(a[0], np.concatenate([a[1], a[1]])).all()  # a duplicated mesh
    assert not _flags(a[0], a[1]).any()  # itself alone


def test_the_bake_warns_naming_the_floor_and_not_for_a_clean_box():
    floor, tris = floor_and_cube(0.0)
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0.1, 0.1, 0.2]), np.full(3, 500.0))])
    rep = bake(scene, [floor], BakeSettings(photons=5_000, backend="CPU"))
    note = [w for w in rep.warnings if "coincides with their surface" in w]
    assert len(note) == 1 and "floor (" in note[0], rep.warnings
    scene, meshes = F.open_box((0.0, 0.0, 0.0))
    rep = bake(scene, meshes, BakeSettings(photons=5_000, backend="CPU"))
    assert not any("coincides" in w for w in rep.warnings)


@pytest.mark.parametrize("backend", ["CPU", "GPU"])
@pytest.mark.parametrize("direct", ["shadow_rays", "photons"])
def test_a_light_in_a_cube_standing_flush_on_the_floor_leaves_the_floor_dark(direct, backend):
    """The issue's case 3: a 500 W light inside a closed cube standing exactly on the floor read up to 481
    under the cube and 1.8 on average over the whole floor (its outline discs). Cycles reads 0 everywhere:
    the cube's bottom face covers the floor there (a ray from the floor meets it at distance 0), and nothing
    leaves the cube. Now the covered discs are 0, the outline discs take their uncovered side, and photons
    that land on the covered floor are absorbed. Exactly 0 with shadow rays (the extension's default) and
    with photons alone: a photon that ends on the inside of the cube's wall within 1e-4 L of the floor was
    carried on through it by the end tolerance, onto the floor outside (docs/leaks.md; 5 outline discs at up to
    0.060 at this count and seed, 1.9e-4 of the 316 the cube's inside floor receives), and is not now: a
    crossing past a segment's end counts only for discs in its end face's plane (predicate.crossing_mask).
    The GPU backend (its compute mode's plane gather: gather.row_past_end) the same. Mutant: batch_flux without
    the end faces (today's tolerance for every disc) fails the photons cases (0.0599 on both backends)."""
    floor, tris = floor_and_cube(0.0)
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0.1, 0.1, 0.2]), np.full(3, 500.0))])
    rep = bake(scene, [floor], BakeSettings(photons=50_000, backend=backend, direct=direct))
    assert np.all(rep.values[0] == 0.0), (direct, backend, float(rep.values[0].max()))


@pytest.mark.parametrize("chunk", [1 << 20, 7, 1])
def test_near_overlaps_is_every_centre_in_a_pairs_grown_box(monkeypatch, chunk):
    """_near_overlaps against its definition, pair by pair: the discs whose centre lies in the box where a
    pair's two triangles' boxes meet, grown by its margin. Many boxes at once, in chunks of any size (1: each
    box its own chunk; 7: boxes split across chunks), and a box past the chunk alone, give the same set."""
    from detp_bake.detp_addon import coincident as C

    monkeypatch.setattr(C, "NEAR_CHUNK", chunk)
    rng = np.random.default_rng(3)
    T = 300
    tri = rng.random((T, 1, 3)) * 4 + rng.normal(size=(T, 3, 3)) * 0.4
    tri = np.concatenate([tri, tri + rng.normal(size=(T, 1, 3)) * 0.1])  # each with a shifted copy: pairs
    I, J = np.arange(T), T + np.arange(T)
    c = rng.random((4000, 3)) * 5 - 0.5
    r = rng.random(4000) * 0.05 + 0.01
    size = float(np.ptp(tri.reshape(-1, 3), axis=0).max())
    grow = 4.0 * (C.NUDGE + C.PLANE_TOL) * float(r.max()) + 4.0 * C.SCENE_TOL * size
    lo = np.maximum(tri[I].min(axis=1), tri[J].min(axis=1)) - grow
    hi = np.minimum(tri[I].max(axis=1), tri[J].max(axis=1)) + grow
    want = ((c[:, None] >= lo[None]) & (c[:, None] <= hi[None])).all(axis=2).any(axis=1)
    assert 100 < want.sum() < len(c)  # (neither none nor all: the test can tell)
    assert np.array_equal(C._near_overlaps(c, r, tri, I, J), want)
