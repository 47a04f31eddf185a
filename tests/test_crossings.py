"""Flush discs and the end-point gather (detp_addon/crossings.py, issue 13): exact against brute force.

The gather changes which (segment, disc) pairs are *tested*, never the predicate, so the only difference
allowed from the all-pairs reference is float64 summation order: 1e-9 of the largest flux (as in
test_estimate.py). Any pair the gather misses is a whole segment's power, far above that.

- A synthetic scene traced by Embree (the bake's tracer): a floor with open edges, a block standing on it,
  a mat 1 cm above it (segments that stop short of the floor: what a reach carries on), a tilted box
  (convex edges), a tessellated sphere (curved), a transparent sheet that photons pass at random, a wall of
  two big triangles, and two coplanar quads that do not share their vertices. Discs on
  all of them, some tilted off their surface, some in the air. The classification is checked case by case,
  and the sum against brute force on traced photon paths (with bounces and passes through the sheet).
- The premise: a disc that does not lie in its surface (near an open edge, tilted, in the air) marked flush
  by hand loses crossings, so a wrong classification cannot pass these tests unseen.
- Real bakes (bpy): the segments and discs of the first batch of a vertex bake of the demo Cornell box
  (64 bounces, clip and reach on), of its 32^2 lightmap bake, and of the furniture interior, recorded from
  the bake's own call, against brute force on a sample of the discs.
"""
import numpy as np
import pytest

from detp_bake.detp_addon import crossings as X
from detp_bake.detp_addon.estimate import disc_flux
from detp_bake.detp_addon.photons import EmbreeTracer, intersect_through
from detp_bake.detp_addon.scene import Scene


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def grid_quad(o, u, v, k):
    """A quad o + a u + b v, a, b in [0, 1], as 2 k^2 triangles (shared corners: welded)."""
    o, u, v = (np.asarray(x, float) for x in (o, u, v))
    a = np.linspace(0, 1, k + 1)
    P = o + a[:, None, None] * u + a[None, :, None] * v
    tris = []
    for i in range(k):
        for j in range(k):
            p00, p10, p01, p11 = P[i, j], P[i + 1, j], P[i, j + 1], P[i + 1, j + 1]
            tris += [[p00, p10, p11], [p00, p11, p01]]
    return np.array(tris)


def box(center, size, rot=None, k=3):
    """A closed box of six k x k quads (its edges convex), rotated by rot about its centre."""
    c, s = np.asarray(center, float), np.asarray(size, float) / 2
    R = np.eye(3) if rot is None else rot
    e = np.eye(3)
    faces = []
    for ax in range(3):
        for sg in (-1, 1):
            o = -s.copy()
            o[ax] = sg * s[ax]
            faces.append(grid_quad(o, e[(ax + 1) % 3] * 2 * s[(ax + 1) % 3], e[(ax + 2) % 3] * 2 * s[(ax + 2) % 3], k))
    return np.concatenate(faces) @ R.T + c


def sphere(center, radius, k=24):
    th = np.linspace(0, np.pi, k + 1)
    ph = np.linspace(0, 2 * np.pi, 2 * k + 1)
    P = np.stack([np.sin(th)[:, None] * np.cos(ph)[None], np.sin(th)[:, None] * np.sin(ph)[None],
                  np.cos(th)[:, None] * np.ones_like(ph)[None]], -1)
    tris = []
    for i in range(k):
        for j in range(2 * k):
            a, b, c, d = P[i, j], P[i + 1, j], P[i + 1, j + 1], P[i, j + 1]
            if i > 0:
                tris.append([a, b, d])
            if i < k - 1:
                tris.append([b, c, d])
    return np.array(tris) * radius + np.asarray(center, float)


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


PARTS = {
    "floor": grid_quad([-1, -1, 0], [2, 0, 0], [0, 2, 0], 10),
    "block": box([0.3, 0.3, 0.2], [0.4, 0.4, 0.4]),
    "tilted": box([-0.5, 0.4, 0.8], [0.5, 0.5, 0.3], rot_x(0.5)),
    "sphere": sphere([0.5, -0.5, 0.5], 0.3),
    "sheet": grid_quad([-0.9, -0.9, 0.6], [0.8, 0, 0], [0, 0.8, 0], 4),
    "wall": grid_quad([-1, 1, 0], [2, 0, 0], [0, 0, 1.5], 1),
    "seam_a": grid_quad([1.2, -1, 0], [0.5, 0, 0], [0, 2, 0], 4),
    "seam_b": grid_quad([1.7, -1, 0], [0.5, 0, 0], [0, 2, 0], 5),
    "mat": grid_quad([-0.6, -0.6, 0.01], [0.5, 0, 0], [0, 0.5, 0], 2),  # 1 cm above the floor
}


