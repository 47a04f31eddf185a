"""Plane groups and the plane gather (detp_addon/planes.py, issue 13): exact against brute force.

The plane gather changes which (segment, disc) pairs are *tested*, never the predicate, so the only
difference allowed from the all-pairs reference is float64 summation order: 1e-9 of the largest flux (as
in test_estimate.py and test_crossings.py). A pair the gather misses is a whole segment's power, far above
that (each segment's power here is uniform in [0, 1)).

- Adversarial segments at coplanar discs whose centres and normals are perturbed within the grouping
  tolerance (so the group's plane is not any disc's own): aimed at the rim from the front, grazing
  (d.n from -1e-2 down to -1e-12, and 0), ending on the plane or just short of it, long, and random.
- The synthetic Embree scene of test_crossings.py (open edges, convex edges, a mat above the floor, a
  sphere, a transparent sheet): every disc that falls in a group, flush or not.
- Reach and clip chords on grouped discs.
- Any labelling is exact (a group's plane and bounds are fitted to its members: labels decide the speed
  only); the premises: with the grazing pairs left out, or with a group's delta understated, the sum is
  wrong.
"""
import numpy as np
import pytest

from detp_bake.detp_addon import planes as PL
from detp_bake.detp_addon.estimate import EstimatorError, disc_flux
from detp_bake.detp_addon.inputs import Rays, Targets


def rays_of(S, et=1e-4):
    """The segments of a fixture dict as the estimators' record."""
    return Rays(S["o"], S["d"], S["L"], S["P"], et)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def assert_same(a, b):
    scale = max(1.0, float(np.abs(b).max()))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale)


def coplanar_discs(rng, M=400):
    """Two planes of discs (z = 0.3, and one tilted through (0.5, 0.5, 0.5)); each disc's centre moved up
    to 2e-7 off its plane and its normal tilted up to 2e-7: inside one group, never exactly on its plane."""
    out = []
    for nrm, p0 in (([0, 0, 1.0], [0, 0, 0.3]), (unit(np.array([0.3, -0.2, 1.0])), [0.5, 0.5, 0.5])):
        nrm = unit(np.asarray(nrm, float))
        a = unit(np.cross(nrm, [1.0, 0, 0]))
        b = np.cross(nrm, a)
        uv = rng.uniform(-1, 1, (M, 2))
        c = np.asarray(p0) + uv[:, :1] * a + uv[:, 1:] * b + rng.uniform(-2e-7, 2e-7, (M, 1)) * nrm
        n = unit(nrm + rng.uniform(-2e-7, 2e-7, (M, 3)))
        out.append((c, n))
    c = np.concatenate([x[0] for x in out])
    n = np.concatenate([x[1] for x in out])
    r = rng.uniform(0.03, 0.12, len(c))
    return c, n, r


def adversarial_segments(rng, c, n, r, k=800):
    rays = []

    def aim(j, rad, dn, dist, ends=None):
        nj = n[j]
        t1 = unit(np.cross(nj, rng.normal(size=(len(j), 3))))
        target = c[j] + t1 * (rad * r[j])[:, None]
        b = unit(np.cross(nj, rng.normal(size=(len(j), 3))))
        s = np.sqrt(np.clip(1 - dn * dn, 0, 1))
        dd = unit(b * s[:, None] + nj * dn[:, None])
        o = target - dd * dist[:, None]
        rays.append((o, dd, dist * 2 if ends is None else ends))

    M = len(c)
    aim(rng.integers(0, M, k), rng.uniform(0.99, 1.01, k), -rng.uniform(0.05, 1, k), rng.uniform(0.05, 0.5, k))
    dn = -np.logspace(-12, -2, k)
    dn[::10] = 0.0
    aim(rng.integers(0, M, k), rng.uniform(0, 1.0, k), dn, rng.uniform(0.001, 0.3, k))
    dist = rng.uniform(0.05, 0.5, k)
    aim(rng.integers(0, M, k), rng.uniform(0, 0.99, k), -rng.uniform(0.1, 1, k), dist,
        ends=dist * rng.choice([1.0, 1 - 1e-5, 1 + 1e-5, 1 - 1e-3, 1 - 1e-4], k))
    aim(rng.integers(0, M, k), rng.uniform(0, 1.0, k), -rng.uniform(0.05, 1, k), rng.uniform(3, 10, k),
        ends=np.full(k, 50.0))
    N0 = 4000
    rays.append((rng.uniform(-1.5, 1.5, (N0, 3)), unit(rng.normal(size=(N0, 3))), rng.uniform(0.01, 3.0, N0)))
    o = np.concatenate([x[0] for x in rays])
    d = unit(np.concatenate([x[1] for x in rays]))
    L = np.concatenate([x[2] for x in rays])
    return o, d, L, rng.random((len(o), 2))


