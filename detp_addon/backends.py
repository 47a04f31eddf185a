# SPDX-License-Identifier: GPL-3.0-or-later
"""Flux backends: the object a bake's estimate runs on.

A backend has ``name`` ('GPU' or 'CPU': what ran), ``renderer`` (for the report) and
``flux(o, d, L, P, targets, end_face=None, faces=None) -> (M, C)``, the power of the segments crossing each
disc of ``targets`` (``batches.Targets``) from its front side (``end_face``, ``faces``: the triangle each
segment ended on and the scene's ``predicate.face_table``, see estimate.disc_flux; the CPU backend uses
them). ``CPUBackend`` is the grid estimator of estimate.py;
``GPUBackend`` the moderngl one of ``gpu/`` (this module is the one place the engine reaches ``gpu/``,
and only when a GPU backend is made); ``FallbackBackend`` runs one and, if it fails, finishes on the
other with the same settings. ``make_backend(settings)`` builds the backend a bake's settings ask for; a
worker process calls it to rebuild one (backends pickle without their GL context).
"""
from __future__ import annotations

import traceback
from typing import Callable, Protocol

import numpy as np

from . import estimate
from .clock import Clock

__all__ = ["FluxBackend", "CPUBackend", "GPUBackend", "FallbackBackend", "make_backend", "gpu_disc_flux",
           "gpu_probe"]


class FluxBackend(Protocol):
    name: str
    renderer: str

    def flux(self, o, d, L, P, targets, end_face=None, faces=None) -> np.ndarray:
        ...


class CPUBackend:
    """estimate.disc_flux's grid estimator (numpy)."""

    name = "CPU"
    renderer = "numpy (CPU)"

    def __init__(self, end_tolerance: float = estimate.DEFAULT_END_TOLERANCE):
        self.end_tolerance = float(end_tolerance)

    def flux(self, o, d, L, P, targets, end_face=None, faces=None):
        return estimate.disc_flux(o, d, L, P, targets.centers, targets.normals, targets.radii, backend="cpu",
                                  end_tolerance=self.end_tolerance, reach=targets.reach, clip=targets.clip,
                                  flush=targets.flush, plane=targets.plane, end_face=end_face, faces=faces)

    def __repr__(self):
        return f"CPUBackend(end_tolerance={self.end_tolerance!r})"


def gpu_disc_flux(origins, directions, lengths, power, centers, normals, radii, *,
                  end_tolerance=estimate.DEFAULT_END_TOLERANCE, reach=None, clip=None, flush=None, plane=None,
                  end_face=None, faces=None, **options):
    """estimate.disc_flux's arguments, checked the same way, on the GPU backend (``gpu/estimate.py``).

    ``options``: ``mode`` ('compute', 'fragment', None / 'auto'), ``context``, ``limits``, ``timings`` and
    the modes' tuning parameters. Raises GPUUnavailable when no GL context can be made.
    """
    if not (0.0 <= end_tolerance < 1.0):
        raise estimate.EstimatorError("end_tolerance must be in [0, 1)")
    o, d, L, P, c, n, r = estimate.validate_inputs(origins, directions, lengths, power, centers, normals, radii)
    reach = estimate.validate_reach(reach, len(c))
    clip = estimate.validate_clip(clip, len(c))
    flush = estimate.validate_flush(flush, len(c))
    plane = estimate.validate_plane(plane, len(c))
    end_face, faces = estimate.validate_ends(end_face, faces, len(o))
    if end_face is not None:  # (the compute mode's plane gather: gpu/gather.run_planes)
        options.update(end_face=end_face, faces=faces)
    from ..gpu import estimate as gpu_estimate  # imported late: moderngl is optional for the engine

    if reach is not None:
        options["reach"] = reach
    if clip is not None:
        options["clip"] = clip
    if flush is not None:
        options["flush"] = flush
    if plane is not None:
        options["plane"] = plane
    return gpu_estimate.disc_flux(o, d, L, P, c, n, r, end_tolerance=end_tolerance, **options)


