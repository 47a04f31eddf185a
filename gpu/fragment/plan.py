# SPDX-License-Identifier: GPL-3.0-or-later
"""The sizes of one fragment-mode run, fixed before any GL work, and the phase clock.

``Plan.make(limits, prep, **tuning)`` takes the context's limits, the prepared
rays and discs and the tuning parameters of ``run`` and gives every width,
count and shader variant the other pieces use; a request the context cannot
hold raises ``GPUUnavailable`` with the reason. ``PhaseClock`` adds per-phase
seconds and counters to the caller's ``timings`` sink (``detp_addon/clock.py``).
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np

from ...detp_addon.clock import add
from ..context import GPUUnavailable


MAX_FACTOR = 64  # the largest pyramid factor the plan raises reduce_factor to (a loop of 64 fetches per texel)


def pow2ceil(n):
    return 1 << max(0, int(n - 1).bit_length())


def levels(n, f, clamp):
    """Reductions of the counting pyramid along an axis of n texels, ``f`` per step (x: min(f, w))."""
    k = 0
    while n > 1:
        n = (n + (min(f, n) if clamp else f) - 1) // (min(f, n) if clamp else f)
        k += 1
    return k


def side(limits):
    """The largest power of two within the context's texture size and viewport."""
    s = min(int(limits.max_texture_size), int(limits.max_viewport))
    if s < 1:
        raise GPUUnavailable("the context reports no texture size")
    return 1 << (s.bit_length() - 1)


def capacity(limits, data_width, list_width):
    """Rays (or discs) one engine run holds: a data or list texture's width times its rows."""
    s = side(limits)
    return min(pow2ceil(int(data_width)), pow2ceil(int(list_width)), s) * s


def chord_count(clip):
    """Clip chords per disc: 0 (no clip), or K of an (M, 4) or (M, K, 4) array."""
    if clip is None:
        return 0
    return 1 if np.ndim(clip) == 2 else int(np.shape(clip)[1])


def subset(prep, rays, discs):
    """``prep`` with only the rays and discs of the slices given (same frame)."""
    sub = copy.copy(prep)
    for name in ("o", "d", "t_lo", "t_end", "P", "keep"):
        setattr(sub, name, getattr(prep, name)[rays])
    for name in ("c", "n", "r", "reach", "clip"):
        a = getattr(prep, name)
        setattr(sub, name, None if a is None else a[discs])
    sub.N, sub.M = len(sub.o), len(sub.c)
    return sub


