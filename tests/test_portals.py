"""Portals (issue 26): the sun's and the world's photons start on Cycles' light portals (emission.PortalSet).

The scene: a closed 4 x 3 x 2.5 m room of grey (0.5) triangles with a 1.2 x 1 m window in its east wall,
a sun (3 W/m^2, angle 0) and a grey world (radiance 0.3) outside. The tracer is run alone with the
independent ('random') sampler, so the noise of a sum of photon powers over any set of segments is exactly
sqrt(sum of their squared powers) (the photons are independent; Russian roulette and the split are part of
each photon's own draws), and every tolerance is 4.5 of those sigmas (a false alarm under 1e-5 per check):

- bounce 0 through a portal that is the window: the power the first segments bring into the room is the
  closed form, the sun's strength x window area x cos (2.889 W) plus the world's pi L A (1.131 W);
- the power landing on the floor, bounce by bounce (0-2), with and without a portal, agrees within the
  combined noise: with the portal the window; a portal half again as large, its rim on the wall (the wall
  shadows it: the portal photons' shadow rays); the window under a 1 m overhang (it shadows part of the
  window); a portal over half the window (the other half's light comes from the residual disc photons); a
  second portal 0.4 m inside the room behind the window's (light through both is the first one's only); a
  disk (ellipse) portal inscribed in the window (its corners: the disc photons'), and one round the window
  on the wall; a portal 1 cm inside a pane of transparency 0.5 (its shadow rays take the pane's
  transmittance);
- the portal's photons are many times less noisy than the disc's (the point of it): the floor's bounce-0
  sigma at least 4 times smaller for the same photon count (measured 6x);
- a portal ignores light that does not pass it going in: a sun shining out through it (from the room's side)
  is not portal-split, and no portal photon starts on the wrong side or heads outward;
- a degenerate portal is refused by name; a scene with portals survives the job file; Blender's area light
  with Cycles' Portal flag is read as a portal, not a light.
"""
import numpy as np
import pytest

from detp_bake.detp_addon import jobio
from detp_bake.detp_addon.emission import PortalSunEmitter, PortalWorldEmitter, SunEmitter, build_emitters
from detp_bake.detp_addon.photons import PhotonTracer
from detp_bake.detp_addon.scene import Portal, Scene, SceneError, SunLight

SUN_DIR = np.array([-1.0, 0.25, -0.7]) / np.linalg.norm([-1.0, 0.25, -0.7])
SIGMAS = 4.5
X, Y, Z = 4.0, 3.0, 2.5


def quad(o, u, v):
    o, u, v = (np.asarray(x, float) for x in (o, u, v))
    return [np.array([o, o + u, o + u + v]), np.array([o, o + u + v, o + v])]


def wall_with_hole(o, u, v, hole):
    u0, u1, v0, v1 = hole
    o, u, v = (np.asarray(x, float) for x in (o, u, v))
    return (quad(o, u0 * u, v) + quad(o + u1 * u, (1 - u1) * u, v) + quad(o + u0 * u, (u1 - u0) * u, v0 * v)
            + quad(o + u0 * u + v1 * v, (u1 - u0) * u, (1 - v1) * v))


def window_room(portal_scale=1.0, portal=True, sun=True, world=0.3, sun_dir=SUN_DIR, extra=(), portal_y=1.5,
                second=False, shape="RECTANGLE", glass=False, portal_x=X):
    """The room; the window is y 0.9..2.1, z 1..2 in the wall x = 4; the portal is centred (portal_x,
    portal_y, 1.5) (``second``: another, 1.6 x 1.4 m, 0.4 m inside the room, parallel to it; ``glass``: a pane
    of transparency 0.5 and albedo 0 in the window)."""
    T = (quad((0, 0, 0), (X, 0, 0), (0, Y, 0)) + quad((0, 0, Z), (0, Y, 0), (X, 0, 0))
         + quad((0, 0, 0), (0, 0, Z), (0, Y, 0)) + quad((0, 0, 0), (X, 0, 0), (0, 0, Z))
         + quad((0, Y, 0), (0, 0, Z), (X, 0, 0)) + wall_with_hole((X, 0, 0), (0, Y, 0), (0, 0, Z), (0.3, 0.7, 0.4, 0.8))
         + list(extra))
    n_room = len(T)
    if glass:
        T += quad((X, 0.9, 1.0), (0, 1.2, 0), (0, 0, 1.0))
    tris = np.array(T)
    albedo = np.full((len(tris), 3), 0.5)
    albedo[n_room:] = 0.0
    transparency = np.zeros((len(tris), 3))
    transparency[n_room:] = 0.5
    lights = [SunLight(np.asarray(sun_dir, float), np.full(3, 3.0), 0.0, name="Sun")] if sun else []
    portals = []
    if portal:
        portals = [Portal(np.array([portal_x, portal_y, 1.5]), np.array([0, 0.6, 0]) * portal_scale,
                          np.array([0, 0, 0.5]) * portal_scale, np.array([-1.0, 0, 0]), shape, name="Window")]
        if second:
            portals.append(Portal(np.array([X - 0.4, 1.5, 1.5]), np.array([0, 0.8, 0]), np.array([0, 0, 0.7]),
                                  np.array([-1.0, 0, 0]), "RECTANGLE", name="Inner"))
    return Scene(tris, albedo, np.zeros((len(tris), 3)), lights=lights, world=np.full(3, world), portals=portals,
                 transparency=transparency)


