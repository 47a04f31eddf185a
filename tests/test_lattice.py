"""The lattice gather (detp_addon/lattice.py, issue 13): exact against brute force.

The lattice changes how the sure rows' crossings are *summed* (whole bins by differences of a running sum,
rim points decided in 2D with a margin, the undecided ones by the predicate), so the only difference allowed
from the all-pairs reference is float64 summation order. The running sum adds a rounding of about
(points in the group) x 1e-16 of the largest flux: 1e-9 of it (as in test_planes.py) is far above that and
far below one segment's power (uniform in [0, 1) here), which is what a wrong whole bin or a lost rim point
costs. MIN_FLAT (and MIN_FLAT_GL) is lowered so that groups of a few thousand discs take the lattice (it only sets where the
lattice pays).

- Flat walls of texel-like discs (one normal bit for bit per wall, one wall tilted, so offsets differ by
  rounding), radii varied, chords on a third of them; the adversarial segments of test_planes.py (rims,
  grazing down to d.n = 0, ends just short of and past the plane, long) and photon-like ones ending on the
  walls.
- Real segments and texel discs of a lightmap bake (the five-wall box at 64², clip chords at the corners),
  against the plane gather's pair tests (pinned to brute force in test_planes.py).
- The premises: whole bins a little past the rim, or every row taken as sure, give a wrong sum.
"""
import numpy as np
import pytest

from detp_bake.detp_addon import lattice as LA
from detp_bake.detp_addon import planes as PL
from detp_bake.detp_addon.estimate import disc_flux
from detp_bake.detp_addon.inputs import Rays, Targets
from test_planes import assert_same, rays_of, unit


def flat_walls(rng, k=45):
    """Two walls of k x k discs on a texel lattice, each with one normal (bit for bit) and its own 2D frame."""
    cs, ns = [], []
    for nrm, p0 in (([0, 0, 1.0], [0, 0, 0.3]), (unit(np.array([0.3, -0.2, 1.0])), [0.5, 0.5, 0.5])):
        nrm = unit(np.asarray(nrm, float))
        a = unit(np.cross(nrm, [1.0, 0, 0]))
        b = np.cross(nrm, a)
        g = (np.arange(k) + 0.5) / k * 2.0 - 1.0
        U, V = np.meshgrid(g, g)
        cs.append(np.asarray(p0) + U.reshape(-1, 1) * a + V.reshape(-1, 1) * b)
        ns.append(np.tile(nrm, (k * k, 1)))
    c, n = np.concatenate(cs), np.concatenate(ns)
    r = rng.uniform(2.5, 3.5, len(c)) * 2.0 / k
    M = len(c)
    clip = np.full((M, 2, 4), [0.0, 0.0, 0.0, 1e30])
    cut = rng.random(M) < 0.33
    for j in range(2):
        u = unit(np.cross(n[cut], rng.normal(size=(cut.sum(), 3))))
        clip[cut, j, :3] = u
        clip[cut, j, 3] = rng.uniform(-0.3, 0.9, cut.sum()) * r[cut]
    return c, n, r, clip


def photon_segments(rng, c, n, k=12000):
    """Segments ending on the walls' discs' planes from random front directions, some ending short, and some
    starting just past the plane."""
    j = rng.integers(0, len(c), k)
    q = c[j] + unit(np.cross(n[j], rng.normal(size=(k, 3)))) * rng.uniform(0, 0.15, (k, 1))
    d = unit(-n[j] * rng.uniform(0.02, 1, (k, 1)) + rng.normal(size=(k, 3)) * 0.4)
    flip = np.einsum("ij,ij->i", d, n[j]) >= 0
    d[flip] = -n[j][flip]
    L = rng.uniform(0.05, 1.5, k)
    o = q - L[:, None] * d
    L = L * rng.choice([1.0, 1.0, 1.0, 1 - 1e-3, 1 + 5e-5, 0.5], k)
    # Segments that start 5e-12 past the plane (within the plane group's delta, so the plane gather's queries
    # return them), going on through it: no crossing (t < 0), and not sure rows.
    k2 = k // 10
    j = rng.integers(0, len(c), k2)
    q = c[j] + unit(np.cross(n[j], rng.normal(size=(k2, 3)))) * rng.uniform(0, 0.05, (k2, 1))
    d2 = unit(-n[j] + rng.normal(size=(k2, 3)) * 0.3)
    o2 = q - 5e-12 * n[j]
    return np.concatenate([o, o2]), np.concatenate([d, d2]), np.concatenate([L, np.full(k2, 0.2)])