@pytest.fixture(scope="module")
def coplanar():
    rng = np.random.default_rng(21)
    c, n, r = coplanar_discs(rng)
    o, d, L, P = adversarial_segments(rng, c, n, r)
    return dict(c=c, n=n, r=r, o=o, d=d, L=L, P=P, ref=disc_flux(o, d, L, P, c, n, r, backend="brute"),
                rng=rng)


def test_groups_of_perturbed_coplanar_discs(coplanar):
    lab = PL.plane_groups(coplanar["c"], coplanar["n"], coplanar["r"])
    assert sorted(np.bincount(lab)) == [400, 400]
    idx = PL.PlaneIndex(coplanar["c"], coplanar["n"], coplanar["r"], lab)
    # The perturbation (2e-7 of offset, 2e-7 of tilt over r <= 0.12) is in each group's delta.
    assert np.all(idx.delta > 1e-7) and np.all(idx.delta < 1e-6)


def test_plane_gather_equals_brute_on_adversarial_segments(coplanar):
    S = coplanar
    got = PL.plane_gather(rays_of(S), Targets(S["c"], S["n"], S["r"]))
    assert (S["ref"][:, 0] > 0).sum() > 0.9 * len(S["r"])
    assert_same(got, S["ref"])
    # The grazing case is in the data: the pairs found only by the grazing search carry power.
    idx = PL.plane_index(S["c"], S["n"], S["r"], PL.plane_groups(S["c"], S["n"], S["r"]))
    _, _, _, gz_s, gz_g = PL.queries(idx, rays_of(S))
    assert len(gz_s) > 50


def test_without_the_grazing_search_the_sum_is_wrong(coplanar, monkeypatch):
    """The premise of the grazing search: segments within cos_g of the plane do cross discs."""
    S = coplanar
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    monkeypatch.setattr(PL, "grazing_pairs", lambda *a, **k: empty)
    got = PL.plane_gather(rays_of(S), Targets(S["c"], S["n"], S["r"]))
    assert np.abs(got - S["ref"]).max() > 1e-3


def test_reach_and_clip_on_grouped_discs(coplanar):
    S = coplanar
    rng = np.random.default_rng(5)
    M = len(S["r"])
    reach = np.where(rng.random(M) < 0.3, rng.uniform(0, 0.05, M), 0.0)
    clip = np.zeros((M, 2, 4))
    clip[..., 3] = 1e30
    cut = rng.random(M) < 0.4
    u = unit(np.cross(S["n"][cut], rng.normal(size=(cut.sum(), 3))))
    clip[cut, 0, :3] = u
    clip[cut, 0, 3] = rng.uniform(-0.5, 0.8, cut.sum()) * S["r"][cut]
    # Segments that stop 1-3 cm short of the plane: only a reach counts them.
    j = rng.integers(0, M, 1500)
    dd = unit(-S["n"][j] + 0.5 * rng.normal(size=(1500, 3)))
    dd[np.einsum("ij,ij->i", dd, S["n"][j]) > -0.2] = -S["n"][j][np.einsum("ij,ij->i", dd, S["n"][j]) > -0.2]
    o = S["c"][j] - dd * 0.3
    L = np.full(1500, 0.3) - rng.uniform(0.01, 0.03, 1500) / np.abs(np.einsum("ij,ij->i", dd, S["n"][j]))
    o = np.concatenate([S["o"], o])
    d = np.concatenate([S["d"], dd])
    L = np.concatenate([S["L"], L])
    P = rng.random((len(o), 2))
    ref = disc_flux(o, d, L, P, S["c"], S["n"], S["r"], backend="brute", reach=reach, clip=clip)
    no_reach = disc_flux(o, d, L, P, S["c"], S["n"], S["r"], backend="brute", clip=clip)
    assert np.abs(ref - no_reach).max() > 1.0  # the reach matters in this data
    got = PL.plane_gather(Rays(o, d, L, P, 1e-4), Targets(S["c"], S["n"], S["r"], reach=reach, clip=clip))
    assert_same(got, ref)
    # And through the estimator's split (labels given, CPU backend).
    lab = PL.plane_groups(S["c"], S["n"], S["r"])
    assert_same(disc_flux(o, d, L, P, S["c"], S["n"], S["r"], reach=reach, clip=clip, plane=lab), ref)