@dataclass(frozen=True)
class Plan:
    """Every size and variant of one run (one page of rays and discs)."""

    DW: int                  # data textures' width (rays and discs: one texel each), a power of two
    LW: int                  # list textures' largest width, a power of two
    TILE: int                # llvmpipe's tile: the leaf kernel's target is at most one tile wide
    rows_per_pass: int       # most rows of one ray-disc draw
    rays_per_slice: int
    min_rays_per_slice: int
    leaf_size: int
    max_depth: int
    partial_splits: bool
    factor: int              # the counting pyramid's reduction per step (a power of two; reduce_factor, raised
                             # where the prefix pass's 4 samplers per level pass the texture units)
    NL: int                  # pyramid levels per axis (base included) of the largest list
    G: int                   # power groups (4 channels each)
    dpf: int                 # discs per fragment of the leaf kernel
    reach: bool              # the bake has per-disc reach
    nclip: int               # clip chords per disc (0: none)
    local_energy: bool       # a leaf's local ray copies carry the rays' power
    glsl_version: str        # "400 core" or "330 core"

    @property
    def clip(self):
        return self.nclip > 0

    @property
    def n_local(self):
        """Textures of a leaf's local ray copies: origin, direction and (with local_energy) G powers."""
        return 2 + (self.G if self.local_energy else 0)

    @classmethod
    def make(cls, limits, prep, *, data_width, list_width, rays_per_slice, rows_per_pass, discs_per_fragment,
             leaf_size, max_depth, reduce_factor, partial_splits=False):
        # Every texture and viewport within the context's limits: widths and the row counts (checked by
        # run(), which pages rays and discs past them) at most the largest power of two they allow.
        s = side(limits)
        DW = min(pow2ceil(int(data_width)), s)
        LW = min(pow2ceil(int(list_width)), s)
        rays_per_slice = int(rays_per_slice)
        draw_buffers = int(limits.max_draw_buffers)
        factor = pow2ceil(max(2, int(reduce_factor)))
        # Pyramid levels per axis (base included) of the largest list, for the prefix pass's samplers: 4 per
        # level. Where the units are too few (16, GL 3.3's minimum, against 5 levels of the defaults), a
        # larger factor (fewer levels; the counts are exact whatever the factor) up to MAX_FACTOR.
        rows = math.ceil(max(prep.N, prep.M, 1) / LW)
        units = int(limits.max_texture_units)

        def n_levels(f):
            return max(levels(LW, f, True), levels(rows, f, False)) + 1

        def too_many(nl):  # GLSL 3.30 shaders index 16 samplers per array (sampler_index.glsl)
            return 4 * nl > units or (2 * nl > 16 and limits.gl_version < 400)

        NL = n_levels(factor)
        while too_many(NL) and factor < MAX_FACTOR:
            factor *= 2
            NL = n_levels(factor)
        if 4 * NL > units:
            raise GPUUnavailable(f"the prefix pass needs {4 * NL} texture units ({NL} pyramid levels "
                                 f"per axis with a pyramid factor of {factor}), the context has {units}: raise "
                                 "list_width or reduce_factor")
        if 2 * NL > 16 and limits.gl_version < 400:
            raise GPUUnavailable(f"the prefix pass indexes {2 * NL} samplers per array; GLSL 3.30 shaders "
                                 "handle 16 (sampler_index.glsl): raise list_width or reduce_factor")
        nclip = chord_count(prep.clip)
        G = (prep.C + 3) // 4
        # Discs per fragment: each ray the kernel reads is tested against this many discs (outputs: one per
        # disc and power group, within the draw-buffer limit).
        dpf = max(1, min(int(discs_per_fragment), draw_buffers // G,
                         # the scatter reads G * dpf partial textures in its vertex shader
                         (int(limits.max_vertex_texture_units) - 1) // G))
        need = {"draw buffers (power groups of the scatter, the disc split's 4 outputs)": (max(G, 4),
                                                                                          draw_buffers),
                "vertex texture units (the scatter)": (1 + G * dpf, int(limits.max_vertex_texture_units)),
                "texture units (the ray-disc kernel)": (7 + G + (nclip > 1), units)}
        for what, (n, have) in need.items():
            if n > have:
                raise GPUUnavailable(f"the fragment mode needs {n} {what} for {prep.C} power channels; the "
                                     f"context has {have}")
        return cls(
            DW=DW, LW=LW, TILE=min(64, s), rows_per_pass=min(pow2ceil(max(int(rows_per_pass), 1)), s),
            rays_per_slice=rays_per_slice, min_rays_per_slice=max(1, min(16, rays_per_slice)),
            leaf_size=int(leaf_size), max_depth=int(max_depth), partial_splits=bool(partial_splits),
            factor=factor, NL=NL, G=G, dpf=dpf, reach=prep.reach is not None, nclip=nclip,
            # A leaf's local ray copies carry the rays' power too where the split's gather has outputs for
            # it (index, origin, direction + G powers <= 8 draw buffers): the kernel then reads the power
            # of a crossing ray at the ray's own texel, not through the ray list (1.7x faster on llvmpipe).
            local_energy=3 + G <= draw_buffers,
            glsl_version=limits.glsl_version)


class PhaseClock:
    """Per-phase seconds and counters into ``stats`` (a ``detp_addon.clock.Clock`` or a dict, through its
    ``add``); with ``profile`` each phase ends with ``ctx.finish()``."""

    def __init__(self, ctx, stats, profile):
        self.ctx, self.stats, self.profile = ctx, stats, bool(profile)

    def timed(self, phase, t0):
        if self.profile:
            self.ctx.finish()
        add(self.stats, phase, time.perf_counter() - t0)

    def add(self, key, n=1):
        add(self.stats, key, n)
