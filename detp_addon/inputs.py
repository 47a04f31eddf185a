# SPDX-License-Identifier: GPL-3.0-or-later
"""The two records every estimator takes: the segments (``Rays``) and the discs (``Targets``).

Every flux estimator (estimate.py's grid walk and brute force, crossings.py's end-point gather, planes.py's
plane gather, lattice.py, the GPU's gpu/compute.py, gpu/gather.py) is ``f(rays, targets, ...)``: the arrays
travel together, by name, and a function reads the fields it needs. ``estimate.disc_flux`` and
``backends.gpu_disc_flux`` keep the loose-array API (validate, then build these).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .predicate import DEFAULT_END_TOLERANCE

__all__ = ["Rays", "Targets"]


@dataclass(frozen=True, eq=False)
class Rays:
    """Ray segments and the tolerance at their end (estimate.py's module doc): what a flux estimate sums."""

    origins: np.ndarray  # (N, 3) float64
    directions: np.ndarray  # (N, 3) unit
    lengths: np.ndarray  # (N,)
    power: np.ndarray  # (N, C)
    end_tolerance: float = DEFAULT_END_TOLERANCE
    # (N,) int: the row of ``faces`` each segment ended on (-1: none, it left the scene), and the scene's
    # (T + 1, 6) ``predicate.face_table``: a crossing past a segment's end counts only for the discs in its
    # end face's plane (predicate.crossing_mask). None (both): every crossing within the tolerance counts.
    end_face: np.ndarray | None = None
    faces: np.ndarray | None = None

    def __len__(self):
        return len(self.lengths)

    def ends(self, ri) -> dict:
        """The end-face arguments of ``predicate.crossing_mask`` for the segments ``ri`` ({} without them)."""
        if self.end_face is None or self.faces is None:
            return {}
        ef = self.end_face
        if isinstance(ri, slice):  # the brute force's rows (S, 1) against every disc: a pair's row is sel[0]
            return {"end_face": lambda sel: ef[ri][sel[0]], "faces": self.faces}
        return {"end_face": lambda sel: ef[ri[sel[0]]], "faces": self.faces}

    @property
    def channels(self) -> int:
        return self.power.shape[1]

    def arrays(self):
        """(origins, directions, lengths, power), for the numerics that name them o, d, L, P."""
        return self.origins, self.directions, self.lengths, self.power


_PER_DISC = ("centers", "normals", "radii", "reach", "clip", "flush", "plane")


@dataclass(frozen=True, eq=False)
class Targets:
    """Every disc of a bake (or of one estimator's part of them), concatenated: what a batch's estimate reads."""

    centers: np.ndarray  # (M, 3)
    normals: np.ndarray  # (M, 3) unit
    radii: np.ndarray  # (M,)
    reach: np.ndarray | None = None  # (M,) concave carry-on distance (estimate.py), or None
    clip: np.ndarray | None = None  # (M, 4) or (M, K, 4) clip chords (clipping.py), or None
    flush: np.ndarray | None = None  # (M,) bool: discs whose crossings the end-point gather finds (crossings.py)
    plane: np.ndarray | None = None  # (M,) int: plane group (planes.py), -1 none; their crossings by the plane gather

    def __len__(self):
        return len(self.radii)

    @property
    def area(self) -> np.ndarray:
        """(M,) the discs' area before clipping, pi r^2."""
        return np.pi * self.radii * self.radii

    def arrays(self):
        """(centers, normals, radii, reach, clip), for the numerics that name them c, n, r, reach, clip."""
        return self.centers, self.normals, self.radii, self.reach, self.clip

    def take(self, idx) -> "Targets":
        """The discs ``idx`` (every per-disc field taken along axis 0; None stays None)."""
        return Targets(**{f: None if getattr(self, f) is None else np.take(getattr(self, f), idx, axis=0)
                          for f in _PER_DISC})

    def having(self, **fields) -> "Targets":
        """A copy with these fields replaced."""
        return replace(self, **fields)