def floor_flux(scene, n, seed, bounces=3):
    """(flux landing on the floor from above per bounce (bounces + 1,), its sigma) of n independent photons."""
    tr = PhotonTracer(scene, max_bounces=bounces, seed=seed, sampler="random")
    tot, sq = np.zeros(bounces + 1), np.zeros(bounces + 1)
    for s in tr.batches(n, batch_size=1 << 17):
        end = s.origins + s.lengths[:, None] * s.directions
        on = (s.hit & (np.abs(end[:, 2]) < 1e-4) & (s.directions[:, 2] < 0)
              & (end[:, 0] > 0) & (end[:, 0] < X) & (end[:, 1] > 0) & (end[:, 1] < Y))
        p = s.power[:, 0]
        for b in range(bounces + 1):
            m = on & (s.bounce == b)
            tot[b] += p[m].sum()
            sq[b] += (p[m] ** 2).sum()
    return tot, np.sqrt(sq)


def test_bounce0_through_a_portal_is_the_closed_form():
    tr = PhotonTracer(window_room(), max_bounces=0, seed=1, sampler="random")
    tot = sq = 0.0
    for s in tr.batches(300_000, batch_size=1 << 17):
        inside = np.all((s.origins > -1e-3) & (s.origins < np.array([X, Y, Z]) + 1e-3), axis=1) & s.hit
        tot += s.power[inside, 0].sum()
        sq += (s.power[inside, 0] ** 2).sum()
    want = 3.0 * 1.2 * 1.0 * -SUN_DIR[0] + np.pi * 0.3 * 1.2
    assert abs(tot - want) < SIGMAS * np.sqrt(sq), (tot, want, np.sqrt(sq))
    assert np.sqrt(sq) < 0.01 * want  # the check is sharp: 0.2% noise


OVERHANG = quad((X, 0.5, 2.05), (0, 2.0, 0), (1.0, 0, 0))  # 1 m out over the window, 5 cm above its head


CASES = {"window": {}, "larger, rim on the wall": {"portal_scale": 1.5}, "under an overhang": {"extra": OVERHANG},
         "half the window": {"portal_scale": 0.5, "portal_y": 1.2}, "a second portal behind it": {"second": True},
         "an ellipse inscribed in the window": {"shape": "DISK"},
         "an ellipse round the window, on the wall": {"portal_scale": 1.6, "shape": "DISK"},
         "behind a half-transparent pane": {"glass": True, "portal_x": X - 0.01}}


@pytest.mark.parametrize("case", list(CASES))
def test_with_and_without_a_portal_agree(case):
    kw = CASES[case]
    f0, s0 = floor_flux(window_room(portal=False, **kw), 600_000, seed=2, bounces=2)
    f1, s1 = floor_flux(window_room(portal=True, **kw), 150_000, seed=3, bounces=2)
    assert f0[0] > 0.5 and f0[1] > 0.03  # lit, so the comparison means something
    z = (f1 - f0) / np.hypot(s0, s1)
    assert np.all(np.abs(z) < SIGMAS), (case, f0, f1, z)


def test_a_portal_cuts_the_noise():
    _, s0 = floor_flux(window_room(portal=False), 250_000, seed=4, bounces=0)
    _, s1 = floor_flux(window_room(portal=True), 250_000, seed=4, bounces=0)
    assert s1[0] * 4 < s0[0], (s0, s1)


