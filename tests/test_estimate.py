"""disc_flux: the CPU grid backend against the all-pairs reference, and the predicate's edge cases.

Both backends are float64 and evaluate the same predicate (``crossing_mask``), so
the only allowed difference is summation order: 1e-9 relative.
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.estimate import EstimatorError, crossing_mask, disc_flux


def unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_set(rng, N, M, rmin=0.005, rmax=0.05):
    c = rng.random((M, 3))
    n = unit(rng.normal(size=(M, 3)))
    r = rng.uniform(rmin, rmax, M)
    o = rng.random((N, 3))
    d = unit(rng.normal(size=(N, 3)))
    L = rng.uniform(0.05, 1.0, N)
    P = rng.random((N, 3))
    return o, d, L, P, c, n, r


def assert_same(a, b):
    scale = max(1.0, float(np.abs(b).max()))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale)


def test_grid_equals_brute_random():
    rng = np.random.default_rng(1)
    args = random_set(rng, 20000, 1500)
    ref = disc_flux(*args, backend="brute")
    assert ref.sum() > 0 and (ref[:, 0] > 0).sum() > 500  # the set really crosses
    assert_same(disc_flux(*args, backend="cpu"), ref)


def test_grid_equals_brute_hard_cases():
    """Discs straddling cells, rays much longer than the scene, grazing rays, rays from behind, discs of mixed size."""
    rng = np.random.default_rng(2)
    o, d, L, P, c, n, r = random_set(rng, 6000, 800, 0.001, 0.2)
    # Long rays: start far outside and cross everything.
    o[:500] = rng.normal(size=(500, 3)) * 10
    d[:500] = unit(0.5 - o[:500])
    L[:500] = 100.0
    # Grazing rays: direction within 1e-7 of the plane of a disc, aimed at it.
    k = np.arange(500, 1500)
    j = rng.integers(0, len(c), len(k))
    t, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    inplane = unit(np.cross(n[j], rng.normal(size=(len(k), 3))))
    d[k] = unit(inplane - 1e-7 * n[j])
    o[k] = c[j] - 0.5 * r[j, None] * inplane
    L[k] = 1.0
    # From behind: aimed at discs through their back side (never counted).
    k2 = np.arange(1500, 2500)
    j2 = rng.integers(0, len(c), len(k2))
    o[k2] = c[j2] - 0.3 * n[j2]
    d[k2] = n[j2]
    # Discs on cell boundaries: centres on a lattice.
    c[:200] = np.round(c[:200] * 8) / 8
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute")
    got = disc_flux(o, d, L, P, c, n, r, backend="cpu")
    assert_same(got, ref)
    # Each from-behind ray reaches its own disc's plane inside the disc, yet never counts for it.
    L[k2] = 1.0
    assert not crossing_mask(o[k2], d[k2], L[k2], c[j2], n[j2], r[j2]).any()
    assert crossing_mask(c[j2] + 0.3 * n[j2], -n[j2], L[k2], c[j2], n[j2], r[j2]).all()  # same, from the front


def test_grid_equals_brute_with_reach_and_clustered_discs():
    """Discs on two planes (empty space between, exercising the skip) with a concave reach."""
    rng = np.random.default_rng(3)
    M = 3000
    c = np.column_stack([rng.random(M), rng.random(M), np.where(rng.random(M) < 0.5, 0.0, 1.0)])
    n = np.where(c[:, 2:] > 0.5, [0.0, 0.0, -1.0], [0.0, 0.0, 1.0])
    r = rng.uniform(0.01, 0.03, M)
    reach = rng.uniform(0, 0.01, M)
    N = 20000
    o = np.column_stack([rng.random(N), rng.random(N), rng.uniform(0.01, 0.99, N)])
    d = unit(rng.normal(size=(N, 3)))
    tz = np.where(d[:, 2] > 0, (1.0 - o[:, 2]) / d[:, 2], -o[:, 2] / d[:, 2])
    L = tz * rng.uniform(0.97, 1.0, N)  # end just short of the planes: only reach gets some of them there
    P = rng.random((N, 2))
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute", reach=reach)
    assert_same(disc_flux(o, d, L, P, c, n, r, backend="cpu", reach=reach), ref)
    without = disc_flux(o, d, L, P, c, n, r, backend="cpu")
    assert ref.sum() > without.sum() * 1.05  # reach really carried segments on


def test_segment_ending_on_disc_counts_once():
    """A photon that hits the surface the disc lies on: the segment counts, the bounce from there does not."""
    c = np.array([[0.0, 0.0, 0.0]])
    n = np.array([[0.0, 0.0, 1.0]])
    r = np.array([0.1])
    o = np.array([[0.01, 0.02, 1.0], [0.01, 0.02, 1e-7]])
    d = unit(np.array([[0.0, 0.0, -1.0], [0.3, 0.1, 1.0]]))
    # Rounding puts the end a few ulps before the plane: the relative tolerance covers it.
    L = np.array([1.0 * (1 - 1e-12), 5.0])
    for backend in ("brute", "cpu"):
        f = disc_flux(o, d, L, np.array([1.0, 10.0]), c, n, r, backend=backend)
        assert f[0, 0] == pytest.approx(1.0)
    # With no tolerance a segment ending 1e-12 short is not counted: the tolerance is what makes it count.
    f = disc_flux(o[:1], d[:1], L[:1], np.ones(1), c, n, r, end_tolerance=0.0)
    assert f[0, 0] == 0.0


def test_predicate_edges():
    c = np.zeros((1, 3))
    n = np.array([[0.0, 0.0, 1.0]])
    r = np.array([1.0])
    # Exactly parallel ray in the plane: never counted, no division by zero.
    assert not crossing_mask(np.array([-2.0, 0, 0]), np.array([1.0, 0, 0]), 10.0, c[0], n[0], r[0])
    # Rim: inside by 1e-9 counts, outside by 1e-9 does not.
    o = np.array([[1 - 1e-9, 0, 1.0], [1 + 1e-9, 0, 1.0]])
    d = np.array([[0, 0, -1.0], [0, 0, -1.0]])
    assert crossing_mask(o, d, np.array([2.0, 2.0]), c, n, r).tolist() == [True, False]
    # Segment too short to reach the plane.
    assert not crossing_mask(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]), 0.5, c[0], n[0], r[0])


def test_channels_and_empty_inputs():
    rng = np.random.default_rng(4)
    o, d, L, P, c, n, r = random_set(rng, 3000, 200)
    one = disc_flux(o, d, L, P[:, 0], c, n, r)
    assert one.shape == (200, 1)
    five = disc_flux(o, d, L, np.repeat(P[:, :1], 5, axis=1), c, n, r)
    assert five.shape == (200, 5) and np.allclose(five, one)
    assert disc_flux(o[:0], d[:0], L[:0], P[:0], c, n, r).shape == (200, 3)
    assert disc_flux(o, d, L, P, c[:0], n[:0], r[:0]).shape == (0, 3)


@pytest.mark.parametrize("bad", ["nan", "shape", "backend", "negative_length", "reach"])
def test_bad_inputs_raise_with_reason(bad):
    rng = np.random.default_rng(5)
    o, d, L, P, c, n, r = random_set(rng, 10, 5)
    kw = {}
    if bad == "nan":
        o[3, 1] = np.nan
    elif bad == "shape":
        d = d[:, :2]
    elif bad == "backend":
        kw["backend"] = "quantum"
    elif bad == "negative_length":
        L[0] = -1
    elif bad == "reach":
        kw["reach"] = np.ones(4)
    with pytest.raises(EstimatorError) as e:
        disc_flux(o, d, L, P, c, n, r, **kw)
    assert len(str(e.value)) > 10


def test_segment_box_window_against_a_scalar_slab_reference():
    """grid.segment_box_window (the GPU's ray clipping and the CPU walk's start) against the slab method ray
    by ray in Python floats: the same IEEE operations, so the windows must agree bit for bit, with direction
    components of 0 (inside the slab: no bound; outside: empty) and origins on the box's faces."""
    from detp_bake.detp_addon.grid import segment_box_window

    rng = np.random.default_rng(8)
    N = 3000
    o = rng.uniform(-2, 2, (N, 3))
    d = rng.normal(size=(N, 3))
    d[rng.random((N, 3)) < 0.15] = 0.0
    o[rng.random((N, 3)) < 0.05] = 1.0  # on the face x/y/z = hi
    t_end = rng.uniform(0, 4, N)
    lo, hi = np.array([-1.0, -0.5, -1.0]), np.array([1.0, 1.0, 0.5])
    t0, t1 = segment_box_window(o, d, t_end, lo, hi)
    for i in range(N):
        a, b = 0.0, float(t_end[i])
        for k in range(3):
            ok, dk = float(o[i, k]), float(d[i, k])
            if dk == 0.0:
                inside = lo[k] <= ok <= hi[k]
                ta, tb = (-math.inf, math.inf) if inside else (math.inf, -math.inf)
            else:
                inv = 1.0 / dk
                ta, tb = sorted(((lo[k] - ok) * inv, (hi[k] - ok) * inv))
            a, b = max(a, ta), min(b, tb)
        assert (t0[i], t1[i]) == (a, b), i
    assert (t0 <= t1).sum() > 300 and (t0 > t1).sum() > 300  # both kinds of segment are in the test


