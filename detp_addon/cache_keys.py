# SPDX-License-Identifier: GPL-3.0-or-later
"""Keys of the in-process caches (grids, plane indexes, flat groups) that a bake reuses between photon
batches: a digest of the arrays' bytes, read through the buffer protocol (no copy of a 1 M-disc array)."""
from __future__ import annotations

import hashlib

import numpy as np


def arrays_key(*arrays, prefix: bytes = b"") -> str:
    """Hex digest (16 bytes, blake2b) of ``prefix`` and each array's bytes, ``None`` counting as ``-``."""
    h = hashlib.blake2b(prefix, digest_size=16)
    for a in arrays:
        h.update(b"-" if a is None else np.ascontiguousarray(a))
    return h.hexdigest()
