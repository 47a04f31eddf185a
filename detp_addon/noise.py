# SPDX-License-Identifier: GPL-3.0-or-later
"""The bake's error estimate from its noise: the expected relative RMSE, the QMC photons' noise factor, and
the two-seed measurement it is checked against (tests/test_noise.py, bench/noise_check.py).

The estimate's parts (docs/method.md, "The error estimate"):

- photons: sum of squared powers per disc (the independent-photon variance), times one factor for all discs
  measured from the difference of the even and the odd batches (``noise_scale``; QMC photons only);
- direct light by shadow rays: the variance direct.direct_light returns (per disc a collapsed-strata shape,
  scaled to the level an independent second sampling of a subset of the discs measures).
"""
from __future__ import annotations

import numpy as np

__all__ = ["expected_error", "noise_scale", "two_seed_noise", "pooled_noise"]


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