class GPUBackend:
    """The moderngl backend. ``open()`` makes (or finds) the GL context and settles the mode (the one asked
    for in ``options['mode']``, or the one the context allows: compute needs GL 4.3), raising
    GPUUnavailable with the reason; ``flux`` opens it first if needed. ``timings``: the per-phase seconds
    and counters of every ``flux`` call, summed (``options['timings']`` where given, else a new
    ``clock.Clock``)."""

    name = "GPU"

    def __init__(self, options: dict | None = None, end_tolerance: float = estimate.DEFAULT_END_TOLERANCE):
        self.options = dict(options or {})
        self.end_tolerance = float(end_tolerance)
        self.renderer = "?"
        self.mode = None
        self.why = ""
        self.context_why = ""  # the route that made the context and why (gpu/opener.py), once opened
        self._context = None
        timings = self.options.get("timings")
        self.timings = Clock() if timings is None else timings

    def open(self):
        if self._context is not None:
            return self
        from ..gpu import estimate as gpu_estimate

        gc = gpu_estimate.GPUContext.get()
        mode, why = gpu_estimate.choose_mode(gc, gpu_estimate.context_limits(gc, self.options.get("limits")),
                                             self.options.get("mode"))
        # The renderer as the report and the panel show it: the driver's string and the context's route.
        self._context, self.renderer, self.mode, self.why = gc, f"{gc.renderer} ({gc.context_label})", mode, why
        self.context_why = gc.context_why
        return self

    def flux(self, o, d, L, P, targets, end_face=None, faces=None):
        # The segments' end faces reach the compute mode's plane gather (gpu/gather.run_planes); the walk,
        # the end-point gather and the fragment mode keep the end tolerance for every disc (docs/leaks.md).
        self.open()
        options = dict(self.options, mode=self.mode, timings=self.timings)
        return gpu_disc_flux(o, d, L, P, targets.centers, targets.normals, targets.radii,
                             end_tolerance=self.end_tolerance, reach=targets.reach, clip=targets.clip,
                             flush=targets.flush, plane=targets.plane, end_face=end_face, faces=faces, **options)

    def __getstate__(self):  # the GL context stays in its process; a worker opens its own
        state = dict(self.__dict__)
        state["_context"] = None
        return state

    def __repr__(self):
        return f"GPUBackend(options={self.options!r}, end_tolerance={self.end_tolerance!r})"


class FallbackBackend:
    """``primary`` until it fails, then ``fallback`` for the rest of the bake (the failed call included),
    with a warning in ``warnings`` (and ``log``). ``name`` and ``renderer`` are those of the one running."""

    def __init__(self, primary, fallback, log: Callable[[str], None] | None = None):
        self.primary, self.fallback = primary, fallback
        self.active = primary
        self.warnings: list[str] = []
        self.log = log

    @property
    def name(self):
        return self.active.name

    @property
    def renderer(self):
        return self.active.renderer

    def flux(self, o, d, L, P, targets, end_face=None, faces=None):
        ends = {} if end_face is None else {"end_face": end_face, "faces": faces}
        if self.active is self.primary:
            try:
                return self.primary.flux(o, d, L, P, targets, **ends)
            except Exception as exc:  # a driver or GPU failure: finish on the fallback, said in the report
                msg = f"{self.primary.name} backend failed ({exc}); finishing on the {self.fallback.name} backend"
                self.warnings.append(msg)
                if self.log is not None:
                    # The traceback too: a bug in the GPU path must not pass for a driver's refusal.
                    self.log(f"warning: {msg}\n{traceback.format_exc().rstrip()}")
                self.active = self.fallback
        return self.fallback.flux(o, d, L, P, targets, **ends)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["log"] = None
        return state


def make_backend(settings, log: Callable[[str], None] | None = None, warnings: list | None = None):
    """The backend ``settings`` (a BakeSettings) ask for: CPUBackend, or a GPU backend that falls back to
    the CPU one with the same ``end_tolerance``. A GPU that cannot be opened gives the CPU backend and a
    warning (appended to ``warnings``, and logged), not an error."""
    log = log or (lambda s: None)
    cpu = CPUBackend(settings.end_tolerance)
    if settings.backend == "CPU":
        return cpu
    gpu = GPUBackend(settings.gpu_options, settings.end_tolerance)
    try:
        gpu.open()
    except Exception as exc:  # GPUUnavailable or a driver failure: report, don't raise
        msg = f"GPU backend unavailable ({exc}); using the CPU backend"
        if warnings is not None:
            warnings.append(msg)
        log(f"warning: {msg}")
        return cpu
    if gpu.context_why:
        log(f"GL context: {gpu.context_why}")
    log(f"GPU {gpu.mode} mode" + (f" ({gpu.why})" if gpu.why else ""))
    return FallbackBackend(gpu, cpu, log)


def gpu_probe(options: dict | None = None) -> dict:
    """What a bake's GPU backend would get in this process: the same context (``GPUContext.get``) and mode,
    as ``{"gl_renderer", "gl_version", "gl_context", "gl_context_why", "gpu_mode", "gpu_mode_why"}``, or
    ``{"gl_error"}``. Never raises ("Check GPU" shows it)."""
    gpu = GPUBackend(options)
    try:
        gpu.open()
    except Exception as exc:  # noqa: BLE001 - GPUUnavailable, or moderngl missing: the reason is the answer
        return {"gl_error": f"{exc}"}
    gc = gpu._context
    return {"gl_renderer": gc.renderer, "gl_version": gc.gl_version, "gl_context": gc.context_label,
            "gl_context_why": gc.context_why, "gpu_mode": gpu.mode, "gpu_mode_why": gpu.why}
