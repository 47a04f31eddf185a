"""Where density estimation is known to fail (docs/reference.md), measured, with the product's stated behaviour.

Scenes are built as arrays (no Blender), surfaces black unless said, so the truth is a closed form. Noise
model: a disc expecting K crossings has relative sigma 1/sqrt(K), K = photons x flux / power.
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.discs import DiscError, MeshArrays
from detp_bake.detp_addon.scene import PointLight, Scene, SceneError, SunLight


def grid(origin, u, v, nu, nv):
    """A grid of quads spanning origin + [0,1] u + [0,1] v; normal = u x v."""
    a = np.linspace(0, 1, nu + 1)
    b = np.linspace(0, 1, nv + 1)
    A, B = np.meshgrid(a, b, indexing="ij")
    P = np.asarray(origin, float) + A.ravel()[:, None] * np.asarray(u, float) + B.ravel()[:, None] * np.asarray(v, float)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    return P, quads


def mesh_from(name, P, quads, albedo=0.0):
    n = np.cross(P[quads[:, 1]] - P[quads[:, 0]], P[quads[:, 3]] - P[quads[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    edges = np.unique(np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]],
                                              quads[:, [3, 0]]]), axis=1), axis=0)
    tris = P[np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])]
    m = MeshArrays(name, P, edges, quads.ravel(), np.repeat(np.arange(len(quads)), 4),
                   np.repeat(n, 4, axis=0), np.full((len(quads), 3), albedo))
    return m, tris


def scene_of(parts, lights, albedo=0.0):
    tris = np.concatenate([t for _, t in parts])
    return Scene(tris, np.full((len(tris), 3), albedo), np.zeros((len(tris), 3)), lights=lights)


def point_E(P, light, power):
    """E/pi on a surface of normal n at points P from a point light (no occlusion), per point: (P, n)."""
    I = power / (4 * math.pi)

    def f(pts, n):
        d = light - pts
        dist = np.linalg.norm(d, axis=1)
        return I * np.maximum(np.einsum("ij,j->i", d, n), 0) / dist ** 3 / math.pi
    return f


def test_concave_edge_within_10_percent():
    """Floor meets wall; behind the wall is dark. Plain discs read 0.5 E at the wall; clipped ones hold."""
    light = np.array([1.0, 0.0, 1.0])
    floor, ftri = mesh_from("floor", *grid((0, -1, 0), (2, 0, 0), (0, 2, 0), 40, 40))
    wall, wtri = mesh_from("wall", *grid((0, -1, 0), (0, 2, 0), (0, 0, 2), 40, 40))  # normal +x
    sc = scene_of([(floor, ftri), (wall, wtri)], [PointLight(light, np.full(3, 100.0))])
    E = point_E(None, light, 100.0)
    truth = E(floor.positions, np.array([0, 0, 1.0]))
    r = 0.1
    near = (floor.positions[:, 0] < 0.5 * r) & (np.abs(floor.positions[:, 1]) < 0.5)  # within r/2 of the wall
    out = {}
    for clip, rc in ((False, False), (True, False), (True, True)):
        rep = bake(sc, [floor, wall], BakeSettings(photons=800_000, backend="CPU", radius=r, clip=clip, recentre=rc))
        v = rep.values[0][rep.discs[0].element_to_disc, 0]
        out[clip, rc] = v[near] / truth[near]
    # Unclipped: the REFERENCE's 1 - [acos q - q sqrt(1-q^2)]/pi, 0.50 at the wall: at least 20% low here.
    assert out[False, False].mean() < 0.8
    # Clipped: within 10% (bias), over ~80 vertices at ~2,000 crossings each (noise of the mean ~0.3%).
    # Without recentring, what is left is the clipped disc's centroid sitting up to 4r/(3 pi) off the
    # vertex, into the room, in a gradient of 1.5/m here: +6% at the wall, +4-8% measured.
    assert abs(out[True, False].mean() - 1) < 0.10
    assert np.percentile(np.abs(out[True, False] - 1), 90) < 0.20
    # Recentred (the default): the neighbours' gradient moves the value from the centroid to the vertex.
    # Measured 1.000 at the wall; 3% allows the noise of the mean (~0.3%) and of the fitted gradient.
    assert abs(out[True, True].mean() - 1) < 0.03
    assert np.percentile(np.abs(out[True, True] - 1), 90) < 0.10


def test_thin_wall_does_not_leak():
    """Two rooms, a wall 0.02 thick between them, r = 0.1: the dark room must read 0 next to the wall."""
    light = np.array([1.0, 0.0, 1.0])
    lit, ltri = mesh_from("lit", *grid((0.01, -1, 0), (2, 0, 0), (0, 2, 0), 40, 40))
    dark, dtri = mesh_from("dark", *grid((-2.01, -1, 0), (2, 0, 0), (0, 2, 0), 40, 40))
    parts = [(lit, ltri), (dark, dtri)]
    # The wall: a box x in [-0.01, 0.01], two faces and a top, longer than the floors so that no light
    # comes around its ends.
    for name, o, u, v in (("wall+", (0.01, -1.5, 0), (0, 3, 0), (0, 0, 2)), ("wall-", (-0.01, 1.5, 0), (0, -3, 0), (0, 0, 2)),
                          ("top", (-0.01, -1.5, 2), (0.02, 0, 0), (0, 3, 0))):
        parts.append(mesh_from(name, *grid(o, u, v, 4, 4)))
    sc = scene_of(parts, [PointLight(light, np.full(3, 100.0))])
    # r = 0.0632 once leaked at the dark floor's corner on the wall (a probe off the floor's open edge
    # started inside the wall and the wrong side was kept), so several radii are checked.
    for clip, leaks, r in ((False, True, 0.1), (True, False, 0.1), (True, False, 0.0632), (True, False, 0.125)):
        rep = bake(sc, [lit, dark], BakeSettings(photons=400_000 if r == 0.1 else 150_000, backend="CPU",
                                                 radius=r, clip=clip))
        lit_v = rep.values[0][:, 0]
        dark_v = rep.values[1][:, 0]
        near = rep.discs[1].centers[:, 0] > -0.2
        if leaks:  # the plain method leaks, up to ~0.5 E right at the wall (measured here for the record)
            assert dark_v[near].max() > 0.1 * lit_v.max()
        else:  # truth is exactly 0: no segment may count there
            assert dark_v.max() == 0.0


def test_convex_sphere_bias_is_second_order():
    """Outside of a sphere under a vertical sun: E = S cos(theta); topological bias of order (r/R)^2."""
    import bpy  # noqa: F401  (bmesh needs Blender's module loaded)
    import bmesh

    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=4, radius=1.0)
    P = np.array([v.co[:] for v in bm.verts])
    F = np.array([[v.index for v in f.verts] for f in bm.faces])
    E = np.array([[e.verts[0].index, e.verts[1].index] for e in bm.edges])
    bm.free()
    n = P / np.linalg.norm(P, axis=1, keepdims=True)
    m = MeshArrays("ball", P, E, F.ravel(), np.repeat(np.arange(len(F)), 3), n[F.ravel()], np.zeros((len(F), 3)))
    sc = Scene(P[F], np.zeros((len(F), 3)), np.zeros((len(F), 3)),
               lights=[SunLight(np.array([0, 0, -1.0]), np.full(3, 3.0))])
    r = 0.1
    rep = bake(sc, [m], BakeSettings(photons=600_000, backend="CPU", radius=r))
    v = rep.values[0][rep.discs[0].element_to_disc, 0]
    truth = 3.0 * np.maximum(n[:, 2], 0) / math.pi
    cap = n[:, 2] > 0.5  # away from the terminator, where the disc straddles the shadow line
    rel = v[cap] / truth[cap] - 1
    # Bias of order (r/R)^2 = 1%; noise per disc ~ 1/sqrt(K) ~ 4% here, of the mean ~0.2%.
    assert abs(rel.mean()) < 2 * (r / 1.0) ** 2 + 0.01
    assert np.sqrt(np.mean(rel ** 2)) < 0.08


def test_low_photon_count_reports_its_noise():
    """At 3,000 photons the per-disc noise the bake reports must match the error it actually makes."""
    light = np.array([0.0, 0.0, 1.5])
    plane, tri = mesh_from("plane", *grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 20, 20))
    sc = scene_of([(plane, tri)], [PointLight(light, np.full(3, 100.0))])
    r = 0.15
    rep = bake(sc, [plane], BakeSettings(photons=3_000, backend="CPU", radius=r, clip=False))
    v = rep.values[0][:, 0]
    noise = rep.noise[0]
    c = rep.discs[0].centers
    # Truth: the disc mean of E/pi (quadrature), so the only difference is noise.
    rr = (np.arange(12) + 0.5) / 12 * r
    aa = (np.arange(24) + 0.5) / 24 * 2 * math.pi
    R, A = np.meshgrid(rr, aa, indexing="ij")
    w = (R / R.sum()).ravel()
    px = c[:, :1] + (R * np.cos(A)).ravel()
    py = c[:, 1:2] + (R * np.sin(A)).ravel()
    truth = ((100 / (4 * math.pi)) * 1.5 / (1.5 ** 2 + px ** 2 + py ** 2) ** 1.5 * w).sum(1) / math.pi
    ok = v > 0
    assert ok.mean() > 0.95  # ~30 crossings per disc: nearly every disc is hit
    z = (v[ok] - truth[ok]) / (noise[ok] * v[ok])
    assert 0.7 < np.sqrt(np.mean(z ** 2)) < 1.5


@pytest.mark.parametrize("scale", [1e-3, 1e4])
def test_huge_and_tiny_scales(scale):
    """The same plane and light scaled by 1e-3 and 1e4: the same numbers with E scaled by 1/scale^2."""
    light = np.array([0.0, 0.0, 1.5]) * scale
    P, q = grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 10, 10)
    plane, tri = mesh_from("plane", P * scale, q)
    sc = scene_of([(plane, tri)], [PointLight(light, np.full(3, 100.0))])
    rep = bake(sc, [plane], BakeSettings(photons=100_000, backend="CPU", radius=0.2 * scale))
    v = rep.values[0][:, 0] * scale ** 2
    assert np.all(np.isfinite(v))
    centre = np.argmin(np.linalg.norm(rep.discs[0].centers[:, :2], axis=1))
    expect = 100 / (4 * math.pi) / 1.5 ** 2 / math.pi * (1 - 0.75 * (0.2 / 1.5) ** 2)
    assert v[centre] == pytest.approx(expect, rel=0.1)  # ~1,300 crossings: 3% noise


def test_degenerate_geometry_gives_results_or_clear_errors():
    light = PointLight(np.array([0.0, 0.0, 1.0]), np.full(3, 50.0))
    P, q = grid((-1, -1, 0), (2, 0, 0), (0, 2, 0), 8, 8)
    # Duplicate vertices (an unwelded seam), a zero-area quad, a non-manifold fin sharing an edge.
    P2 = np.concatenate([P, P[:9]])
    q2 = q.copy()
    q2[0] = [q[0][0], q[0][0], q[0][0], q[0][0]]  # zero-area face
    fin = np.array([[len(P2), len(P2) + 1, 1, 0]])
    P3 = np.concatenate([P2, P[[0, 1]] + [0, 0, 0.5]])
    m, tri = mesh_from("deg", P3, np.concatenate([q2, fin]))
    # Zero-area faces have no normal: corner normals become NaN; the mesh builder must cope.
    assert np.isnan(m.corner_normals).any()
    sc = scene_of([(m, tri)], [light])
    rep = bake(sc, [m], BakeSettings(photons=50_000, backend="CPU"))
    v = rep.values[0]
    assert np.all(np.isfinite(v)) and v.max() > 0
    assert rep.warnings and "no usable normal" in rep.warnings[0]
    # What the result is: the 81 grid vertices and the fin's 4 corners get a disc each, the 9 loose duplicates
    # none; the zero-area face's corners are one disc of radius 0, written as 0 with infinite noise.
    ds = rep.discs[0]
    assert len(ds) == 85 and ds.n_degenerate == 1
    dead = ds.radii == 0
    assert dead.sum() == 1 and v[dead].max() == 0 and np.isinf(rep.noise[0][dead]).all()
    truth = np.array([point_E(None, light.position, 50.0)(c[None], n)[0] for c, n in zip(ds.centers, ds.normals)])
    # Every other disc reads the point light's closed form: exactly by shadow rays (one ray each; the
    # fin faces away from the light, 0), and within the disc's bias by photons. The photon bake's mean
    # over the plane: its noise (80 discs of 1.5-2.5% each, overlapping ~3 times) is ~0.4%; the disc-average
    # bias is at most 0.75 (r/h)^2 = 4.7% (r = 0.25, the edge length; h = 1), of either sign across the
    # plane. Without the degenerate faces handled, the zero-area face's NaN normal spreads NaN or 0 into
    # its neighbours' discs.
    sr = bake(sc, [m], BakeSettings(photons=2_000, backend="CPU", direct="shadow_rays"))
    np.testing.assert_allclose(sr.values[0][~dead, 0], truth[~dead], rtol=1e-9, atol=1e-12)
    lit = ~dead & (truth > 0)
    assert abs(v[lit, 0].mean() / truth[lit].mean() - 1) < 0.75 * (0.25 / 1.0) ** 2 + 4 * 0.004
    # NaN coordinates: a clear error, not NaN in the output.
    bad = MeshArrays("nan", P * np.nan, m.edges, m.corner_verts, m.corner_faces, m.corner_normals, m.face_albedo)
    with pytest.raises(DiscError, match="NaN"):
        bake(sc, [bad], BakeSettings(photons=1000, backend="CPU"))
    with pytest.raises(SceneError, match="NaN"):
        scene_of([(m, tri * np.nan)], [light]).validate()


def test_curvature_cap_keeps_the_sphere_bias_under_target():
    """Inside of a sphere (R = 1, rho = 0.5, light at the centre): E = P/(4 pi R^2)/(1 - rho).

    With the automatic radius (the edge length, 0.15 here) the tangent-disc bias is ~-0.75 (r/R)^2 = -1.7%
    plus the faceting; the curvature cap (1% target) brings r to 0.115 and the bias to about -1.2% (measured).
    Noise of the mean over 642 vertices at 300k photons: ~0.1%.
    """
    import bpy  # noqa: F401
    import bmesh

    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=4, radius=1.0)
    P = np.array([v.co[:] for v in bm.verts])
    F = np.array([[v.index for v in f.verts] for f in bm.faces])[:, ::-1]  # facing inwards
    E = np.array([[e.verts[0].index, e.verts[1].index] for e in bm.edges])
    bm.free()
    rho = 0.5
    m = MeshArrays("in", P, E, F.ravel(), np.repeat(np.arange(len(F)), 3), -P[F.ravel()], np.full((len(F), 3), rho))
    sc = Scene(P[F], np.full((len(F), 3), rho), np.zeros((len(F), 3)),
               lights=[PointLight(np.zeros(3), np.full(3, 100.0))])
    exact = 100 / (4 * math.pi) / (1 - rho) / math.pi
    got = {}
    for cap in (0.0, 0.01):
        rep = bake(sc, [m], BakeSettings(photons=300_000, backend="CPU", max_bounces=30, curvature_bias=cap))
        got[cap] = rep.values[0][:, 0].mean() / exact - 1
        if cap:
            assert rep.discs[0].radii.max() <= 1.0 * math.sqrt(cap / 0.75) * 1.05
    assert got[0.0] < -0.015  # uncapped: the (r/R)^2 bias is there
    assert abs(got[0.01]) < 0.015 and abs(got[0.01]) < abs(got[0.0])