def synthetic_scene():
    names = list(PARTS)
    tris = np.concatenate([PARTS[k] for k in names])
    part = np.concatenate([np.full(len(PARTS[k]), i) for i, k in enumerate(names)])
    alb = np.full((len(tris), 3), 0.7)
    tr = np.zeros((len(tris), 3))
    tr[part == names.index("sheet")] = 0.5
    return Scene(tris, alb, np.zeros_like(alb), transparency=tr), part, names


def surface_discs(scene, part, names, rng, M):
    """Discs at random points of the triangles (by area), radius 0.02..0.15, the face's normal (the smooth
    normal on the sphere); then some tilted 1e-3 off it, some flipped, some lifted into the air."""
    A = scene.areas
    f = rng.choice(len(A), M, p=A / A.sum())
    b = rng.dirichlet([1, 1, 1], M)
    c = np.einsum("mk,mkj->mj", b, scene.triangles[f])
    n = scene.face_normals[f].copy()
    sph = part[f] == names.index("sphere")
    n[sph] = unit(c[sph] - np.array([0.5, -0.5, 0.5]))
    r = rng.uniform(0.02, 0.15, M)
    kind = np.zeros(M, int)
    m = rng.random(M)
    tilt = m < 0.08
    n[tilt] = unit(n[tilt] + 1e-3 * unit(np.cross(n[tilt], rng.normal(size=(tilt.sum(), 3)))))
    kind[tilt] = 1
    flip = (m >= 0.08) & (m < 0.16)
    n[flip] = -n[flip]
    air = (m >= 0.16) & (m < 0.2)
    c[air] += n[air] * rng.uniform(0.01, 0.1, (air.sum(), 1))
    kind[air] = 2
    return c, n, r, f, kind


def trace_paths(scene, rng, N, bounces=3):
    """Photon-like segments: random starts in the room, closest hits by Embree (passing the transparent sheet
    at random, as the tracer does), then cosine-ish bounces from the hit, offset off the surface."""
    tracer = EmbreeTracer(scene)
    eps = 1e-5
    o = rng.uniform([-1, -1, 0.05], [1.9, 1, 1.4], (N, 3))
    d = unit(rng.normal(size=(N, 3)))
    out = []
    for _ in range(bounces + 1):
        t, prim, _, _ = intersect_through(tracer, scene, o, d, rng, eps)
        hit = prim >= 0
        L = np.where(hit, t, 6.0)
        out.append((o, d, L))
        o, d = o[hit], d[hit]
        p = o + t[hit, None] * d
        fn = scene.face_normals[prim[hit]]
        side = np.where(np.einsum("ij,ij->i", d, fn)[:, None] < 0, fn, -fn)
        nd = unit(rng.normal(size=(len(p), 3)))
        nd = np.where(np.einsum("ij,ij->i", nd, side)[:, None] < 0, -nd, nd)
        o, d = p + eps * side, unit(nd + side)
    o = np.concatenate([s[0] for s in out])
    d = np.concatenate([s[1] for s in out])
    L = np.concatenate([s[2] for s in out])
    P = rng.random((len(o), 2))
    return o, d, L, P, tracer


def assert_same(a, b):
    scale = max(1.0, float(np.abs(b).max()))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale)


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(7)
    scene, part, names = synthetic_scene()
    c, n, r, f, kind = surface_discs(scene, part, names, rng, 2500)
    o, d, L, P, tracer = trace_paths(scene, rng, 20000)
    flush = X.flush_discs(c, n, r, scene.triangles, tracer.intersect, opaque=~scene.maybe_transparent)
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute")
    return dict(scene=scene, part=part, names=names, c=c, n=n, r=r, f=f, kind=kind, o=o, d=d, L=L, P=P,
                tracer=tracer, flush=flush, ref=ref)


def _dist_to_rect_edge(p, lo, hi):
    """In-plane distance from p (x, y) to the border of the rectangle [lo, hi]."""
    return np.minimum.reduce([p[:, 0] - lo[0], hi[0] - p[:, 0], p[:, 1] - lo[1], hi[1] - p[:, 1]])


