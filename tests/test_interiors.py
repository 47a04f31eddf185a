"""Small rooms of the interiors corpus (bench/scenes.py, issue 11), baked through the operator with the
extension's defaults (Shadow Rays, GPU backend falling back to the CPU) unless a test says otherwise.

- A closed room behind a 1 cm wall from a lit one: light cannot get in, so every vertex and texel must be
  exactly 0 (no tolerance: any crossing counted there is a leak).
- The sun through a ceiling opening with no bounces: the direct light is a closed form, strength x cos / pi
  inside the sun's patch and 0 outside it. With shadow rays it has no noise, so both are checked to float
  rounding away from the patch's penumbra (its width is the sun's angle times the ceiling height, 3 cm).
- The same with the photons carrying the direct light: a floor vertex further from the patch than its disc
  radius (plus the penumbra) has no crossing of its disc, so it reads exactly 0 (a strict xfail: one stray
  photon at the foot of a zero-thickness wall, see its reason), and at most 1% of the sun (one photon: 0.13%).
- The sunlit room with its sky and 4 bounces, floor mean against Cycles at the same bounce limit. Tolerance:
  the issue's 3% goal for a surface mean (the two renderers differ in definition at contact lines and in
  disc blur) plus 4 standard errors of the difference, from Cycles' two seeds (independent vertices) and the
  bake's own per-vertex noise over the independent discs (floor area / disc area).
"""
import math
import os
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
import scenes as S  # noqa: E402

import blender_util as U  # noqa: E402

pytestmark = pytest.mark.usefixtures("registered")

OPENING = 0.4  # half-width of the ceiling opening of scenes.interior_sun_opening
CEILING = (3.0, 3.15)  # the slabs' underside and top: a ray through the opening clears both


def _bake(objs, tmp_path=None, **props):
    s = bpy.context.scene.detp
    for k, v in props.items():
        setattr(s, k, v)
    if tmp_path is not None:
        s.output_dir = str(tmp_path) + os.sep
    U.select_only(objs)
    assert bpy.ops.detp.bake() == {"FINISHED"}


def test_dark_neighbour_room_is_exactly_zero(tmp_path):
    """Two closed 2 x 2 x 2 m rooms sharing a 1 cm wall, a point light in the west one."""
    sc = S.interior_neighbour(spacing=0.25, lo=(-2.0, -1.0, 0.0), hi=(2.01, 1.0, 2.0))
    bpy.context.view_layer.update()
    lit = [o for o in sc["baked"] if o not in sc["dark"]]
    _bake(sc["baked"], photons=300_000)
    for o in lit:  # the lit room is lit (so the test is not vacuous)
        assert U.point_values(o, "DETP_Lighting").min() > 0.05, o.name
    leaks = {o.name: int((U.point_values(o, "DETP_Lighting") != 0).any(axis=1).sum()) for o in sc["dark"]}
    assert not any(leaks.values()), f"dark-room vertices with light: {leaks}"
    _bake(sc["dark"] + lit[:1], tmp_path, target="IMAGE_TEXTURES", resolution=32, uv_map="UVMap", margin=0)
    for o in sc["dark"]:
        px = U.image_pixels(bpy.data.images[f"{o.name}_DETP"])
        assert np.count_nonzero(px) == 0, (o.name, np.count_nonzero(px), px.max())
    assert U.image_pixels(bpy.data.images[f"{lit[0].name}_DETP"]).min() > 0.05


def _sun_room(**kw):
    sc = S.interior_sun_opening(**kw)
    bpy.context.view_layer.update()
    sun = next(o for o in bpy.context.scene.objects if o.type == "LIGHT")
    d = -np.array(sun.matrix_world)[:3, 2]  # the sun's light travels along its local -z
    return sc, sun, d / np.linalg.norm(d)


def _patch_distance(P, d):
    """Signed distance (in the opening's planes, > 0 outside) of where each point's ray to the sun crosses the
    slabs' underside and top from the edge of the opening, the larger of the two: < 0 lit, > 0 in shadow."""
    out = []
    for z in CEILING:
        s = (z - P[:, 2]) / -d[2]
        q = P[:, :2] - s[:, None] * d[:2]
        out.append(np.abs(q).max(axis=1) - OPENING)
    return np.maximum(*out)


