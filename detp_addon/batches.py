# SPDX-License-Identifier: GPL-3.0-or-later
"""The core of a bake: photon batches -> disc flux accumulators, and their deterministic sum.

A bake's photons are split into batches (``PhotonPlan``). Batch i is traced alone from (seed, stream, i)
(``PhotonTracer.trace_batch``) and estimated at every disc of the bake (``Targets``) by a flux backend
(``backends.py``): ``batch_flux`` is that one pure step, (tracer, targets, backend, plan, i) ->
``BatchFlux``. Batches add, and ``FluxSum`` / ``combine`` / ``tree_sum`` add them in one fixed tree shape,
so the in-process bake and a cluster's tree reduction give the same bits.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import sampling as S
from .clock import Clock
from .inputs import Targets

__all__ = ["PhotonPlan", "Targets", "BatchFlux", "batch_flux", "combine", "tree_sum",
           "FluxSum"]


@dataclass(frozen=True)
class PhotonPlan:
    """``n_photons`` photons in batches of at most ``batch_size``, split over the emitters by ``weights``.

    Batch sizes and per-emitter counts are those ``PhotonTracer.batches()`` has always used: the photon count
    split evenly over ``n_batches`` batches, each batch's split over the emitters by the weights (largest
    remainder). An emitter's photons each carry its power over its total count (``totals``), so any split is
    unbiased; an emitter of weight 0 emits nothing. ``stream`` picks an independent random stream.
    """

    n_photons: int
    batch_size: int
    stream: int
    weights: tuple  # per emitter

    def __post_init__(self):
        if int(self.n_photons) <= 0:
            raise ValueError(f"a photon plan needs > 0 photons, not {self.n_photons}")
        if int(self.batch_size) <= 0:
            raise ValueError(f"a photon plan needs a batch size > 0, not {self.batch_size}")
        w = np.asarray(self.weights, dtype=np.float64)
        if w.ndim != 1 or not len(w) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"photon weights must be >= 0, finite and not all 0, not {self.weights!r}")

    @property
    def n_batches(self) -> int:
        return max(1, -(-int(self.n_photons) // int(self.batch_size)))

    @cached_property
    def sizes(self) -> np.ndarray:
        """(n_batches,) photons per batch."""
        return S.allocate(int(self.n_photons), np.ones(self.n_batches))

    @cached_property
    def per_batch(self) -> np.ndarray:
        """(n_batches, E) photons per batch and emitter."""
        w = np.asarray(self.weights, dtype=np.float64)
        return np.array([S.allocate(int(k), w) for k in self.sizes]).reshape(self.n_batches, len(w))

    @cached_property
    def totals(self) -> np.ndarray:
        """(E,) photons per emitter over the whole plan."""
        return self.per_batch.sum(axis=0)

    @cached_property
    def _starts(self) -> np.ndarray:
        return np.concatenate([np.zeros((1, len(self.weights)), np.int64), np.cumsum(self.per_batch, axis=0)])

    def counts(self, i: int) -> np.ndarray:
        """(E,) photons of batch i per emitter."""
        return self.per_batch[self._index(i)]

    def offsets(self, i: int) -> np.ndarray:
        """(E,) each emitter's QMC sequence index where batch i starts: its photons in batches 0..i-1."""
        return self._starts[self._index(i)]

    def seed_sequence(self, seed: int, i: int) -> np.random.SeedSequence:
        """Batch i's random stream: the i-th child of SeedSequence([seed, stream]) (what spawn() gives)."""
        return np.random.SeedSequence([int(seed), int(self.stream)], spawn_key=(self._index(i),))

    def _index(self, i) -> int:
        i = int(i)
        if not 0 <= i < self.n_batches:
            raise IndexError(f"batch {i} of a plan of {self.n_batches}")
        return i


@dataclass
class BatchFlux:
    """What one batch (or a sum of batches) adds to the bake.

    ``acc`` (M, 4): flux RGB and the sum of squared channel-mean powers of the crossings per disc.
    ``alt`` (M,): the channel-mean flux with the sign of each batch's parity (+ even, - odd): the even
    batches' sum minus the odd ones', from which the QMC noise is measured (bake.py, noise_scale).
    ``sq`` (M,) or None: the sum over batches of each batch's squared channel-mean flux (asked for by the
    open-ended pass, whose runs are one batch each).
    """

    acc: np.ndarray
    emitted: np.ndarray  # (3,) power the batch's photons left the lights with
    photons: int
    segments: int
    alt: np.ndarray
    sq: np.ndarray | None = None
    batches: int = 1
    trace_s: float = 0.0
    estimate_s: float = 0.0

    def __post_init__(self):
        self.acc = np.asarray(self.acc, dtype=np.float64)


