# SPDX-License-Identifier: GPL-3.0-or-later
"""The crossing predicate (estimate.py's module doc states it), for paired rows: the one test every estimator
(the brute force, the grid walk, the end-point gather) is exact against."""
from __future__ import annotations

import numpy as np

from .grid import REACH_MIN_COS

DEFAULT_END_TOLERANCE = 1e-4

# The end face (``end_face``, ``faces``): a segment's crossing past its end (L < t <= L (1 + end_tolerance))
# counts only where the segment ended on a face that lies in the disc's plane: normals within FACE_COS_TOL
# (1 - |n_f . n_j|) and the face's plane within FACE_PLANE_TOL r_j of the disc's centre (coincident.py's
# PLANE_TOL and COS_TOL), plus FACE_EPS of the coordinates for rounding.
FACE_COS_TOL = 1e-4
FACE_PLANE_TOL = 1e-3
FACE_EPS = 1e-12

__all__ = ["DEFAULT_END_TOLERANCE", "crossing_mask", "face_table", "on_face", "kept_for_faces"]


def face_table(triangles) -> np.ndarray:
    """(T + 1, 6) float64: each triangle's unit normal and first vertex, and a last row of NaN (the row of
    end face -1: a segment that ends on no face), the ``faces`` of ``crossing_mask``."""
    tri = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fl = np.linalg.norm(fn, axis=1)
    fn = np.divide(fn, fl[:, None], out=np.zeros_like(fn), where=fl[:, None] > 0)
    out = np.full((len(tri) + 1, 6), np.nan)
    out[:-1, :3], out[:-1, 3:] = fn, tri[:, 0]
    return out


def kept_for_faces(obj, name, faces, make):
    """``make()``, kept on ``obj`` (a plane index, a flat group) as attribute ``name`` for this face table: made
    again only for another table (another array object; the kept reference keeps its id from being reused)."""
    hit = getattr(obj, name, None)
    if hit is not None and hit[0] is faces:
        return hit[1]
    out = make()
    setattr(obj, name, (faces, out))
    return out


def on_face(faces, f, c, n, r):
    """(K,) bool: the end faces f (K,) (rows of ``faces``; -1 the NaN row) lie in the planes of discs
    (c, n, r) (K, 3), (K, 3), (K,) (see FACE_COS_TOL). No face (-1) is never in a plane."""
    fr = faces[f]
    fn, fv = fr[:, :3], fr[:, 3:]
    cos = np.abs(np.einsum("ij,ij->i", fn, n))
    off = np.abs(np.einsum("ij,ij->i", fv - c, n))
    slack = FACE_EPS * (np.abs(c).sum(axis=1) + np.abs(fv).sum(axis=1))
    return (cos >= 1.0 - FACE_COS_TOL) & (off <= FACE_PLANE_TOL * r + slack)


def crossing_mask(o, d, L, c, n, r, end_tolerance=DEFAULT_END_TOLERANCE, reach=None, clip=None,
                  end_face=None, faces=None, end_sure=None):
    """The crossing predicate for paired rows (o[k], d[k], L[k]) x (c[k], n[k], r[k], reach[k], clip[k]).

    All arguments broadcast; returns a boolean array. ``clip[k]`` is one chord (4,) or K chords (K, 4):
    with K chords, give ``clip`` all the dimensions of the broadcast rows (one more than ``o``'s).

    ``end_face`` (int, broadcast like ``L``: the row of ``faces`` the segment ended on, -1 none; or a function
    of ``np.nonzero``'s tuple of the pairs that need it, giving theirs: no gather for every pair) and
    ``faces`` (``face_table``): a crossing past the segment's end (t > L, within the end tolerance) counts
    only where that face lies in the disc's plane (``on_face``), or the disc has a reach past FACE_PLANE_TOL
    r (a concave disc's segments end on faces that are not its plane: their carry-on is kept as it was; the
    reach of a flat disc, 1e-24 to 1e-6 r from rounding on the Cornell box's walls, is not one). Without
    them every crossing within L (1 + end_tolerance) counts, as before. ``end_sure(sel, f)``: optional, the
    pairs ``sel`` (ending on faces f) known to pass ``on_face`` (a caller's table; the others are tested).
    """
    dn = np.einsum("...i,...i->...", d, n)
    front = dn < 0.0
    safe = np.where(front, dn, -1.0)
    t = np.einsum("...i,...i->...", c - o, n) / safe
    tmax = L * (1.0 + end_tolerance)
    if reach is not None:
        tmax = tmax + reach / np.maximum(-safe, REACH_MIN_COS)
    ok = front & (t > 0.0) & (t <= tmax)
    p = o + t[..., None] * d - c
    ok &= np.einsum("...i,...i->...", p, p) <= r * r
    if clip is not None:
        clip = np.asarray(clip)
        if clip.ndim <= p.ndim:  # one chord per disc, (..., 4)
            clip = clip[..., None, :]
        if np.ndim(ok) == 0:
            ok &= bool(np.all(np.einsum("i,ki->k", p, clip[..., :3]) <= clip[..., 3]))
        else:
            # Only the pairs that passed the rest (a few of the candidates) take the chord tests.
            sel = np.nonzero(ok)
            cs = np.broadcast_to(clip, ok.shape + clip.shape[-2:])[sel]
            ps = np.broadcast_to(p, ok.shape + (3,))[sel]
            ok[sel] = np.all(np.einsum("ni,nki->nk", ps, cs[..., :3]) <= cs[..., 3], axis=1)
    if end_face is not None and faces is not None:
        past = ok & (t > L)
        if reach is not None:  # a concave disc's reach (not a flat disc's rounding-sized one) keeps its carry
            past &= ~(np.asarray(reach) > FACE_PLANE_TOL * np.asarray(r))
        if np.ndim(past) == 0:
            if past:
                ok = bool(on_face(faces, np.reshape(end_face, 1), np.reshape(c, (1, 3)), np.reshape(n, (1, 3)),
                                  np.reshape(r, 1))[0])  # (one pair: end_face an int, not a function)
        else:
            sel = np.nonzero(past)
            if len(sel[0]):
                sh = past.shape
                f = end_face(sel) if callable(end_face) else np.broadcast_to(end_face, sh)[sel]
                if end_sure is not None:
                    yes = end_sure(sel, f)
                    rest = np.nonzero(~yes)[0]
                    sel, f = tuple(x[rest] for x in sel), f[rest]
                ok[sel] = on_face(faces, f, np.broadcast_to(c, sh + (3,))[sel],
                                  np.broadcast_to(n, sh + (3,))[sel], np.broadcast_to(r, sh)[sel])
    return ok
