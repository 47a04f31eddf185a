"""Issue 23, lights as Cycles defines them: a spot light with a radius and soft falloff off is Cycles' sphere
light cut by the cone only for receivers outside the sphere (kernel/light/spot.h); inside it, every direction
sees the sphere's radiance P / (4 pi^2 R^2). With soft falloff it is Cycles' disc facing the receiver, each
of its points cut by the cone (below). Engine level, CPU, black surfaces (no bounces)."""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import Scene, SpotLight

from test_engine import _plane_mesh
from test_failure_cases import grid, mesh_from


def _plane(n=10, size=2.0):
    return _plane_mesh(n, size)


def test_a_spot_whose_sphere_encloses_the_plane_lights_it_as_the_sphere_from_inside():
    """A 100 W spot of radius 3 m, 30 degrees, 1 m above a 2 m plane (every vertex inside its sphere): Cycles
    reads P / (4 pi^2 R^2) = 0.281 (E / pi) at every vertex, the cone cutting nothing inside. Before, the spot
    emitted from a disc facing its axis, into the cone only: the plane read the cone's patch (0.23-0.63 of
    Cycles over the open box of docs/user_scenes.md). Each vertex within 5 of its standard errors (the bake's
    own noise), the mean within 4 of the mean's; the disc averages a uniform field (no bias)."""
    tris, mesh = _plane()
    P, R = 100.0, 3.0
    spot = SpotLight(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), np.full(3, P), math.radians(30), 0.1,
                     radius=R, soft_falloff=False)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=[spot])
    rep = bake(scene, [mesh], BakeSettings(photons=100_000, backend="CPU", direct="photons", max_bounces=0))
    v = rep.values[0][:, 0]
    noise = rep.noise[0]
    truth = P / (4 * math.pi ** 2 * R * R)
    assert np.all(np.abs(v / truth - 1) < 5 * noise), (v / truth).min()
    sigma = np.sqrt(np.mean(noise ** 2) / len(v))
    assert abs(v.mean() / truth - 1) < 4 * sigma, (v.mean() / truth, sigma)


# Soft falloff (Blender's default): Cycles' spot is its point light's disc of radius R at the light, facing the
# receiving point x, each disc point y's light cut by the cone's mask of the direction from y to x
# (kernel/light/spot.h, not is_sphere): E(x) = I / (pi R^2) x integral over the disc of
# mask(y -> x) cos_x+ cos_y / s^2 dA, I = P / (4 pi). Before, the spot was left to photons emitted from a
# disc facing each photon's direction into the cone only: under a radius enclosing the 2 m box, 0.19-0.23
# of Cycles (docs/user_scenes.md).
POS = np.array([0.0, 0.0, 1.0])
AXIS = np.array([math.sin(0.3), 0.0, -math.cos(0.3)])  # tilted 0.3 rad
SIZE, BLEND, POWER = math.radians(60), 0.2, 100.0


def _mask(cos):
    """Cycles' smoothstep of the spot's cone, written out."""
    ch = math.cos(SIZE / 2)
    t = np.clip((cos - ch) / ((1 - ch) * BLEND), 0, 1)
    return t * t * (3 - 2 * t)


def brute_spot_soft(x, n, R, c=POS, nr=100, nphi=200):
    """E(x) / I of the soft-falloff spot by a midpoint rule over the facing disc's polar coordinates."""
    u = x - c
    d = float(np.linalg.norm(u))
    e1 = np.cross(u, [0.0, 1.0, 0.0] if abs(u[1]) < 0.9 * d else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u / d, e1)
    rho = (np.arange(nr) + 0.5) / nr
    ph = (np.arange(nphi) + 0.5) / nphi * 2 * math.pi
    Rr, Ph = np.meshgrid(rho, ph, indexing="ij")
    y = c + (R * Rr * np.cos(Ph))[..., None] * e1 + (R * Rr * np.sin(Ph))[..., None] * e2
    w = y - x
    s = np.linalg.norm(w, axis=-1)
    cx = np.maximum((w @ n) / s, 0)
    g = cx * (d / s) / s ** 2 * _mask(-(w @ AXIS) / s)
    return float((g * 2 * Rr).mean())


def _soft_spot(R):
    return SpotLight(POS, AXIS, np.full(3, POWER), SIZE, BLEND, radius=R, soft_falloff=True)


@pytest.mark.parametrize("R", [0.5, 3.0])
def test_a_soft_falloff_spot_is_shadow_rayed_as_cycles_disc_with_the_mask_of_each_point(R):
    """A black plane (no bounces: the bake is the direct light alone), the spot 1 m above it, of radius 0.5 m
    (under the plane's size) and 3 m (a disc wider than the plane). Against the brute quadrature (its own
    error under 1e-4, checked at 4x the cells): each lit vertex (over 5% of the brightest) within 6x its
    reported noise (256 stratified rays; the reported noise is the measured level's, its z-scores' RMS 1.2
    over three seeds here, the largest of 121 4.9), the dark ones under 1% of the brightest, and the lit
    vertices' mean within 4 of its standard errors."""
    tris, mesh = _plane()
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=[_soft_spot(R)])
    rep = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", direct="shadow_rays", direct_samples=256))
    c = rep.discs[0].centers
    truth = POWER / (4 * math.pi) * np.array([brute_spot_soft(x, np.array([0, 0, 1.0]), R) for x in c]) / math.pi
    v = rep.values[0][:, 0]
    lit = truth > 0.05 * truth.max()
    sig = rep.noise[0][lit] * truth[lit]
    assert np.all(np.abs(v[lit] - truth[lit]) <= 6 * sig), (np.abs(v[lit] - truth[lit]) / sig).max()
    assert np.all(np.abs(v[~lit] - truth[~lit]) <= 0.01 * truth.max())
    se = np.sqrt((sig ** 2).sum()) / lit.sum()
    assert abs(v[lit].mean() - truth[lit].mean()) < 4 * se, (v[lit].mean() / truth[lit].mean(), se)
    assert np.median(rep.noise[0][lit]) < 0.2


