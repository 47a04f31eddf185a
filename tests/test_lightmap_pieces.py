"""Lightmaps baked in pieces (detp_addon/pieces.py, issue 24): a map made and estimated a band of rows at a time
gives the texels and values of one bake of the whole map, and the bake memory budget's arithmetic
(detp_addon/memory_budget.py) sizes the pieces and refuses what cannot fit.

The scene: a floor and a back wall (2 m, their corner a contact line: discs clipped, light bounced between
them) under a point light, each a 128 x 128 lightmap through its own UV square, 10,000 photons, shadow rays.
"""
import numpy as np
import pytest

from detp_bake.detp_addon import bake as B
from detp_bake.detp_addon import memory_budget as MB
from detp_bake.detp_addon import texels as tx
from detp_bake.detp_addon.bake import BakeSettings
from detp_bake.detp_addon.discs import DiscError, MeshArrays, build_discs, disc_count
from detp_bake.detp_addon.errors import SettingsError
from detp_bake.detp_addon.pieces import TexelSource, bake_lightmaps, halo_rows
from detp_bake.detp_addon.scene import PointLight, Scene

RES = 128
PHOTONS = 10_000


def _quad(o, u, v):
    o, u, v = (np.asarray(x, float) for x in (o, u, v))
    return np.array([[o, o + u, o + u + v], [o, o + u + v, o + v]])


WALLS = [_quad([-1, -1, 0], [2, 0, 0], [0, 2, 0]), _quad([-1, 1, 0], [2, 0, 0], [0, 0, 2])]
ALBEDO = np.array([(0.8, 0.8, 0.8)] * 2 + [(0.8, 0.2, 0.1)] * 2)
UV = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)


def _scene():
    return Scene(np.concatenate(WALLS), ALBEDO, np.zeros_like(ALBEDO),
                 lights=[PointLight(np.array([0.2, 0.1, 1.0]), np.full(3, 100.0))])


def _sources(scene):
    r_min = tx.noise_floor_radius(float(scene.areas.sum()), PHOTONS)
    out = []
    for k, T in enumerate(WALLS):
        nrm = np.repeat(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])[:, None, :], 3, axis=1)
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
        out.append(TexelSource(f"wall{k}", T, nrm, UV, ALBEDO[2 * k:2 * k + 2], RES, RES,
                               tri_verts=np.array([[0, 1, 2], [0, 2, 3]]), min_radius=r_min))
    return out


def _settings(denoise):
    return BakeSettings(photons=PHOTONS, backend="CPU", direct="shadow_rays", batch_size=10_000, denoise=denoise)


def _both(denoise, rows):
    """(one bake, the same in pieces of ``rows`` rows and their halo, the pieces' log)."""
    scene = _scene()
    s = _settings(denoise)
    one = bake_lightmaps(scene, _sources(scene), s, piece_texels=10 ** 9)
    halo = halo_rows(_sources(scene)[0], s)
    lines = []
    many = bake_lightmaps(scene, _sources(scene), s, piece_texels=RES * (rows + 2 * halo), log=lines.append)
    return one, many, lines


def _same(one, many, rtol):
    (r1, m1), (r2, m2) = one, many
    for a, b, t1, t2 in zip(r1.values, r2.values, m1, m2):
        assert np.array_equal(t1.discs.element_to_disc, t2.discs.element_to_disc)
        assert np.array_equal(t1.island, t2.island)
        assert np.array_equal(t1.discs.radii, t2.discs.radii)
        np.testing.assert_allclose(b, a, rtol=rtol, atol=0)
        assert a.min() > 0  # (every texel lit: a test of something)


def test_a_map_in_many_pieces_is_the_map_in_one():
    # Each piece traces the same photons (same seeds and batches) and every texel reads the same crossings:
    # without the denoiser (which is what reads neighbours) the values agree to rounding (sums in another
    # order: 1e-15 measured, 1e-12 allowed), the texels, islands and radii bit for bit.
    one, many, lines = _both(denoise=False, rows=48)
    assert sum("piece" in ln and "texels prepared" in ln for ln in lines) == 2 * 3  # 128 rows in 48s: 3 each
    _same(one, many, 1e-12)
    assert one[0].expected_error == pytest.approx(many[0].expected_error, rel=0.1)  # (k2 is per piece)