def batch_flux(tracer, targets: Targets, backend, plan: PhotonPlan, i: int, *, squares: bool = False) -> BatchFlux:
    """Trace batch ``i`` of ``plan`` and estimate it at ``targets`` with ``backend``.

    Pure: the tracer, the targets and the plan are read, never changed (a backend may keep GPU buffers, or
    switch to its fallback, inside itself). ``squares``: fill ``BatchFlux.sq``.
    """
    t0 = time.perf_counter()
    seg, emitted = tracer.trace_batch(plan, i, drop_direct=True)  # (the shadow-rayed lights' first ones: direct.py)
    t1 = time.perf_counter()
    n_seg = len(seg) + seg.dropped
    # The power's channels and the square of its scalar (the channels' mean, as power.mean(axis=1), from
    # columns: a reduction along axis 1 of an (N, 3) array costs several times as much)
    pw = seg.power
    P = np.empty((len(pw), pw.shape[1] + 1))
    P[:, :-1] = pw
    scalar = pw[:, 0].copy()
    for k in range(1, pw.shape[1]):
        scalar += pw[:, k]
    scalar /= pw.shape[1]
    P[:, -1] = scalar * scalar
    # Each segment's end face: a crossing past its end counts only for discs in that face's plane (the CPU
    # backend; estimate.disc_flux). A tracer or Segments without them: every crossing in the tolerance.
    faces = getattr(tracer, "faces", None) if getattr(seg, "end_face", None) is not None else None
    ends = {} if faces is None else {"end_face": seg.end_face, "faces": faces}
    acc = backend.flux(seg.origins, seg.directions, seg.lengths, P, targets, **ends)
    fm = acc[:, :3].mean(axis=1)
    t2 = time.perf_counter()
    return BatchFlux(acc, np.asarray(emitted, np.float64), int(plan.sizes[int(i)]), n_seg,
                     fm if int(i) % 2 == 0 else -fm, fm * fm if squares else None, 1, t1 - t0, t2 - t1)


def batch_clock() -> Clock:
    """A runner's ``stats``: the seconds its batches spent tracing and estimating, and their segments."""
    return Clock(trace_s=0.0, estimate_s=0.0, segments=0)


def add_batch(stats: Clock, result: BatchFlux):
    """Add what ``result`` cost (``trace_s``, ``estimate_s``, ``segments``) to a runner's ``stats``."""
    stats.add("trace_s", result.trace_s)
    stats.add("estimate_s", result.estimate_s)
    stats.add("segments", result.segments)


def combine(a: BatchFlux, b: BatchFlux) -> BatchFlux:
    """a + b, a new BatchFlux (neither is changed). Addition of floats is commutative, so combine(a, b) and
    combine(b, a) are the same bits; it is not associative, hence the fixed tree of FluxSum / tree_sum."""
    if a.acc.shape != b.acc.shape:
        raise ValueError(f"cannot add batch fluxes of {a.acc.shape} and {b.acc.shape}")
    if (a.sq is None) != (b.sq is None):
        raise ValueError("cannot add a batch flux with squares to one without")
    return BatchFlux(a.acc + b.acc, a.emitted + b.emitted, a.photons + b.photons, a.segments + b.segments,
                     a.alt + b.alt, None if a.sq is None else a.sq + b.sq, a.batches + b.batches,
                     a.trace_s + b.trace_s, a.estimate_s + b.estimate_s)


def tree_sum(results: list):
    """The sum of ``results`` in the fixed tree: at each level adjacent pairs (0, 1), (2, 3), ... are added
    and an odd last one is carried up unchanged, e.g. ((b0 + b1) + (b2 + b3)) + b4. A cluster's tree
    reduction does exactly these additions level by level; ``FluxSum`` does them streaming."""
    level = list(results)
    if not level:
        raise ValueError("nothing to add")
    while len(level) > 1:
        nxt = [combine(level[k], level[k + 1]) for k in range(0, len(level) - 1, 2)]
        if len(level) % 2:
            nxt.append(level[-1])
        level = nxt
    return level[0]


@dataclass
class FluxSum:
    """``tree_sum`` of batches added one by one, in order, keeping O(log n) partial sums.

    The partials are the complete aligned blocks of 2^k batches (a binary counter); at the end they are
    added right to left (the smallest first), which is the tree's shape: a block left over at one level is
    carried up until it meets its left neighbour.
    """

    _stack: list = field(default_factory=list)  # [(block size, partial sum)], sizes strictly decreasing
    n: int = 0

    def add(self, i: int, result: BatchFlux, size: int = 1) -> None:
        """Add batch ``i``; or, with ``size`` (a power of two) > 1, the block of batches i .. i + size - 1
        already summed as ``tree_sum`` sums them (a cluster's reduction of an aligned block: i a multiple
        of size). Batches and blocks come in order."""
        i, size = int(i), int(size)
        if i != self.n:
            raise ValueError(f"FluxSum takes batches in order: expected {self.n}, got {i}")
        if size < 1 or size & (size - 1) or i % size:
            raise ValueError(f"a block of {size} batches at {i}: the size must be a power of two dividing i")
        # i is a multiple of size, so every partial on the stack covers at least size batches.
        self.n += size
        part = result
        while self._stack and self._stack[-1][0] == size:
            _, left = self._stack.pop()
            size, part = 2 * size, combine(left, part)
        self._stack.append((size, part))

    def total(self) -> BatchFlux:
        if not self._stack:
            raise ValueError("nothing to add")
        part = self._stack[-1][1]
        for _, left in reversed(self._stack[:-1]):
            part = combine(left, part)
        return part
