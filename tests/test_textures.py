"""Materials as Cycles sees them: image lookups, textured albedo and emission, alpha, Cycles' own colours.

The first tests run on the engine's arrays (no Blender data); the later ones build scenes in bpy and
compare with Cycles. Tolerances: lookups are exact arithmetic (1e-6), Cycles' colour bake of byte images
agrees to a byte step (1/255 before decoding, so 2e-3 after); baked light is compared within the issue's
3% on means over regions of a few hundred vertices, after checking that the noise measured from two seeds
of each renderer leaves that budget at least 3 standard deviations wide (the noise of a mean of two
seeds is |a - b| / 2 per region, pooled over the regions).
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon import jobio
from detp_bake.detp_addon import textures as tx
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.discs import DiscSet
from detp_bake.detp_addon.photons import PhotonTracer
from detp_bake.detp_addon.scene import PointLight, Scene


# -- lookups -------------------------------------------------------------------
def _img(px, **kw):
    px = np.asarray(px, dtype=np.float32)
    if px.ndim == 2:
        px = np.repeat(px[..., None], 4, axis=2)
        px[..., 3] = 1.0
    return tx.Image("t", px, **kw)


def test_image_lookup_follows_blenders_pixel_grid_interpolation_and_extension():
    # A 2 x 2 grey image, row 0 at v = 0: p[y, x].
    p = np.array([[0.1, 0.2], [0.3, 0.4]])
    at = lambda img, u, v: tx.sample(img, [[u, v]])[0, 0]  # noqa: E731
    closest = {e: _img(p, interpolation="Closest", extension=e) for e in tx.EXTENSIONS}
    linear = {e: _img(p, interpolation="Linear", extension=e) for e in tx.EXTENSIONS}
    # Closest: the pixel holding the point; pixel x covers u in [x, x + 1) / W.
    assert at(closest["REPEAT"], 0.25, 0.25) == pytest.approx(0.1)
    assert at(closest["REPEAT"], 0.75, 0.25) == pytest.approx(0.2)
    assert at(closest["REPEAT"], 0.26, 0.74) == pytest.approx(0.3)
    # Linear: exact at pixel centres, the mean half way between them (x = u W - 1/2).
    assert at(linear["REPEAT"], 0.75, 0.75) == pytest.approx(0.4)
    assert at(linear["REPEAT"], 0.5, 0.25) == pytest.approx(0.15)
    assert at(linear["REPEAT"], 0.5, 0.5) == pytest.approx(0.25)
    # At u = 0 the left neighbour is pixel -1: wrapped, clamped, cut or mirrored.
    assert at(linear["REPEAT"], 0.0, 0.25) == pytest.approx(0.15)
    assert at(linear["EXTEND"], 0.0, 0.25) == pytest.approx(0.1)
    assert at(linear["CLIP"], 0.0, 0.25) == pytest.approx(0.05)
    assert at(linear["MIRROR"], 0.0, 0.25) == pytest.approx(0.1)
    # Outside the square: u = 1.25 is pixel 2.
    assert at(closest["REPEAT"], 1.25, 0.25) == pytest.approx(0.1)
    assert at(closest["EXTEND"], 1.25, 0.25) == pytest.approx(0.2)
    assert at(closest["CLIP"], 1.25, 0.25) == 0.0
    assert at(closest["MIRROR"], 1.25, 0.25) == pytest.approx(0.2)
    assert at(closest["MIRROR"], 1.75, 0.25) == pytest.approx(0.1)
    assert at(closest["REPEAT"], -0.25, 0.25) == pytest.approx(0.2)


def test_byte_srgb_images_interpolate_before_decoding_and_udim_tiles_pick_by_uv():
    p = np.array([[0.8, 0.1]])
    img = _img(p, interpolation="Linear", extension="EXTEND", srgb=True)
    # Half way: the sRGB values are averaged, then decoded (what Cycles' colour bake reads at a tile edge).
    assert tx.sample(img, [[0.5, 0.5]])[0, 0] == pytest.approx(float(tx.srgb_to_linear(0.45)), abs=1e-6)
    assert tx.sample(img, [[0.25, 0.5]])[0, 0] == pytest.approx(float(tx.srgb_to_linear(0.8)), abs=1e-6)
    # Byte images are kept as bytes: value / 255.
    b = tx.Image("b", np.array([[[204, 204, 204, 255], [51, 51, 51, 255]]], np.uint8), "Linear", "EXTEND",
                 srgb=True)
    assert tx.sample(b, [[0.5, 0.5]])[0, 0] == pytest.approx(float(tx.srgb_to_linear(0.5)), abs=1e-6)
    assert b.mean()[0] == pytest.approx(float(tx.srgb_to_linear(0.8) + tx.srgb_to_linear(0.2)) / 2, abs=1e-6)
    tiles = {1001: _img([[0.1]]).pixels, 1002: _img([[0.2]]).pixels, 1011: _img([[0.3]]).pixels}
    img = tx.Image("udim", None, "Closest", "REPEAT", tiles)
    v = tx.sample(img, [[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [2.5, 0.5]])
    np.testing.assert_allclose(v[:, 0], [0.1, 0.2, 0.3, 1.0])
    np.testing.assert_allclose(v[3], tx.MISSING)  # a tile the image lacks: Cycles' magenta
    with pytest.raises(tx.TextureError):
        tx.Image("bad", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(tx.TextureError):
        tx.Image("bad", np.zeros((2, 2, 4), np.float32), interpolation="Smart")


def _two_triangle_surfaces():
    """One quad (two triangles) with UVs over the unit square and a material (1 - alpha) x base + 0.1."""
    rgba = np.zeros((1, 2, 4), np.float32)
    rgba[0, 0] = (1.0, 0.0, 0.0, 0.25)
    rgba[0, 1] = (0.0, 1.0, 0.0, 0.75)
    img = tx.Image("rg", rgba, "Closest", "REPEAT")
    lookups = [tx.Lookup("image", 0, 0, "rgb"), tx.Lookup("image", 0, 0, "alpha"),
               tx.Lookup("image", 0, 0, "rgb", (-1.0, 0.0, 1.0, 0.0, 1.0, 0.0))]  # u -> 1 - u (a Mapping)
    albedo = tx.simplify(tx.add(tx.mul(tx.one_minus(tx.lookup(1)), tx.lookup(0)), tx.const(0.1)))
    mat = tx.SurfaceMaterial(albedo, tx.lookup(2), tx.one_minus(tx.lookup(1)))
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    return tx.Surfaces([img], lookups, [mat], [0, 0], uv[None])


def test_expressions_expand_products_and_survive_the_job_file(tmp_path):
    surf = _two_triangle_surfaces()
    assert len(surf.materials[0].albedo) == 3  # base - alpha*base + 0.1
    # Triangle 0 at barycentrics giving uv (0.8, 0.1): the right pixel (green, alpha 0.75).
    b = np.array([[0.2, 0.7, 0.1]])
    np.testing.assert_allclose(surf.evaluate("albedo", [0], b)[0], [0.1, 0.25 + 0.1, 0.1])
    np.testing.assert_allclose(surf.evaluate("transparency", [0], b)[0], [0.25] * 3)
    np.testing.assert_allclose(surf.evaluate("emission", [0], b)[0], [1.0, 0.0, 0.0])  # mirrored: the left pixel
    # uv (0.2, 0.3) on triangle 1: the left pixel (red, alpha 0.25).
    b1 = np.array([[0.5, 0.2, 0.3]])  # uv = 0.2 (1,1) + 0.3 (0,1) = (0.2, 0.5)
    np.testing.assert_allclose(surf.evaluate("albedo", [1], b1)[0], [0.75 + 0.1, 0.1, 0.1])
    tris = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]]], float)
    scene = Scene(tris, np.full((2, 3), 0.5), np.zeros((2, 3)), lights=[PointLight(np.ones(3), np.ones(3))],
                  transparency=np.full((2, 3), 0.5), surfaces=surf)
    ds = DiscSet("d", np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.array([0.1]), np.ones((1, 3)), "POINT",
                 np.zeros(1, dtype=np.int64))
    path = tmp_path / "job.npz"
    jobio.save_job(path, scene, [ds], BakeSettings())
    scene2, _, _ = jobio.load_job(path)
    bb = np.random.default_rng(0).dirichlet(np.ones(3), 50)
    prim = np.arange(50) % 2
    for what in tx.Surfaces.WHAT:
        np.testing.assert_allclose(scene2.surfaces.evaluate(what, prim, bb), surf.evaluate(what, prim, bb))
    np.testing.assert_allclose(scene2.transparency, scene.transparency)
    # The scene reads the textured value where it varies, the flat one elsewhere.
    np.testing.assert_allclose(scene2.albedo_at(np.array([0]), b), [[0.1, 0.35, 0.1]])


# -- photons through transparent surfaces, textured emission ------------------
def _quad(z, half=2.0, flip=False):
    a = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    t = np.array([[a[0], a[1], a[2]], [a[0], a[2], a[3]]])
    return t[:, ::-1] if flip else t


def _floor_discs(n=15, half=1.2, r=0.12):
    g = np.linspace(-half, half, n)
    X, Y = np.meshgrid(g, g)
    c = np.column_stack([X.ravel(), Y.ravel(), np.zeros(n * n)])
    M = len(c)
    return DiscSet("floor", c, np.tile([0, 0, 1.0], (M, 1)), np.full(M, r), np.ones((M, 3)), "POINT",
                   np.arange(M))


def _point_disc_mean(c, r, h, I):
    """Mean over each disc (radius r, in the plane z = 0) of I h / d^3 under a point at height h."""
    rr = (np.arange(12) + 0.5) / 12 * r
    aa = (np.arange(24) + 0.5) / 24 * 2 * np.pi
    R, A = np.meshgrid(rr, aa, indexing="ij")
    w = (R / R.sum()).ravel()
    px = c[:, :1] + (R * np.cos(A)).ravel()
    py = c[:, 1:2] + (R * np.sin(A)).ravel()
    return (I * h / (h * h + px ** 2 + py ** 2) ** 1.5 * w).sum(axis=1)


@pytest.mark.parametrize("direct", ["photons", "shadow_rays"])
def test_a_transparent_sheet_passes_its_share_of_photons_and_shadow_rays(direct):
    """A black sheet of transparency 0.3 at z = 1 under a point light at z = 2 above a black floor: the
    floor gets 0.3 of the light, by photons or by shadow rays (each disc's ray passes with p = 0.3)."""
    tau, P, h = 0.3, 100.0, 2.0
    tris = np.concatenate([_quad(0.0, 3.0), _quad(1.0, 3.0)])
    trans = np.zeros((4, 3))
    trans[2:] = tau
    scene = Scene(tris, np.zeros((4, 3)), np.zeros((4, 3)), lights=[PointLight(np.array([0, 0, h]), np.full(3, P))],
                  transparency=trans)
    ds = _floor_discs(n=21 if direct == "shadow_rays" else 15)
    rep = bake(scene, [ds], BakeSettings(photons=400_000, backend="CPU", quantity="IRRADIANCE", sampler="random",
                                         direct=direct, clip=False, seed=3))
    E = rep.values[0][:, 0]
    expect = tau * _point_disc_mean(ds.centers, 0.12, h, P / (4 * np.pi))
    if direct == "photons":
        # Every disc: Poisson noise of its crossings (reported), z-scores around 1.
        assert np.isfinite(rep.noise[0]).all()  # every disc saw crossings
        z = (E - expect) / (expect * rep.noise[0])
        assert abs(z.mean()) < 4 / np.sqrt(len(z)) * 2 and np.sqrt(np.mean(z ** 2)) < 1.5
        # The total: the discs overlap (spacing 0.17 m, radius 0.12 m), so the mean's noise is taken as
        # twice the independent-disc value.
        assert abs(E.mean() / expect.mean() - 1) < 4 * 2 * np.sqrt(np.mean(rep.noise[0] ** 2) / len(E))
    else:
        # One ray per disc at its centre: visible with p = 0.3, so E / E_point is 0 or 1 and its mean over
        # M discs is 0.3 +- sqrt(0.21 / M).
        point = P / (4 * np.pi) * h / (h * h + (ds.centers[:, :2] ** 2).sum(axis=1)) ** 1.5
        frac = E / point
        assert np.all((np.abs(frac) < 1e-9) | (np.abs(frac - 1) < 1e-6))
        assert abs(frac.mean() - tau) < 4 * np.sqrt(tau * (1 - tau) / len(frac))


def test_photons_bounce_off_the_opaque_part_with_its_own_albedo():
    """A sheet of transparency 0.5 and weighted albedo 0.25 (opaque part 0.5) under a light: of the power
    reaching it, 0.5 passes and 0.25 is reflected, the rest absorbed."""
    tris = _quad(1.0, 50.0)
    scene = Scene(tris, np.full((2, 3), 0.25), np.zeros((2, 3)),
                  lights=[PointLight(np.array([0, 0, 2.0]), np.full(3, 10.0))], transparency=np.full((2, 3), 0.5))
    tracer = PhotonTracer(scene, max_bounces=1, seed=1, sampler="random")
    segs = list(tracer.batches(200_000))
    power = np.concatenate([s.power[:, 0] for s in segs])
    bounce = np.concatenate([s.bounce for s in segs])
    d = np.concatenate([s.directions for s in segs])
    down = (bounce == 0) & (d[:, 2] < 0)  # about half of the photons head for the sheet
    # Segments of bounce 0 heading down carry the power that passed (merged into one segment past the sheet).
    passed = power[down].sum()
    reflected = power[bounce == 1].sum()
    assert passed / 5.0 == pytest.approx(1.0, abs=0.02)  # 10 W x 1/2 downwards: all of it reaches past
    # Of the 5 W hitting the sheet (it is wide: ~all), 0.25 comes back (noise ~1% of survivors).
    assert reflected / 5.0 == pytest.approx(0.25, rel=0.05)


RED_GLASS = np.array([0.8, 0.2, 0.2])  # coloured transparency: mean 0.4, max 0.8


def _square_solid_angle(a, h):
    """Solid angle of a square of half side a seen from a point at height h over its centre (docs/reference.md's
    rectangle: 4 asin(a b / sqrt((a^2 + h^2)(b^2 + h^2))) with b = a)."""
    return 4.0 * math.asin(a * a / (a * a + h * h))


def test_coloured_glass_passes_mean_T_of_the_photons_and_reflects_the_rest_with_its_opaque_albedo():
    """A red sheet, T = (0.8, 0.2, 0.2), of opaque-part albedo 0.5 (weighted albedo 0.5 (1 - mean T) = 0.3,
    what the Blender side hands over), 1 m under a point light of 10 W a channel. Closed form: the sheet (a
    100 m square) receives P_s = 10 Omega / 4 pi; a photon passes with t = mean(T) = 0.4, its power times
    T / t, so the power past it is T P_s; one that stops (1 - t) meets the opaque part (albedo 0.5), so the
    power reflected is 0.5 (1 - t) P_s = 1.47 W a channel. (t = max(T) = 0.8 with the same albedo over 1 - mean:
    0.5 x 0.2 x 5 = 0.49 W.) Tolerance: 4 standard errors of a binomial count of N photons, sqrt((1 - p) / (N p))
    relative, with p the photon's chance of the event (0.5% and 0.4% here)."""
    N, P0, h, a = 200_000, 10.0, 1.0, 50.0
    tris = _quad(1.0, a)
    t_mean = RED_GLASS.mean()
    scene = Scene(tris, np.full((2, 3), 0.5 * (1 - t_mean)), np.zeros((2, 3)),
                  lights=[PointLight(np.array([0, 0, 1.0 + h]), np.full(3, P0))],
                  transparency=np.tile(RED_GLASS, (2, 1)))
    tracer = PhotonTracer(scene, max_bounces=1, seed=5, sampler="random")
    segs = list(tracer.batches(N))
    power = np.concatenate([s.power for s in segs])
    bounce = np.concatenate([s.bounce for s in segs])
    hit = np.concatenate([s.hit for s in segs])
    d = np.concatenate([s.directions for s in segs])
    share = _square_solid_angle(a, h) / (4 * math.pi)  # of the light's photons that meet the sheet
    P_s = P0 * share
    reflected = power[bounce == 1].sum(axis=0)
    p_refl = share * (1 - t_mean) * 0.5
    expect_refl = 0.5 * (1 - t_mean) * P_s
    assert expect_refl == pytest.approx(1.47, abs=0.01)
    np.testing.assert_allclose(reflected, expect_refl, rtol=4 * math.sqrt((1 - p_refl) / (N * p_refl)))
    # Past the sheet (nothing below it: those segments leave the scene) the power is T P_s, channel by channel.
    xy = d[:, :2] / np.maximum(-d[:, 2:], 1e-12)  # where a downward segment from the light meets z = 1
    through = (bounce == 0) & (d[:, 2] < 0) & ~hit & (np.abs(xy) < a).all(axis=1)
    p_pass = share * t_mean
    np.testing.assert_allclose(power[through].sum(axis=0), RED_GLASS * P_s,
                               rtol=4 * math.sqrt((1 - p_pass) / (N * p_pass)))


def _red_glass_over_a_black_floor():
    P, h = 100.0, 2.0
    tris = np.concatenate([_quad(0.0, 3.0), _quad(1.0, 3.0)])
    trans = np.zeros((4, 3))
    trans[2:] = RED_GLASS
    scene = Scene(tris, np.zeros((4, 3)), np.zeros((4, 3)), lights=[PointLight(np.array([0, 0, h]), np.full(3, P))],
                  transparency=trans)
    ds = _floor_discs(n=21)
    rep = bake(scene, [ds], BakeSettings(photons=20_000, backend="CPU", quantity="IRRADIANCE", sampler="random",
                                         direct="shadow_rays", clip=False, seed=3))
    point = P / (4 * np.pi) * h / (h * h + (ds.centers[:, :2] ** 2).sum(axis=1)) ** 1.5
    return rep.values[0] / point[:, None]


def test_shadow_rays_pass_coloured_glass_with_the_mean_of_its_transparency():
    """The floor under the red sheet of the test above, lit by shadow rays (one a disc, at its centre): each
    ray passes with p = mean(T) = 0.4 (StochasticShadows) and then carries T / p, so the channel mean of
    E / E_point is 0 or 1 and its mean over the 441 discs is 0.4 +- 4 sqrt(0.4 x 0.6 / 441) = 0.4 +- 0.094
    (a pass probability of max(T) reads 0.8 of passes, each of channel mean 0.5)."""
    frac = _red_glass_over_a_black_floor().mean(axis=1)
    assert np.all((np.abs(frac) < 1e-9) | (np.abs(frac - 1) < 1e-6))
    tau = RED_GLASS.mean()
    assert abs(frac.mean() - tau) < 4 * np.sqrt(tau * (1 - tau) / len(frac))


def test_shadow_rays_under_coloured_glass_read_its_colour():
    """Cycles attenuates a shadow ray by T channel by channel, and the photons carry T / t: under the red sheet
    the red channel reads 0.8 E_point, green and blue 0.2 (the mean of each channel within 4 sigma as above)."""
    frac = _red_glass_over_a_black_floor()
    sd = 4 * np.sqrt(0.24 / len(frac))
    np.testing.assert_allclose(frac.mean(axis=0), RED_GLASS, atol=sd)


def test_textured_emission_reads_the_image_at_each_photon():
    """A 1 x 1 emitter at z = 1, radiance 10 on its left half (image) and 0 on the right: power and the
    light under each half follow the half that emits (polygon closed form)."""
    a = np.array([[0, 0, 1.0], [1, 0, 1.0], [1, 1, 1.0], [0, 1, 1.0]])
    tris = np.concatenate([np.array([[a[0], a[1], a[2]], [a[0], a[2], a[3]]]), _quad(0.0, 3.0)])
    px = np.zeros((1, 2, 4), np.float32)
    px[0, 0] = (1, 1, 1, 1)
    img = tx.Image("half", px, "Closest", "EXTEND")
    mat = tx.SurfaceMaterial([], tx.scale(tx.lookup(0), 10.0), [])
    uv = np.zeros((1, 4, 3, 2))
    uv[0, 0] = a[[0, 1, 2], :2]
    uv[0, 1] = a[[0, 2, 3], :2]
    surf = tx.Surfaces([img], [tx.Lookup("image", 0, 0, "rgb")], [mat], [0, 0, -1, -1], uv)
    flat = np.zeros((4, 3))
    flat[:2] = 5.0  # the image's mean: what the Blender side hands over as the flat value
    scene = Scene(tris, np.zeros((4, 3)), flat, surfaces=surf)
    tracer = PhotonTracer(scene, max_bounces=0, seed=2, sampler="random")
    segs = list(tracer.batches(100_000))
    # Both sides emit: 2 pi L A over the emitting half.
    assert tracer.emitted_power[0] == pytest.approx(2 * np.pi * 10 * 0.5, rel=1e-9 + 0.01)
    starts = np.concatenate([s.origins for s in segs])
    power = np.concatenate([s.power[:, 0] for s in segs])
    assert power[starts[:, 0] > 0.5 + 1e-9].max() == 0.0  # photons from the black half carry nothing
    assert power[starts[:, 0] < 0.5 - 1e-9].min() > 0.0
    c = np.array([[0.25, 0.5, 0.0], [0.75, 0.5, 0.0], [1.25, 0.5, 0.0]])
    ds = DiscSet("f", c, np.tile([0, 0, 1.0], (3, 1)), np.full(3, 0.05), np.ones((3, 3)), "POINT", np.arange(3))
    rep = bake(scene, [ds], BakeSettings(photons=1_000_000, backend="CPU", quantity="IRRADIANCE", max_bounces=0,
                                         clip=False, sampler="random", seed=4))
    E = rep.values[0][:, 0]

    def polygon(x, verts, L=10.0):
        r = verts - x
        r = r / np.linalg.norm(r, axis=1, keepdims=True)
        s = 0.0
        for i in range(len(r)):
            u, v = r[i], r[(i + 1) % len(r)]
            cr = np.cross(u, v)
            s += np.arccos(np.clip(u @ v, -1, 1)) * cr[2] / np.linalg.norm(cr)
        return L / 2 * abs(s)

    left = np.array([[0, 0, 1.0], [0.5, 0, 1.0], [0.5, 1, 1.0], [0, 1, 1.0]])
    exact = np.array([polygon(x, left) for x in c])
    # Disc radius 0.05 at h = 1: bias under 0.2%; noise as reported (2-5%), 4 sigma.
    np.testing.assert_array_less(np.abs(E / exact - 1), 4 * rep.noise[0] + 0.005)


# -- Blender: images read as Cycles reads them ---------------------------------
def _bpy():
    import bpy

    import blender_util as U

    return bpy, U


def _image(name, W, H, *, float_buffer=False, seed=0, alpha_lo=1.0):
    bpy, _ = _bpy()
    img = bpy.data.images.new(name, W, H, alpha=True, float_buffer=float_buffer)
    rng = np.random.default_rng(seed)
    px = rng.random((H, W, 4)).astype(np.float32)
    px[..., 3] = alpha_lo + (1 - alpha_lo) * px[..., 3]
    if float_buffer:
        px[..., :3] *= 0.95  # (a float colour above 1 would be clamped here, not by Cycles: see docs/materials.md)
    img.pixels.foreach_set(px.ravel())
    img.pack()
    return img


def _material(name, build):
    """A material whose Surface is build(nodes, links) -> shader output socket."""
    bpy, _ = _bpy()
    mat = bpy.data.materials.new(name)
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(build(nt.nodes, nt.links), out.inputs["Surface"])
    return mat


def _tex(nodes, img, interpolation="Linear", extension="REPEAT"):
    t = nodes.new("ShaderNodeTexImage")
    t.image, t.interpolation, t.extension = img, interpolation, extension
    return t


def _case_material(case):
    bpy, _ = _bpy()
    if case == "srgb_linear_repeat_premultiplied":
        img = _image("I1", 7, 5, alpha_lo=0.2)

        def build(n, links):
            d = n.new("ShaderNodeBsdfDiffuse")
            links.new(_tex(n, img).outputs["Color"], d.inputs["Color"])
            return d.outputs[0]
    elif case == "noncolor_closest_extend":
        img = _image("I2", 6, 4, seed=1)
        img.colorspace_settings.name = "Non-Color"

        def build(n, links):
            d = n.new("ShaderNodeBsdfDiffuse")
            links.new(_tex(n, img, "Closest", "EXTEND").outputs["Color"], d.inputs["Color"])
            return d.outputs[0]
    elif case == "float_linear_clip":
        img = _image("I3", 5, 5, float_buffer=True, seed=2)

        def build(n, links):
            d = n.new("ShaderNodeBsdfDiffuse")
            links.new(_tex(n, img, "Linear", "CLIP").outputs["Color"], d.inputs["Color"])
            return d.outputs[0]
    elif case == "principled_alpha_mirror":
        img = _image("I4", 6, 6, seed=3, alpha_lo=0.0)

        def build(n, links):
            p = n.new("ShaderNodeBsdfPrincipled")
            t = _tex(n, img, "Closest", "MIRROR")
            links.new(t.outputs["Color"], p.inputs["Base Color"])
            links.new(t.outputs["Alpha"], p.inputs["Alpha"])
            p.inputs["Metallic"].default_value = 0.25
            # No specular layer: Cycles' layering takes its reflectance (~4% at IOR 1.5) off the diffuse
            # colour, which this bake does not model (docs/materials.md).
            p.inputs["Specular IOR Level"].default_value = 0.0
            return p.outputs[0]
    elif case == "mix_nodes":
        img = _image("I5", 8, 3, seed=4, alpha_lo=0.0)

        def build(n, links):
            t = _tex(n, img)
            mix = n.new("ShaderNodeMix")
            mix.data_type, mix.blend_type = "RGBA", "MULTIPLY"
            sock = {s.identifier: s for s in mix.inputs}
            links.new(t.outputs["Color"], sock["A_Color"])
            sock["B_Color"].default_value = (0.9, 0.5, 0.2, 1.0)
            sock["Factor_Float"].default_value = 0.7
            d = n.new("ShaderNodeBsdfDiffuse")
            links.new(next(s for s in mix.outputs if s.identifier == "Result_Color"), d.inputs["Color"])
            ms = n.new("ShaderNodeMixShader")
            ms.inputs["Fac"].default_value = 0.8
            links.new(n.new("ShaderNodeEmission").outputs[0], ms.inputs[1])
            links.new(d.outputs[0], ms.inputs[2])
            return ms.outputs[0]
    elif case == "mapping_nodes":
        img = _image("I6", 6, 5, seed=6)

        def build(n, links):
            uvmap = n.new("ShaderNodeUVMap")
            a = n.new("ShaderNodeMapping")
            a.inputs["Location"].default_value = (0.1, -0.2, 0.3)
            a.inputs["Rotation"].default_value = (0.3, -0.2, 0.5)
            a.inputs["Scale"].default_value = (1.5, 0.7, 2.0)
            b = n.new("ShaderNodeMapping")
            b.vector_type = "TEXTURE"
            b.inputs["Location"].default_value = (0.05, 0.1, 0.0)
            b.inputs["Rotation"].default_value = (0.0, 0.0, -0.4)
            b.inputs["Scale"].default_value = (0.8, 1.2, 1.0)
            links.new(uvmap.outputs["UV"], a.inputs["Vector"])
            links.new(a.outputs["Vector"], b.inputs["Vector"])
            t = _tex(n, img, "Linear", "MIRROR")
            links.new(b.outputs["Vector"], t.inputs["Vector"])
            d = n.new("ShaderNodeBsdfDiffuse")
            links.new(t.outputs["Color"], d.inputs["Color"])
            return d.outputs[0]
    elif case in ("cubic_float", "smart_srgb"):
        img = _image("I7", 7, 6, seed=7, float_buffer=case == "cubic_float")

        def build(n, links):
            d = n.new("ShaderNodeBsdfDiffuse")
            links.new(_tex(n, img, case.split("_")[0].title(), "REPEAT").outputs["Color"], d.inputs["Color"])
            return d.outputs[0]
    return _material(case, build)


def _cycles_color(U, bpy, obj, name="CyclesColor"):
    """Cycles' DIFFUSE bake with the Color pass only: the diffuse albedo at each vertex (corners averaged)."""
    scene = U._cycles_settings(1, 4, 0)
    scene.render.bake.target = "VERTEX_COLORS"
    ca = obj.data.color_attributes
    if ca.get(name) is None:
        ca.new(name, "FLOAT_COLOR", "POINT")
    ca.active_color = ca[name]
    U.select_only([obj])
    bpy.ops.object.bake(type="DIFFUSE", pass_filter={"COLOR"}, target="VERTEX_COLORS")
    return U.point_values(obj, name)


CASES = ["srgb_linear_repeat_premultiplied", "noncolor_closest_extend", "float_linear_clip",
         "principled_alpha_mirror", "mix_nodes", "mapping_nodes", "cubic_float", "smart_srgb"]


@pytest.mark.usefixtures("registered")
@pytest.mark.parametrize("case", CASES)
def test_albedo_at_each_vertex_is_cycles_diffuse_color(case):
    """The albedo the bake reads at each corner (COMBINED's, and a photon's at a hit there) against Cycles'
    own Color bake of the same plane, whose UVs run from -0.3 to 1.4 so every extension mode shows."""
    bpy, U = _bpy()
    from detp_bake.operators.extract import SceneMaterials, extract_bake_mesh

    U.reset()
    plane = U.grid_plane(size=2.0, cuts=23)
    plane.data.materials.clear()
    plane.data.materials.append(_case_material(case))
    U.set_uvs(plane, lambda co, fc: (co[:, :2] + 1.0) / 2.0 * 1.7 - 0.3)
    cyc = _cycles_color(U, bpy, plane)
    notes = set()
    mesh = extract_bake_mesh(plane, bpy.context.evaluated_depsgraph_get(), SceneMaterials("FULL", notes))
    V = len(mesh.positions)
    cnt = np.bincount(mesh.corner_verts, minlength=V)[:, None]
    ours = np.stack([np.bincount(mesh.corner_verts, mesh.corner_albedo[:, k], V) for k in range(3)], 1) / cnt
    # Byte pixels: one step (1/255) of a stored sRGB value is at most 0.0094 of linear colour (at 1), and
    # Blender rounds premultiplied bytes; float pixels: float32 rounding.
    np.testing.assert_allclose(ours, cyc, atol=2e-4 if "float" in case else 0.01)
    assert cyc.std(axis=0).min() > 0.01  # the texture varies over the plane: the comparison has teeth
    if case == "srgb_linear_repeat_premultiplied":
        # COMBINED through the operator: a sun of strength pi gives E/pi = 1, so the bake reads the albedo.
        U.add_light("SUN", location=(0, 0, 3), energy=math.pi, angle=0.0)
        U.select_only([plane])
        s = bpy.context.scene.detp
        s.photons, s.backend, s.quantity, s.radius = 1000, "CPU", "COMBINED", 0.05
        assert bpy.ops.detp.bake() == {"FINISHED"}
        got = U.point_values(plane, "DETP_Lighting")
        np.testing.assert_allclose(got, ours, rtol=1e-4, atol=1e-6)  # float32 attribute
        s.materials = "FLAT"
        assert bpy.ops.detp.bake() == {"FINISHED"}
        flat = U.point_values(plane, "DETP_Lighting")
        assert np.abs(flat - cyc).max() > 0.1  # the old behaviour (one mean colour) does not


def test_float_pixels_in_an_srgb_colour_space_are_already_linear():
    """Blender holds a float image's pixels linear whatever its colour space says (a 16-bit PNG reloads as
    float, colour space sRGB): they are read as stored, only byte pixels in sRGB are decoded. Linear 0.216
    (sRGB 0.5) must read 0.216, not its decode 0.038. Exact: float32 pixels pass through unchanged."""
    from detp_bake.operators.materials import to_linear_rgba

    px = np.full((2, 2, 4), 0.216, np.float32)
    px[..., 3] = 1.0
    for space in ("sRGB", "sRGB EOTF", "Filmic sRGB"):
        notes = set()
        stored, srgb = to_linear_rgba(px, is_float=True, colorspace=space, alpha_mode="STRAIGHT", associated=True,
                                      notes=notes, name="f")
        assert srgb is False and stored.dtype == np.float32 and np.array_equal(stored, px), space
        img = tx.Image("f", stored, "Linear", "REPEAT", None, srgb)
        assert tx.sample(img, [[0.5, 0.5]])[0, 0] == pytest.approx(0.216, rel=1e-6)
    # The same bytes' worth as a byte image in sRGB is decoded at the lookup (0.5 -> 0.214).
    stored, srgb = to_linear_rgba(np.full((2, 2, 4), 0.5, np.float32), is_float=False, colorspace="sRGB",
                                  alpha_mode="STRAIGHT", associated=True, notes=set(), name="b")
    assert srgb is True and stored.dtype == np.uint8


@pytest.mark.usefixtures("registered")
def test_a_16_bit_png_reloaded_by_blender_reads_its_linear_albedo_as_cycles_does(tmp_path):
    """A float image of linear 0.216 saved as a 16-bit PNG and loaded again: Blender gives it colour space
    sRGB, is_float True and pixels of 0.2153 (16-bit sRGB steps). The albedo read at every corner is those
    pixels (1e-4: float32) and Cycles' own Color bake of the plane (2e-4, as the float cases above), not the
    sRGB decode of them (0.038, 5.6x too dark)."""
    bpy, U = _bpy()
    from detp_bake.operators.extract import SceneMaterials, extract_bake_mesh

    U.reset()
    src = bpy.data.images.new("Lin", 4, 4, alpha=True, float_buffer=True)
    px = np.full((4, 4, 4), 0.216, np.float32)
    px[..., 3] = 1.0
    src.pixels.foreach_set(px.ravel())
    path = str(tmp_path / "grey16.png")
    st = bpy.context.scene.render.image_settings
    st.file_format, st.color_depth, st.color_mode = "PNG", "16", "RGBA"
    src.save_render(path, scene=bpy.context.scene)
    img = bpy.data.images.load(path)
    assert img.is_float and img.colorspace_settings.name == "sRGB"
    stored = np.empty(64, np.float32)
    img.pixels.foreach_get(stored)
    assert abs(float(stored[0]) - 0.216) < 2e-3  # linear in memory

    def build(n, links):
        d = n.new("ShaderNodeBsdfDiffuse")
        links.new(_tex(n, img).outputs["Color"], d.inputs["Color"])
        return d.outputs[0]

    plane = U.grid_plane(size=2.0, cuts=3)
    plane.data.materials.clear()
    plane.data.materials.append(_material("Png16", build))
    U.set_uvs(plane, lambda co, fc: (co[:, :2] + 1.0) / 2.0)
    notes = set()
    mesh = extract_bake_mesh(plane, bpy.context.evaluated_depsgraph_get(), SceneMaterials("FULL", notes))
    np.testing.assert_allclose(mesh.corner_albedo, stored[0], atol=1e-4)
    cyc = _cycles_color(U, bpy, plane)
    np.testing.assert_allclose(cyc, stored[0], atol=2e-4)


# -- Blender: light against Cycles ---------------------------------------------
def _checker_image(name="Checker", nx=2, ny=2, px=20, red=(0.9, 0.1, 0.1), white=(0.8, 0.8, 0.8)):
    bpy, _ = _bpy()
    W, H = nx * px, ny * px
    img = bpy.data.images.new(name, W, H, alpha=True, float_buffer=False)
    odd = ((np.arange(W)[None, :] // px + np.arange(H)[:, None] // px) % 2).astype(bool)
    pix = np.ones((H, W, 4), np.float32)
    pix[..., :3] = np.where(odd[..., None], np.array(white, np.float32), np.array(red, np.float32))
    img.pixels.foreach_set(pix.ravel())
    img.pack()
    return img


def _image_diffuse(name, img, interpolation="Linear"):
    def build(n, links):
        d = n.new("ShaderNodeBsdfDiffuse")
        links.new(_tex(n, img, interpolation).outputs["Color"], d.inputs["Color"])
        return d.outputs[0]

    return _material(name, build)


def _walls(U, g=0.4, cuts=20):
    out = []
    for name, loc, rot in (("WallNY", (0, -2, 2), (-math.pi / 2, 0, 0)), ("WallPY", (0, 2, 2), (math.pi / 2, 0, 0)),
                           ("WallNX", (-2, 0, 2), (0, math.pi / 2, 0)), ("WallPX", (2, 0, 2), (0, -math.pi / 2, 0))):
        out.append(U.grid_plane(name, size=4.0, cuts=cuts, location=loc, rotation=rot, color=(g, g, g)))
    return out


def _wall_halves(U, walls, values):
    """(8, 3): the mean over each wall's two halves (left, right), away from its edges and corners (a vertex
    on a contact line is ill-defined: Cycles reads about half there, a clipped disc the outside value)."""
    out = []
    for w, v in zip(walls, values):
        p = U.world_vertices(w)
        t = p[:, 0] if np.abs(p[:, 1]).min() > 1.9 else p[:, 1]
        inner = (p[:, 2] > 0.15) & (p[:, 2] < 3.85) & (np.abs(t) < 1.85)
        out += [v[inner & (t < -0.1)].mean(axis=0), v[inner & (t > 0.1)].mean(axis=0)]
    return np.array(out)


def _against_cycles(U, bpy, objs, reduce, *, samples, bounces, photons, radius, seeds=(1, 2), modes=("FULL",),
                    **props):
    """Region means of Cycles and of the bake in each materials mode (two seeds for the first, one for the
    controls after it), and the pooled relative noise of the first's difference from Cycles (means of two
    seeds: the two seeds' half difference per region)."""
    cyc = [reduce(U.cycles_vertex_bake(objs, samples=samples, seed=s, bounces=bounces)) for s in seeds]
    s = bpy.context.scene.detp
    s.photons, s.backend, s.radius, s.max_bounces = photons, "CPU", radius, bounces
    for k, v in props.items():
        setattr(s, k, v)
    out = {}
    for mode in modes:
        s.materials = mode
        det = []
        for seed in (seeds if mode == modes[0] else seeds[:1]):  # the others are controls: one seed
            s.seed = seed
            U.select_only(objs)
            assert bpy.ops.detp.bake() == {"FINISHED"}
            det.append(reduce([U.point_values(o, "DETP_Lighting") for o in objs]))
        out[mode] = np.mean(det, axis=0)
        if mode == modes[0]:
            c = np.mean(cyc, axis=0)
            var = ((cyc[0] - cyc[1]) / 2) ** 2 + ((det[0] - det[1]) / 2) ** 2
            sigma = float(np.sqrt(np.mean(var / (c * c))))
    return np.mean(cyc, axis=0), out, sigma


@pytest.mark.usefixtures("registered")
def test_checkerboard_floor_bleeds_its_pattern_onto_the_walls_as_in_cycles():
    """A red and white checkerboard floor (2 x 2 tiles, a packed sRGB byte image) in a grey room open to a
    sun straight above: the walls get only light bounced off the floor, so each wall's half over a red tile
    is red, the half over a white tile pale. Per wall half and channel the bake is within 3% of Cycles;
    the old flat mean colour (materials FLAT) reads the same pink everywhere and misses by over 10%."""
    bpy, U = _bpy()
    U.reset()
    floor = U.grid_plane("Floor", size=4.0, cuts=41)  # 41 cuts: no vertex on the tile edges at x, y = 0
    floor.data.materials.clear()
    floor.data.materials.append(_image_diffuse("CheckerMat", _checker_image()))
    U.set_uvs(floor, lambda co, fc: (co[:, :2] + 2.0) / 4.0)
    walls = _walls(U)
    U.add_light("SUN", location=(0, 0, 6), energy=5.0, angle=0.0)
    # 12 bounces on both sides: the light has converged, so no bounce-count convention can differ.
    c, d, sigma = _against_cycles(U, bpy, walls, lambda v: _wall_halves(U, walls, v)[:, :2], samples=128,
                                  bounces=12, photons=200_000, radius=0.2, modes=("FULL", "FLAT"))
    assert sigma < 0.01, sigma  # 3% is at least 3 sigma
    rel = d["FULL"] / c - 1
    assert np.abs(rel).max() < 0.03, rel
    # The pattern is there to miss: green (white tiles only) differs by 25% between a wall's halves.
    assert np.abs(c[0::2, 1] / c[1::2, 1] - 1).min() > 0.2
    assert np.abs(d["FLAT"] / c - 1).max() > 0.1


def _lattice_image(n=8, step=4):
    """Alpha 1 on bars one pixel wide every ``step`` pixels, 0 in the holes between (56% open)."""
    bpy, _ = _bpy()
    img = bpy.data.images.new("Lattice", n, n, alpha=True, float_buffer=False)
    x = np.arange(n)
    bar = (x[None, :] % step == 0) | (x[:, None] % step == 0)
    pix = np.ones((n, n, 4), np.float32)
    pix[..., :3] = 0.5
    pix[..., 3] = bar
    img.pixels.foreach_set(pix.ravel())
    img.pack()
    return img


def _lattice_material(kind):
    def build(n, links):
        if kind == "principled_alpha_image":
            p = n.new("ShaderNodeBsdfPrincipled")
            t = _tex(n, _lattice_image(), "Closest")
            links.new(t.outputs["Alpha"], p.inputs["Alpha"])
            p.inputs["Base Color"].default_value = (0.5, 0.5, 0.5, 1)
            return p.outputs[0]
        d = n.new("ShaderNodeBsdfDiffuse")
        d.inputs["Color"].default_value = (0.6, 0.6, 0.6, 1)
        ms = n.new("ShaderNodeMixShader")
        ms.inputs["Fac"].default_value = 0.4
        links.new(d.outputs[0], ms.inputs[1])
        links.new(n.new("ShaderNodeBsdfTransparent").outputs[0], ms.inputs[2])
        return ms.outputs[0]

    return _material(kind, build)


@pytest.mark.usefixtures("registered")
@pytest.mark.parametrize("kind", ["principled_alpha_image", "mix_transparent_constant"])
def test_sun_through_an_alpha_cut_lattice_lights_the_floor_as_in_cycles(kind):
    """A 2 x 2 m lattice window 1 m above a grey floor, in front of a sun: a Principled BSDF whose Alpha is
    an image's (bars opaque, holes clear, Closest), or a Mix of a Diffuse with a Transparent BSDF at 0.4.
    With shadow rays (the default) the floor's pattern (RMS over its vertices) and its mean are within 3% of
    Cycles; all light from photons, the mean is (the pattern is blurred by the discs). Flat materials
    (the lattice's mean alpha everywhere) miss the pattern; treating the lattice as opaque (the old code)
    misses the mean."""
    bpy, U = _bpy()
    U.reset()
    floor = U.grid_plane("Floor", size=4.0, cuts=40, color=(0.5, 0.5, 0.5))
    lat = U.grid_plane("Lattice", size=2.0, cuts=1, location=(0, 0, 1.0))
    lat.data.materials.clear()
    lat.data.materials.append(_lattice_material(kind))
    U.set_uvs(lat, lambda co, fc: (co[:, :2] + 1.0) / 2.0)
    U.add_light("SUN", location=(0, 0, 6), rotation=(0.3, 0.2, 0), energy=3.0, angle=0.0)
    cyc = [U.cycles_vertex_bake([floor], samples=32, seed=s)[0][:, 0] for s in (1, 2)]
    c = np.mean(cyc, axis=0)
    assert abs(cyc[0].mean() / cyc[1].mean() - 1) < 0.005  # the means' noise leaves 3% wide open
    s = bpy.context.scene.detp
    s.photons, s.backend, s.radius = 200_000, "CPU", 0.1
    got = {}
    for direct, mode in (("SHADOW_RAYS", "FULL"), ("PHOTONS", "FULL"), ("SHADOW_RAYS", "FLAT")):
        s.direct, s.materials = direct, mode
        U.select_only([floor])
        assert bpy.ops.detp.bake() == {"FINISHED"}
        got[direct, mode] = U.point_values(floor, "DETP_Lighting")[:, 0]
    rms = lambda d: float(np.sqrt(np.mean((d - c) ** 2)) / c.mean())  # noqa: E731
    d = got["SHADOW_RAYS", "FULL"]
    assert abs(d.mean() / c.mean() - 1) < 0.03
    assert abs(got["PHOTONS", "FULL"].mean() / c.mean() - 1) < 0.03
    if kind == "principled_alpha_image":
        # Per vertex the noise is Cycles' indirect at 32 spp (~1%); the shadow rays are exact where the
        # alpha is 0 or 1.
        assert rms(d) < 0.03, rms(d)
        assert c.std() / c.mean() > 0.3  # a pattern of light and shadow to get right
        assert rms(got["SHADOW_RAYS", "FLAT"]) > 0.15
    else:
        # A shadow ray passes a sheet of transparency 0.4 with p = 0.4 (StochasticShadows) until direct.py
        # multiplies its rays by photons.transmittance (tested above): each vertex under the sheet reads
        # 0 or the full sun, unbiased but noisy (27% RMS here); Cycles attenuates every ray by 0.4.
        under = (np.abs(U.world_vertices(floor)[:, :2] - [0.3, -0.2]) < 0.6).all(axis=1)
        frac = d[under] / c[~under].max()
        assert abs(frac.mean() - c[under].mean() / c[~under].max()) < 0.05


def test_shadow_transmittance_multiplies_the_layers_and_skips_them_for_visibility():
    """For direct.py: visible(SkipTransparent) x transmittance is Cycles' transparent shadow, exactly."""
    from detp_bake.detp_addon.photons import EmbreeTracer, SkipTransparent, transmittance

    tris = np.concatenate([_quad(1.0), _quad(2.0), _quad(3.0, 0.5)])
    trans = np.zeros((6, 3))
    trans[0:2] = (0.5, 0.4, 0.3)
    trans[2:4] = 0.5  # the quad at z = 3 stays opaque
    scene = Scene(tris, np.zeros((6, 3)), np.zeros((6, 3)), lights=[PointLight(np.zeros(3), np.ones(3))],
                  transparency=trans)
    tr = EmbreeTracer(scene)
    o = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.5], [0.0, 0.0, 0.0]])
    d = np.tile([0.0, 0.0, 1.0], (4, 1))
    w = transmittance(tr, scene, o, d, np.array([10.0, 10.0, 10.0, 1.5]), 1e-6)
    np.testing.assert_allclose(w, [[0.25, 0.2, 0.15], [0.25, 0.2, 0.15], [0.5] * 3, [0.5, 0.4, 0.3]])
    t, prim = SkipTransparent(tr, scene, 1e-6).intersect(o, d)
    assert list(prim >= 0) == [True, False, True, True]  # the opaque quad at z = 3 covers |x|, |y| < 0.5
    np.testing.assert_allclose(t[[0, 2, 3]], [3.0, 1.5, 3.0], rtol=1e-5)


