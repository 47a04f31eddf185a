# SPDX-License-Identifier: GPL-3.0-or-later
"""Textures of the fragment mode: the pool, the node lists, and the rays' and discs' data.

``TexturePool`` makes textures and framebuffers and takes textures back for
reuse (keyed by size, components and type); it owns everything it made and
releases it all in ``release``. ``NodeList`` is a node's list of ray or disc
indices (an R32I texture; a leaf's rays also their local copies).
``SceneTextures.upload`` puts a page's rays and discs in RGBA32F textures
(one texel per ray or disc, ``plan.DW`` wide) and makes the result texture.
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from .plan import pow2ceil


class NodeList:
    __slots__ = ("tex", "n", "w", "h", "rays")

    def __init__(self, tex, n, w, h, rays=None):
        self.tex, self.n, self.w, self.h = tex, n, w, h
        self.rays = rays  # a leaf's ray list: its rays' (origin, direction[, power]) copies in list order, or None

    def textures(self):
        return [self.tex] + list(self.rays or ())


class TexturePool:
    def __init__(self, ctx, moderngl):
        self.ctx, self.mgl = ctx, moderngl
        self._free = defaultdict(list)
        self._fbos = {}
        self._owned = []

    @property
    def textures_made(self):
        return len(self._owned)

    @property
    def framebuffers_made(self):
        return len(self._fbos)

    def tex(self, w, h, comps, dtype, data=None):
        """A (w x h) texture, NEAREST, no repeat: a free one of that shape, or (always with ``data``) a new one."""
        key = (w, h, comps, dtype)
        if data is None and self._free[key]:
            return self._free[key].pop()
        t = self.ctx.texture((w, h), comps, data, dtype=dtype)
        t.filter = (self.mgl.NEAREST, self.mgl.NEAREST)
        t.repeat_x = t.repeat_y = False
        self._owned.append(t)
        return t

    def put(self, *texs):
        """Give textures back for reuse (None is ignored)."""
        for t in texs:
            if t is not None:
                self._free[(t.width, t.height, t.components, t.dtype)].append(t)

    def fbo(self, *texs):
        """The framebuffer with ``texs`` as colour attachments (one per combination, kept)."""
        key = tuple(t.glo for t in texs)
        f = self._fbos.get(key)
        if f is None:
            f = self.ctx.framebuffer(color_attachments=list(texs))
            self._fbos[key] = f
        return f

    def upload(self, rows, comps, width):
        """A (width x h) texture holding rows (n x comps float32) in row-major order."""
        n = len(rows)
        h = max(1, math.ceil(n / width))
        buf = np.zeros((h * width, comps), np.float32)
        buf[:n] = rows
        return self.tex(width, h, comps, "f4", buf.tobytes())

    def new_list(self, indices, max_width):
        """A NodeList of ``indices``, at most ``max_width`` (a power of two) wide."""
        n = len(indices)
        w = min(max_width, pow2ceil(max(n, 1)))
        h = max(1, math.ceil(n / w))
        buf = np.zeros(w * h, np.int32)
        buf[:n] = indices
        return NodeList(self.tex(w, h, 1, "i4", buf.tobytes()), n, w, h)

    def release(self):
        for f in self._fbos.values():
            f.release()
        for t in self._owned:
            t.release()
        self._fbos.clear()
        self._owned.clear()
        self._free.clear()


class SceneTextures:
    """A page's rays and discs on the GPU (inputs of every kernel) and the result (the scatter's target).

    ray_o: entry point + t_end; ray_d: direction + t_lo; energy: G textures of 4 power channels;
    disc_c: centre + reach (0 without); disc_n: normal + radius; disc_u: the first clip chord (with clip);
    disc_more: the other chords, nclip - 1 texels per disc in disc order (with nclip > 1); result: G
    textures of the per-disc flux, additively blended into through result_fbo.
    """

    def __init__(self, pool, prep, plan):
        p, G, DW = prep, plan.G, plan.DW
        self.ray_o = pool.upload(np.concatenate([p.o, p.t_end[:, None]], axis=1), 4, DW)
        self.ray_d = pool.upload(np.concatenate([p.d, p.t_lo[:, None]], axis=1), 4, DW)
        P32 = np.zeros((p.N, 4 * G), np.float32)
        P32[:, :p.C] = p.P
        self.energy = [pool.upload(P32[:, 4 * g:4 * g + 4], 4, DW) for g in range(G)]
        reach = np.zeros((p.M, 1), np.float32) if p.reach is None else p.reach.astype(np.float32)[:, None]
        self.disc_c = pool.upload(np.concatenate([p.c, reach], axis=1), 4, DW)
        self.disc_u = self.disc_more = None
        if plan.clip:
            chords = np.asarray(p.clip, np.float32).reshape(p.M, plan.nclip, 4)
            self.disc_u = pool.upload(chords[:, 0], 4, DW)
            if plan.nclip > 1:
                self.disc_more = pool.upload(chords[:, 1:].reshape(-1, 4), 4, DW)
        self.disc_n = pool.upload(np.concatenate([p.n, p.r[:, None]], axis=1), 4, DW)
        hM = max(1, math.ceil(p.M / DW))
        self.result = [pool.tex(DW, hM, 4, "f4", np.zeros(DW * hM * 4, np.float32).tobytes()) for _ in range(G)]
        self.result_fbo = pool.fbo(*self.result)
        self.M, self.C, self.G = p.M, p.C, G

    def read_result(self):
        """The (M, C) float64 flux summed into the result textures."""
        out = np.zeros((self.M, 4 * self.G))
        for g in range(self.G):
            a = np.frombuffer(self.result[g].read(), dtype=np.float32).reshape(-1, 4)
            out[:, 4 * g:4 * g + 4] = a[:self.M]
        return out[:, :self.C]
