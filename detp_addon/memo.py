# SPDX-License-Identifier: GPL-3.0-or-later
"""The one cache of derived data a bake keeps between photon batches, under one byte budget.

A bake calls its estimators once per batch with the same discs, so what they derive from the discs alone
(the end-point gather's grids, the plane index, the compute walk's grid tables, a Dask worker's tracer and
targets) is kept here, keyed by a digest of its inputs (``cache_keys``). Every user takes a ``Space`` (a
name of its own within the keys) of the process-wide ``MEMO``; all spaces share one budget
(``BakeSettings.cache_mb``, set by the bake that runs: ``MEMO.resize``; the extension takes it from
the preference Bake Memory, capped at 2 GB: operators/bake_job.cache_mb_for), and the least recently used entry
goes first, whichever space it is in. An entry larger than the whole budget is not kept (it is rebuilt,
the bake still right). Thread-safe (a Dask worker's threads share it).
"""
from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict

import numpy as np

__all__ = ["Memo", "Space", "MEMO", "DEFAULT_BUDGET", "cached"]

DEFAULT_BUDGET = 2 << 30  # bytes; BakeSettings.cache_mb's default


class Memo:
    def __init__(self, budget: int = DEFAULT_BUDGET):
        self.budget = int(budget)
        self._items: OrderedDict = OrderedDict()  # (space, key) -> (value, nbytes)
        self._bytes = 0
        self._lock = threading.Lock()
        self.evictions = 0

    def space(self, name: str) -> "Space":
        return Space(self, name)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get(self, space, key):
        with self._lock:
            hit = self._items.get((space, key))
            if hit is None:
                return None
            self._items.move_to_end((space, key))
            return hit[0]

    def put(self, space, key, value, nbytes: int):
        """Keep ``value`` (``nbytes`` of memory) under ``key``, making room oldest first; returns ``value``."""
        nbytes = int(nbytes)
        with self._lock:
            old = self._items.pop((space, key), None)
            if old is not None:
                self._bytes -= old[1]
            if nbytes > self.budget:
                return value
            self._evict(self.budget - nbytes)
            self._items[(space, key)] = (value, nbytes)
            self._bytes += nbytes
        return value

    def _evict(self, room):
        while self._items and self._bytes > room:
            _, (_, b) = self._items.popitem(last=False)
            self._bytes -= b
            self.evictions += 1

    def resize(self, budget: int):
        with self._lock:
            self.budget = int(budget)
            self._evict(self.budget)

    def clear(self, space: str | None = None):
        with self._lock:
            for k in [k for k in self._items if space is None or k[0] == space]:
                self._bytes -= self._items.pop(k)[1]

    def count(self, space: str | None = None) -> int:
        with self._lock:
            return sum(1 for k in self._items if space is None or k[0] == space)


class Space:
    """One user's keys in a Memo: ``get(key)``, ``put(key, value, nbytes)``, ``clear()``."""

    def __init__(self, memo: Memo, name: str):
        self.memo, self.name = memo, name

    def get(self, key):
        return self.memo.get(self.name, key)

    def put(self, key, value, nbytes):
        return self.memo.put(self.name, key, value, nbytes)

    def clear(self):
        self.memo.clear(self.name)

    def __len__(self):
        return self.memo.count(self.name)


MEMO = Memo()


def _is_record(value):
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _arrays_in(value):
    if isinstance(value, np.ndarray):
        yield value
    elif isinstance(value, (tuple, list)):
        for v in value:
            yield from _arrays_in(v)
    elif _is_record(value):
        for f in dataclasses.fields(value):
            yield from _arrays_in(getattr(value, f.name))


def _copied(value):
    if isinstance(value, np.ndarray):
        return value.copy()
    if _is_record(value):
        return dataclasses.replace(value, **{f.name: _copied(getattr(value, f.name))
                                             for f in dataclasses.fields(value) if f.init})
    if isinstance(value, tuple):
        return tuple(_copied(v) for v in value)
    if isinstance(value, list):
        return [_copied(v) for v in value]
    return value


def cached(space: Space, key: str, make):
    """``make()``'s value (arrays, or tuples, lists and dataclasses of them and of immutable values) kept in
    ``space`` under ``key``: a bake's set-up that reads only the scene and the discs (coincident pairs, the clipping), computed
    once for a scene baked again. Each call gets its own copy of the arrays (the kept ones are never handed
    out, so a caller writing into what it got changes no later bake). A value over ``SHARE`` of the budget is
    not kept (a lightmap's million texels, or its pieces, each baked once: they would push out what the
    estimators reuse between batches)."""
    hit = space.get(key)
    if hit is None:
        hit = make()
        nbytes = sum(a.nbytes for a in _arrays_in(hit))
        if nbytes <= SHARE * space.memo.budget:
            space.put(key, _copied(hit), nbytes)
        return hit
    return _copied(hit)


SHARE = 1 / 8  # cached: the largest value kept, as a share of the budget
