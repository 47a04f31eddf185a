# SPDX-License-Identifier: GPL-3.0-or-later
"""From flux per disc to the quantities a bake writes.

- IRRADIANCE: E = flux / (pi r^2), W/m^2.
- LIGHTING:   E / pi, what Cycles' DIFFUSE bake writes with DIRECT + INDIRECT.
- COMBINED:   albedo * E / pi, the same with COLOR.
"""
from __future__ import annotations

import numpy as np

QUANTITIES = ("IRRADIANCE", "LIGHTING", "COMBINED")
UNITS = {"IRRADIANCE": "W/m^2", "LIGHTING": "W/m^2/sr (E/pi)", "COMBINED": "W/m^2/sr (albedo*E/pi)"}


def irradiance(flux, radii, area=None):
    """E = flux / area; the area is pi r^2 unless a clipped disc's area is given."""
    area = np.pi * np.asarray(radii, dtype=np.float64) ** 2 if area is None else np.asarray(area, dtype=np.float64)
    return np.divide(flux, area[:, None], out=np.zeros_like(flux, dtype=np.float64), where=area[:, None] > 0)


def from_flux(flux, radii, albedo, quantity, area=None):
    if quantity not in QUANTITIES:
        raise ValueError(f"unknown quantity {quantity!r}; expected one of {', '.join(QUANTITIES)}")
    E = irradiance(flux, radii, area)
    if quantity == "IRRADIANCE":
        return E
    if quantity == "LIGHTING":
        return E / np.pi
    return np.asarray(albedo, dtype=np.float64) * E / np.pi


def relative_noise(flux, flux_sq):
    """Per-disc relative standard error from the sums of power and power^2 (per channel)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.sqrt(flux_sq) / flux
    return np.where(flux > 0, rel, np.inf)