def test_any_labelling_is_exact(coplanar):
    """A group's plane, delta and grazing bound are fitted to its members, so labels only decide the speed:
    discs of both planes mixed into random groups (delta ~ 0.5 m: every segment is grazing) still sum as
    brute force."""
    S = coplanar
    rng = np.random.default_rng(9)
    bad = rng.integers(0, 3, len(S["r"]))
    got = disc_flux(S["o"], S["d"], S["L"], S["P"], S["c"], S["n"], S["r"], plane=bad)
    assert_same(got, S["ref"])


def test_an_understated_delta_loses_crossings(coplanar, monkeypatch):
    """The premise of delta: with the plane taken as every disc's own (delta 0), the grazing segments at
    discs 2e-7 off the plane are searched at the wrong place and their crossings are lost."""
    S = coplanar
    orig = PL._plane_of

    def no_delta(c, n, r, scale):
        ng, og, delta, cos, rmed = orig(c, n, r, scale)
        return ng, og, 0.0, PL.COS_FLOOR, rmed

    monkeypatch.setattr(PL, "_plane_of", no_delta)
    PL._CACHE.clear()
    got = PL.plane_gather(rays_of(S), Targets(S["c"], S["n"], S["r"]))
    PL._CACHE.clear()
    assert np.abs(got - S["ref"]).max() > 1e-3


def test_synthetic_scene_every_grouped_disc_against_brute():
    """The Embree-traced scene of test_crossings.py: discs on open and convex edges, on the floor under a
    mat, on a transparent sheet, tilted and in the air; every disc that falls in a group, by the plane
    gather, against brute force, and the whole set through the split (walk and end-point gather for the
    rest) against brute force."""
    import test_crossings as TC
    from detp_bake.detp_addon import crossings as X

    rng = np.random.default_rng(7)
    scene, part, names = TC.synthetic_scene()
    c, n, r, f, kind = TC.surface_discs(scene, part, names, rng, 2500)
    o, d, L, P, tracer = TC.trace_paths(scene, rng, 20000)
    lab = PL.plane_groups(c, n, r)
    g = lab >= 0
    assert g.sum() > 1500 and (lab.max() + 1) >= 8
    # Grouped discs on the open floor edge, the block's convex edges, the transparent sheet: not flush.
    flush = X.flush_discs(c, n, r, scene.triangles, tracer.intersect, opaque=~scene.maybe_transparent)
    assert (g & ~flush).sum() > 200
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute")
    assert_same(PL.plane_gather(Rays(o, d, L, P, 1e-4), Targets(c[g], n[g], r[g], plane=lab[g])), ref[g])
    assert_same(disc_flux(o, d, L, P, c, n, r, flush=flush, plane=lab), ref)


def test_groups_need_min_size_and_a_thin_plane():
    rng = np.random.default_rng(2)
    c = np.column_stack([rng.uniform(-1, 1, (50, 2)), np.zeros(50)])
    n = np.tile([0.0, 0, 1], (50, 1))
    r = np.full(50, 0.1)
    assert (PL.plane_groups(c[:7], n[:7], r[:7]) == -1).all()  # fewer than MIN_GROUP
    assert (PL.plane_groups(c, n, r) == 0).all()
    # A curved patch (normals spread) forms no group; a group cap keeps the largest.
    n2 = unit(n + rng.normal(scale=0.05, size=n.shape))
    assert (PL.plane_groups(c, n2, r) == -1).all()
    c3 = np.concatenate([c, c[:20] + [0, 0, 1.0]])
    n3 = np.concatenate([n, n[:20]])
    r3 = np.concatenate([r, r[:20]])
    lab = PL.plane_groups(c3, n3, r3, max_groups=1)
    assert (lab[:50] == 0).all() and (lab[50:] == -1).all()


def test_bad_plane_argument_is_a_clear_error():
    o = np.zeros((1, 3))
    d = np.array([[0, 0, -1.0]])
    with pytest.raises(EstimatorError, match="plane"):
        disc_flux(o, d, [1.0], [1.0], np.zeros((2, 3)), np.array([[0, 0, 1.0]] * 2), [0.1, 0.1],
                  plane=np.zeros(3, int))
    with pytest.raises(EstimatorError, match="plane"):
        disc_flux(o, d, [1.0], [1.0], np.zeros((2, 3)), np.array([[0, 0, 1.0]] * 2), [0.1, 0.1],
                  plane=np.zeros(2))