@pytest.mark.usefixtures("registered")
def test_an_emissive_textured_screen_lights_a_dark_room_as_in_cycles():
    """A 1.6 x 0.9 m screen (Emission, Color from an image: orange on its left half, blue on its right,
    strength 8) facing into a room with no other light: the floor's quadrants take the colour of the half of
    the screen they face. Per quadrant, red and blue within 3% of Cycles; flat materials (the image's mean
    colour) give every quadrant the same purple."""
    bpy, U = _bpy()
    U.reset()
    img = bpy.data.images.new("Screen", 32, 18, alpha=True, float_buffer=False)
    pix = np.ones((18, 32, 4), np.float32)
    pix[:, :16, :3] = (1.0, 0.45, 0.1)
    pix[:, 16:, :3] = (0.1, 0.45, 1.0)
    img.pixels.foreach_set(pix.ravel())
    img.pack()

    def build(n, links):
        e = n.new("ShaderNodeEmission")
        links.new(_tex(n, img).outputs["Color"], e.inputs["Color"])
        e.inputs["Strength"].default_value = 8.0
        return e.outputs[0]

    floor = U.grid_plane("Floor", size=4.0, cuts=40, color=(0.5, 0.5, 0.5))
    walls = _walls(U, g=0.3, cuts=8)
    screen = U.grid_plane("Screen", size=1.0, cuts=1, location=(0, 1.9, 1.0), rotation=(math.pi / 2, 0, 0))
    screen.scale = (1.6, 0.9, 1.0)
    screen.data.materials.clear()
    screen.data.materials.append(_material("ScreenMat", build))
    U.set_uvs(screen, lambda co, fc: co[:, :2] + 0.5)
    assert len(walls) == 4
    p = U.world_vertices(floor)

    def quadrants(values):
        v = values[0][:, [0, 2]]
        out = []
        for near in (p[:, 1] > 0.1, p[:, 1] < -0.1):
            for side in (p[:, 0] < -0.1, p[:, 0] > 0.1):
                out.append(v[near & side & (np.abs(p[:, :2]).max(axis=1) < 1.85)].mean(axis=0))
        return np.array(out)

    c, d, sigma = _against_cycles(U, bpy, [floor], quadrants, samples=64, bounces=4, photons=200_000, radius=0.2,
                                  modes=("FULL", "FLAT"))
    assert sigma < 0.01, sigma
    rel = d["FULL"] / c - 1
    assert np.abs(rel).max() < 0.03, rel
    assert c[0, 0] / c[0, 1] > 2 * c[1, 0] / c[1, 1]  # the near-left quadrant is orange, the near-right blue
    assert np.abs(d["FLAT"] / c - 1).max() > 0.1


