"""Direct light by shadow rays (detp_addon/direct.py) against closed forms and against the photons.

Tolerances: a single-ray light (point, spot, sun of angle 0) has no noise, so those values must match the
closed form to float rounding (1e-9 relative). An area light's 16 stratified samples per vertex have the
noise the bake reports (direct.direct_light: collapsed strata, scaled to an independent second sampling of
a subset); the tests require the error to be within that noise
(RMS z-score under 1.5) and the mean over the vertices to be unbiased within 4 of its standard errors.
"""
import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.direct import shadow_ray_lights
from detp_bake.detp_addon.discs import MeshArrays
from detp_bake.detp_addon.emission import build_emitters, scene_bounds
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene, SpotLight, SunLight

from test_engine import _plane_mesh


def _black_plane(lights, n=20):
    tris, mesh = _plane_mesh(n=n, size=2.0)
    return Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=lights), mesh


def _settings(**kw):
    return BakeSettings(photons=kw.pop("photons", 2_000), backend="CPU", direct="shadow_rays", radius=0.1, **kw)


def test_point_light_direct_is_the_closed_form():
    power, h = 30.0, 1.0
    scene, mesh = _black_plane([PointLight(np.array([0.2, -0.1, h]), np.array([power] * 3))])
    rep = bake(scene, [mesh], _settings())
    c = rep.discs[0].centers
    d2 = ((c[:, :2] - [0.2, -0.1]) ** 2).sum(axis=1) + h * h
    truth = power / (4 * np.pi) * h / d2 ** 1.5 / np.pi
    assert np.allclose(rep.values[0][:, 0], truth, rtol=1e-9, atol=0)
    assert np.all(rep.noise[0] == 0)  # one ray each, and the black plane sends no photon on


def test_spot_and_sun_of_zero_angle_are_closed_forms():
    axis = np.array([0.0, 0.0, -1.0])
    spot = SpotLight(np.array([0.0, 0.0, 1.0]), axis, np.array([40.0] * 3), spot_size=np.radians(60), blend=0.3)
    sun = SunLight(np.array([0.6, 0.0, -0.8]), np.array([2.0] * 3))
    scene, mesh = _black_plane([spot, sun])
    rep = bake(scene, [mesh], _settings())
    c = rep.discs[0].centers
    em = build_emitters(scene, scene_bounds(scene))
    w = np.array([0.0, 0.0, 1.0]) - c
    d = np.linalg.norm(w, axis=1)
    cos_axis = -(w / d[:, None]) @ axis
    E_spot = 40.0 / (4 * np.pi) * em[0]._mask(cos_axis) * (w[:, 2] / d) / d ** 2
    E_sun = 2.0 * 0.8
    assert np.allclose(rep.values[0][:, 0], (E_spot + E_sun) / np.pi, rtol=1e-9, atol=0)


def _disc_light_E(x, centre, a, power, nq=(96, 192)):
    """E at points x (on z = 0, facing +z) from a downward disc light of radius a: a polar quadrature."""
    nr, na = nq
    rr = (np.arange(nr) + 0.5) / nr * a
    aa = (np.arange(na) + 0.5) / na * 2 * np.pi
    R, A = np.meshgrid(rr, aa, indexing="ij")
    dA = (R * (a / nr) * (2 * np.pi / na)).ravel()
    y = np.column_stack([centre[0] + (R * np.cos(A)).ravel(), centre[1] + (R * np.sin(A)).ravel(),
                         np.full(R.size, centre[2])])
    L = power / (np.pi * np.pi * a * a)
    w = y[None] - x[:, None]
    d2 = (w ** 2).sum(axis=2)
    cos = w[..., 2] / np.sqrt(d2)  # the same for both ends: parallel planes
    return (L * cos * cos / d2 * dA).sum(axis=1)


def test_area_light_direct_is_unbiased_and_within_its_reported_noise():
    a, h, P = 0.3, 0.8, 50.0
    light = AreaLight(np.array([0.1, 0.0, h]), np.array([a, 0, 0]), np.array([0, a, 0]), np.array([0, 0, -1.0]),
                      np.array([P] * 3), shape="DISK")
    scene, mesh = _black_plane([light])
    rep = bake(scene, [mesh], _settings(direct_samples=16))
    c = rep.discs[0].centers
    truth = _disc_light_E(c, light.position, a, P) / np.pi
    v = rep.values[0][:, 0]
    sd = rep.noise[0] * v
    assert np.all(sd > 0)
    z = (v - truth) / sd
    assert np.sqrt(np.mean(z ** 2)) < 1.5
    rel = v / truth - 1
    assert abs(rel.mean()) < 4 * rel.std() / np.sqrt(len(rel)) + 1e-4
    # On the axis, the closed form P / (pi (h^2 + a^2)) checks the quadrature itself.
    on_axis = _disc_light_E(np.array([[0.1, 0.0, 0.0]]), light.position, a, P)[0]
    assert on_axis == pytest.approx(P / (np.pi * (h * h + a * a)), rel=1e-3)


