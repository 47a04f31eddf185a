"""Open Image Denoise on lightmaps through Blender's compositor (operators/oidn.py; docs/denoise.md).

Skipped where this Blender cannot run it (oidn.available: no OIDN in the build, no compositor node groups).
Tolerances: the synthetic lightmap's noise is 5% per texel, independent (what OIDN is made for): the mean of a
border strip of ~150 texels has 0.4% noise before denoising, so 1% is 2.5 of its standard deviations; the dilation
it guards moves those means by 1.7-2.8% when the gap is left black (measured).
"""
import json

import bpy
import numpy as np
import pytest

import test_lightmap as TL
from detp_bake.operators import oidn

pytestmark = [pytest.mark.usefixtures("registered"),
              pytest.mark.skipif(not oidn.available()[0], reason=f"no OIDN here: {oidn.available()[1]}")]


def _two_islands(res=64, seed=1):
    """Two 2 x 2 m quads side by side in 3D (touching at x = 0), two UV islands with a gap of 0.1 in u between
    them; values 1 on the left, 10 on the right, 5% independent noise per texel."""
    from detp_bake.detp_addon.texels import texel_discs

    quads = [((-2, -1, 0), (0, -1, 0), (0, 1, 0), (-2, 1, 0)), ((0, -1, 0), (2, -1, 0), (2, 1, 0), (0, 1, 0))]
    uvq = [((0.05, 0.05), (0.45, 0.05), (0.45, 0.95), (0.05, 0.95)),
           ((0.55, 0.05), (0.95, 0.05), (0.95, 0.95), (0.55, 0.95))]
    tris, uvs, tv = [], [], []
    for q, (p, u) in enumerate(zip(quads, uvq)):
        for a, b, c in ((0, 1, 2), (0, 2, 3)):
            tris.append([p[a], p[b], p[c]])
            uvs.append([u[a], u[b], u[c]])
            tv.append([4 * q + a, 4 * q + b, 4 * q + c])
    tris = np.array(tris, float)
    t = texel_discs("P", tris, np.tile([0, 0, 1.0], (4, 3, 1)), np.array(uvs), np.full((4, 3), 0.5), res, res,
                    radius=0.05, tri_verts=np.array(tv))
    assert t.n_islands == 2
    ds = t.discs
    left = ds.centers[:, 0] < 0
    truth = np.where(left, 1.0, 10.0)
    v = truth * (1 + 0.05 * np.random.default_rng(seed).standard_normal(len(ds)))
    return t, v[:, None] * np.ones(3), truth, left


def test_oidn_keeps_the_islands_apart_and_leaves_nothing_behind():
    """Dilated before, masked after: each island's border texels keep their own island's level (no black gap
    and no other island bled in); the noise falls; the temporary scene, images and node tree are gone."""
    before = (len(bpy.data.scenes), len(bpy.data.images), len(bpy.data.node_groups), bpy.context.scene.name)
    td, v, truth, left = _two_islands()
    out = oidn.denoise_lightmaps([td], [v])[0][:, 0]
    after = (len(bpy.data.scenes), len(bpy.data.images), len(bpy.data.node_groups), bpy.context.scene.name)
    assert after == before
    x = td.discs.centers[:, 0]
    h = 4.0 / (0.8 * 64)  # metres per texel
    for side, level in ((left, 1.0), (~left, 10.0)):
        border = side & (np.abs(x) < 3 * h)  # the three texel columns at the gap
        assert border.sum() > 100
        assert abs(out[border].mean() / level - 1) < 0.01
        inner = side & (np.abs(x) > 4 * h) & (np.abs(x) < 1.8)
        assert np.sqrt(np.mean((out[inner] / level - 1) ** 2)) < 0.5 * np.sqrt(np.mean((v[inner, 0] / level - 1) ** 2))


def test_an_oidn_lightmap_bake_is_named_and_no_worse_than_undenoised(tmp_path):
    """Denoise 'OIDN' on the split plane of test_lightmap: the report and the panel name it (not measured), the
    image written is the denoised one, and its error against the closed form is below the undenoised bake's
    (the same photons: measured 8.8% against 9.3%)."""
    from detp_bake.operators import bake_job, panel

    TL.lit_scene(split=True, photons=300_000, radius=0.1, tmp=tmp_path, denoise="OIDN")
    job, rep = TL.bake_job_run()
    d = rep.summary()["denoise"]
    assert d["mode"] == "OIDN" and d["measured"] is False and d["expected_relative_rmse"] is None
    assert "Open Image Denoise" in panel.denoise_line(json.loads(bake_job.summary_json(job, rep, 1.0))["denoise"])
    td = job.texels[0]
    img = TL.U.image_pixels(bpy.data.images[job.images[0]]).reshape(-1, 3)[td.covered][:, 0]
    idx = td.discs.element_to_disc[td.covered]
    truth = TL.disc_mean(td.discs.centers[idx, :2], 0.1)
    raw = rep.values[0][idx, 0]
    assert not np.allclose(img, raw, rtol=1e-3)
    err = np.sqrt(np.mean((img - truth) ** 2))
    assert err < np.sqrt(np.mean((raw - truth) ** 2))


def test_oidn_where_it_cannot_run_is_refused_before_the_bake(monkeypatch):
    from detp_bake.operators import bake_job
    from detp_bake.operators.extract import ExtractError

    TL.lit_scene(split=True, photons=10_000, denoise="OIDN")
    monkeypatch.setattr(oidn, "available", lambda: (False, "a build without it"))
    with pytest.raises(ExtractError, match="Open Image Denoise.*a build without it"):
        bake_job.prepare(bpy.context)