def test_the_denoiser_sees_its_whole_reach_and_one_noise_factor_across_pieces():
    # The texel filter reads neighbours up to its reach: a piece carries halo_rows of them on either side.
    # Its weights also read the noise, whose QMC factor (noise.noise_scale) is fitted over all discs: the
    # pieces' photon passes measure it over every texel first (measured per piece instead, 20% of the texels
    # differed, rms 0.12 of their noise, in bands). So the values agree to rounding, the factor too. The
    # filter works in float32 on the texel grid (denoise.GridFilter), and a piece's arrays are of another
    # shape, so its sums round otherwise: up to 1.5e-5 relative measured, 1e-4 allowed (a missing halo moves the
    # rows beside a cut by 0.16: watched failing).
    one, many, lines = _both(denoise=True, rows=48)
    assert one[0].denoise["mode"] == "TEXEL"
    assert any("the noise's calibration" in ln for ln in lines)
    _same(one, many, 1e-4)
    assert many[0].noise_factor == pytest.approx(one[0].noise_factor, rel=1e-12)


def test_a_band_of_rows_is_cut_from_the_whole_map():
    src = _sources(_scene())[0]
    whole = src.discs()
    band = src.discs(rows=(37, 90))
    e = whole.discs.element_to_disc[37 * RES:90 * RES]
    assert np.array_equal(band.discs.element_to_disc >= 0, e >= 0)
    sel = e[e >= 0]
    for name in ("centers", "normals", "radii", "albedo", "inward"):
        assert np.array_equal(getattr(band.discs, name), getattr(whole.discs, name)[sel]), name
    with pytest.raises(DiscError):
        src.discs(rows=(90, 37))


def test_a_map_made_at_once_reports_its_texels_progress():
    # A map that fits at once is made in one texel_discs call (minutes at 4096^2): it reports the share of
    # its candidate texels done after each slice, rising, below 1, and the discs are those made without it.
    # Slices of 2,000 candidates over a 128^2 wall: about 8 calls (watched failing with the call removed).
    from detp_bake.operators.bake_job import texel_progress

    src = _sources(_scene())[0]
    seen = []
    td = tx.texel_discs(src.name, src.tri_pos, src.tri_nrm, src.tri_uv, src.tri_albedo, RES, RES,
                        tri_verts=src.tri_verts, min_radius=src.min_radius, chunk=2000, progress=seen.append)
    assert len(seen) >= 5 and all(0 < a < b < 1 for a, b in zip(seen, seen[1:]))
    plain = src.discs()
    for name in ("centers", "normals", "radii"):
        assert np.array_equal(getattr(td.discs, name), getattr(plain.discs, name)), name
    lines = []
    texel_progress(src, lines.append, every_s=0.0)(0.4)
    assert lines == ["texels of 'wall0' (128 x 128): 40% prepared"]
    assert texel_progress(src, None) is None


def test_a_time_budget_is_shared_out_over_the_pieces(monkeypatch):
    # --time-budget is the whole bake's: each of n pieces stops at 1/n of it (each applied the whole budget
    # before: a 16-piece bake took 16 times what the user set). The pieces' bakes are recorded, not run.
    import detp_bake.detp_addon.pieces as P

    seen = []

    def fake_bake(scene, discs, settings, **kw):
        seen.append(settings.time_budget)
        raise P.Cancelled()
    monkeypatch.setattr(P, "bake", fake_bake)
    scene = _scene()
    s = BakeSettings(photons=PHOTONS, backend="CPU", direct="shadow_rays", batch_size=10_000, denoise=False,
                     time_budget=30.0)
    n = sum(len(P.row_pieces(src.width, src.height, RES * 48, 0)) for src in _sources(scene))
    with pytest.raises(P.Cancelled):
        bake_lightmaps(scene, _sources(scene), s, piece_texels=RES * 48)
    assert n == 6 and seen == [pytest.approx(30.0 / n)]