@pytest.fixture(scope="module")
def walls():
    import test_planes as TP

    rng = np.random.default_rng(31)
    c, n, r, clip = flat_walls(rng)
    o1, d1, L1, _ = TP.adversarial_segments(rng, c, n, r, k=600)
    o2, d2, L2 = photon_segments(rng, c, n)
    o, d, L = np.concatenate([o1, o2]), np.concatenate([d1, d2]), np.concatenate([L1, L2])
    P = rng.random((len(o), 3))
    return dict(c=c, n=n, r=r, clip=clip, o=o, d=d, L=L, P=P,
                ref=disc_flux(o, d, L, P, c, n, r, backend="brute", clip=clip))


@pytest.fixture
def small_flat(monkeypatch):
    monkeypatch.setattr(LA, "MIN_FLAT", 64)
    monkeypatch.setattr(LA, "MIN_FLAT_GL", 64)
    PL._CACHE.clear()
    yield
    PL._CACHE.clear()


def lattice_stats(S, clip):
    lab = PL.plane_groups(S["c"], S["n"], S["r"])
    idx = PL.plane_index(S["c"], S["n"], S["r"], lab, None, True)
    si, _, cid, _, _ = PL.queries(idx, rays_of(S))
    out = np.zeros((len(S["c"]), 3))
    keep, st = LA.lattice_gather(idx, out, rays_of(S), Targets(S["c"], S["n"], S["r"], clip=clip), si, cid)
    return st, keep


def test_lattice_equals_brute_on_flat_walls(walls, small_flat):
    S = walls
    assert (S["ref"][:, 0] > 0).sum() > 0.9 * len(S["r"])
    for clip in (None, S["clip"]):
        ref = S["ref"] if clip is not None else disc_flux(S["o"], S["d"], S["L"], S["P"], S["c"], S["n"], S["r"],
                                                          backend="brute")
        got = PL.plane_gather(rays_of(S), Targets(S["c"], S["n"], S["r"], clip=clip))
        assert_same(got, ref)
        # The lattice did the work: two flat groups, most rows sure, whole bins and rim points both used.
        st, keep = lattice_stats(S, clip)
        assert st["flat_groups"] == 2 and st["sure_rows"] > 0.8 * len(keep) and (~keep).sum() == st["sure_rows"]
        assert st["bin_rows"] > 1000 and st["rim_pairs"] > 1000
    # Chords are decided in 2D, the predicate left to the few pairs within the margin.
    assert st["predicate_pairs"] < 0.01 * st["rim_pairs"]
    # And through the estimator (labels from the bake's plane_groups, CPU backend).
    lab = PL.plane_groups(S["c"], S["n"], S["r"])
    assert_same(disc_flux(S["o"], S["d"], S["L"], S["P"], S["c"], S["n"], S["r"], clip=S["clip"], plane=lab),
                S["ref"])


