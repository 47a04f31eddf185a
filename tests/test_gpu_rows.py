# SPDX-License-Identifier: GPL-3.0-or-later
"""The host side of the GPU gather's rows (gpu/gather.py) and its fixed-point power (gpu/prep.py), exactly:
no GL context needed. The table is the shader's input bit for bit, so these are equalities, not tolerances."""
import numpy as np
import pytest

from detp_bake.gpu.gather import _row_table, _row_texels, _sorted_rows
from detp_bake.gpu.prep import fixed_point


@pytest.mark.parametrize("C", [1, 3, 4, 5])
def test_row_table_texels_hold_each_rows_point_window_direction_and_power(C):
    rng = np.random.default_rng(C)
    S, R = 50, 80
    d = rng.normal(size=(S, 3))
    q = rng.integers(-2 ** 30, 2 ** 30, (S, C)).astype(np.int32)
    seg = rng.integers(0, S, R)
    ref, t_lo, t_hi = rng.normal(size=(R, 3)), -rng.random(R), rng.random(R)
    rt = _row_table(seg, t_lo, t_hi, d, q, ref=ref)
    K = _row_texels(C)
    assert rt.shape == (R, K, 4) and rt.dtype == np.uint32
    f = rt[:, :2].view(np.float32)
    assert np.array_equal(f[:, 0, :3], ref.astype(np.float32))
    assert np.array_equal(f[:, 0, 3], t_lo.astype(np.float32))
    assert np.array_equal(f[:, 1, :3], d[seg].astype(np.float32))
    assert np.array_equal(f[:, 1, 3], t_hi.astype(np.float32))
    powers = rt[:, 2:].reshape(R, -1)
    assert np.array_equal(powers[:, :C].view(np.int32), q[seg])
    assert not powers[:, C:].any()  # the last texel's unused channels are 0
    # the reference point made on the segment's line: o + t d - shift in float64, then rounded once
    o, t, shift = rng.normal(size=(S, 3)) * 100, rng.random(R), np.array([90.0, -40.0, 7.0])
    on = _row_table(seg, t_lo, t_hi, d, q, o=o, t=t, shift=shift)
    assert np.array_equal(on[:, 0].view(np.float32)[:, :3], (o[seg] + t[:, None] * d[seg] - shift).astype(np.float32))
    assert np.array_equal(on[:, 1:], rt[:, 1:])


@pytest.mark.parametrize("K", [3, 4])
def test_sorted_rows_moves_whole_rows_in_a_stable_order_by_cell(K):
    rng = np.random.default_rng(K)
    R = 1000
    cid = rng.integers(0, 40, R)
    table = rng.integers(0, 2 ** 32, (R, K, 4), dtype=np.uint64).astype(np.uint32)
    rows = _sorted_rows(cid, table)
    order = np.argsort(cid, kind="stable")  # ties keep the rows' own order (the shader sums in it)
    assert np.array_equal(rows.cid, cid[order])
    assert np.array_equal(rows.table, table[order])
    # a table that is not contiguous (a slice of a wider one) is permuted the same
    wide = np.concatenate([table, table], axis=2)[:, :, :4]
    assert np.array_equal(_sorted_rows(cid, wide).table, table[order])
    empty = _sorted_rows(np.zeros(0, np.int64), np.zeros((0, K, 4), np.uint32))
    assert empty.table.shape == (0, K, 4) and len(empty.cid) == 0


def test_fixed_point_scales_each_channel_by_its_largest_magnitude():
    P = np.array([[1.0, -8.0, 0.0, 2.0], [-4.0, 2.0, 0.0, np.nextafter(2.0, 0)], [0.5, 0.0, 0.0, -1.0]])
    q, scale = fixed_point(P)
    assert np.array_equal(scale, [2.0 ** 30 / 4, 2.0 ** 30 / 8, 1.0, 2.0 ** 30 / 2])  # an all-zero channel: 1
    assert np.array_equal(q, np.rint(P * scale).astype(np.int32))
    assert np.abs(q).max(axis=0).tolist() == [2 ** 30, 2 ** 30, 0, 2 ** 30]
    q0, s0 = fixed_point(np.zeros((0, 3)))
    assert q0.shape == (0, 3) and np.array_equal(s0, [1.0, 1.0, 1.0])


def test_fixed_to_float_joins_the_two_words_as_twos_complement():
    """The accumulators' (lo, hi) uint32 words back to the signed 64-bit sums, over the scale: values past
    32 bits, negative sums (hi all ones), zero; the same as the shift-and-or reference."""
    from detp_bake.gpu.prep import fixed_to_float

    want = np.array([[0, 1, -1], [2 ** 40 + 7, -(2 ** 40) - 3, 2 ** 62], [-(2 ** 63), 123456789, -5]], np.int64)
    words = want.view(np.uint64)
    pairs = np.stack([(words & 0xFFFFFFFF).astype(np.uint32), (words >> 32).astype(np.uint32)], axis=-1)
    scale = np.array([2.0, 4.0, 0.5])
    got = fixed_to_float(pairs.reshape(-1), 3, 3, scale)
    assert np.array_equal(got, want.astype(np.float64) / scale)