def test_snap_normals_makes_a_face_of_rounded_normals_flat_and_leaves_curved_ones():
    """A planar face's discs whose normals differ by float rounding (1e-7, a rotated block's two triangles)
    get one normal bit for bit, the group's mean, within 1e-6 of each; a gently curved patch (normals 1e-4
    apart, still one group) and ungrouped discs keep theirs. Then lattice.is_flat sees the face as flat."""
    from detp_bake.detp_addon.lattice import is_flat

    rng = np.random.default_rng(3)
    M = 600
    ax = np.array([0.3, -0.5, 0.81])
    ax /= np.linalg.norm(ax)
    n = np.tile(ax, (M, 1))
    n[:200] += rng.uniform(-1e-7, 1e-7, (200, 3))       # group 0: rounding
    n[200:400] += rng.uniform(-2e-4, 2e-4, (200, 3))    # group 1: curved
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    labels = np.repeat([0, 1, -1], 200)
    out = PL.snap_normals(labels, n)
    assert out is not n
    g0 = np.arange(200)
    assert np.all(out[g0] == out[0]) and np.abs(out[g0] - n[g0]).max() < 1e-6
    assert abs(np.linalg.norm(out[0]) - 1.0) < 1e-15
    assert np.array_equal(out[200:], n[200:])
    assert is_flat(g0, out, min_size=100) and not is_flat(g0, n, min_size=100)
    # Nothing to snap: the same array back.
    assert PL.snap_normals(np.full(M, -1), n) is n


def test_a_rotated_face_of_float32_vertices_is_flat_after_the_bake_labels_it():
    """bake.stage_flush (the bake's plane labelling) on the discs of a rotated square of two triangles whose
    vertices are float32, as Blender stores them: each triangle's normal, from its own vertices, differs
    from the other's by rounding; after the stage the face's discs share one normal (lattice.is_flat), so
    its lightmap texels take the lattice gather instead of pair tests (the demo Cornell box's blocks: 512²
    lightmap estimate 23.7 s -> 12.9 s)."""
    from types import SimpleNamespace

    from detp_bake.detp_addon.bake import stage_flush
    from detp_bake.detp_addon.batches import Targets
    from detp_bake.detp_addon.lattice import is_flat

    a, b = 0.7, 0.3
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) @ (Rx @ Rz).T + [0.3, 0.1, 0.2]
    v = sq.astype(np.float32).astype(np.float64)
    tri = [v[[0, 1, 2]], v[[0, 2, 3]]]
    nrm = [np.cross(t[1] - t[0], t[2] - t[0]) for t in tri]
    nrm = [x / np.linalg.norm(x) for x in nrm]
    assert not np.array_equal(nrm[0], nrm[1])  # the rounding this is about
    rng = np.random.default_rng(5)
    c, n = [], []
    for t, nt in zip(tri, nrm):
        w = rng.dirichlet([1, 1, 1], 300)
        c.append(w @ t)
        n.append(np.tile(nt, (300, 1)))
    c, n = np.concatenate(c), np.concatenate(n)
    targets = Targets(c, n, np.full(len(c), 0.01))
    out = stage_flush(SimpleNamespace(scene=None), targets, lambda msg: None)
    assert out.plane is not None and (out.plane == 0).all()
    m = np.arange(len(c))
    assert is_flat(m, out.normals, min_size=2) and not is_flat(m, n, min_size=2)