def test_classification_case_by_case(synthetic):
    S = synthetic
    part, names, kind, flush, c, r = S["part"][S["f"]], S["names"], S["kind"], S["flush"], S["c"], S["r"]
    on = lambda k: (part == names.index(k))  # noqa: E731
    # Never flush: tilted off the surface, in the air, on the sphere, on the transparent sheet.
    assert not flush[kind == 1].any()
    assert not flush[kind == 2].any()
    assert not flush[on("sphere")].any()
    assert not flush[on("sheet")].any()
    # The floor: flush exactly when the disc stays inside the floor (its border is an open edge; the block
    # stands on it, the floor runs on under it, so the block's foot is no border of the floor). Under the
    # block its bottom face lies in the floor's plane: a probe may find either, so those are left out.
    under = np.all(np.abs(c[:, :2] - 0.3) < 0.2 + r[:, None], axis=1)
    fl = on("floor") & (kind == 0) & ~under
    dist = _dist_to_rect_edge(c[:, :2], (-1, -1), (1, 1))
    # Flush only inside, and flush wherever the disc keeps clear of the border by more than 0.1% of r
    # (the classifier's margin is r 1e-4 plus tolerances).
    assert np.all(dist[fl & flush] > r[fl & flush])
    assert np.all(flush[fl & (dist > r * (1 + 1e-3))])
    assert flush[fl].sum() > 100 and (~flush[fl]).sum() > 20
    # The wall of two triangles: one patch, the diagonal is not a border.
    wl = on("wall") & (kind == 0)
    xz = c[:, [0, 2]]
    dist = _dist_to_rect_edge(xz, (-1, 0), (1, 1.5))
    assert np.all(dist[wl & flush] > r[wl & flush]) and np.all(flush[wl & (dist > r * (1 + 1e-3))])
    assert flush[wl].any()
    # The block's and the tilted box's faces: flush only away from their (convex) edges.
    for k in ("block", "tilted"):
        m = on(k) & (kind == 0)
        assert flush[m].any() and not flush[m].all()
    # The two coplanar quads do not share vertices: their seam at x = 1.7 is a border.
    sm = (on("seam_a") | on("seam_b")) & (kind == 0)
    near_seam = np.abs(c[:, 0] - 1.7) < r
    assert not flush[sm & near_seam].any()
    assert flush[sm & ~near_seam].any()


def test_gather_equals_brute_on_traced_paths(synthetic):
    S = synthetic
    args = (S["o"], S["d"], S["L"], S["P"], S["c"], S["n"], S["r"])
    ref = S["ref"]
    assert (ref[S["flush"], 0] > 0).sum() > 500  # the flush discs really are crossed
    assert_same(disc_flux(*args, backend="cpu", flush=S["flush"]), ref)


def test_a_disc_wrongly_marked_flush_loses_crossings(synthetic):
    """The premise: only discs in their surface have all their crossings at segment ends. Marked flush by
    hand, discs near an open edge, tilted, in the air or on the transparent sheet read less than brute force."""
    S = synthetic
    args = (S["o"], S["d"], S["L"], S["P"], S["c"], S["n"], S["r"])
    wrong = ~S["flush"] & (S["r"] > 0)
    ref = S["ref"]
    got = disc_flux(*args, backend="cpu", flush=np.ones(len(S["r"]), bool))
    lost = ref[:, 0] - got[:, 0]
    assert np.all(lost[S["flush"]] == pytest.approx(0, abs=1e-9 * ref.max()))
    assert (lost[wrong] > 1e-6 * ref.max()).sum() > 0.3 * wrong.sum()


def floor_edge_chords(S, inset):
    """Chords that cut each floor disc along the floor's nearest open edge, ``inset`` (times r) inside it
    (negative: past it); no chord for the other discs."""
    c, r = S["c"], S["r"]
    M = len(r)
    clip = np.zeros((M, 2, 4))
    clip[..., 3] = 1e30
    on_floor = (S["part"][S["f"]] == S["names"].index("floor")) & (S["kind"] == 0)
    gaps = np.stack([c[:, 0] + 1, 1 - c[:, 0], c[:, 1] + 1, 1 - c[:, 1]], axis=1)
    dirs = np.array([[-1.0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0]])
    k = np.argmin(gaps, axis=1)
    clip[on_floor, 0, :3] = dirs[k[on_floor]]
    clip[on_floor, 0, 3] = gaps[on_floor, k[on_floor]] - inset * r[on_floor]
    clip[on_floor, 1, :3] = -dirs[k[on_floor]]  # a second chord, to the far side at r: cuts nothing
    clip[on_floor, 1, 3] = r[on_floor]
    return clip, on_floor, gaps.min(axis=1), np.sort(gaps, axis=1)[:, 1]