def test_reach_on_flat_walls(walls, small_flat):
    """A reach (the carry-on of concave corners) on a third of the discs, and segments that stop 1-3 cm short
    of the walls, which only a reach counts: the rows they make are not sure, so the pair tests take them with
    the whole predicate, and the sum is still brute force's."""
    S = walls
    rng = np.random.default_rng(41)
    M = len(S["r"])
    reach = np.where(rng.random(M) < 0.3, rng.uniform(0, 0.05, M), 0.0)
    j = rng.integers(0, M, 3000)
    dd = unit(-S["n"][j] + 0.5 * rng.normal(size=(3000, 3)))
    back = np.einsum("ij,ij->i", dd, S["n"][j]) > -0.2
    dd[back] = -S["n"][j][back]
    o = S["c"][j] - dd * 0.3
    L = 0.3 - rng.uniform(0.01, 0.03, 3000) / np.abs(np.einsum("ij,ij->i", dd, S["n"][j]))
    o, d, L = np.concatenate([S["o"], o]), np.concatenate([S["d"], dd]), np.concatenate([S["L"], L])
    P = rng.random((len(o), 3))
    ref = disc_flux(o, d, L, P, S["c"], S["n"], S["r"], backend="brute", reach=reach, clip=S["clip"])
    # The short segments (the last 3000) are the ones only a reach counts: with and without it on them alone.
    short = (o[-3000:], d[-3000:], L[-3000:], P[-3000:], S["c"], S["n"], S["r"])
    assert np.abs(disc_flux(*short, backend="brute", reach=reach, clip=S["clip"])
                  - disc_flux(*short, backend="brute", clip=S["clip"])).max() > 1.0
    rays, targets = Rays(o, d, L, P, 1e-4), Targets(S["c"], S["n"], S["r"], reach=reach, clip=S["clip"])
    got = PL.plane_gather(rays, targets)
    assert_same(got, ref)
    lab = PL.plane_groups(S["c"], S["n"], S["r"])
    idx = PL.plane_index(S["c"], S["n"], S["r"], lab, reach, True)
    si, _, cid, _, _ = PL.queries(idx, rays)
    keep, st = LA.lattice_gather(idx, np.zeros((M, 3)), rays, targets, si, cid)
    assert st["flat_groups"] == 2 and st["sure_rows"] > 0.5 * len(si) and keep.sum() > 1000


def test_whole_bins_past_the_rim_are_caught(walls, small_flat, monkeypatch):
    """The premise of the rim margin: whole bins allowed a quarter of a bin past the rim (EPS < 0) take
    points outside discs, and the sum is wrong by whole segments' power."""
    S = walls
    monkeypatch.setattr(LA, "EPS", -0.25 * LA.BIN_Y * float(np.median(S["r"])) / 2.0)
    got = PL.plane_gather(rays_of(S), Targets(S["c"], S["n"], S["r"], clip=S["clip"]))
    assert np.abs(got - S["ref"]).max() > 0.1


def test_rows_that_are_not_sure_are_caught(walls, small_flat, monkeypatch):
    """The premise of the sure test: with every row taken as sure, segments that stop short of the plane
    (or pass it beyond the end tolerance) are counted, and the sum is wrong."""
    S = walls
    orig = LA._sure_points

    def all_sure(fg, rays, s):
        sure, pu, pv, dl = orig(fg, rays, s)
        o, d = rays.origins, rays.directions
        on, dn = o[s] @ fg.n, d[s] @ fg.n
        t = (0.5 * (fg.a0 + fg.a1) - on) / np.where(dn < 0, dn, -1.0)
        p = o[s] + t[:, None] * d[s]
        return dn < -LA.FRONT, p @ fg.u, p @ fg.v, np.zeros(len(s))

    monkeypatch.setattr(LA, "_sure_points", all_sure)
    got = PL.plane_gather(rays_of(S), Targets(S["c"], S["n"], S["r"], clip=S["clip"]))
    assert np.abs(got - S["ref"]).max() > 0.1


def capture_lightmap_batch(res=64, photons=30_000):
    """The plane gather's inputs of the first photon batch of a CPU lightmap bake of the five-wall box."""
    from detp_bake.detp_addon import estimate as E
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from test_gpu_limits import box_lightmap

    scene, meshes = box_lightmap(res, photons)
    cap = []
    orig = E.plane_gather

    def spy(*a, **k):
        if not cap:
            cap.append((a, k))
        return orig(*a, **k)

    E.plane_gather = spy
    try:
        bake(scene, meshes, BakeSettings(photons=photons, backend="CPU", direct="shadow_rays", batch_size=photons))
    finally:
        E.plane_gather = orig
    assert cap, "the bake made no plane gather"
    return cap[0]