@pytest.mark.usefixtures("registered")
def test_a_node_graph_not_evaluated_here_gets_cycles_own_colour_cached_and_the_file_is_left_as_it_was():
    """A procedural Checker Texture feeds the Diffuse colour: FULL asks Cycles (a Color bake into a temporary
    corner attribute), says so, caches it by node tree, and leaves the file's attributes, selection and render
    settings as they were; a changed node tree is baked again; TEXTURES uses the socket's own value."""
    bpy, U = _bpy()
    from detp_bake.operators import materials as M
    from detp_bake.operators.extract import SceneMaterials, extract_bake_mesh, extract_scene

    U.reset()
    M.clear_cache()

    def build(n, links):
        ch = n.new("ShaderNodeTexChecker")
        ch.inputs["Color1"].default_value = (0.8, 0.1, 0.1, 1)
        ch.inputs["Color2"].default_value = (0.1, 0.2, 0.8, 1)
        ch.inputs["Scale"].default_value = 3.0
        d = n.new("ShaderNodeBsdfDiffuse")
        d.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1)
        links.new(ch.outputs["Color"], d.inputs["Color"])
        return d.outputs[0]

    plane = U.grid_plane(size=2.0, cuts=17)
    plane.data.materials.clear()
    plane.data.materials.append(_material("Procedural", build))
    other = U.grid_plane("Other", size=1.0, cuts=2, location=(3, 0, 0))
    U.add_light("SUN", location=(0, 0, 3), energy=2.0)
    ca = plane.data.color_attributes
    ca.new("Mine", "BYTE_COLOR", "CORNER")
    ca.new("Theirs", "FLOAT_COLOR", "POINT")
    ca.active_color = ca["Theirs"]  # not the first: removing the temporary one would make the first active
    U.select_only([other])
    scene = bpy.context.scene
    before = (scene.render.engine, scene.cycles.samples, [a.name for a in ca], ca.active_color.name,
              [o.name for o in bpy.context.selected_objects], bpy.context.view_layer.objects.active.name)

    def extract(mode):
        notes = set()
        mats = SceneMaterials(mode, notes, bpy.context)
        extract_scene(bpy.context.evaluated_depsgraph_get(), notes=notes, materials=mats)
        mesh = extract_bake_mesh(plane, bpy.context.evaluated_depsgraph_get(), mats)
        V = len(mesh.positions)
        cnt = np.bincount(mesh.corner_verts, minlength=V)[:, None]
        alb = (mesh.corner_albedo if mesh.corner_albedo is not None
               else mesh.face_albedo[mesh.corner_faces])
        return np.stack([np.bincount(mesh.corner_verts, alb[:, k], V) for k in range(3)], 1) / cnt, notes

    ours, notes = extract("FULL")
    assert any("baked by Cycles" in n for n in notes) and any("Color bake" in n for n in notes), notes
    after = (scene.render.engine, scene.cycles.samples, [a.name for a in ca], ca.active_color.name,
             [o.name for o in bpy.context.selected_objects], bpy.context.view_layer.objects.active.name)
    assert after == before
    again, notes2 = extract("FULL")
    assert any("(cached)" in n for n in notes2) and np.array_equal(again, ours)
    flat, notes3 = extract("TEXTURES")
    assert np.allclose(flat, 0.5) and any("socket's own value" in n for n in notes3)
    cyc = _cycles_color(U, bpy, plane)
    np.testing.assert_allclose(ours, cyc, atol=1e-5)  # the same bake, read back
    assert cyc[:, 0].std() > 0.2  # the checker shows at the vertices
    # A change to the node tree is a new key.
    plane.data.materials[0].node_tree.nodes["Checker Texture"].inputs["Scale"].default_value = 5.0
    changed, notes4 = extract("FULL")
    assert not any("(cached)" in n for n in notes4) and np.abs(changed - ours).max() > 0.1