def test_clipped_and_reaching_discs(synthetic):
    """A floor disc that reaches past the open edge, cut along it just inside the floor, is flush: its kept
    part lies in the floor (a second chord, to the far side of the disc, is no border). Cut just past the edge,
    it is not. A disc with a reach stays flush (the gather carries its window on by the reach). The sums with
    chords, reach and the gather equal brute force."""
    S = synthetic
    M = len(S["r"])
    args = (S["o"], S["d"], S["L"], S["P"], S["c"], S["n"], S["r"])
    tri, hit, opq = S["scene"].triangles, S["tracer"].intersect, ~S["scene"].maybe_transparent
    # A reach of 3 cm on floor discs under the mat (1 cm above the floor: segments ending on it count),
    # 1% of r on every third disc.
    under_mat = np.all(np.abs(S["c"][:, :2] + 0.35) < 0.2, axis=1) & (S["part"][S["f"]] == S["names"].index("floor"))
    reach = np.where(under_mat, 0.03, np.where(np.arange(M) % 3 == 1, 0.01, 0.0) * S["r"])
    for inset, want in ((1e-3, True), (0.0, True), (-1e-3, False)):
        clip, on_floor, gap, gap2 = floor_edge_chords(S, inset)
        # Reaches past one edge (not two, at a corner), the centre well in.
        over = on_floor & (gap < S["r"]) & (gap > 0.2 * S["r"]) & (gap2 > S["r"] * 1.01)
        under = np.all(np.abs(S["c"][:, :2] - 0.3) < 0.2 + S["r"][:, None], axis=1)
        over &= ~under
        fl = X.flush_discs(S["c"], S["n"], S["r"], tri, hit, opaque=opq, clip=clip, reach=reach)
        assert over.sum() > 20
        assert np.all(fl[over] == want), (inset, fl[over].sum(), over.sum())
        ref = disc_flux(*args, backend="brute", clip=clip, reach=reach)
        assert (ref[fl & (reach > 0), 0] > 0).sum() > 50
        if inset == 0.0:  # the reach counts segments ending on the mat (once: it does not depend on the inset)
            plain = disc_flux(*args, backend="brute", clip=clip)
            assert np.abs(ref - plain)[fl & under_mat].sum() > 0
        assert_same(disc_flux(*args, backend="cpu", clip=clip, reach=reach, flush=fl), ref)
    # Without the chord those discs reach past the edge: not flush.
    fl = X.flush_discs(S["c"], S["n"], S["r"], tri, hit, opaque=opq, reach=reach)
    assert not fl[over].any()


def _floor_with_a_turned_square_hole(centre, half_diag, size=1.0):
    """A floor [-size, size]^2 at z = 0 facing +z with a hole: the square |x - cx| + |y - cy| <= half_diag
    (turned 45 degrees, so its borders are oblique to the axes and its corners reflex corners of the floor).
    Four convex pentagons between the hole and the outer square, fanned into triangles and cut once more
    (interior edges join: one flat patch). Returns (triangles, the hole's corners in order)."""
    cx, cy = centre
    k = half_diag
    hole = np.array([[cx + k, cy], [cx, cy + k], [cx - k, cy], [cx, cy - k]])
    outer = {0: [[size, cy], [size, size], [cx, size]], 1: [[cx, size], [-size, size], [-size, cy]],
             2: [[-size, cy], [-size, -size], [cx, -size]], 3: [[cx, -size], [size, -size], [size, cy]]}
    tris = []
    for q in range(4):
        poly = np.array([hole[q]] + outer[q] + [hole[(q + 1) % 4]])
        mid = poly.mean(axis=0)
        for i in range(len(poly)):
            a, b = poly[i], poly[(i + 1) % len(poly)]
            tris.append([[*a, 0.0], [*b, 0.0], [*mid, 0.0]])
    tris = np.array(tris)
    up = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[:, 2] > 0
    tris[~up] = tris[~up][:, ::-1]
    return tris, hole