def test_real_lightmap_batch_lattice_equals_pair_tests():
    """Real segments and texel discs: the lattice (on by default, the five walls at 64² are flat groups of
    4096 texels) against the plane gather's pair tests, which test_planes.py pins to brute force."""
    (rays, targets), _ = capture_lightmap_batch()
    clip = targets.clip
    assert clip is not None and (np.asarray(clip)[..., 3] < 1e29).any()  # corner texels carry chords
    PL._CACHE.clear()
    got = PL.plane_gather(rays, targets)
    ref = PL.plane_gather(rays, targets, lattice=False)
    assert_same(got, ref)
    idx = PL.plane_index(targets.centers, targets.normals, targets.radii, targets.plane, targets.reach, True)
    si, _, cid, _, _ = PL.queries(idx, rays)
    keep, st = LA.lattice_gather(idx, np.zeros((len(targets), rays.channels)), rays, targets, si, cid)
    assert st["flat_groups"] == 5 and st["sure_rows"] > 0.99 * len(si) and st["bin_rows"] > 0


def test_compute_mode_takes_the_lattice(walls, small_flat, gc):
    """The GPU backend's plane gather (gpu/gather.py run_planes) hands the flat groups' sure rows to the
    lattice on the host and the rest to the GPU: within the float32 bounds of brute force (test_gpu_estimate's
    check; the band is what the rim- and end-aimed segments put in it on purpose), with the lattice's counts
    in the timings; and with the lattice off, every row goes to the GPU."""
    from detp_bake.detp_addon.backends import gpu_disc_flux
    from test_gpu_estimate import check, flux_bounds

    S = walls
    o, d, L, P, c, n, r, clip = (S[k] for k in ("o", "d", "L", "P", "c", "n", "r", "clip"))
    steep = (np.abs(d @ np.unique(n, axis=0).T) > 1e-3).all(axis=1)  # grazing ones: float64 on the host
    # Every third of them: the brute-force bounds below are 57 M pairs for all (80-175 s loaded); a third
    # still gives the lattice its two flat groups and thousands of sure rows.
    steep &= np.arange(len(steep)) % 3 == 0
    o, d, L, P = o[steep], d[steep], L[steep], P[steep]
    lab = PL.plane_groups(c, n, r)
    bounds = flux_bounds(o, d, L, P, c, n, r, clip=clip)  # the brute-force bounds, once for both runs
    for lattice in (True, False):
        T = {}
        g = gpu_disc_flux(o, d, L, P, c, n, r, mode="compute", clip=clip, plane=lab, timings=T, lattice=lattice)
        check(g, o, d, L, P, c, n, r, clip=clip, max_amb_frac=0.15, bounds=bounds)  # the data band is 12.2% here
        if lattice:
            assert T["lattice_flat_groups"] == 2 and T["lattice_sure_rows"] > 0.6 * steep.sum()  # of the segments; most meet a wall
        else:
            assert "lattice_s" not in T and T["plane_pairs"] > 0


def test_lattice_option_reaches_only_the_plane_gather(gc):
    """``gpu_options={"lattice": False}`` (as the benchmarks pass it) on discs that the walk takes: the option
    is consumed by the plane gather's path, the walk runs on the GPU (no TypeError, no fallback)."""
    from detp_bake.detp_addon.backends import gpu_disc_flux
    from test_gpu_estimate import check, random_volume

    o, d, L, P, c, n, r = random_volume(np.random.default_rng(3), 300, 3000)
    T = {}
    g = gpu_disc_flux(o, d, L, P, c, n, r, mode="compute", lattice=False, timings=T)
    check(g, o, d, L, P, c, n, r)
    assert T["walk_s"] > 0