@pytest.mark.usefixtures("registered")
def test_combined_lightmap_reads_the_albedo_at_each_texel_as_cycles_does():
    """COMBINED into a lightmap through a UV map other than the texture's: a sun of strength pi over a lone
    plane gives E/pi = 1, so each texel reads the albedo at its own point, as Cycles' bake with the Color
    pass does (exact direct light on both sides: one byte step)."""
    bpy, U = _bpy()
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=4)
    plane.data.materials.clear()
    plane.data.materials.append(_image_diffuse("Tex", _image("L1", 9, 7, seed=5), "Closest"))
    U.set_uvs(plane, lambda co, fc: (co[:, :2] + 1.0) / 2.0 * 1.3, name="TexUV")  # the texture's UV map
    U.set_uvs(plane, lambda co, fc: (co[:, :2] + 1.0) / 2.0, name="Lightmap")
    plane.data.uv_layers["TexUV"].active_render = True
    U.add_light("SUN", location=(0, 0, 3), energy=math.pi, angle=0.0)
    res = 32
    cyc = U.cycles_image_bake(plane, res, samples=1, margin=0, with_color=True)
    s = bpy.context.scene.detp
    s.target, s.quantity, s.resolution, s.uv_map, s.margin = "IMAGE_TEXTURES", "COMBINED", res, "Lightmap", 0
    s.photons, s.backend, s.output_dir = 1000, "CPU", bpy.app.tempdir
    U.select_only([plane])
    assert bpy.ops.detp.bake() == {"FINISHED"}
    got = U.image_pixels(bpy.data.images[f"{plane.name}_DETP"])
    # Texels whose point is near a pixel edge of the 9 x 7 texture may fall on either side: leave out those
    # within a texel's width of an edge (both bakes sample texel centres, but not bit for bit alike).
    u = (np.arange(res) + 0.5) / res * 1.3
    far = lambda x, n: np.abs(x * n - np.round(x * n)) > 1.3 * n / res  # noqa: E731
    keep = far(u, 9)[None, :] & far(u, 7)[:, None]
    assert keep.sum() > 100
    np.testing.assert_allclose(got[keep], cyc[keep], atol=0.01)
    assert cyc[keep].std(axis=0).min() > 0.03


