# SPDX-License-Identifier: GPL-3.0-or-later
"""GPU backend of ``disc_flux`` (moderngl).

Two modes (``options["mode"]``):

- ``"compute"`` (default): uniform grid in SSBOs, one compute invocation per
  ray walking it, fixed-point integer atomics. See ``compute.py``.
- ``"fragment"``: the 2008 seed's design: rays and discs in RGBA32F textures,
  a depth-first octree built on demand with every test in fragment kernels,
  a three-pass compaction and a vertex-shader scatter. See ``fragment/``.

``mode`` None or ``"auto"`` (the default) picks the compute mode where the
context has GL 4.3 compute shaders and storage buffers, else the fragment mode
(``choose_mode``). Every buffer and texture is sized against the context's
limits (``limits.py``); ``limits`` (a dict) lowers them, for tests.

``reach`` (M,) and ``clip`` (M, 4), the per-disc carry-on and clip chord of
the main estimator, are implemented by both modes.

``flush`` (M,) bool, the discs that lie in an opaque flat surface
(``detp_addon/crossings.py``): the compute mode takes their crossings from the
end-point gather (``gather.py``) and walks only the others; the fragment mode
walks every disc.

Other options: ``context`` (a ``GPUContext``; default ``GPUContext.get()``),
``timings`` (a dict filled with per-phase seconds), and per-mode tuning
parameters (see each module's ``run``).
"""
from __future__ import annotations

import numpy as np

from ..detp_addon.crossings import by_kind
from ..detp_addon.grid import REACH_MIN_COS
from ..detp_addon.inputs import Rays, Targets
from .context import GPUContext, GPUUnavailable
from .limits import LimitError
from .prep import Prepared

MODES = ("compute", "fragment")
DEFAULT_MODE = "compute"

__all__ = ["GPUUnavailable", "GPUContext", "disc_flux", "renderer", "gpu_info", "choose_mode", "MODES",
           "DEFAULT_MODE"]


def context_limits(gc, overrides=None):
    """The limits the backend sizes against on ``gc``: the context's, lowered by ``overrides``."""
    try:
        return gc.limits.lowered(overrides)
    except LimitError as e:
        raise GPUUnavailable(str(e)) from e


def choose_mode(gc=None, limits=None, mode=None):
    """(mode, reason): the mode asked for, or (None / "auto") the compute mode where the context has GL 4.3
    compute shaders and storage buffers, else the fragment mode, with the reason to log."""
    gc = gc or GPUContext.get()
    limits = limits or gc.limits
    if mode in (None, "auto"):
        why = limits.why_no_compute()
        if why:
            return "fragment", why
        return DEFAULT_MODE, ""
    if mode not in MODES:
        raise GPUUnavailable(f"unknown GPU mode {mode!r}; expected one of auto, {', '.join(MODES)}")
    return mode, ""


def _keyword_names(*funcs):
    import inspect

    return {p.name for f in funcs for p in inspect.signature(f).parameters.values()
            if p.kind is inspect.Parameter.KEYWORD_ONLY}


def _check_options(mode, options):
    """A tuning option no function of ``mode`` takes is a TypeError naming it, whichever path the discs
    take (a misspelt option must not pass unnoticed where the flush discs' gathers run instead of the walk)."""
    if mode == "compute":
        from . import compute, gather

        known = _keyword_names(compute.run, compute.run_paged, gather.run, gather.run_planes)
    else:
        from . import fragment

        known = _keyword_names(fragment.run)
    unknown = sorted(set(options) - known - {"cache_key", "cell_size"})
    if unknown:
        raise TypeError(f"unknown {mode}-mode GPU option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")


def disc_flux(o, d, L, P, c, n, r, *, end_tolerance, **options):
    reach = options.pop("reach", None)
    clip = options.pop("clip", None)
    flush = options.pop("flush", None)
    plane = options.pop("plane", None)
    lattice = options.pop("lattice", True)  # the plane gather's host lattice (gather.run_planes); else unused
    gather_discs = options.pop("gather_discs", None)  # the gathers' listings per work item (gather.DISCS)
    end_face = options.pop("end_face", None)  # the segments' end faces (predicate.crossing_mask): the plane
    faces = options.pop("faces", None)  # gather's only (gather.run_planes); the walk and end gather keep the tolerance
    gc = options.pop("context", None) or GPUContext.get()
    limits = context_limits(gc, options.pop("limits", None))
    mode, _ = choose_mode(gc, limits, options.pop("mode", None))
    _check_options(mode, options)
    M, C = len(c), P.shape[1]
    if M == 0 or len(o) == 0:
        return np.zeros((M, C))
    reach_min_cos = REACH_MIN_COS
    reach = None if reach is None else np.asarray(reach, np.float64)
    clip = None if clip is None else np.asarray(clip, np.float64)
    rays = Rays(o, d, L, P, end_tolerance)
    targets = Targets(c, n, r, reach=reach, clip=clip, flush=flush, plane=plane)
    # This context current for the whole call (and the caller's back after it): another GL context made
    # in the process (a second copy of the package, Blender's own) must not receive these calls.
    with gc.ctx:
        if mode == "compute":
            ends = None if end_face is None or faces is None else Rays(o, d, L, P, end_tolerance, end_face, faces)
            return _compute(gc, rays, targets, limits, options, lattice=lattice, gather_discs=gather_discs,
                            plane_rays=ends)
        # The fragment mode walks every disc, flush or not.
        from . import fragment
        return fragment.run(gc, Prepared(rays, targets, reach_min_cos), limits=limits, **options)


def _compute(gc, rays, targets, limits, options, *, lattice, gather_discs, plane_rays=None):
    """The compute mode: plane groups by the plane gather, other flush discs by the end-point gather, the
    rest by the walk (detp_addon/planes.py, crossings.py)."""
    reach_min_cos = REACH_MIN_COS
    why = limits.why_no_compute()  # the walk, the end-point gather and the plane gather alike
    if why:
        raise GPUUnavailable(f"compute mode unavailable: {why}")
    from . import compute
    flush, plane = targets.flush, targets.plane
    if (flush is None or not np.any(flush)) and (plane is None or not np.any(np.asarray(plane) >= 0)):
        return compute.run_paged(gc, rays, targets, reach_min_cos, limits=limits, **options)
    from . import gather

    common = dict(limits=limits, reach_min_cos=reach_min_cos, timings=options.get("timings"),
                  local_size=options.get("local_size", 64))
    if gather_discs is not None:
        common["gather_discs"] = int(gather_discs)
    if plane is not None:
        shape = None if targets.clip is None else np.shape(targets.clip)
        targets = targets.having(plane=gather.fit_groups(plane, rays.channels, shape, limits))
    return by_kind(targets, rays.channels,
                   lambda part: gather.run_planes(gc, rays if plane_rays is None else plane_rays, part,
                                                  lattice=lattice, **common),
                   lambda part: gather.run(gc, rays, part, **common),
                   lambda part: compute.run_paged(gc, rays, part, reach_min_cos, limits=limits, **options))


def renderer(context=None) -> str:
    """The GL renderer string of the context the backend uses (raises ``GPUUnavailable``)."""
    return (context or GPUContext.get()).renderer


def gpu_info(context=None) -> dict:
    """``{"renderer", "gl_version"}`` of the context the backend uses, for logs and the bake's JSON.

    Raises ``GPUUnavailable`` (with the reason) when no context can be created.
    """
    return (context or GPUContext.get()).info()