def test_stable_order_is_numpys_stable_argsort():
    """grid.stable_order (the gathers' row sort by cell, by 16-bit radix passes) gives exactly the permutation
    of np.argsort(kind="stable"): ties in their first order, keys across the 2^16 and 2^32 steps, the
    fallbacks (negative keys, 2^32 and above) and no keys."""
    from detp_bake.detp_addon.grid import stable_order

    rng = np.random.default_rng(5)
    cases = [rng.integers(0, 50, 10_000), rng.integers(0, 1 << 16, 10_000), rng.integers(60_000, 200_000, 10_000),
             rng.integers(0, 1 << 32, 10_000), np.array([65535, 65536, 0, 65536, 65535, (1 << 32) - 1, 0]),
             np.array([65536, 1, 0, 65536, 1]), np.array([1 << 32, 3, 1 << 32, 0]), np.array([-1, 5, -1, 2]),
             np.zeros(0, np.int64)]
    for keys in cases:
        got = stable_order(keys)
        assert np.array_equal(got, np.argsort(keys, kind="stable")), keys[:8]


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("which", ["origins", "directions", "lengths", "power", "centers", "normals", "radii", "clip"])
def test_a_non_finite_value_anywhere_is_refused_by_its_arrays_name(which, value):
    """Every input array, a NaN or an infinity in any one place (the last row: a check of the first rows only
    would pass it), is refused naming the array; finite chords at 1e30 (a slot no disc uses) are not."""
    rng = np.random.default_rng(6)
    o, d, L, P, c, n, r = random_set(rng, 10, 5)
    arrays = dict(origins=o, directions=d, lengths=L, power=P, centers=c, normals=n, radii=r,
                  clip=np.tile([1.0, 0.0, 0.0, 1e30], (5, 2, 1)))
    disc_flux(*(arrays[k] for k in ("origins", "directions", "lengths", "power", "centers", "normals", "radii")),
              clip=arrays["clip"])  # (finite: accepted)
    a = arrays[which].copy()
    a.reshape(-1)[-1] = value
    arrays[which] = a
    with pytest.raises(EstimatorError, match=which):
        disc_flux(*(arrays[k] for k in ("origins", "directions", "lengths", "power", "centers", "normals", "radii")),
                  clip=arrays["clip"])