def test_the_budget_bakes_4096_in_pieces_and_names_what_fits():
    GB = 1 << 30

    def need(s):  # the arithmetic, written out: process + max(results held + smallest piece, writing)
        n = s * s
        one = MB.PROCESS_BYTES + MB.BYTES_PER_TEXEL * n
        piece = min(n, MB.MIN_PIECE_ROWS * s)
        return min(one, MB.PROCESS_BYTES + max(MB.HELD_BYTES_PER_TEXEL * n + MB.BYTES_PER_TEXEL * piece,
                                               MB.WRITE_BYTES_PER_TEXEL * n))

    MB.check([(4096, 4096)], 4 * GB, "w")  # in pieces: fits
    pt = MB.piece_texels([(4096, 4096)], 4 * GB)
    assert 4096 * MB.MIN_PIECE_ROWS <= pt < 4096 * 4096
    assert MB.PROCESS_BYTES + MB.HELD_BYTES_PER_TEXEL * 4096 ** 2 + MB.BYTES_PER_TEXEL * pt <= 4 * GB
    assert MB.piece_texels([(512, 512)], 4 * GB) == 512 * 512  # fits at once: one piece, as before
    largest = max(s for s in range(8, 16384) if need(s) <= 4 * GB)
    with pytest.raises(SettingsError, match=f"the largest resolution that fits is {largest:,}$"):
        MB.check([(16384, 16384)], 4 * GB, "w")
    MB.check([(largest, largest)], 4 * GB, "w")
    with pytest.raises(SettingsError):
        MB.check([(largest + 1, largest + 1)], 4 * GB, "w")
    with pytest.raises(SettingsError, match="not even 8 x 8 fits"):
        MB.check([(64, 64)], 1 << 20, "w")  # (the process alone is past 1 MB)


def test_a_vertex_bake_counts_its_discs_not_its_vertices():
    # A flat-shaded cube: 8 vertices, 24 discs (a vertex per normal of its faces).
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    cv = np.array([i for q in quads for i in q])
    cf = np.repeat(np.arange(6), 4)
    fn = np.array([np.cross(v[q[1]] - v[q[0]], v[q[2]] - v[q[0]]) for q in quads])
    edges = np.array(sorted({tuple(sorted((q[k], q[(k + 1) % 4]))) for q in quads for k in range(4)}))
    mesh = MeshArrays("Cube", v, edges, cv, cf, fn[cf], np.full((6, 3), 0.5))
    assert disc_count(mesh) == len(build_discs(mesh)) == 24
    MB.check_discs({"Cube": 24}, MB.PROCESS_BYTES + 24 * MB.BYTES_PER_DISC, "w")
    with pytest.raises(SettingsError, match="'Cube': 24 discs .* at most 23 discs fit"):
        MB.check_discs({"Cube": 24}, MB.PROCESS_BYTES + 24 * MB.BYTES_PER_DISC - 1, "w")


def test_pieces_cross_the_worker_process_boundary(tmp_path):
    # The modal bake's worker gets the lightmaps as TexelSources (jobio) and sends back the whole maps' grids.
    from detp_bake.detp_addon import jobio
    from detp_bake.detp_addon.pieces import maps_of

    scene = _scene()
    src = _sources(scene)
    s = _settings(False)
    jobio.save_job(tmp_path / "job.npz", scene, [], s, src, 5_000)
    back, pt = jobio.load_pieces(tmp_path / "job.npz")
    assert pt == 5_000 and [b.name for b in back] == ["wall0", "wall1"]
    for a, b in zip(src, back):
        for k in jobio.SOURCE_ARRAYS + jobio.SOURCE_META:
            assert np.array_equal(getattr(a, k), getattr(b, k)), k
    rep, maps = bake_lightmaps(scene, back[:1], s, piece_texels=5_000)
    jobio.save_report(tmp_path / "r.npz", rep)
    rep2 = jobio.load_report(tmp_path / "r.npz")
    got = maps_of(rep2)[0]
    assert (got.width, got.height) == (RES, RES)
    assert np.array_equal(got.discs.element_to_disc, maps[0].discs.element_to_disc)
    assert np.array_equal(got.image(rep2.values[0]), maps[0].image(rep.values[0]))