@pytest.mark.usefixtures("registered")
def test_missing_and_packed_images_get_a_note_and_read_as_cycles_reads_them():
    """A missing image file reads Cycles' magenta (1, 0, 1) and says so; a packed one says it is packed."""
    bpy, U = _bpy()
    from detp_bake.operators.extract import SceneMaterials, extract_bake_mesh

    U.reset()
    missing = bpy.data.images.new("Missing", 4, 4)
    missing.source, missing.filepath = "FILE", "/nonexistent/missing.png"
    missing.reload()
    packed = _image("Packed", 4, 4)
    planes = []
    for i, img in enumerate((missing, packed)):
        p = U.grid_plane(f"P{i}", size=1.0, cuts=2, location=(2 * i, 0, 0))
        p.data.materials.clear()
        p.data.materials.append(_image_diffuse(f"M{i}", img))
        U.set_uvs(p, lambda co, fc: co[:, :2] + 0.5)
        planes.append(p)
    cyc = _cycles_color(U, bpy, planes[0])
    notes = set()
    mats = SceneMaterials("FULL", notes)
    mesh = extract_bake_mesh(planes[0], bpy.context.evaluated_depsgraph_get(), mats)
    extract_bake_mesh(planes[1], bpy.context.evaluated_depsgraph_get(), mats)
    np.testing.assert_allclose(cyc, 1 - np.array([[0, 1, 0]]) + 0 * cyc)
    np.testing.assert_allclose(mesh.corner_albedo, 1 - np.array([[0, 1, 0]]) + 0 * mesh.corner_albedo)
    assert any("'Missing' has no pixels" in n and "magenta" in n for n in notes), notes
    assert any("'Packed' is packed" in n for n in notes), notes


