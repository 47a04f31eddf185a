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
from .clipping import centroid_offsets, clip_discs, recentre
from .crossings import flush_discs
from .direct import DIRECTS, direct_light, shadow_ray_lights
from .discs import DiscSet, MeshArrays, build_discs, own_side
from .emission import scene_bounds
from .noise import expected_error, noise_scale
from .photons import SAMPLERS, Cancelled, PhotonTracer, StochasticShadows
from .scene import Scene

__all__ = ["BakeSettings", "BakeReport", "bake", "Cancelled"]


@dataclass
class BakeSettings:
    photons: int = 1_000_000
    max_bounces: int = 4
    radius: float = 0.0  # 0 = automatic, from the vertex spacing
    radius_scale: float = 0.0  # automatic radius x this; 0 = from the photon count (see auto_radius_scale)
    curvature_bias: float = 0.01  # automatic radius: cap r so the curvature bias stays under this
    backend: str = "GPU"  # 'GPU' or 'CPU'
    quantity: str = "LIGHTING"
    seed: int = 0
    batch_size: int = 1 << 17
    end_tolerance: float = estimate.DEFAULT_END_TOLERANCE
    clip: bool = True  # clip discs against nearby walls (see clipping.py)
    flush_gather: bool = True  # flush discs' crossings by the end-point gather (crossings.py); False: all walked
    recentre: bool = True  # a cut disc's value moved from its centroid to its centre (clipping.recentre)
    quality: float = 0.0  # > 0: trace until the expected relative RMSE from noise is at most this
    time_budget: float = 0.0  # > 0: trace until this many seconds have gone (with quality: whichever first)
    max_photons: int = 50_000_000  # the cap of an open-ended (quality / time) bake
    importance: bool = True  # split photons over the lights by their pilot contribution to the baked discs
    # Automatic radius: grow discs expected to see fewer crossings than this (0 = off). Off by default: on the
    # Cornell box at 400 it cut the error at 300k photons (7.7% -> 6.9%) but cost 40% more time, and at 1M
    # photons it was slightly worse (4.7% -> 4.9%); spending the time on photons does better there.
    min_crossings: float = 0.0
    max_growth: float = 2.0  # ... by at most this factor
    pilot_photons: int = 4_000  # per light, for the importance split
    gpu_options: dict = field(default_factory=dict)
    sampler: str = "qmc"  # photon paths from a scrambled Halton sequence ('qmc') or independent ('random')
    # Direct light of lamps by shadow rays at the disc centres, photons for the rest ('shadow_rays'), or all
    # of it from the photons ('photons': the plain estimator, what the engine's tests pin); see direct.py.
    # The extension's setting (scene.detp.direct) defaults to shadow rays.
    direct: str = "photons"
    direct_samples: int = 16  # shadow rays per disc and area light (or sun with an angle)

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
        if self.radius_scale < 0:
            raise ValueError("radius scale must be >= 0 (0 = from the photon count)")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {', '.join(SAMPLERS)}, not {self.sampler!r}")
        if self.direct not in DIRECTS:
            raise ValueError(f"direct must be one of {', '.join(DIRECTS)}, not {self.direct!r}")
        if int(self.direct_samples) < 1:
            raise ValueError("direct_samples must be >= 1")
        if self.quality < 0 or self.time_budget < 0:
            raise ValueError("quality and time budget must be >= 0 (0 = off)")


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
    expected_error: float = float("nan")  # expected relative RMSE from noise (see expected_error())
    stop_reason: str = "photons"
    light_weights: list | None = None
    radius_scale: float = 1.0  # the automatic radius' scale over the mesh spacing that was used
    noise_factor: float = 1.0  # measured noise over the independent-photon noise (QMC: < 1; see noise_scale)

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
            "expected_relative_rmse": None if not np.isfinite(self.expected_error) else float(self.expected_error),
            "stop_reason": self.stop_reason,
            "noise_factor": round(self.noise_factor, 4),
            "radius_scale": round(self.radius_scale, 4),
            "light_weights": self.light_weights,
            "emitted_power_w": [float(x) for x in self.emitted_power],
            "warnings": list(self.warnings),
        }