def test_a_portal_ignores_light_that_does_not_pass_it_going_in():
    # A sun shining out of the window (from the room's side): no direction of it passes the portal inward.
    out = build_emitters(window_room(sun_dir=-SUN_DIR, world=0.0))
    assert len(out) == 1 and type(out[0]) is SunEmitter
    sc = window_room()
    em = build_emitters(sc)
    assert [type(e) for e in em] == [PortalSunEmitter, PortalWorldEmitter]
    rng = np.random.default_rng(5)
    for e in em:
        o, d, phi, extra = e.sample(rng, 20_000, 20_000)
        portal = extra["clear"]  # (one portal, every direction heading in: every portal photon is shadow-rayed)
        # Portal photons: 7/8 of them (RESIDUAL_SHARE), on the window (just inside it), heading in.
        assert abs(portal.mean() - 0.875) < 0.02
        assert np.all(np.abs(o[portal, 0] - X) < 1e-3) and np.all(d[portal, 0] < 0)
        assert np.all((np.abs(o[portal, 1] - 1.5) <= 0.6 + 1e-4) & (np.abs(o[portal, 2] - 1.5) <= 0.5 + 1e-4))
        # Disc photons that reach the window end there (tmax): their light is the portal photons'.
        resid = ~portal
        assert np.all(np.isinf(extra["tmax"][portal]))
        through = np.isfinite(extra["tmax"]) & resid
        assert through.any()
        hit = o[through] + extra["tmax"][through, None] * d[through]
        assert np.all(np.abs(hit[:, 0] - X) < 1e-3)
        assert np.all((np.abs(hit[:, 1] - 1.5) <= 0.6 + 1e-6) & (np.abs(hit[:, 2] - 1.5) <= 0.5 + 1e-6))


def test_a_degenerate_portal_is_refused_by_name():
    sc = window_room()
    sc.portals[0].axis_v = np.zeros(3)
    with pytest.raises(SceneError, match="portal 'Window'.*no area"):
        sc.validate()
    sc = window_room()
    sc.portals[0].position = np.array([np.nan, 0, 0])
    with pytest.raises(SceneError, match="portal 'Window'.*not finite"):
        PhotonTracer(sc)


def test_portals_survive_the_job_file():
    sc = window_room(portal_scale=0.7)
    meta, arrays = jobio.scene_to_arrays(sc)
    back = jobio.scene_from_arrays(meta, arrays)
    assert len(back.portals) == 1 and back.portals[0].name == "Window"
    for k in ("position", "axis_u", "axis_v", "normal"):
        np.testing.assert_array_equal(getattr(back.portals[0], k), getattr(sc.portals[0], k))
    assert len(back.lights) == 1


def test_blender_reads_a_cycles_portal_as_a_portal():
    bpy = pytest.importorskip("bpy")
    import math

    from detp_bake.operators.extract import extract_scene

    import blender_util as U

    U.reset()
    U.grid_plane("Floor", size=2.0, cuts=2, color=(0.5, 0.5, 0.5))
    U.add_light("SUN", energy=2.0)
    ob = U.add_light("AREA", location=(2.0, 0.3, 1.5), rotation=(0, math.pi / 2, 0), energy=50.0, shape="RECTANGLE",
                     size=1.0, size_y=1.2)
    ob.name = "WindowPortal"
    ob.data.cycles.is_portal = True
    lamp = U.add_light("AREA", location=(0, 0, 2.0), energy=10.0, size=0.5)
    lamp.name = "Lamp"
    bpy.context.view_layer.update()
    sc = extract_scene(bpy.context.evaluated_depsgraph_get())
    assert [p.name for p in sc.portals] == ["WindowPortal"]
    assert sorted(type(L).__name__ for L in sc.lights) == ["AreaLight", "SunLight"]  # the portal is no light
    p = sc.portals[0]
    np.testing.assert_allclose(p.normal, [-1, 0, 0], atol=1e-6)  # its -Z: into the room
    np.testing.assert_allclose(p.position, [2.0, 0.3, 1.5], atol=1e-6)
    assert p.area == pytest.approx(1.2, rel=1e-6)
    ob.scale = (0.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(SceneError, match="portal 'WindowPortal'"):
        extract_scene(bpy.context.evaluated_depsgraph_get()).validate()