@pytest.mark.usefixtures("registered")
def test_udim_tiles_are_read_tile_by_tile_as_cycles_reads_them(tmp_path):
    """Three UDIM tiles on disk (1001, 1002, 1011) under UVs reaching into tile 1012, which the image lacks
    (Cycles reads magenta there): the albedo per vertex is Cycles' Color bake to a byte step."""
    bpy, U = _bpy()
    from detp_bake.operators.extract import SceneMaterials, extract_bake_mesh

    U.reset()
    rng = np.random.default_rng(0)
    for t in (1001, 1002, 1011):
        im = bpy.data.images.new(f"t{t}", 5, 4, alpha=True)
        im.pixels.foreach_set(rng.random(5 * 4 * 4).astype(np.float32))
        im.filepath_raw, im.file_format = str(tmp_path / f"tile.{t}.png"), "PNG"
        im.save()
    img = bpy.data.images.load(str(tmp_path / "tile.1001.png"))
    img.source = "TILED"
    assert sorted(t.number for t in img.tiles) == [1001, 1002, 1011]
    plane = U.grid_plane(size=2.0, cuts=23)
    plane.data.materials.clear()
    plane.data.materials.append(_image_diffuse("Udim", img))
    U.set_uvs(plane, lambda co, fc: (co[:, :2] + 1.0) / 2.0 * 1.9)
    cyc = _cycles_color(U, bpy, plane)
    mesh = extract_bake_mesh(plane, bpy.context.evaluated_depsgraph_get(), SceneMaterials("FULL", set()))
    V = len(mesh.positions)
    cnt = np.bincount(mesh.corner_verts, minlength=V)[:, None]
    ours = np.stack([np.bincount(mesh.corner_verts, mesh.corner_albedo[:, k], V) for k in range(3)], 1) / cnt
    np.testing.assert_allclose(ours, cyc, atol=0.01)
    uv = (U.world_vertices(plane)[:, :2] + 1.0) / 2.0 * 1.9
    assert np.allclose(cyc[(uv > 1.01).all(axis=1)], [1, 0, 1])  # tile 1012: magenta in both