# auto_radius_scale(): s(N) = (N / AUTO_SCALE_N0)^(-1/4), within [1, AUTO_SCALE_MAX]. Bias grows as r^2 and
# noise as 1 / (r sqrt(N)), so the best radius goes as N^(-1/4). Fitted on the Cornell box against Cycles at
# 2048 spp (QMC photons; bench/results/speed_accuracy.md) for the time to reach an error, not the error at
# a photon count: with recentred cut discs, 3x at 50k photons has less error than 2.5x (MSE 52 against 56,
# two seeds) but costs 20% more time per photon on the GPU (wider discs, more tests), and reaching 7.4%
# took the same time either way (0.6 s); the CPU backend's cost grows faster with the disc area. So the
# smaller scale: ~2.5 at 50k photons, 1.7 at 300k, 1.26 at 1M, 1 past 2.56M.
AUTO_SCALE_N0 = 2.56e6
AUTO_SCALE_MAX = 2.5
# ... and the grown radius stays under this fraction of the scene's bounding radius (half its diagonal), so a
# coarse mesh (edges of a tenth of the scene, say) keeps its spacing: the lighting's gradients scale with the
# scene, and a disc that wide would blur them.
AUTO_GROW_CAP = 0.1


def auto_radius_scale(photons: int) -> float:
    """The automatic radius' scale over the mesh spacing for a bake of ``photons`` photons."""
    return float(np.clip((max(int(photons), 1) / AUTO_SCALE_N0) ** -0.25, 1.0, AUTO_SCALE_MAX))


def effective_radius_scale(settings: "BakeSettings") -> float:
    """The scale a bake uses: the set one, or (0) the photon count's; an open-ended bake (quality or time)
    does not know its photon count and uses 1."""
    if settings.radius_scale > 0:
        return float(settings.radius_scale)
    if settings.quality > 0 or settings.time_budget > 0:
        return 1.0
    return auto_radius_scale(settings.photons)


