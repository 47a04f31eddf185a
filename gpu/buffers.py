# SPDX-License-Identifier: GPL-3.0-or-later
"""The storage buffers of one compute-shader call (compute.py's walk, gather.py's gather)."""
from __future__ import annotations

import numpy as np


class StorageBuffers:
    """Buffers made from arrays and bound to their binding points; released a group at a time as the call
    moves on (``release``), and whatever is left at its end (``release_all``, from a ``finally``)."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.live = []

    def bind(self, a, binding: int):
        """A buffer holding ``a`` (16 zero bytes if it is empty: GL wants a size > 0), bound to ``binding``."""
        b = self.ctx.buffer(np.ascontiguousarray(a).tobytes() if a.size else b"\0" * 16)
        b.bind_to_storage_buffer(binding)
        self.live.append(b)
        return b

    def release(self, buffers) -> None:
        for b in buffers:
            self.live.remove(b)
            b.release()

    def release_all(self) -> None:
        for b in self.live:
            b.release()
        self.live = []
