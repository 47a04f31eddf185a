# SPDX-License-Identifier: GPL-3.0-or-later
"""Every numeric setting's allowed range, written once, and the one check against it.

The command line (operators/cli.py: each option before the file is opened), the operator
(operators/bake_job.prepare) and the engine's API (BakeSettings.validate, which ``bake()`` calls first)
all check through ``check`` / ``check_all``; operators/properties.py takes its hard ``min`` / ``max`` from
the same table, so a value the check lets through is never clamped by a property on its way to the bake.
Out of range is a SettingsError naming the setting and its range; nothing is clamped here.

The bounds: counts are 32-bit (a Blender IntProperty holds no more); ``max_bounces`` stops at Cycles'
own limit (1024); lengths, times and scales are finite (``inf`` / ``nan`` are refused: an infinite radius
lost the indirect light with a page of overflow warnings, issue 24); a lightmap is 8 to 65,536 texels a
side (the memory estimate, operators/lightmap.check_memory, refuses what does not fit long before that).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from .errors import SettingsError

__all__ = ["INT_MAX", "Range", "RANGES", "check", "check_all"]

INT_MAX = 2 ** 31 - 1  # a Blender IntProperty's (and a C int's) largest value


@dataclass(frozen=True)
class Range:
    kind: type  # int or float
    lo: float
    hi: float
    zero: str = ""  # what 0 means where it is a switch ("0 = automatic")

    def describe(self) -> str:
        def num(x):
            return f"{int(x):,}" if self.kind is int or float(x).is_integer() else f"{x:g}"

        what = "an integer" if self.kind is int else "a number"
        s = f"{what} from {num(self.lo)} to {num(self.hi)}"
        return f"{s} ({self.zero})" if self.zero else s


RANGES: dict[str, Range] = {
    # The bake (BakeSettings' fields; scene.detp's properties of the same name).
    "photons": Range(int, 1, INT_MAX),
    "max_bounces": Range(int, 0, 1024),
    "radius": Range(float, 0.0, 1e6, "0 = automatic"),
    "radius_scale": Range(float, 0.0, 100.0, "0 = from the photon count"),
    "direct_samples": Range(int, 0, 1_000_000, "0 = automatic"),
    "seed": Range(int, 0, INT_MAX),
    "quality": Range(float, 0.0, 1.0, "0 = off"),
    "time_budget": Range(float, 0.0, 1e7, "seconds; 0 = off"),
    "cluster_workers": Range(int, 0, 4096, "0 = in this process"),
    "denoise_strength": Range(float, 0.05, 4.0, "the filter's reach; 1 = twice the disc radius"),
    "cache_mb": Range(int, 0, 1 << 24, "MB kept between photon batches; 0 = nothing"),
    "batch_size": Range(int, 1, INT_MAX),
    "max_photons": Range(int, 1, INT_MAX),
    "pilot_photons": Range(int, 1, INT_MAX),
    # The lightmap target (scene.detp only).
    "resolution": Range(int, 8, 65_536),
    "texels_per_meter": Range(float, 0.0, 1e6, "0 = use the resolution"),
    "margin": Range(int, 0, 4096),
}


def check(name: str, value, label: str | None = None):
    """``value`` if it lies in RANGES[name] (an int for an integer setting), else a SettingsError naming
    ``label`` (default: the setting's name) and the range. Booleans and strings are refused, not read as
    numbers; an integer setting takes a float only if it is a whole number (1e6 photons)."""
    r = RANGES[name]
    label = label or name
    bad = SettingsError(f"{label} must be {r.describe()}, not {value!r}")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise bad
    v = float(value)
    if not math.isfinite(v) or not r.lo <= v <= r.hi:
        raise bad
    if r.kind is int:
        if not v.is_integer():
            raise bad
        return int(value)
    return v


def check_all(values: dict, labels: dict | None = None) -> dict:
    """``check`` every ``name: value`` of ``values`` whose name has a range; the checked values."""
    labels = labels or {}
    return {k: check(k, v, labels.get(k)) for k, v in values.items() if k in RANGES}
