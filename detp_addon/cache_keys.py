# SPDX-License-Identifier: GPL-3.0-or-later
"""Keys of the in-process caches (grids, plane indexes, flat groups) that a bake reuses between photon
batches: a digest of the arrays' bytes, read through the buffer protocol (no copy of a 1 M-disc array)."""
from __future__ import annotations

import hashlib

import numpy as np


def arrays_key(*arrays, prefix: bytes = b"") -> str:
    """Hex digest (SHA-1, 20 bytes) of ``prefix`` and each array's dtype, shape and bytes, ``None`` counting as
    ``-`` (so the same bytes as (2, 6) and (3, 4), or as float64 and int64, are other keys). SHA-1, not
    blake2b: the processors' SHA instructions make it about twice as fast (0.67 against 1.40 ms a MB on this
    machine's EPYC), and a bake hashes its triangles and discs for each kept set-up (memo.cached: about 6 MB a
    Cornell bake); a key needs no protection against a forger, only against chance."""
    h = hashlib.sha1(prefix)
    for a in arrays:
        if a is None:
            h.update(b"-")
        else:
            a = np.ascontiguousarray(a)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(a)
    return h.hexdigest()