def test_contact_line_vertex_reads_the_mean_of_its_two_sides():
    """A wall standing on the floor along x = 0, the floor running on under it: a floor vertex on that line
    has faces on both sides of the wall, and reads the mean of the two sides' limits, as Cycles' vertex bake
    averages the corners around it (issue 23, case 2: it read the lit side, the through room's floor under
    its walls 1.91x Cycles-512, now 0.99x; docs/user_scenes.md). The light is on the x < 0 side, so that
    mean is half the point formula, to float precision (a radius-0 light's shadow rays are exact, and
    the floor is black). The line's two end vertices too have a face on each side of the wall, and read
    the mean (Cycles' vertex bake of a wall through a roof reads half the lit side's value at the line's
    ends as along it; these ends read the lit side before their faces' sides were read corner by corner)."""
    tris, mesh = _plane_mesh(n=20, size=2.0)
    wall = np.array([[[0, -1, 0], [0, 1, 0], [0, 1, 1]], [[0, -1, 0], [0, 1, 1], [0, -1, 1]]], float)
    all_tris = np.concatenate([tris, wall])
    T = len(all_tris)
    pos = np.array([-0.5, 0.0, 1.0])
    scene = Scene(all_tris, np.zeros((T, 3)), np.zeros((T, 3)), lights=[PointLight(pos, np.array([30.0] * 3))])
    rep = bake(scene, [mesh], _settings())
    c = rep.discs[0].centers
    w = pos - c
    d = np.linalg.norm(w, axis=1)
    truth = 30.0 / (4 * np.pi) * (w[:, 2] / d) / d ** 2 / np.pi
    v = rep.values[0][:, 0]
    on_line = np.abs(c[:, 0]) < 1e-9
    lit_side = c[:, 0] < -1e-9
    assert on_line.sum() == 21
    assert np.allclose(v[on_line], 0.5 * truth[on_line], rtol=1e-9)
    assert np.allclose(v[lit_side], truth[lit_side], rtol=1e-9)
    assert np.all(v[c[:, 0] > 1e-9] == 0)  # behind the wall


def _grid_mesh(name, o, u, v, nu, nv):
    """A quad o + [0,1]u + [0,1]v cut into nu x nv cells, facing u x v, black: (triangles, MeshArrays)."""
    o, u, v = (np.asarray(x, float) for x in (o, u, v))
    a, b = np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1)
    P = (o + a[:, None, None] * u + b[None, :, None] * v).reshape(-1, 3)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    edges = np.unique(np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]], quads[:, [2, 3]],
                                              quads[:, [3, 0]]]), axis=1), axis=0)
    nrm = np.cross(u, v)
    nrm /= np.linalg.norm(nrm)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mesh = MeshArrays(name, P, edges, quads.ravel(), np.repeat(np.arange(len(quads)), 4),
                      np.tile(nrm, (quads.size, 1)), np.zeros((len(quads), 3)))
    return P[tris], mesh


@pytest.mark.parametrize("mirror", [1.0, -1.0])
def test_contact_lines_where_the_floor_ends_at_the_wall_take_the_light_of_their_own_side(mirror):
    """A floor that ends at the foot of a wall (x = 0; the floor on the x < 0 side, or mirrored to x > 0), so
    the step into each point's own faces is used at both meshes' contact-line vertices, in both directions:
    the floor's edge vertices step away from the wall (their faces lie on the floor's side), the wall's foot
    vertices step up (their faces lie above the floor). Three point lights: A above the floor, lighting both;
    B behind the wall, whose light the wall takes from the whole floor; C under the floor in front of the wall,
    whose light the floor takes from the wall but past the floor's side borders (|y| > 1). The limit from each
    point's own side: A (and C past those borders) on every vertex of both meshes (closed form, 1e-9: one ray
    each, black surfaces). Without the step, an origin on
    the other surface sees B (floor edge) or C (wall foot) through it; stepped the wrong way, the floor edge
    loses A and sees B, the wall foot sees C. No two lights are mirror images across the wall's or the
    floor's plane (a point on the line would read the same from either). (The wall's foot vertices at the floor's corners, y = +-1, are
    left out: there the floor's own border passes through them.)"""
    m = np.array([mirror, 1.0, 1.0])
    sw = (lambda a, b: (a, b)) if mirror > 0 else (lambda a, b: (b, a))  # keep the faces' sides when mirrored
    ftris, floor = _grid_mesh("floor", m * [-1, -1, 0], *sw(m * [1, 0, 0], [0, 2, 0]), *sw(10, 20))
    wtris, wall = _grid_mesh("wall", [0, -1.2, 0], *sw([0, 0, 1.0], [0, 2.4, 0]), *sw(10, 12))
    assert np.allclose(floor.corner_normals[0], [0, 0, 1]) and np.allclose(wall.corner_normals[0], -m * [1, 0, 0])
    tris = np.concatenate([ftris, wtris])
    T = len(tris)
    lights = {k: m * p for k, p in (("A", [-0.5, 0.1, 1.0]), ("B", [0.7, -0.3, 1.2]), ("C", [-0.6, -0.2, -0.8]))}
    I = 30.0
    scene = Scene(tris, np.zeros((T, 3)), np.zeros((T, 3)),
                  lights=[PointLight(np.asarray(p, float), np.full(3, I)) for p in lights.values()])
    rep = bake(scene, [floor, wall], _settings())
    for k, (ds, nrm) in enumerate(((rep.discs[0], [0, 0, 1.0]), (rep.discs[1], -m * [1, 0, 0]))):
        c = ds.centers
        w = lights["A"] - c
        d = np.linalg.norm(w, axis=1)
        truth = I / (4 * np.pi) * np.maximum(w @ nrm, 0) / d ** 3 / np.pi
        if k == 1:  # C lights the part of the wall past the floor's side border (|y| > 1) that the floor leaves
            sC = c[:, 2] / (c[:, 2] - lights["C"][2])  # where the ray to C meets z = 0
            y0 = c[:, 1] + (lights["C"][1] - c[:, 1]) * sC
            wc = lights["C"] - c
            dc = np.linalg.norm(wc, axis=1)
            truth = truth + (np.abs(y0) > 1) * I / (4 * np.pi) * np.maximum(wc @ nrm, 0) / dc ** 3 / np.pi
        v = rep.values[k][:, 0]
        ok = np.ones(len(c), bool) if k == 0 else ~((np.abs(c[:, 2]) < 1e-9) & (np.abs(np.abs(c[:, 1]) - 1) < 1e-9))
        line = (np.abs(c[:, 0]) < 1e-9) if k == 0 else ((np.abs(c[:, 2]) < 1e-9) & (np.abs(c[:, 1]) < 1))
        assert (line & ok).sum() == (21 if k == 0 else 9)
        np.testing.assert_allclose(v[line & ok], truth[line & ok], rtol=1e-9, atol=0,
                                   err_msg="floor edge" if k == 0 else "wall foot")
        np.testing.assert_allclose(v[ok], truth[ok], rtol=1e-9, atol=0)