@pytest.mark.parametrize("R", [0.5, 3.0])
def test_a_soft_falloff_spots_photons_carry_cycles_irradiance(R):
    """The photons' own flux (no discs) on a black 6 m floor 1 m under the spot: per 1 m bin, their power over
    its area against I x the brute quadrature averaged over the bin (4 x 4 points), within 5 sigma + 1% of the
    brightest bin (the quadrature's own error), sigma = sqrt(sum phi^2) of the bin's own photons. R = 3 m: the
    disc is wider than the cone's patch, so the bins outside it are lit by the disc's far points (their
    direction from the centre is outside the cone: the emission must reach past it)."""
    from detp_bake.detp_addon.photons import PhotonTracer

    P, q = grid((-3, -3, 0), (6, 0, 0), (0, 6, 0), 6, 6)
    _, tri = mesh_from("floor", P, q)
    scene = Scene(tri, np.zeros((len(tri), 3)), np.zeros((len(tri), 3)), lights=[_soft_spot(R)])
    tracer = PhotonTracer(scene, max_bounces=0, sampler="random")
    segs = list(tracer.batches(200_000))
    end = np.concatenate([s.origins + s.lengths[:, None] * s.directions for s in segs])
    phi = np.concatenate([s.power[:, 0] for s in segs])
    hit = np.concatenate([s.hit for s in segs])
    # Those that leave the scene (weighed where they leave its box; the light on its top face: some at once)
    # carry a finite power >= 0 too.
    assert (~hit).any() and np.all(np.isfinite(phi)) and np.all(phi >= 0)
    end, phi = end[hit], phi[hit]
    ix = np.clip(np.floor(end[:, 0] + 3).astype(int), 0, 5)
    iy = np.clip(np.floor(end[:, 1] + 3).astype(int), 0, 5)
    a = (np.arange(4) + 0.5) / 4
    got, want, sig = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
    for bx in range(6):
        for by in range(6):
            m = (ix == bx) & (iy == by)
            got[bx, by], sig[bx, by] = phi[m].sum(), math.sqrt((phi[m] ** 2).sum())
            want[bx, by] = POWER / (4 * math.pi) * np.mean(
                [brute_spot_soft(np.array([bx - 3 + u, by - 3 + w, 0.0]), np.array([0, 0, 1.0]), R, nr=40, nphi=80)
                 for u in a for w in a])
    assert want.min() < 0.1 * want.max()
    assert np.all(np.abs(got - want) <= 5 * sig + 0.01 * want.max()), np.abs(got - want) / np.maximum(sig, 1e-12)


def brute_spot_sphere(x, n, R, c=POS, nz=200, nphi=200):
    """E(x) / L of the spot's sphere (soft falloff off) seen from x outside it: a midpoint rule over the cone
    of directions D towards the sphere, each times the mask of -D (from the sphere's point to x) and cos_x+."""
    u = c - x
    d = float(np.linalg.norm(u))
    u = u / d
    cmax = math.sqrt(1 - (R / d) ** 2)
    z = cmax + (1 - cmax) * (np.arange(nz) + 0.5) / nz
    ph = (np.arange(nphi) + 0.5) / nphi * 2 * math.pi
    Z, Ph = np.meshgrid(z, ph, indexing="ij")
    e1 = np.cross(u, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    sz = np.sqrt(1 - Z * Z)
    D = (sz * np.cos(Ph))[..., None] * e1 + (sz * np.sin(Ph))[..., None] * e2 + Z[..., None] * u
    g = np.maximum(D @ n, 0) * _mask(-(D @ AXIS))
    return float(g.mean() * 2 * math.pi * (1 - cmax))


def test_a_sphere_spot_is_shadow_rayed_with_the_mask_outside_it_only():
    """Soft falloff off, shadow rays: a sphere of 0.5 m 1 m above the black plane (every vertex outside it)
    reads L x the cone of directions to it, each cut by the mask of its direction from the sphere to x
    (L = P / (4 pi^2 R^2)); one of 3 m (every vertex inside) L pi, the cone cutting nothing. Each lit vertex
    within 6x its reported noise (256 rays), the dark ones under 1% of the brightest; inside, exact."""
    tris, mesh = _plane()
    for R in (0.5, 3.0):
        spot = SpotLight(POS, AXIS, np.full(3, POWER), SIZE, BLEND, radius=R, soft_falloff=False)
        scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)), lights=[spot])
        rep = bake(scene, [mesh], BakeSettings(photons=20_000, backend="CPU", direct="shadow_rays",
                                               direct_samples=256))
        L = POWER / (4 * math.pi ** 2 * R * R)
        v = rep.values[0][:, 0]
        if R > 1:
            np.testing.assert_allclose(v, L, rtol=1e-9)
            continue
        c = rep.discs[0].centers
        truth = L * np.array([brute_spot_sphere(x, np.array([0, 0, 1.0]), R) for x in c]) / math.pi
        lit = truth > 0.05 * truth.max()
        assert (~lit).any()
        sig = rep.noise[0][lit] * truth[lit]
        assert np.all(np.abs(v[lit] - truth[lit]) <= 6 * sig + 1e-3 * truth.max()), (
            (np.abs(v[lit] - truth[lit]) / sig).max())
        assert np.all(np.abs(v[~lit] - truth[~lit]) <= 0.01 * truth.max())
