# SPDX-License-Identifier: GPL-3.0-or-later
"""One bake, start to end, on arrays: Scene + meshes -> values per element.

Stages (each timed): discs, tracer set-up, photon tracing, disc flux,
quantities. Photon batches are traced and estimated one after the other, so
memory is bounded by one batch of segments.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import estimate, quantities
from .discs import DiscSet, MeshArrays, build_discs
from .photons import Cancelled, PhotonTracer
from .scene import Scene

__all__ = ["BakeSettings", "BakeReport", "bake", "Cancelled"]


@dataclass
class BakeSettings:
    photons: int = 1_000_000
    max_bounces: int = 4
    radius: float = 0.0  # 0 = automatic, from the vertex spacing
    radius_scale: float = 1.0
    backend: str = "GPU"  # 'GPU' or 'CPU'
    quantity: str = "LIGHTING"
    seed: int = 0
    batch_size: int = 1 << 17
    end_tolerance: float = estimate.DEFAULT_END_TOLERANCE
    gpu_options: dict = field(default_factory=dict)

    def validate(self):
        if int(self.photons) <= 0:
            raise ValueError("photons must be > 0")
        if int(self.max_bounces) < 0:
            raise ValueError("max_bounces must be >= 0")
        if self.radius < 0:
            raise ValueError("radius must be >= 0 (0 = automatic)")
        if self.backend not in ("GPU", "CPU"):
            raise ValueError(f"backend must be 'GPU' or 'CPU', not {self.backend!r}")
        if self.quantity not in quantities.QUANTITIES:
            raise ValueError(f"quantity must be one of {', '.join(quantities.QUANTITIES)}")


@dataclass
class BakeReport:
    discs: list[DiscSet]
    values: list[np.ndarray]  # (M_k, 3) per mesh, the requested quantity
    noise: list[np.ndarray]  # (M_k,) relative standard error per disc
    timings: dict
    photons: int
    segments: int
    backend: str  # what actually ran: 'GPU' or 'CPU'
    renderer: str
    emitted_power: np.ndarray
    warnings: list[str]

    def summary(self) -> dict:
        noise = np.concatenate(self.noise) if self.noise else np.zeros(0)
        finite = noise[np.isfinite(noise)]
        return {
            "photons": self.photons,
            "segments": self.segments,
            "discs": int(sum(len(d) for d in self.discs)),
            "backend": self.backend,
            "renderer": self.renderer,
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "median_relative_noise": float(np.median(finite)) if finite.size else None,
            "emitted_power_w": [float(x) for x in self.emitted_power],
            "warnings": list(self.warnings),
        }


def _gpu_flux_fn(settings, warnings, log):
    """Return (flux function, backend name, renderer) honouring the GPU request with a CPU fallback."""
    def cpu(o, d, L, P, c, n, r, reach=None):
        return estimate.disc_flux(o, d, L, P, c, n, r, backend="cpu", end_tolerance=settings.end_tolerance,
                                  reach=reach)

    if settings.backend == "CPU":
        return cpu, "CPU", "numpy (CPU)"
    try:
        from ..gpu import estimate as gpu_estimate

        renderer = gpu_estimate.renderer()
    except Exception as exc:  # GPUUnavailable or a driver failure: report, don't raise
        msg = f"GPU backend unavailable ({exc}); using the CPU backend"
        warnings.append(msg)
        log(f"warning: {msg}")
        return cpu, "CPU", "numpy (CPU)"

    def gpu(o, d, L, P, c, n, r, reach=None):
        return estimate.disc_flux(o, d, L, P, c, n, r, backend="gpu", end_tolerance=settings.end_tolerance,
                                  reach=reach, **settings.gpu_options)

    return gpu, "GPU", renderer


def bake(scene: Scene, meshes: list[MeshArrays | DiscSet], settings: BakeSettings | None = None, *,
         progress: Callable[[float, str], None] | None = None,
         should_cancel: Callable[[], bool] | None = None,
         log: Callable[[str], None] | None = None) -> BakeReport:
    """Bake the requested quantity at the discs of ``meshes``; raise Cancelled if asked to stop.

    Each target is a MeshArrays (discs are built from its vertices) or a ready DiscSet (texels, say).
    """
    settings = settings or BakeSettings()
    settings.validate()
    log = log or (lambda s: None)
    warnings: list[str] = []
    timings = {}

    def check():
        if should_cancel is not None and should_cancel():
            raise Cancelled()

    t = time.perf_counter()
    discs = [m if isinstance(m, DiscSet) else build_discs(m, settings.radius, settings.radius_scale)
             for m in meshes]
    if not discs or sum(len(d) for d in discs) == 0:
        raise ValueError("nothing to bake: no discs")
    for ds in discs:
        if ds.n_degenerate:
            warnings.append(f"{ds.name}: {ds.n_degenerate} elements have no usable normal (zero-area faces); "
                            "they are written as 0")
    centers = np.concatenate([d.centers for d in discs])
    normals = np.concatenate([d.normals for d in discs])
    radii = np.concatenate([d.radii for d in discs])
    reach = np.concatenate([d.reach if d.reach is not None else np.zeros(len(d)) for d in discs])
    reach = reach if reach.max(initial=0) > 0 else None
    timings["discs"] = time.perf_counter() - t
    log(f"{len(radii):,} discs, radius {np.median(radii):.4g} (median)")
    check()

    t = time.perf_counter()
    tracer = PhotonTracer(scene, max_bounces=settings.max_bounces, seed=settings.seed)
    flux_fn, backend, renderer = _gpu_flux_fn(settings, warnings, log)
    timings["tracer_setup"] = time.perf_counter() - t
    log(f"backend {backend}: {renderer}")

    acc = np.zeros((len(radii), 4))
    n_seg = 0
    t_trace = t_est = 0.0
    n_photons = int(settings.photons)

    def on_trace(frac, msg):
        if progress is not None:
            progress(0.05 + 0.9 * frac, msg)

    it = tracer.batches(n_photons, settings.batch_size, progress=None, should_cancel=should_cancel)
    done = 0
    while True:
        t = time.perf_counter()
        try:
            seg = next(it)
        except StopIteration:
            break
        t_trace += time.perf_counter() - t
        check()
        t = time.perf_counter()
        scalar = seg.power.mean(axis=1, keepdims=True)
        P = np.concatenate([seg.power, scalar * scalar], axis=1)
        try:
            acc += flux_fn(seg.origins, seg.directions, seg.lengths, P, centers, normals, radii, reach)
        except Exception as exc:
            if backend != "GPU":
                raise
            msg = f"GPU backend failed ({exc}); finishing on the CPU backend"
            warnings.append(msg)
            log(f"warning: {msg}")
            flux_fn, backend, renderer = _gpu_flux_fn(BakeSettings(backend="CPU"), warnings, log)
            acc += flux_fn(seg.origins, seg.directions, seg.lengths, P, centers, normals, radii, reach)
        t_est += time.perf_counter() - t
        n_seg += len(seg)
        done = min(n_photons, done + settings.batch_size)
        on_trace(done / n_photons, f"{done:,} / {n_photons:,} photons, {n_seg:,} segments")
        log(f"  {done:,} / {n_photons:,} photons traced and estimated")
    timings["trace"] = t_trace
    timings["estimate"] = t_est

    t = time.perf_counter()
    values, noise = [], []
    start = 0
    for ds in discs:
        sl = slice(start, start + len(ds))
        start += len(ds)
        flux = acc[sl, :3]
        r_area = ds.radii if ds.area_fraction is None else ds.radii * np.sqrt(ds.area_fraction)
        values.append(quantities.from_flux(flux, r_area, ds.albedo, settings.quantity))
        noise.append(quantities.relative_noise(flux.mean(axis=1), acc[sl, 3]))
    timings["quantities"] = time.perf_counter() - t
    if progress is not None:
        progress(1.0, "estimated")
    return BakeReport(discs, values, noise, timings, n_photons, n_seg, backend, renderer,
                      tracer.emitted_power.copy(), warnings)