def _gpu_flux_fn(settings, warnings, log):
    """Return (flux function, backend name, renderer) honouring the GPU request with a CPU fallback."""
    def cpu(o, d, L, P, c, n, r, reach=None, clip=None, flush=None):
        return estimate.disc_flux(o, d, L, P, c, n, r, backend="cpu", end_tolerance=settings.end_tolerance,
                                  reach=reach, clip=clip, flush=flush)

    if settings.backend == "CPU":
        return cpu, "CPU", "numpy (CPU)"
    options = dict(settings.gpu_options)
    try:
        from ..gpu import estimate as gpu_estimate

        gc = gpu_estimate.GPUContext.get()
        renderer = gc.renderer
        # The mode asked for, or the one the context allows (compute needs GL 4.3), with the reason.
        mode, why = gpu_estimate.choose_mode(gc, gpu_estimate.context_limits(gc, options.get("limits")),
                                             options.get("mode"))
    except Exception as exc:  # GPUUnavailable or a driver failure: report, don't raise
        msg = f"GPU backend unavailable ({exc}); using the CPU backend"
        warnings.append(msg)
        log(f"warning: {msg}")
        return cpu, "CPU", "numpy (CPU)"
    options["mode"] = mode
    log(f"GPU {mode} mode" + (f" ({why})" if why else ""))

    def gpu(o, d, L, P, c, n, r, reach=None, clip=None, flush=None):
        return estimate.disc_flux(o, d, L, P, c, n, r, backend="gpu", end_tolerance=settings.end_tolerance,
                                  reach=reach, clip=clip, flush=flush, **options)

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
    scale = effective_radius_scale(settings)
    grow_cap = AUTO_GROW_CAP * scene_bounds(scene).radius if settings.radius_scale <= 0 else np.inf
    discs = [m if isinstance(m, DiscSet) else build_discs(m, settings.radius, scale, settings.curvature_bias,
                                                          grow_cap)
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
    inward = np.concatenate([d.inward if d.inward is not None else np.zeros((len(d), 3)) for d in discs])
    timings["discs"] = time.perf_counter() - t
    log(f"{len(radii):,} discs, radius {np.median(radii):.4g} (median)"
        + (f", {scale:.2f} x the mesh spacing" if settings.radius <= 0 else ""))
    check()

    t = time.perf_counter()
    tracer = PhotonTracer(scene, max_bounces=settings.max_bounces, seed=settings.seed, sampler=settings.sampler)
    flux_fn, backend, renderer = _gpu_flux_fn(settings, warnings, log)
    shadowed = shadow_ray_lights(tracer.emitters) if settings.direct == "shadow_rays" else []
    tracer.direct_lights = set(shadowed)
    timings["tracer_setup"] = time.perf_counter() - t
    log(f"backend {backend}: {renderer}")
    area, clip = np.pi * radii * radii, None
    state = {"flux_fn": flux_fn, "backend": backend, "renderer": renderer, "t_trace": 0.0, "t_est": 0.0,
             "segments": 0, "flush": None}

    def flux_of(seg):
        if seg.direct is not None and seg.direct.any():
            # First segments of shadow-rayed lights: their direct light comes from direct_light().
            keep = ~seg.direct
            seg = type(seg)(seg.origins[keep], seg.directions[keep], seg.lengths[keep], seg.power[keep],
                            seg.bounce[keep])
        scalar = seg.power.mean(axis=1, keepdims=True)
        P = np.concatenate([seg.power, scalar * scalar], axis=1)
        try:
            return state["flux_fn"](seg.origins, seg.directions, seg.lengths, P, centers, normals, radii, reach,
                                    clip, state["flush"])
        except Exception as exc:
            if state["backend"] != "GPU":
                raise
            msg = f"GPU backend failed ({exc}); finishing on the CPU backend"
            warnings.append(msg)
            log(f"warning: {msg}")
            state["flux_fn"], state["backend"], state["renderer"] = _gpu_flux_fn(BakeSettings(backend="CPU"),
                                                                                   warnings, log)
            return state["flux_fn"](seg.origins, seg.directions, seg.lengths, P, centers, normals, radii, reach,
                                    clip, state["flush"])

    def run(n, stream, on_batch=None, halves=None):
        """Flux of n photons (powers normalised to n), batch by batch.

        ``halves`` (2, M): receives the channel-mean flux of the even and of the odd batches (at least two
        batches are then traced), from which the QMC noise is measured (see noise_scale()).
        """
        acc = np.zeros((len(radii), 4))
        bs = settings.batch_size if halves is None else max(1, min(settings.batch_size, -(-int(n) // 2)))
        it = tracer.batches(n, bs, should_cancel=should_cancel, stream=stream)
        done, bi = 0, 0
        while True:
            t = time.perf_counter()
            try:
                seg = next(it)
            except StopIteration:
                return acc
            state["t_trace"] += time.perf_counter() - t
            check()
            t = time.perf_counter()
            a = flux_of(seg)
            acc += a
            if halves is not None:
                halves[bi % 2] += a[:, :3].mean(axis=1)
            bi += 1
            state["t_est"] += time.perf_counter() - t
            state["segments"] += len(seg)
            done = min(n, done + bs)
            if on_batch is not None:
                on_batch(done)

    light_weights = None
    if settings.importance and len(tracer.emitters) > 1:
        t = time.perf_counter()
        light_weights = _pilot_weights(tracer, run, area, settings, log)
        tracer.weights = np.asarray(light_weights)
        tracer.emitted_power[:] = 0
        timings["pilot"] = time.perf_counter() - t

    n_photons = int(settings.photons)
    adaptive = settings.quality > 0 or settings.time_budget > 0
    vertex = np.concatenate([np.full(len(d), not isinstance(m, DiscSet)) for d, m in zip(discs, meshes)])
    if settings.radius <= 0 and settings.min_crossings > 0 and not adaptive and vertex.any():
        t = time.perf_counter()
        radii, reach = _density_radii(run, radii, reach, vertex, discs, n_photons, settings, log)
        area = np.pi * radii * radii
        tracer.emitted_power[:] = 0
        timings["pilot_radius"] = time.perf_counter() - t
    if settings.clip:
        t = time.perf_counter()
        clip, radii, area = clip_discs(centers, normals, radii, reach, tracer.tracer.intersect, scene.face_normals,
                                       inward)
        cut = (clip[..., 3] < 1e29).sum(axis=1)
        n_clipped = int((cut > 0).sum())
        clip = clip if n_clipped else None
        timings["clip"] = time.perf_counter() - t
        log(f"{n_clipped:,} discs clipped against nearby geometry ({int((cut > 1).sum()):,} by more than one wall)")
    if settings.flush_gather:  # discs in a flat opaque surface: crossings by the end-point gather (crossings.py)
        t = time.perf_counter()
        state["flush"] = flush_discs(centers, normals, radii, scene.triangles, tracer.tracer.intersect,
                                     opaque=~scene.maybe_transparent, reach=reach, clip=clip)
        timings["flush"] = time.perf_counter() - t
        log(f"{int(state['flush'].sum()):,} discs flush with their surface (end-point gather)")
    start = 0
    for ds in discs:  # the report's discs carry the radii the estimate used
        ds.radii = radii[start:start + len(ds)].copy()
        start += len(ds)
    M = len(radii)
    d_flux, d_var = np.zeros((M, 3)), np.zeros(M)
    if shadowed:
        t = time.perf_counter()
        side = own_side(inward, radii)
        # Through alpha-cut or transparent surfaces, shadow rays pass at random with their transparency.
        shadow = (StochasticShadows(tracer.tracer, scene, tracer.eps, settings.seed) if tracer.any_transparent
                  else tracer.tracer)
        E_d, var_d = direct_light(tracer.emitters, shadowed, shadow, centers, normals, tracer.eps,
                                  side=side, samples=settings.direct_samples, seed=settings.seed)
        d_flux, d_var = E_d * area[:, None], var_d * area * area
        timings["direct"] = time.perf_counter() - t
        log(f"direct light of {len(shadowed)} of {len(tracer.emitters)} light(s) by shadow rays")
    check()

    def with_direct(a):
        """Photon flux and squared-power sums with the direct light's flux and variance added."""
        return np.column_stack([a[:, :3] + d_flux, a[:, 3] + d_var])

    t_start = time.perf_counter()
    stop = "photons"
    noise_k2 = 1.0
    if not adaptive:
        def on_batch(done):
            if progress is not None:
                progress(0.05 + 0.9 * done / n_photons, f"{done:,} / {n_photons:,} photons")
            log(f"  {done:,} / {n_photons:,} photons traced and estimated")

        halves = np.zeros((2, len(radii))) if settings.sampler == "qmc" else None
        acc = run(n_photons, 0, on_batch, halves)
        if halves is not None:
            # The two halves' difference estimates the variance of their sum (slightly over: QMC halves
            # are negatively correlated, so this stays on the safe side).
            noise_k2 = noise_scale((halves[0] - halves[1]) ** 2, acc[:, 3], area)
            acc[:, 3] *= noise_k2
        err = expected_error(with_direct(acc), area)
        used = n_photons
    else:
        # Independent runs of one batch each, averaged: the estimate after k runs is their mean, and the
        # sum of squared powers of that mean is the runs' sum over k^2.
        B = int(settings.batch_size)
        total = np.zeros((len(radii), 4))
        s1, s2 = np.zeros(len(radii)), np.zeros(len(radii))  # per-run channel-mean flux: sum, sum of squares
        k = 0
        while True:
            a = run(B, k + 1)
            total[:, :3] += a[:, :3]
            total[:, 3] += a[:, 3]
            fm = a[:, :3].mean(axis=1)
            s1 += fm
            s2 += fm * fm
            k += 1
            acc = np.column_stack([total[:, :3] / k, total[:, 3] / (k * k)])
            if settings.sampler == "qmc":
                # Runs are independent QMC estimates: the variance of their mean from their spread.
                noise_k2 = noise_scale(np.maximum(s2 - s1 * s1 / k, 0.0) / (k * max(k - 1, 1)), acc[:, 3],
                                       area) if k > 1 else 1.0
                acc[:, 3] *= noise_k2
            err = expected_error(with_direct(acc), area)
            elapsed = time.perf_counter() - t_start
            log(f"  {k * B:,} photons: expected error {err:.2%}")
            if progress is not None:
                fr = [elapsed / settings.time_budget if settings.time_budget > 0 else 0.0,
                      (settings.quality / err) ** 2 if settings.quality > 0 and err > 0 else 0.0]
                progress(0.05 + 0.9 * min(1.0, max(fr)), f"{k * B:,} photons, expected error {err:.2%}")
            if settings.quality > 0 and err <= settings.quality:
                stop = "quality"
                break
            if settings.time_budget > 0 and elapsed >= settings.time_budget:
                stop = "time budget"
                break
            if (k + 1) * B > settings.max_photons:
                stop = "photon cap"
                break
        used = k * B
        tracer.emitted_power /= k
        if stop != "quality" and settings.quality > 0:
            warnings.append(f"stopped at the {stop} with an expected error of {err:.2%} "
                            f"(asked for {settings.quality:.2%})")
    n_seg = state["segments"]
    backend, renderer = state["backend"], state["renderer"]
    t_trace, t_est = state["t_trace"], state["t_est"]
    timings["trace"] = t_trace
    timings["estimate"] = t_est

    t = time.perf_counter()
    values, noise = [], []
    start = 0
    for ds in discs:
        sl = slice(start, start + len(ds))
        start += len(ds)
        flux = acc[sl, :3]
        if clip is not None and settings.recentre and ds.neighbours is not None:
            off = centroid_offsets(clip[sl], radii[sl], normals[sl])
            E = flux / np.maximum(area[sl], 1e-300)[:, None]
            flux = recentre(E, centers[sl], normals[sl], off, ds.neighbours,
                            max_offset=0.45 * radii[sl]) * area[sl][:, None]
        flux = flux + d_flux[sl]  # taken at the centre: nothing to recentre
        values.append(quantities.from_flux(flux, radii[sl], ds.albedo, settings.quantity, area[sl]))
        noise.append(quantities.relative_noise(flux.mean(axis=1), acc[sl, 3] + d_var[sl]))
    timings["quantities"] = time.perf_counter() - t
    if progress is not None:
        progress(1.0, "estimated")
    return BakeReport(discs, values, noise, timings, used, n_seg, backend, renderer,
                      tracer.emitted_power.copy(), warnings, err, stop, light_weights,
                      noise_factor=float(np.sqrt(noise_k2)), radius_scale=scale)


def _density_radii(run, radii, reach, vertex, discs, n_photons, settings, log):
    """Grow the automatic radius of discs that would see too few crossings (the local photon density).

    A pilot of 5% of the photons (at least 20,000, at most a quarter of them) gives each disc its effective number of crossings,
    K = (sum phi)^2 / sum phi^2; scaled to the full run, discs expecting fewer than ``min_crossings``
    grow by sqrt(min_crossings / K) (noise ~ 1/r), at most ``max_growth`` times and never past their
    curvature cap (bias ~ r^2). Discs that saw no crossing at all grow by the maximum. Their concave
    reach grows with the square of the factor (it is ~r^2 past the neighbour ring).
    """
    n_pilot = max(n_photons // 20, min(20_000, n_photons // 4), 1)
    acc = run(n_pilot, 20_000)
    flux = acc[:, :3].mean(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        K = np.where(acc[:, 3] > 0, flux * flux / acc[:, 3], 0.0) * (n_photons / n_pilot)
        grow = np.where(K > 0, np.sqrt(settings.min_crossings / np.maximum(K, 1e-300)), settings.max_growth)
    grow = np.where(vertex, np.clip(grow, 1.0, settings.max_growth), 1.0)
    cap = np.concatenate([d.radius_cap if d.radius_cap is not None else np.full(len(d), np.inf) for d in discs])
    new = np.minimum(radii * grow, np.maximum(cap, radii))
    g = new / np.maximum(radii, 1e-300)
    log(f"{int((g > 1.001).sum()):,} discs grown for the photon density (median factor {np.median(g):.2f})")
    return new, (None if reach is None else reach * g * g)


def _pilot_weights(tracer, run, area, settings, log):
    """Photon split over the lights from a pilot run of each: by its contribution to the baked discs.

    A light none of whose pilot photons reaches a disc gets weight 0 and costs nothing more (its
    contribution is taken as 0: with n pilot photons and no hit, the chance that it carries more than
    3/n of its power to the discs is under 5%). The others get weights in proportion to the sum of E
    they add, but at least 10% of their share by power, so a light that was unlucky in the pilot is
    not starved.
    """
    E = len(tracer.emitters)
    contrib = np.zeros(E)
    for e in range(E):
        tracer.weights = np.eye(E)[e]
        acc = run(int(settings.pilot_photons), 10_000 + e)
        contrib[e] = float((acc[:, :3].mean(axis=1) / np.maximum(area, 1e-300)).sum())
    power = np.array([em.scalar_power for em in tracer.emitters])
    share = power / power.sum()
    if contrib.sum() <= 0:
        return list(share)
    w = contrib / contrib.sum()
    w = np.where(contrib > 0, np.maximum(w, 0.1 * share), 0.0)
    for e in np.nonzero(contrib == 0)[0]:
        log(f"light {e} ({tracer.emitters[e].name}): no pilot photon reached the baked objects; skipped")
    return list(w / w.sum())
