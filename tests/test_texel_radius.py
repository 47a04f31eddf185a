# SPDX-License-Identifier: GPL-3.0-or-later
"""TexelDiscs.with_radius (texels.py): a map's texels at other radius settings, without rasterising it again,
equal to texel_discs' own at those settings bit for bit (the radius is the only thing of a texel they change)."""
import numpy as np
import pytest

from detp_bake.detp_addon.discs import DiscError
from detp_bake.detp_addon.texels import texel_discs


def quad_map(**kw):
    # two triangles, one stretched (so the texels' spacings differ between them), over a 40 x 30 map
    pos = np.array([[[0, 0, 0], [2, 0, 0], [2, 1, 0]], [[0, 0, 0], [2, 1, 0], [0, 3, 0]]], float)
    nrm = np.tile([0.0, 0.0, 1.0], (2, 3, 1))
    uv = np.array([[[0.05, 0.05], [0.95, 0.05], [0.95, 0.5]], [[0.05, 0.05], [0.95, 0.5], [0.05, 0.95]]])
    return texel_discs("quad", pos, nrm, uv, np.full((2, 3), 0.5), 40, 30, **kw)


@pytest.mark.parametrize("radius, scale, r_min", [(0.0, 2.5, 0.0), (0.0, 1.0, 0.09), (0.0, 0.5, 0.03), (0.2, 1.0, 0.0)])
def test_with_radius_is_texel_discs_at_those_settings(radius, scale, r_min):
    base = quad_map(radius_scale=0.5)
    got = base.with_radius(radius, scale, r_min)
    want = quad_map(radius=radius, radius_scale=scale, min_radius=r_min)
    assert np.array_equal(got.discs.radii, want.discs.radii)
    assert np.array_equal(got.discs.centers, want.discs.centers)
    assert np.array_equal(got.discs.element_to_disc, want.discs.element_to_disc)
    assert len(np.unique(base.spacing)) >= 2  # (two spacings: a wrong texel's spacing would show)
    assert np.array_equal(base.discs.radii, quad_map(radius_scale=0.5).discs.radii)  # the original unchanged


def test_with_radius_refuses_a_bad_radius_and_texels_without_spacing():
    base = quad_map()
    for bad in (-1.0, np.nan, np.inf):
        with pytest.raises(DiscError):
            base.with_radius(bad)
    base.spacing = None
    with pytest.raises(DiscError):
        base.with_radius(0.0)
