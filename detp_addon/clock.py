# SPDX-License-Identifier: GPL-3.0-or-later
"""One clock: seconds (and counts) by name, summed.

``Clock`` is a dict of name -> number, so whatever reads a timings dict (the bake's report, its JSON, the
benchmarks) reads a clock as it is, and a plain dict handed in as a sink (``timings={}``, as the GPU
backend's callers do) takes the same entries through ``add``. What keeps time:

- ``bake.bake``: each stage's wall time (``timed``, ``section``), under the report's ``timings`` keys;
- the photon-batch runners (``bake.LocalBatches``, ``distributed.ClusterBatches``): their ``stats``, the
  batches' tracing and estimating seconds (``BatchFlux.trace_s``, ``estimate_s``) and segments, summed;
- the GPU backend (``gpu/compute.py``, ``gpu/gather.py``): per-phase seconds and counters, into the
  ``timings`` sink it is given (a new Clock where none is).

Times are ``time.perf_counter`` differences; no value a bake computes depends on them.
"""
from __future__ import annotations

import time
from contextlib import contextmanager

__all__ = ["Clock", "add"]


def add(sink: dict, name: str, amount):
    """sink[name] += amount (from 0 where absent), on a Clock or a plain dict; returns ``amount``."""
    sink[name] = sink.get(name, 0) + amount
    return amount


class Clock(dict):
    """Seconds and counts by name (a dict: ``clock[name]``), each a sum of what was added under it."""

    def add(self, name: str, amount):
        """Add ``amount`` (seconds, or a count) under ``name``; returns it."""
        return add(self, name, amount)

    def timed(self, name: str, fn, *args, **kwargs):
        """fn(*args, **kwargs), its wall time added under ``name``."""
        with self.section(name):
            return fn(*args, **kwargs)

    @contextmanager
    def section(self, name: str):
        """The wall time of the ``with`` block added under ``name`` (also when it raises)."""
        t = time.perf_counter()
        try:
            yield self
        finally:
            self.add(name, time.perf_counter() - t)

    def merge(self, other) -> "Clock":
        """Add every entry of ``other`` (a Clock or a dict of numbers) to this one; returns self."""
        for name, amount in other.items():
            self.add(name, amount)
        return self