def _dist_to_polygon_region(p, poly):
    """Distance in the plane from points p (N, 2) to the filled convex polygon poly (K, 2) (0 inside)."""
    d = np.full(len(p), np.inf)
    inside = np.ones(len(p), bool)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        ab = b - a
        s = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.linalg.norm(a + s[:, None] * ab - p, axis=1))
        inside &= (ab[0] * (p[:, 1] - a[1]) - ab[1] * (p[:, 0] - a[0])) >= 0  # counter-clockwise: left of each
    return np.where(inside, 0.0, d)


@pytest.mark.parametrize("centre,r_lo", [((0.0, 0.0), 0.12), ((0.0131, -0.0217), 0.12), ((-0.047, 0.0311), 0.12),
                                         ((0.0131, -0.0217), 0.03)])
def test_discs_beside_the_reflex_corners_of_an_oblique_hole_are_flush_exactly_when_clear_of_it(centre, r_lo):
    """A floor with a 45-degree-turned square hole and 3,000 discs of radius 0.12-0.15 m beside its corners
    (each of the hole's borders ends at a reflex corner of the floor, oblique to the classifier's cells): a
    disc is flush exactly when it stays clear of the hole and of the outer border, the brute-force geometric
    truth in the plane (the classifier's margin is r 1e-4 plus tolerances: discs within 1e-3 r of the hole's
    border either way are left out). Then the gather loses nothing against brute force on segments through
    the hole and onto the floor (1e-9 of the largest flux: summation order only). Three hole positions, so the
    grid lines fall differently (searching +-1 cells instead of +-2 marked discs overlapping the hole flush),
    and once with radii from 0.03 m (the cells are the largest disc's reach: a cell sized by the smallest
    disc's misses the large ones' edges)."""
    rng = np.random.default_rng(abs(int(10_000 * centre[0])) + 5)
    tris, hole = _floor_with_a_turned_square_hole(centre, 0.4)
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)))
    tracer = EmbreeTracer(scene)
    M = 3000
    corner = hole[rng.integers(0, 4, M)]
    c2 = corner + rng.uniform(-0.3, 0.3, (M, 2))
    d_hole = _dist_to_polygon_region(c2, hole)
    keep = d_hole > 0  # centres on the floor (a centre over the hole is never flush: its probe misses)
    c2, d_hole = c2[keep], d_hole[keep]
    M = len(c2)
    c = np.column_stack([c2, np.zeros(M)])
    n = np.tile([0, 0, 1.0], (M, 1))
    r = rng.uniform(r_lo, 0.15, M)
    flush = X.flush_discs(c, n, r, scene.triangles, tracer.intersect)
    d_out = _dist_to_rect_edge(c2, (-1, -1), (1, 1))
    clear = np.minimum(d_hole, d_out)
    overlaps = clear < r
    assert overlaps.sum() > 500 and (clear > r * (1 + 1e-3)).sum() > 300
    assert not flush[overlaps].any(), f"{int(flush[overlaps].sum())} discs over the hole marked flush"
    assert flush[clear > r * (1 + 1e-3)].all()
    # The flux: segments from above, some through the hole (the part of a disc over it is crossed mid-segment).
    N = 6000
    o = np.column_stack([np.asarray(centre) + rng.uniform(-0.8, 0.8, (N, 2)), rng.uniform(0.2, 1.0, N)])
    d = unit(np.column_stack([rng.normal(scale=0.5, size=(N, 2)), -np.ones(N)]))
    t, prim = tracer.intersect(o, d)
    L = np.where(prim >= 0, t, 5.0)
    P = rng.random((N, 1))
    ref = disc_flux(o, d, L, P, c, n, r, backend="brute")
    got = disc_flux(o, d, L, P, c, n, r, backend="cpu", flush=flush)
    assert (ref[overlaps & ~flush, 0] > 0).sum() > 100  # the discs over the hole really are crossed
    assert_same(got, ref)


def test_bad_flush_argument_is_a_clear_error():
    from detp_bake.detp_addon.estimate import EstimatorError

    o = np.zeros((1, 3))
    d = np.array([[0, 0, -1.0]])
    with pytest.raises(EstimatorError, match="flush"):
        disc_flux(o, d, [1.0], [1.0], np.zeros((2, 3)), np.array([[0, 0, 1.0]] * 2), [0.1, 0.1],
                  flush=np.ones(3, bool))
    with pytest.raises(EstimatorError, match="flush"):
        disc_flux(o, d, [1.0], [1.0], np.zeros((2, 3)), np.array([[0, 0, 1.0]] * 2), [0.1, 0.1],
                  flush=np.ones(2))