def test_lights_without_a_point_closed_form_stay_with_the_photons():
    # (Point and spot lights with a radius, sphere or soft falloff, are shadow-rayed since issue 23:
    # tests/test_lights_cycles.py, tests/test_spot_radius.py; the world and emissive meshes are not.)
    down = np.array([0, 0, -1.0])
    soft = SpotLight(np.array([0, 0, 1.0]), down, np.array([30.0] * 3), 1.0, 0.1, radius=0.1, soft_falloff=True)
    disc = SpotLight(np.array([0, 0, 1.0]), down, np.array([30.0] * 3), 1.0, 0.1, radius=0.1)
    spots, _ = _black_plane([soft, disc])
    assert shadow_ray_lights(build_emitters(spots, scene_bounds(spots))) == [0, 1]
    spheres, _ = _black_plane([PointLight(np.array([0, 0, 1.0]), np.array([30.0] * 3), radius=0.1, soft_falloff=f)
                               for f in (True, False)])
    assert shadow_ray_lights(build_emitters(spheres, scene_bounds(spheres))) == [0, 1]
    scene, mesh = _black_plane([])
    scene.world = np.full(3, 0.5)
    assert shadow_ray_lights(build_emitters(scene, scene_bounds(scene))) == []
    s = _settings(photons=20_000)
    a = bake(scene, [mesh], s).values[0]
    s.direct = "photons"
    b = bake(scene, [mesh], s).values[0]
    assert np.array_equal(a, b)  # nothing shadow-rayed: the same photons, the same bake


def test_shadow_rays_and_photons_agree_with_bounces():
    """A grey floor and wall under an area light: direct by shadow rays plus indirect photons, against all
    light from photons. Both are unbiased for the same light; their means over each mesh must agree within
    the two bakes' noise (the reported per-disc noise, averaged) plus the disc blur's few per cent at the
    contact line."""
    tris, mesh = _plane_mesh(n=20, size=2.0)
    T = len(tris)
    light = AreaLight(np.array([0.0, 0.0, 1.5]), np.array([0.25, 0, 0]), np.array([0, 0.25, 0]),
                      np.array([0, 0, -1.0]), np.array([40.0] * 3))
    wall = np.array([[[1, -1, 0], [1, 1, 0], [1, 1, 2]], [[1, -1, 0], [1, 1, 2], [1, -1, 2]]], float)
    scene = Scene(np.concatenate([tris, wall]), np.full((T + 2, 3), 0.6), np.zeros((T + 2, 3)), lights=[light])
    mesh.face_albedo = np.full_like(mesh.face_albedo, 0.6)
    out = {}
    for mode in ("shadow_rays", "photons"):
        s = BakeSettings(photons=400_000, backend="CPU", direct=mode, radius=0.1, sampler="random")
        rep = bake(scene, [mesh], s)
        v = rep.values[0][:, 0]
        out[mode] = (v.mean(), np.sqrt(np.mean((rep.noise[0] * v) ** 2) / len(v)))
    (ma, sa), (mb, sb) = out["shadow_rays"], out["photons"]
    assert abs(ma - mb) < 4 * np.hypot(sa, sb) + 0.01 * mb
