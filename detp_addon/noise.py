# SPDX-License-Identifier: GPL-3.0-or-later
"""The bake's error estimate from its noise: the expected relative RMSE, and the QMC photons' noise factor."""
from __future__ import annotations

import numpy as np

__all__ = ["expected_error", "noise_scale"]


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