# -- real bakes --------------------------------------------------------------------------------------------

def _record(run):
    """The arguments of the last disc_flux call of the bake ``run()`` makes (its last photon batch)."""
    from detp_bake.detp_addon import estimate

    calls = []
    orig = estimate.disc_flux

    def spy(*a, **k):
        calls.append((a, dict(k)))
        return orig(*a, **k)

    estimate.disc_flux = spy
    try:
        run()
    finally:
        estimate.disc_flux = orig
    return calls[-1]


def _check_against_brute(call, n_sample, rng, min_flush_clipped=1):
    """The bake's own flux call with its gathers (CPU backend: the plane gather for the discs of plane groups,
    the end-point gather for the other flush discs) against brute force on a sample of the discs: every
    gathered disc with a clip chord, and a random share of the rest."""
    (o, d, L, P, c, n, r), k = call
    flush, plane, clip, reach, tol = k["flush"], k.get("plane"), k["clip"], k["reach"], k["end_tolerance"]
    gathered = np.zeros(len(r), bool)
    if flush is not None:
        gathered |= flush
    if plane is not None:
        gathered |= np.asarray(plane) >= 0
    assert gathered.sum() > 0.3 * len(r)
    cut = np.zeros(len(r), bool) if clip is None else (np.asarray(clip)[..., 3] < 1e29).any(axis=1)
    assert (gathered & cut).sum() >= min_flush_clipped  # the corner case is in the data
    got = disc_flux(o, d, L, P, c, n, r, backend="cpu", end_tolerance=tol, reach=reach, clip=clip, flush=flush,
                    plane=plane)
    risky = np.nonzero(gathered & cut)[0]
    rest = rng.choice(len(r), min(n_sample, len(r)), replace=False)
    sel = np.unique(np.concatenate([risky[:n_sample], rest]))
    ref = disc_flux(o, d, L, P, c[sel], n[sel], r[sel], backend="brute", end_tolerance=tol,
                    reach=None if reach is None else reach[sel], clip=None if clip is None else clip[sel])
    assert (ref[gathered[sel], 0] > 0).sum() > 0.2 * gathered[sel].sum()
    assert_same(got[sel], ref)
    return k


@pytest.fixture
def bpy_scene(registered):
    bpy = pytest.importorskip("bpy")
    return bpy


def test_real_bake_cornell_vertices_against_brute(bpy_scene):
    """The demo Cornell box, vertex bake, 64 bounces (the reference's), clip and reach on, CPU backend."""
    bpy = bpy_scene
    import blender_util as U
    from detp_bake.operators import bake_job
    from detp_bake.operators.demo_scene import build_cornell_box

    objs = build_cornell_box()
    U.select_only(objs)
    p = bpy.context.scene.detp
    p.photons, p.max_bounces, p.backend = 4000, 64, "CPU"
    job = bake_job.prepare(bpy.context)
    call = _record(lambda: bake_job.run(job))
    _check_against_brute(call, 1500, np.random.default_rng(3), min_flush_clipped=50)


def test_real_bake_interior_vertices_against_brute(bpy_scene):
    """The furniture room of bench/interiors.py (wardrobe, sofa, a table on legs), vertex bake, CPU backend."""
    bpy = bpy_scene
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
    import blender_util as U
    import scenes as SC
    from detp_bake.operators import bake_job

    sc = SC.INTERIORS["furniture"]()
    U.select_only(sc["baked"])
    p = bpy.context.scene.detp
    p.photons, p.max_bounces, p.backend = 4000, 8, "CPU"
    job = bake_job.prepare(bpy.context)
    call = _record(lambda: bake_job.run(job))
    _check_against_brute(call, 1500, np.random.default_rng(4), min_flush_clipped=50)


def test_real_bake_lightmap_texels_against_brute():
    """The five-wall box of bench/lightmap_limits.py at 32^2 texels per wall (texel discs clipped at the
    corners), shadow rays, engine bake on the CPU backend."""
    import copy

    from detp_bake.detp_addon.bake import BakeSettings, bake
    from test_gpu_limits import box_lightmap

    scene, meshes = box_lightmap(32, 20_000)
    s = BakeSettings(photons=6000, backend="CPU", batch_size=3000, direct="shadow_rays")
    call = _record(lambda: bake(scene, copy.deepcopy(meshes), s))
    _check_against_brute(call, 1500, np.random.default_rng(5), min_flush_clipped=100)