def test_the_operator_and_the_worker_bake_a_map_in_pieces(registered, tmp_path, monkeypatch):
    # The extension's two paths (bpy.ops.detp.bake in this process, the modal bake's worker process) under a
    # budget that makes a 128^2 map two pieces (86 and 42 rows): the image is the one-piece bake's (denoise
    # off: to rounding, float32 in the image).
    import time

    import bpy

    import blender_util as U
    from detp_bake.operators import bake_job, preferences
    from detp_bake.operators.bake_runner import BakeRunner

    plane, s = U.lit_lightmap_plane(tmp_path / "one", cuts=4, resolution=128, photons=10_000, denoise="OFF")
    assert bpy.ops.detp.bake() == {"FINISHED"}
    one = U.image_pixels(bpy.data.images["Plane_DETP"])
    monkeypatch.setattr(MB, "PROCESS_BYTES", 0)
    monkeypatch.setitem(preferences.DEFAULTS, "bake_memory_mb", 20)  # (29.5 MB at once; pieces of 11,070 texels)
    for path in ("operator", "worker"):
        bpy.data.images.remove(bpy.data.images["Plane_DETP"])
        s.output_dir = str(tmp_path / path) + "/"
        job = bake_job.prepare(bpy.context)
        assert job.sources and not job.texels  # (made in pieces by run)
        if path == "operator":
            bake_job.write(job, bake_job.run(job))
        else:
            runner = BakeRunner(job).start()
            while runner.poll() == runner.RUNNING:
                time.sleep(0.02)
            assert runner.state == runner.DONE, runner.error
            runner.finish()
            assert len(runner.report.values[0]) == 128 * 128
        got = U.image_pixels(bpy.data.images["Plane_DETP"])
        np.testing.assert_allclose(got, one, rtol=1e-6, atol=0, err_msg=path)
        assert one.min() > 0


@pytest.mark.parametrize("denoise", [True, False])
def test_overlapping_uvs_are_counted_once_across_pieces(denoise):
    # Both triangles of the floor on one UV triangle: the texels under it are covered twice. Pieces overlap
    # by their halo, so the count comes from the bands without it: one warning, the one bake's count.
    # Without the denoiser (no halo, no calibration pass) the bands still count the texels covered twice
    # (mutant: that count subtracted).
    scene = _scene()
    src = _sources(scene)[0]
    src.tri_uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 0], [1, 1]]], float)
    s = _settings(denoise)
    rep1, m1 = bake_lightmaps(scene, [src], s, piece_texels=10 ** 9)
    rep2, m2 = bake_lightmaps(scene, [src], s, piece_texels=RES * (30 + 2 * halo_rows(src, s)))
    assert m2[0].stats["pieces"] > 2
    w1 = [w for w in rep1.warnings if "more than one triangle" in w]
    w2 = [w for w in rep2.warnings if "more than one triangle" in w]
    assert len(w1) == 1 and w2 == w1, (w1, w2)
    assert m2[0].stats["overlap_texels"] == m1[0].stats["overlap_texels"] > 0


def test_a_whole_maps_texels_are_kept_for_its_next_bake(monkeypatch):
    """TexelSource.discs keeps a whole map's texels (memo.cached) for the next bake of the same object, map
    size and radius settings: the second call rasterises nothing and gives the same texels, a copy (writing
    into it changes no later bake); another radius setting or resolution is made anew; a piece (rows) is never
    kept. (Watched failing with the radius left out of the key: the second radius read the first's texels.)"""
    from detp_bake.detp_addon import pieces
    from detp_bake.detp_addon.memo import MEMO

    made = []
    real = pieces.texel_discs
    monkeypatch.setattr(pieces, "texel_discs", lambda *a, **k: made.append(a[0]) or real(*a, **k))
    MEMO.clear()
    src = _sources(_scene())[0]
    first = src.discs()
    second = src.discs()
    assert made == ["wall0"]
    for name in ("centers", "normals", "radii", "albedo", "element_to_disc"):
        assert np.array_equal(getattr(first.discs, name), getattr(second.discs, name)), name
    second.discs.radii[:] = -1.0  # a copy: the kept texels are not the caller's
    assert (src.discs().discs.radii > 0).all() and made == ["wall0"]
    wider = TexelSource(src.name, src.tri_pos, src.tri_nrm, src.tri_uv, src.tri_albedo, RES, RES,
                        tri_verts=src.tri_verts, min_radius=2 * src.min_radius)
    assert not np.array_equal(wider.discs().discs.radii, first.discs.radii) and len(made) == 2
    finer = TexelSource(src.name, src.tri_pos, src.tri_nrm, src.tri_uv, src.tri_albedo, 2 * RES, 2 * RES,
                        tri_verts=src.tri_verts, min_radius=src.min_radius)
    assert len(finer.discs().discs) > 3 * len(first.discs) and len(made) == 3
    src.discs(rows=(0, 16))
    src.discs(rows=(0, 16))
    assert len(made) == 5
    MEMO.clear()