def test_sun_through_opening_direct_is_exact_at_contact_lines():
    """Shadow rays, no bounces: a floor or wall vertex at the foot or top of a wall reads the sun only if it
    sees it from inside the room (issue 11: the retry from a contact line went through the wall)."""
    sc, sun, d = _sun_room(spacing=0.25, sky=0.0)
    _bake(sc["baked"], photons=20_000, max_bounces=0, direct="SHADOW_RAYS")
    n_lit = n_dark = 0
    for o in sc["baked"]:
        P = U.world_vertices(o)
        n = np.array(o.data.polygons[0].normal) @ np.array(o.matrix_world)[:3, :3].T
        v = U.point_values(o, "DETP_Lighting")[:, 0]
        g = _patch_distance(P, d)
        # The penumbra in the opening's plane is the sun's angle x the distance to it (at most 3.15/cos m).
        pen = sun.data.angle * (CEILING[1] - P[:, 2]) / -d[2] + 1e-3
        dark, lit = g > pen, g < -pen
        truth = sun.data.energy * max(-(d @ n), 0.0) / math.pi
        assert np.all(v[dark] == 0), (o.name, int((v[dark] != 0).sum()), v[dark].max(), P[dark][v[dark] != 0][:5])
        # The sun's samples spread over its cone (angle a), so cos varies by up to tan(theta) a / 2 < a here.
        assert np.allclose(v[lit], truth, rtol=sun.data.angle, atol=0), (o.name, v[lit] / truth)
        n_lit, n_dark = n_lit + lit.sum(), n_dark + dark.sum()
    assert n_lit > 10 and n_dark > 500


def _photon_sun_far_values(**props):
    """Photons carry the sun, no bounces: the values of the vertices further than their disc from the sun's
    patch (truth 0), and the sun's E/pi on the floor."""
    sc, sun, d = _sun_room(spacing=0.25, sky=0.0)
    r = 0.3
    _bake(sc["baked"], photons=300_000, max_bounces=0, direct="PHOTONS", radius=r, **props)
    out = {}
    for o in sc["baked"]:
        P = U.world_vertices(o)
        v = U.point_values(o, "DETP_Lighting")[:, 0]
        far = _patch_distance(P, d) > r / -d[2] + 0.05  # the disc's shadow in the opening's plane: < r / cos
        out[o.name] = (v[far], P[far])
    return out, sun.data.energy * -d[2] / math.pi


def test_sun_through_opening_photon_discs_do_not_reach_outside():
    """Issue 11: corner discs reached under two walls into the sunlit outside (0.45 at a floor corner, 43% of
    the sun's E/pi). A vertex far from the patch may read at most 1% of it: one photon's crossing in a 0.3 m
    disc is 0.13%, so this allows a few stray crossings (see the next test) and no sunlit outside."""
    far, e_sun = _photon_sun_far_values()
    for name, (v, P) in far.items():
        assert v.max() < 0.01 * e_sun, (name, int((v > 0.01 * e_sun).sum()), v.max() / e_sun, P[v.argmax()])


@pytest.mark.parametrize("backend", ["GPU", "CPU"])
def test_sun_through_opening_photon_discs_read_exactly_zero_far_from_the_patch(backend):
    """A photon ending on a wall's outer face within end_tolerance x its length (1e-4 x 7 m) of the floor's
    plane was counted by the floor discs at the wall's foot, inside the room (a zero-thickness wall): 46 floor
    vertices at up to 0.49% of the sun's E/pi (a strict xfail until now). Each segment's end face now decides
    (predicate.crossing_mask; on the GPU backend the compute mode's plane gather, gather.row_past_end): a
    crossing past a segment's end counts only for discs in its end face's plane. Mutants: batch_flux without
    the end faces fails both; GPUBackend.flux without them fails the GPU case."""
    far, e_sun = _photon_sun_far_values(backend=backend)
    for name, (v, P) in far.items():
        assert np.all(v == 0), (name, int((v != 0).sum()), v.max() / e_sun, P[v != 0][:5])


def test_sunlit_room_floor_mean_matches_cycles():
    """The issue's room (sun + grey sky, 4 bounces, Cycles 4 diffuse bounces), floor mean against Cycles."""
    sc, sun, d = _sun_room(spacing=0.25, sky=0.3)
    floor = sc["baked"][0]
    cyc = [U.cycles_vertex_bake([floor], samples=128, bounces=4, seed=k)[0].mean(axis=1) for k in (1, 2)]
    c = (cyc[0] + cyc[1]) / 2
    se_c = math.sqrt(np.mean((cyc[0] - cyc[1]) ** 2) / 4 / len(c))  # per-vertex var / 2 of the mean of two, / N
    from detp_bake.operators import bake_job

    U.select_only(sc["baked"])
    s = bpy.context.scene.detp
    s.photons, s.max_bounces = 1_000_000, 4
    job = bake_job.prepare(bpy.context)
    rep = bake_job.run(job)
    ds = rep.discs[0]
    v = rep.values[0].mean(axis=1)
    noise = np.where(np.isfinite(rep.noise[0]), rep.noise[0], 0.0) * v  # absolute per-disc noise
    # Overlapping discs share crossings: about floor area / disc area of them are independent.
    n_ind = 16.0 / (math.pi * np.median(ds.radii) ** 2)
    se_d = math.sqrt(np.mean(noise ** 2) / n_ind)
    dm = v[np.maximum(ds.element_to_disc, 0)].mean() if ds.domain == "POINT" else v.mean()
    tol = 0.03 * c.mean() + 4 * math.hypot(se_c, se_d)
    assert abs(dm - c.mean()) < tol, (dm / c.mean(), tol / c.mean())