@pytest.mark.parametrize("gap", [3e-5, 0.02])
def test_parallel_planes_close_together_sum_as_brute_force_grouped_apart_or_merged(gap):
    """Two flat grids of 300 discs (normals +z bit for bit, so the lattice gather takes them; r 0.05-0.1), at
    z = 0 and z = gap: a mat on a floor (3e-5 of the discs' size: 10 OFFSET_Q apart, and thin enough that one
    group of both would be kept) and a shelf 2 cm up. By values: the flux of every disc equals brute force
    (1e-9 of the largest: summation order) with the labels plane_groups gives (two groups, one per plane) and
    with both planes forced into one group (the plane, delta and grazing bound are fitted to the members, so
    a merge costs candidates, never crossings); the crossings are real (most discs of both planes are crossed,
    some segments end between the planes)."""
    rng = np.random.default_rng(31)
    M = 300
    c = np.concatenate([np.column_stack([rng.uniform(-1, 1, (M, 2)), np.full(M, z)]) for z in (0.0, gap)])
    n = np.tile([0.0, 0.0, 1.0], (2 * M, 1))
    r = rng.uniform(0.05, 0.1, 2 * M)
    o, d, L, P = adversarial_segments(rng, c, n, r, k=400)
    # Segments from above that end between the two planes (on the mat's underside, say) and just past them.
    k = 600
    tgt = np.column_stack([rng.uniform(-1, 1, (k, 2)), np.full(k, 0.5 * gap)])
    dd = unit(np.column_stack([rng.normal(scale=0.4, size=(k, 2)), -np.ones(k)]))
    o = np.concatenate([o, tgt - 0.5 * dd])
    d = np.concatenate([d, dd])
    L = np.concatenate([L, np.full(k, 0.5)])
    P = np.concatenate([P, rng.random((k, 2))])
    lab = PL.plane_groups(c, n, r)
    assert lab.min() >= 0 and len(np.unique(lab[:M])) == 1 and len(np.unique(lab[M:])) == 1 and lab[0] != lab[M]
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute")
    assert (ref[:M, 0] > 0).mean() > 0.9 and (ref[M:, 0] > 0).mean() > 0.9
    merged = np.zeros(2 * M, int)
    for labels in (lab, merged):
        PL._CACHE.clear()
        assert_same(PL.plane_gather(Rays(o, d, L, P, 1e-4), Targets(c, n, r, plane=labels)), ref)
        assert_same(disc_flux(o, d, L, P, c, n, r, plane=labels), ref)
    # The segments that end between the planes cross the upper plane's discs only (at 2 cm; at 3e-5 the lower
    # plane lies within the predicate's end tolerance, 1e-4 L = 5e-5, of their end, so it counts them too).
    between = np.arange(len(o)) >= len(o) - k
    lo = disc_flux(o[between], d[between], L[between], P[between], c, n, r, backend="brute")
    assert lo[M:, 0].sum() > 0
    if gap > 1e-3:
        assert lo[:M, 0].sum() == 0


def test_an_index_of_tiny_and_large_discs_is_sized_by_their_extent():
    """Issue 23: a plane group whose median radius is far under its largest (most discs clipped tiny, as
    the old clipping did 10 km from the origin) once got cells 0.35 median radii wide, and each large disc
    was listed in (2 r_max / 0.35 r_med)^2 cells: 196 M entries and an out-of-memory at 10 km. The cells
    now grow until the entries are at most MAX_ENTRIES per disc (+ 65,536); the gather stays exact."""
    rng = np.random.default_rng(5)
    M = 441
    c = np.column_stack([rng.uniform(-1, 1, (M, 2)), np.zeros(M)])
    n = np.tile([0.0, 0.0, 1.0], (M, 1))
    r = np.where(rng.random(M) < 0.9, 0.004, 0.13)  # median 0.004, a tenth at 0.13: ratio 32
    lab = PL.plane_groups(c, n, r)
    assert (lab == 0).all()
    idx = PL.PlaneIndex(c, n, r, lab)
    # Cells of 0.35 median radii: each large disc in ~(2 x 0.13 / 0.0014)^2 = 34,000 cells, 1.5 M entries
    # in all (the old index); the cap is 256 x 441 + 65,536 = 178,432.
    assert len(idx.cell_discs) <= PL.MAX_ENTRIES * M + (1 << 16)
    o, d, L, P = adversarial_segments(rng, c, n, r, k=300)
    got = PL.plane_gather(Rays(o, d, L, P, 1e-4), Targets(c, n, r, plane=lab))
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute")
    assert (ref[:, 0] > 0).sum() > 0.5 * M
    assert_same(got, ref)


def test_the_queries_on_threads_are_the_queries_on_one_thread_in_order(coplanar):
    """The segments' chunks go to threads (planes.queries); their results are joined in chunk order, so the
    arrays are the single thread's exactly, whatever chunk finishes first. Small chunks make 15 of them,
    whose queries are the one-chunk call's (the same rows, each segment's id offset by its chunk's start)."""
    S = coplanar
    idx = PL.plane_index(S["c"], S["n"], S["r"], PL.plane_groups(S["c"], S["n"], S["r"]))
    one = PL.queries(idx, rays_of(S), chunk=512, threads=1)
    many = PL.queries(idx, rays_of(S), chunk=512, threads=4)
    assert len(rays_of(S)) > 14 * 512 and len(one[0]) > 1000 and len(one[3]) > 50
    for a, b in zip(one, many):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    whole = PL.queries(idx, rays_of(S))  # one chunk: 7,200 segments

    def rows(q):
        return sorted(zip(q[0].tolist(), q[2].tolist(), q[1].tolist())), sorted(zip(q[3].tolist(), q[4].tolist()))
    assert rows(many) == rows(whole)
