"""What a bake writes, in each of its three quantities, and the sun's irradiance at any angle.

Tolerances. A point light of radius 0 taken by shadow rays over a single plane is exact: one ray per vertex,
and the photons that leave the plane go up and never cross a disc from its front again, so the bake must equal
the closed form to float rounding (1e-9 relative on the engine's float64 values). A sun with an angle is
sampled by 16 stratified directions per vertex; the test bounds the error of the mean over the vertices by
4 of its standard errors (the spread of the vertices' own errors), plus 1e-6.
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon import quantities as Q
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.scene import PointLight, Scene, SunLight

from test_engine import _plane_mesh

ALBEDO = np.array([0.8, 0.4, 0.2])


def test_from_flux_by_hand():
    """One disc of radius 0.5 (area pi/4) that received a flux of (pi, pi/2, 0) W: E = (4, 2, 0) W/m^2."""
    flux = np.array([[math.pi, math.pi / 2, 0.0]])
    r = np.array([0.5])
    albedo = np.array([[0.5, 0.25, 1.0]])
    assert Q.from_flux(flux, r, albedo, "IRRADIANCE") == pytest.approx(np.array([[4.0, 2.0, 0.0]]), rel=1e-12)
    assert Q.from_flux(flux, r, albedo, "LIGHTING") == pytest.approx(np.array([[4.0, 2.0, 0.0]]) / math.pi,
                                                                     rel=1e-12)
    assert Q.from_flux(flux, r, albedo, "COMBINED") == pytest.approx(np.array([[2.0, 0.5, 0.0]]) / math.pi,
                                                                     rel=1e-12)
    # A clipped disc divides by what is left of it: half the area, twice the irradiance.
    half = Q.from_flux(flux, r, albedo, "IRRADIANCE", area=np.array([math.pi / 8]))
    assert half == pytest.approx(np.array([[8.0, 4.0, 0.0]]), rel=1e-12)
    # A disc of no area (a degenerate vertex) reads 0, not inf or NaN.
    assert np.array_equal(Q.from_flux(flux, np.array([0.0]), albedo, "IRRADIANCE"), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="unknown quantity 'RADIANCE'"):
        Q.from_flux(flux, r, albedo, "RADIANCE")


def test_relative_noise_by_hand():
    """Two crossings of 1 W each: sum 2, sum of squares 2, relative standard error sqrt(2)/2; none: inf."""
    rel = Q.relative_noise(np.array([2.0, 0.0]), np.array([2.0, 0.0]))
    assert rel[0] == pytest.approx(math.sqrt(2) / 2, rel=1e-12) and rel[1] == np.inf


@pytest.mark.parametrize("quantity", Q.QUANTITIES)
def test_each_quantity_of_a_bake_is_its_closed_form(quantity):
    """A coloured plane under a point light of 30 W at (0.2, -0.1, 1): E = I h / d^3 with I = P / (4 pi).

    IRRADIANCE writes E, LIGHTING E/pi (Cycles' DIFFUSE bake, DIRECT + INDIRECT), COMBINED albedo E/pi
    (with COLOR): docs/reference.md's units.
    """
    power, h = 30.0, 1.0
    tris, mesh = _plane_mesh(n=10, albedo=ALBEDO)
    scene = Scene(tris, np.tile(ALBEDO, (len(tris), 1)), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0.2, -0.1, h]), np.array([power] * 3))])
    rep = bake(scene, [mesh], BakeSettings(photons=4_000, backend="CPU", direct="shadow_rays", radius=0.1,
                                           quantity=quantity))
    c = rep.discs[0].centers
    d2 = ((c[:, :2] - [0.2, -0.1]) ** 2).sum(axis=1) + h * h
    E = power / (4 * math.pi) * h / d2 ** 1.5
    expect = {"IRRADIANCE": E[:, None] * np.ones(3), "LIGHTING": E[:, None] / math.pi * np.ones(3),
              "COMBINED": E[:, None] / math.pi * ALBEDO}[quantity]
    np.testing.assert_allclose(rep.values[0], expect, rtol=1e-9, atol=0)


def _sun_plane_bake(angle, direct, photons=2_000, seed=0):
    tilt = math.radians(35.0)
    direction = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])
    tris, mesh = _plane_mesh(n=20)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[SunLight(direction, np.array([3.0] * 3), angle=angle)])
    rep = bake(scene, [mesh], BakeSettings(photons=photons, backend="CPU", direct=direct, radius=0.15,
                                           sampler="random", seed=seed, quantity="IRRADIANCE"))
    return rep, 3.0 * math.cos(tilt)


@pytest.mark.parametrize("degrees", [2.0, 10.0, 30.0, 60.0])
def test_sun_strength_is_the_irradiance_at_any_angle(degrees):
    """A sun of strength S (W/m^2) and angular diameter a, 35 degrees off the normal of a black plane.

    Its directions fill a cone of half-angle a/2 around the axis, entirely above the plane's horizon, so
    E = S x (mean of d.n over the cone) / (mean of d.axis over the cone) = S cos(35 degrees) for every a:
    the mean direction of a uniform cone is the axis times (1 + cos(a/2))/2, the normalisation the sun
    divides by. Blender's sun strength is this irradiance whatever its angle. Without the normalisation
    the bake would read (1 + cos(a/2))/2 of it: -0.008% at 2 degrees, -0.19% at 10, -1.7% at 30, -6.7% at
    60. Shadow rays: 16 stratified directions per vertex.
    """
    rep, E = _sun_plane_bake(math.radians(degrees), "shadow_rays")
    v = rep.values[0][:, 0]
    rel = v / E - 1
    # The vertices' errors are independent (a new jitter per vertex): the mean's standard error is their
    # spread over sqrt(count). At 2 degrees it is ~1e-7, at 60 ~1e-4: far below the missing normalisation.
    se = rel.std(ddof=1) / math.sqrt(len(rel))
    assert abs(rel.mean()) < 4 * se + 1e-6, (rel.mean(), se)
    missing = 1 - (1 + math.cos(math.radians(degrees) / 2)) / 2
    assert missing > 2 * (4 * se + 1e-6) or degrees < 5  # the bug is well outside the band from 10 degrees


@pytest.mark.parametrize("degrees", [30.0])
def test_sun_photons_carry_the_same_irradiance_at_an_angle(degrees):
    """The same sun with its direct light from photons (emission.py's weighting of the cone).

    Noise: a disc of radius 0.15 on a 2 m plane receives K ~ photons x pi r^2 / (area the sun's photons
    cover) crossings; the 441 discs overlap about pi r^2 / spacing^2 ~ 7 times, so the mean over the plane
    has ~441/7 independent discs. The test allows 4 standard errors of that mean, from the bake's own
    reported per-disc noise. At 30 degrees the missing normalisation would be -1.7%.
    """
    rep, E = _sun_plane_bake(math.radians(degrees), "photons", photons=800_000)
    v = rep.values[0][:, 0]
    rel = v / E - 1
    inner = np.abs(rep.discs[0].centers[:, :2]).max(axis=1) < 0.85  # away from the plane's open edge
    overlap = math.pi * 0.15 ** 2 / 0.1 ** 2
    se = np.sqrt(np.mean(rep.noise[0][inner] ** 2) / (inner.sum() / overlap))
    assert abs(rel[inner].mean()) < 4 * se, (rel[inner].mean(), se)
    assert 4 * se < 1 - (1 + math.cos(math.radians(degrees) / 2)) / 2  # the bug is outside the band
