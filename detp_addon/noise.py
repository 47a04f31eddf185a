# SPDX-License-Identifier: GPL-3.0-or-later
"""The bake's error estimate from its noise: the expected relative RMSE, the QMC photons' noise factor, and
the two-seed measurement it is checked against (tests/test_noise.py, bench/noise_check.py).

The estimate's parts (docs/method.md, "The error estimate"):

- photons: sum of squared powers per disc (the independent-photon variance), times one factor for all discs
  measured from the difference of the even and the odd batches (``noise_scale``; QMC photons only);
- direct light by shadow rays: the variance direct.direct_light returns (per disc a collapsed-strata shape,
  scaled to the level an independent second sampling of a subset of the discs measures);
- recentring of cut discs (clipping.recentre) moves a disc's value by a gradient fitted to its neighbours'
  noisy values: the photon variance of the moved discs is scaled by what the same recentring does to the
  difference of two independent halves of the estimate (``recentre_noise``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["expected_error", "noise_scale", "recentre_noise", "recentre_factor", "half_difference", "two_seed_noise",
           "pooled_noise"]


def expected_error(acc, area):
    """Expected relative RMSE of the bake from noise: RMS over discs of sigma(E) over the mean E.

    acc[:, :3] holds the flux, acc[:, 3] the sum of the squared (channel-mean) powers.
    """
    ok = area > 0
    if not ok.any():
        return float("nan")
    E = acc[ok, :3].mean(axis=1) / area[ok]
    sd = np.sqrt(acc[ok, 3]) / area[ok]
    m = E.mean()
    return float(np.sqrt(np.mean(sd * sd)) / m) if m > 0 else float("inf")


def noise_scale(var, sum_sq, area, min_discs=64):
    """QMC noise over the independent-photon noise, squared, from a measured per-disc variance ``var``.

    ``sum_sq`` is the sum of squared powers per disc (the variance of the flux if photons were
    independent). With QMC photons the true variance is lower; per disc the measurement is too noisy
    (one or a few degrees of freedom), so one factor for all discs is fitted, weighted as in
    expected_error(), and applied to sum_sq: the per-disc noise keeps the independent-photon shape at the
    measured overall level. Fewer than ``min_discs`` usable discs, or a factor over 1, give 1.
    """
    ok = (area > 0) & (sum_sq > 0)
    if ok.sum() < min_discs:
        return 1.0
    w = 1.0 / (area[ok] * area[ok])
    k2 = float((var[ok] * w).sum() / (sum_sq[ok] * w).sum())
    return min(max(k2, 0.0), 1.0)


def half_difference(h0, h1, n0=1, n1=1):
    """(M,) a zero-mean perturbation of the size of the estimate's noise, from the sums ``h0``, ``h1`` (M,) of
    two independent sets of n0 and n1 equal parts whose mean over all parts is the estimate (even and odd
    batches: n0 = n1 = 1, the halves summing to the estimate; a quality bake's even and odd runs): the
    difference of the two sets' means, scaled so its variance is the estimate's."""
    h0, h1 = np.asarray(h0, np.float64), np.asarray(h1, np.float64)
    if n0 == 1 and n1 == 1:  # halves of a sum: var(h0 - h1) = var(h0 + h1)
        return h0 - h1
    n = n0 + n1  # the mean of n runs has var v / n; the means' difference v (1/n0 + 1/n1)
    return (h0 / n0 - h1 / n1) * np.sqrt((1.0 / n) / (1.0 / n0 + 1.0 / n1))


def recentre_noise(recentre_fn, E, delta, min_discs=16):
    """(M,) factor on the photon variance of each disc from recentring: 1 for discs recentring leaves alone,
    and for the moved ones one factor fitted over them.

    ``recentre_fn(E)`` recentres (M, 1) values; ``E`` (M,) is the estimate, ``delta`` (M,) a perturbation of
    the size of its noise (``half_difference``: the difference of two independent halves, which the
    estimate's error is distributed like). Recentring is linear in E but for its clamps, so its effect on
    the noise is (R(E + delta) - R(E - delta)) / 2 against delta: the factor is the sum over the moved discs
    of the first squared over the sum of the second squared (the weighting of expected_error, in E), which
    the 2-ring gradient fit makes larger than 1 (+10-30% of variance on the bench's rooms). Fewer than
    ``min_discs`` moved discs, or no difference, give 1.
    """
    E = np.asarray(E, np.float64)[:, None]
    d = np.asarray(delta, np.float64)[:, None]
    R = recentre_fn(np.concatenate([E, E + d, E - d], axis=1))  # (its columns are recentred each on its own)
    return recentre_factor(E[:, 0], d[:, 0], R[:, 0], 0.5 * (R[:, 1] - R[:, 2]), min_discs)


def recentre_factor(E, delta, base, moved_delta, min_discs=16):
    """``recentre_noise`` from the recentred values: ``base`` R(E) and ``moved_delta`` (R(E + delta) -
    R(E - delta)) / 2, all (M,), for a caller that recentres them with its other columns in one call."""
    E, d = np.asarray(E, np.float64), np.asarray(delta, np.float64)
    moved = np.asarray(base) != E
    out = np.ones(len(E))
    den = float((d[moved] ** 2).sum())
    if moved.sum() < min_discs or den <= 0:
        return out
    out[moved] = float((np.asarray(moved_delta)[moved] ** 2).sum()) / den
    return out


def two_seed_noise(a, b, ok=None):
    """The noise of one bake measured from two bakes ``a`` and ``b`` (M,) that differ only in the seed: the
    RMS over discs of (a - b) / sqrt 2, over the mean of a and b; ``ok`` (M,) bool, the discs to count (those
    of area > 0, as expected_error() counts). It includes everything that varies with the seed, the
    recentring of cut discs too, and nothing of the bias."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if ok is not None:
        a, b = a[ok], b[ok]
    m = 0.5 * (a.mean() + b.mean())
    return float(np.sqrt(np.mean((a - b) ** 2) / 2.0) / m) if m > 0 else float("nan")


def pooled_noise(pairs, ok, centers, radii):
    """(noise, its relative standard error) from P >= 2 pairs of bakes [(a, b), ...] that differ only in the
    seed: the noise is two_seed_noise's, pooled (the root of the mean over the pairs of its square); the
    error says how far this measurement itself may be off.

    Discs within 2 r of each other share crossings, and a few discs can carry much of the sum, so the squared
    differences are summed per block of space (cubes of 4 x the median radius, wider than a disc's
    correlation reaches), and each block's variance is taken from its spread over the pairs (ddof 1): the
    blocks' sums are then independent, whatever their different levels. The noise is the square root of the
    mean square: half its relative error. NaN error with fewer than 8 blocks.
    """
    ok = np.asarray(ok, bool)
    if not ok.any():
        return float("nan"), float("nan")
    c = np.asarray(centers, np.float64)[ok]
    cell = 4.0 * float(np.median(np.asarray(radii, np.float64)[ok]))
    key = np.floor((c - c.min(axis=0)) / max(cell, 1e-300)).astype(np.int64)
    _, block = np.unique(key, axis=0, return_inverse=True)
    block = block.ravel()
    S, means = [], []
    for a, b in pairs:
        a, b = np.asarray(a, np.float64)[ok], np.asarray(b, np.float64)[ok]
        S.append(np.bincount(block, (a - b) ** 2) / 2.0)
        means.append(0.5 * (a.mean() + b.mean()))
    S = np.array(S)  # (P, blocks): sum over each block of (a - b)^2 / 2
    P, nb = S.shape
    m = float(np.mean(means))
    total = S.sum(axis=1).mean()  # sum over discs of the variance, pooled
    noise = float(np.sqrt(total / ok.sum()) / m) if m > 0 else float("nan")
    if P < 2 or nb < 8 or total <= 0:
        return noise, float("nan")
    var_total = S.var(axis=0, ddof=1).sum() / P
    return noise, float(0.5 * np.sqrt(var_total) / total)
