# SPDX-License-Identifier: GPL-3.0-or-later
"""The storage buffers and texel tables of one compute-shader call (compute.py's walk, gather.py's gather).

A *table* is an array of items of ``k`` RGBA32UI texels each (float data as its bits) in a 2D texture,
``table_width(k, ...)`` texels a row, read with ``texelFetch`` (``shaders/table.glsl``). The data a shader
reads at addresses that differ from lane to lane (a walk's cell listings, a gather's rows) go in tables:
llvmpipe fetches texels with straight-line gathers, where its storage-buffer loads take a branch per lane
and component (on the seed's 10^5 x 10^6 table the walk went from 4.8 to 3.5 s, the same bits).
"""
from __future__ import annotations

import numpy as np

from .context import GPUUnavailable

TABLE_WIDTH = 4096  # texels a table row, at most (a power of two: the shaders' divisions are shifts)


def table_width(k: int, max_texture_size: int) -> int:
    """Texels a row of a table of ``k`` texels an item: a multiple of k within TABLE_WIDTH and the limit."""
    return max(k, min(TABLE_WIDTH, int(max_texture_size)) // k * k)


def table_capacity(k: int, max_texture_size: int) -> int:
    """Items of ``k`` texels that one table within ``max_texture_size`` holds."""
    return table_width(k, max_texture_size) // k * int(max_texture_size)


class StorageBuffers:
    """Buffers made from arrays and bound to their binding points, and tables bound to texture units;
    released a group at a time as the call moves on (``release``), and whatever is left at its end
    (``release_all``, from a ``finally``)."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.live = []

    def bind(self, a, binding: int):
        """A buffer holding ``a`` (16 zero bytes if it is empty: GL wants a size > 0), bound to ``binding``."""
        # The array itself (the buffer protocol): no bytes copy of it first.
        b = self.ctx.buffer(np.ascontiguousarray(a) if a.size else b"\0" * 16)
        b.bind_to_storage_buffer(binding)
        self.live.append(b)
        return b

    def table(self, a, unit: int, max_texture_size: int, what: str = "table"):
        """A table of the items ``a`` ((n, k, 4) of 32-bit words) on texture unit ``unit``; raises
        GPUUnavailable where it passes ``max_texture_size`` (callers size their chunks by table_capacity)."""
        a = np.ascontiguousarray(a)
        n, k = a.shape[0], a.shape[1]
        w = table_width(k, max_texture_size)
        texels = a.reshape(-1, 4).view(np.uint32)
        rows = max(1, -(-len(texels) // w))
        if rows > max_texture_size or w > max_texture_size:
            raise GPUUnavailable(f"the {what} needs a {w} x {rows} texture, past the context's texture size "
                                 f"limit of {max_texture_size}")
        tex = self.ctx.texture((w, rows), 4, dtype="u4")
        full = len(texels) // w
        if full:
            tex.write(texels[:full * w], viewport=(0, 0, w, full))
        if len(texels) > full * w:
            tex.write(texels[full * w:], viewport=(0, full, len(texels) - full * w, 1))
        tex.use(location=unit)
        self.live.append(tex)
        return tex

    def release(self, buffers) -> None:
        for b in buffers:
            self.live.remove(b)
            b.release()

    def release_all(self) -> None:
        for b in self.live:
            b.release()
        self.live = []
