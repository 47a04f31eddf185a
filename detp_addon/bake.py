# SPDX-License-Identifier: GPL-3.0-or-later
"""One bake, start to end, on arrays: Scene + meshes -> values per element.

``bake()`` is a pipeline of named stages, read top to bottom (their table, inputs and outputs:
docs/development.md, "The bake: a pipeline of stages"). The photon passes sum batches of the core
(batches.py) through a runner; in this process (LocalBatches) batches are traced and estimated one after the
other, so memory is bounded by one batch of segments. Also here: BakeSettings and the extension's defaults table (EXTENSION_DEFAULTS).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import estimate, quantities
from .backends import make_backend
from .batches import BatchFlux, FluxSum, PhotonPlan, Targets, add_batch, batch_clock, batch_flux
from .clock import Clock
from .clipping import (MAX_CHORDS, NO_CLIP, centroid_offsets, clip_discs, recentre, region_moments,
                       through_chords, through_limits)
from .coincident import coincident_warning, coverage
from .crossings import flush_discs
from .planes import plane_groups, snap_normals
from .direct import DIRECTS, direct_light, samples_for, shadow_ray_lights
from .discs import DiscError, DiscSet, MeshArrays, build_discs, corner_offsets, own_side
from .emission import scene_bounds
from .errors import SettingsError
from .frame import far_warning, local_origin, scene_to_local, target_to_local
from .noise import expected_error, half_difference, noise_scale, recentre_factor
from .cache_keys import arrays_key
from .memo import MEMO, cached
from .photons import SAMPLERS, Cancelled, PhotonTracer
from .scene import Scene

__all__ = ["BakeSettings", "BakeReport", "EXTENSION_DEFAULTS", "bake", "Cancelled", "LocalBatches"]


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
    batch_size: int = 1 << 19  # photons per batch (memory: ~200 MB of segments); an open pass runs OPEN_RUN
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
    direct_samples: int = 0  # shadow rays per disc and area light (or sun with an angle); 0 = from the photons
    # Photon batches on a Dask cluster (distributed.py): a LocalCluster of this many worker processes, or
    # the running cluster whose scheduler is at this address (tcp://HOST:8786). Neither: in process.
    cluster_workers: int = 0
    scheduler: str = ""
    # The one budget of what the estimators keep between photon batches (memo.MEMO: gather grids, the plane
    # index, the GPU walk's grid tables, a Dask worker's tracers), in MB; past it the oldest goes.
    cache_mb: int = 2048
    # Denoised by the mesh filter (vertices) or the texel filter (lightmaps), denoise.py: weights from each
    # element's measured noise, the noise left measured on the held-out halves (stage_denoise). Off here (the
    # engine's tests pin the plain estimator); the extension's setting (scene.detp.denoise) defaults to on.
    # Strength: its reach.
    denoise: bool = False
    denoise_strength: float = 1.0

    def validate(self):
        """Refuse settings out of range (a SettingsError naming the setting and its range; nothing is clamped).
        The numeric ranges are ranges.RANGES, which the command line and scene.detp share."""
        from . import ranges

        ranges.check_all({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        if self.backend not in ("GPU", "CPU"):
            raise SettingsError(f"backend must be 'GPU' or 'CPU', not {self.backend!r}")
        if self.quantity not in quantities.QUANTITIES:
            raise SettingsError(f"quantity must be one of {', '.join(quantities.QUANTITIES)}")
        if self.sampler not in SAMPLERS:
            raise SettingsError(f"sampler must be one of {', '.join(SAMPLERS)}, not {self.sampler!r}")
        if self.direct not in DIRECTS:
            raise SettingsError(f"direct must be one of {', '.join(DIRECTS)}, not {self.direct!r}")
        if not 0.0 <= self.end_tolerance < 1.0:  # (a NaN fails these comparisons too)
            raise SettingsError(f"end_tolerance must be in [0, 1), not {self.end_tolerance}")
        if not (self.curvature_bias >= 0 and self.min_crossings >= 0 and self.max_growth >= 1):
            raise SettingsError("curvature_bias and min_crossings must be >= 0, max_growth >= 1")
        if int(self.cluster_workers) > 0 and str(self.scheduler).strip():
            raise SettingsError("a distributed bake takes local cluster workers or a scheduler's address, not both")



def _engine_default(name):
    return BakeSettings.__dataclass_fields__[name].default


# The extension's settings (scene.detp's properties, the command line's options, the preferences) and their
# defaults, written once: the engine's settings take BakeSettings' defaults, in scene.detp's spelling (enum
# values upper case). The extension differs from the engine on one: ``direct`` (users get shadow rays; the
# engine's default is the plain estimator its tests pin). The output settings (what to write, where) are the
# extension's own. operators/properties.py, operators/cli.py and operators/bake_job.py read this table.
EXTENSION_DEFAULTS = {
    "photons": _engine_default("photons"),
    "max_bounces": _engine_default("max_bounces"),
    "radius": _engine_default("radius"),
    "radius_scale": _engine_default("radius_scale"),
    "sampler": _engine_default("sampler").upper(),
    "direct": "SHADOW_RAYS",
    "direct_samples": _engine_default("direct_samples"),
    "backend": _engine_default("backend"),  # the preference's default; scene.detp's is "DEFAULT" (= it)
    "quantity": _engine_default("quantity"),
    "seed": _engine_default("seed"),
    "quality": _engine_default("quality"),
    "time_budget": _engine_default("time_budget"),
    "max_photons": _engine_default("max_photons"),  # the cap of an open-ended bake without a photon count
    # the extension denoises its bakes (the engine's default is off: see BakeSettings): lightmaps by Blender's Open
    # Image Denoise where it has it (else the texel filter), colour attributes by the mesh filter (docs/denoise.md)
    "denoise": "OIDN",
    "denoise_strength": _engine_default("denoise_strength"),
    # The output: what is written, and where.
    "materials": "FULL",
    "target": "VERTEX_COLORS",
    "attribute": "DETP_Lighting",
    "write_noise": False,
    "resolution": 512,
    "uv_map": "",
    "texels_per_meter": 0.0,
    "margin": 16,
    "output_dir": "//detp_bake/",
}

# What ``expected_relative_rmse`` measures, written beside it in every report (issue 23: the expected error
# must not read as the whole error where the bake cannot measure a bias).
EXPECTED_ERROR_COVERS = ("the noise of the photons and shadow rays only (RMS over the discs of their standard "
                         "error, over the mean); not bias: the disc's average over its area, recentring, "
                         "contact lines, coincident faces and a scene far from the origin (see the warnings), "
                         "a denoiser's blur (Open Image Denoise's error against Cycles on the interiors' "
                         "lightmaps read 1.1-2.8x this figure: docs/denoise.md), nor a difference of light "
                         "models from Cycles")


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
    distributed: dict | None = None  # a cluster's bake: distributed.ClusterBatches.info(); None in process
    denoise: dict | None = None  # stage_denoise's account (mode, strength, measured errors); None: not asked for
    # (E, var) per disc behind expected_error (the channel-mean irradiance and its variance, E NaN where the disc
    # has no area): a lightmap baked in pieces (pieces.py) sums them over the texels each piece keeps.
    error_terms: tuple | None = None
    # The part of ``values`` (M_k, 3) per mesh, in the same quantity, of the shadow-rayed lights of next to no
    # noise (direct_light's ``exact``: point and spot lights of radius 0, suns, noisy in their penumbrae only),
    # and its share of each disc's variance (M_k,) in [0, 1]. None where there is none, or where the engine
    # denoised. A denoiser after the bake that must not blur it (bake_job._oidn: lightmaps through Open Image
    # Denoise) sets it aside and adds it back after.
    exact_direct: list | None = None
    exact_share: list | None = None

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
            "expected_error_covers": EXPECTED_ERROR_COVERS,
            "stop_reason": self.stop_reason,
            "noise_factor": round(self.noise_factor, 4),
            "radius_scale": round(self.radius_scale, 4),
            "light_weights": self.light_weights,
            "emitted_power_w": [float(x) for x in self.emitted_power],
            "warnings": list(self.warnings),
            "distributed": self.distributed,
            "denoise": self.denoise or {"mode": "OFF"},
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


# -- the pipeline ------------------------------------------------------------------------------------------------
# bake() runs the stage_* functions below top to bottom, each of explicit inputs and outputs: their one
# description is docs/development.md's table.
# The photon passes and pilots sum batches of the core (batches.py) through a runner: LocalBatches here; a
# cluster's runner has the same ``sum`` and gives the same bits.


class LocalBatches:
    """Photon batches traced and estimated in this process, one after the other, tree-summed (FluxSum).

    ``sum(targets, plan, indices=None, squares=False, on_batch=None) -> BatchFlux`` is all the passes use;
    ``on_batch(result)`` is called after each batch (progress). ``stats`` adds up what every sum cost
    (seconds tracing, seconds estimating, segments traced: a ``clock.Clock``) for the report.
    """

    def __init__(self, tracer: PhotonTracer, backend, should_cancel=None):
        self.tracer, self.backend, self.should_cancel = tracer, backend, should_cancel
        self.stats = batch_clock()

    def sum(self, targets: Targets, plan: PhotonPlan, indices=None, *, squares=False, on_batch=None) -> BatchFlux:
        total = FluxSum()
        for k, i in enumerate(range(plan.n_batches) if indices is None else indices):
            if self.should_cancel is not None and self.should_cancel():
                raise Cancelled()
            result = batch_flux(self.tracer, targets, self.backend, plan, i, squares=squares)
            total.add(k, result)
            add_batch(self.stats, result)
            if on_batch is not None:
                on_batch(result)
        return total.total()


@dataclass
class Direct:
    """Direct light by shadow rays at the disc centres, as flux over the (clipped) disc area."""

    flux: np.ndarray  # (M, 3)
    var: np.ndarray  # (M,) variance of its channel mean
    exact: np.ndarray | None = None  # (M, 3) the part of flux of next to no noise (direct_light's ``exact``)
    exact_var: np.ndarray | None = None  # (M,) its part of var

    @classmethod
    def none(cls, M):
        return cls(np.zeros((M, 3)), np.zeros(M))

    def rescaled(self, rows, f):
        """A new Direct with the flux of ``rows`` times f (their variance times f^2), the exact part with it: a
        disc's direct light is per unit area, so its flux follows a new area (f = new / old)."""
        def times(x, g):
            if x is None:
                return None
            x = x.copy()
            x[rows] *= g
            return x

        f2 = f * f
        return Direct(times(self.flux, f[:, None]), times(self.var, f2), times(self.exact, f[:, None]),
                      times(self.exact_var, f2))

    def added_to(self, acc):
        """Photon flux and squared-power sums with the direct light's flux and variance added."""
        return np.column_stack([acc[:, :3] + self.flux, acc[:, 3] + self.var])


@dataclass
class Photons:
    """A photon pass' estimate, before the noise stage."""

    acc: np.ndarray  # (M, 4) flux RGB and the sum of squared channel-mean powers (independent-photon variance)
    measured_var: np.ndarray | None  # (M,) a measured variance of the channel-mean flux (QMC), else None
    photons: int
    emitted: np.ndarray  # (3,) the power the estimate is normalised to
    stop: str  # 'photons', 'quality', 'time budget' or 'photon cap'
    # (M,) a zero-mean flux perturbation of the size of the photon noise (noise.half_difference: even minus
    # odd batches or runs), from which recentring's share of the noise is measured; None: not measured
    delta: np.ndarray | None = None


@dataclass
class Noise:
    """The noise stage's outcome: acc with its fourth column at the measured noise level, the factor."""

    acc: np.ndarray
    k2: float  # measured noise over the independent-photon noise, squared (noise_scale)
    expected_error: float


_SETUP = MEMO.space("bake.setup")  # the discs, the clipping and the coincident coverage, kept for a next bake


def _discs_of(mesh: MeshArrays, radius, scale, curvature_bias, grow_cap) -> DiscSet:
    """build_discs, kept for the mesh's next bake with the same radius (it reads only the mesh's arrays)."""
    args = (float(radius), float(scale), float(curvature_bias), float(grow_cap))
    arrays = [getattr(mesh, f.name) for f in dataclasses.fields(mesh) if f.name != "name"]
    key = arrays_key(*arrays, prefix=repr((mesh.name, args)).encode())
    return cached(_SETUP, key, lambda: build_discs(mesh, *args))


def stage_discs(scene, meshes, settings):
    """Discs of every target (built from a MeshArrays, or a ready DiscSet used as it is), the radius scale
    used, and warnings."""
    scale = effective_radius_scale(settings)
    grow_cap = AUTO_GROW_CAP * scene_bounds(scene).radius if settings.radius_scale <= 0 else np.inf
    discs = [m if isinstance(m, DiscSet) else _discs_of(m, settings.radius, scale, settings.curvature_bias,
                                                         grow_cap)
             for m in meshes]
    if not discs or sum(len(d) for d in discs) == 0:
        raise DiscError("nothing to bake: no discs")
    warnings = [f"{ds.name}: {ds.n_degenerate} elements have no usable normal (zero-area faces); they are "
                "written as 0" for ds in discs if ds.n_degenerate]
    return discs, scale, warnings


def targets_of(discs: list[DiscSet]) -> Targets:
    """The bake's discs concatenated (not clipped yet)."""
    reach = np.concatenate([d.reach if d.reach is not None else np.zeros(len(d)) for d in discs])
    return Targets(np.concatenate([d.centers for d in discs]), np.concatenate([d.normals for d in discs]),
                   np.concatenate([d.radii for d in discs]), reach if reach.max(initial=0) > 0 else None, None)


def stage_tracer(scene, settings):
    """The photon tracer, and the lights whose direct light is shadow-rayed (their photons' first segments
    are flagged, and left out of the estimate)."""
    tracer = PhotonTracer(scene, max_bounces=settings.max_bounces, seed=settings.seed, sampler=settings.sampler)
    shadowed = shadow_ray_lights(tracer.emitters) if settings.direct == "shadow_rays" else []
    return (tracer.shadow_rayed(shadowed) if shadowed else tracer), shadowed


def stage_light_split(tracer, runner, targets, settings, log):
    """Photon split over the lights from a pilot run of each: by its contribution to the baked discs.

    A light none of whose pilot photons reaches a disc gets weight 0 and costs nothing more (its
    contribution is taken as 0: with n pilot photons and no hit, the chance that it carries more than
    3/n of its power to the discs is under 5%). The others get weights in proportion to the sum of E
    they add, but at least 10% of their share by power, so a light that was unlucky in the pilot is
    not starved.
    """
    E = len(tracer.emitters)
    contrib = np.zeros(E)
    area = targets.area
    for e in range(E):
        plan = tracer.plan(int(settings.pilot_photons), settings.batch_size, 10_000 + e, np.eye(E)[e])
        acc = runner.sum(targets, plan).acc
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


def stage_density_radii(tracer, runner, targets, weights, vertex, discs, settings, log) -> Targets:
    """Grow the automatic radius of discs that would see too few crossings (the local photon density).

    A pilot of 5% of the photons (at least 20,000, at most a quarter of them) gives each disc its effective
    number of crossings, K = (sum phi)^2 / sum phi^2; scaled to the full run, discs expecting fewer than
    ``min_crossings`` grow by sqrt(min_crossings / K) (noise ~ 1/r), at most ``max_growth`` times and never
    past their curvature cap (bias ~ r^2). Discs that saw no crossing at all grow by the maximum. Their
    concave reach grows with the square of the factor (it is ~r^2 past the neighbour ring). Only vertex
    discs (``vertex``) grow.
    """
    n_photons = int(settings.photons)
    n_pilot = max(n_photons // 20, min(20_000, n_photons // 4), 1)
    acc = runner.sum(targets, tracer.plan(n_pilot, settings.batch_size, 20_000, weights)).acc
    radii, reach = targets.radii, targets.reach
    flux = acc[:, :3].mean(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        K = np.where(acc[:, 3] > 0, flux * flux / acc[:, 3], 0.0) * (n_photons / n_pilot)
        grow = np.where(K > 0, np.sqrt(settings.min_crossings / np.maximum(K, 1e-300)), settings.max_growth)
    grow = np.where(vertex, np.clip(grow, 1.0, settings.max_growth), 1.0)
    cap = np.concatenate([d.radius_cap if d.radius_cap is not None else np.full(len(d), np.inf) for d in discs])
    new = np.minimum(radii * grow, np.maximum(cap, radii))
    g = new / np.maximum(radii, 1e-300)
    log(f"{int((g > 1.001).sum()):,} discs grown for the photon density (median factor {np.median(g):.2f})")
    return dataclasses.replace(targets, radii=new, reach=None if reach is None else reach * g * g)


def setup_key(name: bytes, scene: Scene, *arrays) -> str:
    """The cache key of a set-up stage that reads ``arrays`` and the scene's triangles (through its
    intersect): their bytes, dtypes and shapes (arrays_key)."""
    return arrays_key(scene.triangles, *arrays, prefix=name)


def stage_coverage(tracer, targets: Targets, inward):
    """coincident.coverage of the discs (uncovered share, side), kept for the scene's next bake (it reads
    only the discs and the scene's triangles)."""
    side = own_side(inward, targets.radii)
    key = setup_key(b"coverage", tracer.scene, targets.centers, targets.normals, targets.radii, side)
    return cached(_SETUP, key, lambda: coverage(targets.centers, targets.normals, targets.radii,
                                                tracer.scene.triangles, tracer.coincident_pairs, tracer.intersect,
                                                side))


def stage_clip(tracer, targets: Targets, inward, log, offsets=None):
    """Clip discs against nearby walls (clipping.py): the targets with their chords (None if no disc was
    cut) and clipped radii, the discs' areas after clipping, and (M, 3) the in-plane normal of a surface
    passing through a disc whose faces lie on both of its sides (0 where none; such a disc is not cut, and
    its shadow rays are taken on both sides, ``stage_direct``), and (M,) the share of such a disc's corners
    on that normal's side (``offsets``, discs.corner_offsets: 0.5 without them)."""
    def make():
        through = np.zeros((len(targets), 3))
        through_w = np.full(len(targets), 0.5)
        clip, radii, area = clip_discs(targets.centers, targets.normals, targets.radii, targets.reach,
                                       tracer.intersect, tracer.scene.face_normals, inward, through, offsets,
                                       through_w)
        return clip, radii, area, through, through_w

    # It reads only the discs and the scene's triangles (tracer.intersect's), so a scene baked again with the
    # same discs takes it from the cache (memo.cached)
    key = setup_key(b"clip", tracer.scene, targets.centers, targets.normals, targets.radii, targets.reach,
                    tracer.scene.face_normals, inward, offsets)
    clip, radii, area, through, through_w = cached(_SETUP, key, make)
    cut = (clip[..., 3] < 1e29).sum(axis=1)
    n_clipped = int((cut > 0).sum())
    log(f"{n_clipped:,} discs clipped against nearby geometry ({int((cut > 1).sum()):,} by more than one wall)")
    n_through = int((np.abs(through) > 0).any(axis=1).sum())
    if n_through:
        log(f"{n_through:,} discs on a surface passing through them, its faces on both sides: both sides' mean")
    return dataclasses.replace(targets, radii=radii, clip=clip if n_clipped else None), area, through, through_w


def stage_strips(discs, targets: Targets, area, log):
    """Discs on cylinder-like surfaces cut to a strip (``discs.strip_chords``): their two chords go in the last
    chord slots (the nearest walls' keep the first), and their areas are the cut regions'."""
    if all(d.strip is None for d in discs):
        return targets, area
    S = np.concatenate([d.strip if d.strip is not None else np.tile([0.0, 0.0, 0.0, NO_CLIP], (len(d), 2, 1))
                        for d in discs])
    rows = np.nonzero(S[:, 0, 3] < NO_CLIP / 2)[0]
    if not len(rows):
        return targets, area
    clip = np.zeros((len(targets), MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    if targets.clip is not None:
        clip[:] = targets.clip
    walls = clip[rows]
    walls = np.take_along_axis(walls, np.argsort(walls[..., 3], axis=1, kind="stable")[..., None], axis=1)
    clip[rows] = np.concatenate([walls[:, :MAX_CHORDS - 2], S[rows]], axis=1)
    area = np.array(area, dtype=np.float64, copy=True)
    area[rows] = region_moments(targets.radii[rows], clip[rows], targets.normals[rows])[0]
    log(f"{len(rows):,} discs on cylinder-like surfaces cut to strips along them")
    return dataclasses.replace(targets, clip=clip), area


# A disc with a surface through it (stage_clip) is cut to a strip along that surface's line, of half-width
# THROUGH_STRIP of its radius (stage_through_strips). Each of its halves reads its side over the half, and
# clipping.through_limits moves that to the side's limit at the line by a linear model from the neighbours;
# where one side's light changes faster than linearly near the line, the residue grows with the half's
# centroid's distance from the line: 4 r / (3 pi) = 0.42 r for the half-disc, 0.24 r for a strip of r / 2
# (0.12 r for r / 4) on 0.61 (0.31) of the disc's area. Measured (docs/user_scenes.md): a floor under a wall with
# a light 0.18 m from the line read 1.43x the limits' mean with the half-disc, 0.94x with r / 2; the through
# room's wall_x1 roof line 1.33x -> 1.27x Cycles at 8 M photons (1.24x with r / 4), its lines' noise as
# before with r / 2 (no vertex over 1.45x its 32 M value) but up with r / 4 (up to 1.61x): so r / 2.
THROUGH_STRIP = 0.5


def _put_chords(clip, rows, u, D):
    """Write chord (u[k], D[k]) into the first free slot of each disc rows[k] of ``clip`` (M, MAX_CHORDS, 4), in
    place; a disc with no free slot is left as it is. Returns the rows written."""
    free = clip[rows, :, 3] >= NO_CLIP / 2
    some = free.any(axis=1)
    rows, slot = rows[some], np.argmax(free[some], axis=1)
    clip[rows, slot, :3] = np.asarray(u)[some]
    clip[rows, slot, 3] = np.asarray(D)[some]
    return rows


def stage_through_strips(targets: Targets, area, through, log):
    """Discs with a surface through them (``through`` (M, 3), its in-plane normal, 0 where none: stage_clip)
    cut to a strip of half-width THROUGH_STRIP x r along the line, two chords (+-through, a) in their free
    chord slots (the walls' and cylinder strips' keep theirs; a disc with under two free slots stays whole).
    Returns (targets, area, half-width (M,): a, r where not cut)."""
    half = np.array(targets.radii, dtype=np.float64, copy=True)
    if through is None or THROUGH_STRIP >= 1:
        return targets, area, half
    rows = np.nonzero((np.abs(through) > 0).any(axis=1))[0]
    if not len(rows):
        return targets, area, half
    clip = np.zeros((len(targets), MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    if targets.clip is not None:
        clip[:] = targets.clip
    free = clip[rows, :, 3] >= NO_CLIP / 2
    rows = rows[free.sum(axis=1) >= 2]
    if not len(rows):
        return targets, area, half
    a = THROUGH_STRIP * targets.radii[rows]
    for sign in (1.0, -1.0):
        _put_chords(clip, rows, sign * through[rows], a)
    half[rows] = a
    area = np.array(area, dtype=np.float64, copy=True)
    area[rows] = region_moments(targets.radii[rows], clip[rows], targets.normals[rows])[0]
    log(f"{len(rows):,} discs on a surface passing through them cut to strips along it")
    return dataclasses.replace(targets, clip=clip), area, half


# A disc with a surface through it whose neighbour along the line reads a shadow-rayed light that differs from
# its own by more than this share of the larger (a sun's shadow edge crosses the line between them) is cut
# half way to that neighbour (stage_line_steps).
LINE_STEP = 0.5


def stage_line_steps(discs, targets: Targets, area, through, direct: Direct, log):
    """Discs with a surface through them (``through``: stage_clip) cut across the line half way to a line
    neighbour (a mesh neighbour that is such a disc too, on the line) where their shadow-rayed direct light
    steps (by over LINE_STEP of the larger). A shadow edge that crosses the line crosses both surfaces at the
    corner they make, so the indirect light there, from the lit part of the other surface, steps along the
    line too; the through strip runs +-r along the line and its photons averaged across the step (a vertex
    5 cm into the window wall's shadow read 2.3-2.5x Cycles, docs/user_scenes.md). A chord in a free slot,
    u the direction to the neighbour, D half the distance; the direct light is per unit area, so its flux
    follows the new area. Returns (targets, area, direct)."""
    if through is None or LINE_STEP <= 0 or targets.clip is None:
        return targets, area, direct
    both = (np.abs(through) > 0).any(axis=1)
    if not both.any():
        return targets, area, direct
    pairs = [ds.neighbours + sl.start for ds, sl in zip(discs, target_slices(discs))
             if ds.neighbours is not None and len(ds.neighbours)]
    if not pairs:
        return targets, area, direct
    pairs = np.concatenate(pairs)
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    keep = both[a] & both[b]
    a, b = a[keep], b[keep]
    c, r = targets.centers, targets.radii
    d = c[b] - c[a]
    L = np.sqrt((d * d).sum(axis=1))
    on_line = np.abs(np.einsum("ij,ij->i", d, through[a])) <= 1e-3 * r[a]
    Ed = direct.flux.mean(axis=1) / np.maximum(area, 1e-300)
    hi = np.maximum(Ed[a], Ed[b])
    step = on_line & (hi > 0) & (np.abs(Ed[a] - Ed[b]) > LINE_STEP * hi) & (0.5 * L < r[a]) & (L > 0)
    a, d, L = a[step], d[step], L[step]
    if not len(a):
        return targets, area, direct
    clip = np.array(targets.clip, dtype=np.float64, copy=True)
    order = np.argsort(a, kind="stable")
    a, d, L = a[order], d[order], L[order]
    first = np.concatenate([[True], a[1:] != a[:-1]])
    # A line disc has at most two line neighbours: one cut per row a round (a disc with every slot taken stays
    # as it is).
    done = [_put_chords(clip, a[sel], d[sel] / L[sel, None], 0.5 * L[sel]) for sel in (first, ~first)]
    cut = np.unique(np.concatenate(done))
    if not len(cut):
        return targets, area, direct
    area = np.array(area, dtype=np.float64, copy=True)
    old = area[cut].copy()
    area[cut] = region_moments(r[cut], clip[cut], targets.normals[cut])[0]
    direct = direct.rescaled(cut, area[cut] / np.maximum(old, 1e-300))
    log(f"{len(cut):,} discs on a line a surface passes through cut where their direct light steps along it")
    return dataclasses.replace(targets, clip=clip), area, direct


def stage_flush(tracer, targets: Targets, log) -> Targets:
    """Sort the discs by how the estimate finds their crossings: discs that share a plane with others
    (planes.plane_groups) by the plane gather; of the others, those that lie in a flat opaque surface
    (crossings.flush_discs) by the end-point gather; the rest by the walk."""
    scene = tracer.scene
    plane = plane_groups(targets.centers, targets.normals, targets.radii)
    # A planar face's discs share one normal bit for bit (their rounding differences dropped), so the
    # lattice gather can sum them (planes.snap_normals).
    normals = snap_normals(plane, targets.normals)
    if normals is not targets.normals:
        targets = dataclasses.replace(targets, normals=normals)
    rest = np.nonzero(plane < 0)[0]
    flush = np.zeros(len(targets), bool)
    if len(rest):
        sub = (lambda a: None if a is None else a[rest])
        flush[rest] = flush_discs(targets.centers[rest], targets.normals[rest], targets.radii[rest],
                                  scene.triangles, tracer.intersect, opaque=~scene.maybe_transparent,
                                  reach=sub(targets.reach), clip=sub(targets.clip))
    log(f"{len(targets) - len(rest):,} discs in {int(plane.max()) + 1 if len(plane) else 0} plane groups "
        f"(plane gather), {int(flush.sum()):,} other discs flush with their surface (end-point gather), "
        f"{len(rest) - int(flush.sum()):,} walked")
    return dataclasses.replace(targets, flush=flush if flush.any() else None,
                               plane=plane if (plane >= 0).any() else None)


def stage_direct(tracer, shadowed, targets, area, inward, settings, log, through=None, through_w=None) -> Direct:
    """Direct light of the shadow-rayed lights at the disc centres (direct.py). A disc with a surface passing
    through it and its faces on both sides (``through``, stage_clip) takes the mean of the two sides' limits:
    its rays start a step to either side of that surface, as its photons are counted on both."""
    side = own_side(inward, targets.radii)
    # Through alpha-cut or transparent surfaces, shadow rays pass at random with their transparency.
    # The rays per disc: the setting, or (0) from the photon count (direct.samples_for); an automatic quality
    # bake samples the direct light to half its noise target.
    K = samples_for(settings.photons, settings.direct_samples, len(targets))

    def light(rows, side_rows, seed):
        return direct_light(tracer.emitters, shadowed, tracer.visibility(seed), targets.centers[rows],
                            targets.normals[rows], tracer.eps, side=side_rows, samples=K, seed=seed,
                            target=0.5 * settings.quality if int(settings.direct_samples) == 0 else None,
                            exact=True)

    E_d, var_d, E_x, var_x = light(slice(None), side, settings.seed)
    both = np.nonzero((np.abs(through) > 0).any(axis=1))[0] if through is not None else np.zeros(0, int)
    if len(both):
        u = through[both]
        Ea, va, Xa, xa = light(both, u, settings.seed + 1)
        Eb, vb, Xb, xb = light(both, -u, settings.seed + 2)
        w = np.full(len(both), 0.5) if through_w is None else np.asarray(through_w)[both]
        E_d[both] = w[:, None] * Ea + (1 - w)[:, None] * Eb  # each side by its share of the corners
        var_d[both] = w * w * va + (1 - w) * (1 - w) * vb
        E_x[both] = w[:, None] * Xa + (1 - w)[:, None] * Xb
        var_x[both] = w * w * xa + (1 - w) * (1 - w) * xb
    log(f"direct light of {len(shadowed)} of {len(tracer.emitters)} light(s) by shadow rays ({K} per disc "
        "and area light or sun with an angle)")
    return Direct(E_d * area[:, None], var_d * area * area, E_x * area[:, None], var_x * area * area)


def stage_noise(photons: Photons, area, direct: Direct, k2=None) -> Noise:
    """The bake's noise: with a measured variance (QMC photons), one factor for all discs scales the
    independent-photon variance to it (noise_scale, or ``k2`` where the caller measured it over more discs
    than these: a lightmap's pieces, pieces.py); then the expected relative RMSE, direct light included."""
    acc = photons.acc.copy()
    given, k2 = k2, 1.0
    if photons.measured_var is not None:
        k2 = noise_scale(photons.measured_var, acc[:, 3], area) if given is None else float(given)
        acc[:, 3] *= k2
    return Noise(acc, k2, expected_error(direct.added_to(acc), area))


def noise_sums(photons: Photons, area):
    """(usable discs, numerator, denominator) of noise_scale's factor, which add up over pieces of the discs
    (None without a measured variance)."""
    if photons.measured_var is None:
        return None
    ok = (area > 0) & (photons.acc[:, 3] > 0)
    w = 1.0 / (area[ok] * area[ok])
    return int(ok.sum()), float((photons.measured_var[ok] * w).sum()), float((photons.acc[ok, 3] * w).sum())


def fixed_pass(tracer, runner, targets, area, weights, settings, progress, log) -> Photons:
    """``settings.photons`` photons in batches. With QMC photons at least two batches: the difference of the
    even and the odd batches' sums (BatchFlux.alt) estimates the variance of the whole (slightly over: QMC
    halves are negatively correlated, so this stays on the safe side)."""
    n = int(settings.photons)
    qmc = settings.sampler == "qmc"
    bs = max(1, min(settings.batch_size, -(-n // 2))) if qmc else settings.batch_size
    plan = tracer.plan(n, bs, 0, weights)
    done = 0

    def on_batch(result):
        nonlocal done
        done += result.photons
        if progress is not None:
            progress(0.05 + 0.9 * done / n, f"{done:,} / {n:,} photons")
        log(f"  {done:,} / {n:,} photons traced and estimated")

    total = runner.sum(targets, plan, on_batch=on_batch)
    return Photons(total.acc, total.alt ** 2 if qmc else None, n, total.emitted, "photons",
                   total.alt if qmc else None)  # even - odd: half_difference's


def open_photons(total: BatchFlux, k: int, B: int, qmc: bool) -> Photons:
    """The open-ended pass' estimate from the sum of its first k runs (of B photons each): their mean, and the
    sum of squared powers of that mean, the runs' sum over k^2; with QMC photons the variance of the mean is
    measured from the runs' spread (alt: each run's channel-mean flux, summed; sq: their squares)."""
    acc = np.column_stack([total.acc[:, :3] / k, total.acc[:, 3] / (k * k)])
    var = None
    if qmc and k > 1:  # runs are independent QMC estimates
        s1, s2 = total.alt, total.sq
        var = np.maximum(s2 - s1 * s1 / k, 0.0) / (k * max(k - 1, 1))
    return Photons(acc, var, k * B, total.emitted / k, "")


def open_numbers(total: BatchFlux, k: int, ctx: dict) -> float:
    """The expected error the open-ended stop rule reads after k runs, from their sum and ``ctx`` (area,
    direct_flux, direct_var, qmc): what a cluster's worker computes where the sum is (distributed.py), so
    the client reads the number it would in process without fetching the sum."""
    photons = open_photons(total, int(k), 1, bool(ctx["qmc"]))
    return stage_noise(photons, ctx["area"], Direct(ctx["direct_flux"], ctx["direct_var"])).expected_error


# The open-ended pass' run: its stopping granularity, and the run size its noise estimate was calibrated at
# (bench/results/noise_check.md), whatever the memory allows a batch.
OPEN_RUN = 1 << 17


def open_pass(tracer, runner, targets, area, weights, direct: Direct, settings, progress, log) -> Photons:
    """Independent runs of one batch each (streams 1, 2, ...) until the expected error is at most
    ``quality``, ``time_budget`` seconds have gone, or the next run would pass ``max_photons``.

    The stop rule reads only the runs' sum (FluxSum: the same tree as a cluster's reduction), through
    open_numbers. A runner with ``runs`` (a cluster's) keeps the sum where it is computed and hands the
    rule open_numbers of it after each run, in order.
    """
    B = min(int(settings.batch_size), OPEN_RUN, int(settings.max_photons))  # (a cap under one run: one run of it)
    qmc = settings.sampler == "qmc"
    t_start = time.perf_counter()
    ctx = {"area": area, "direct_flux": direct.flux, "direct_var": direct.var, "qmc": qmc}
    ended = []

    def rule(k, err):
        """After k runs with expected error ``err``: True to stop, the reason in ``ended``."""
        elapsed = time.perf_counter() - t_start
        log(f"  {k * B:,} photons: expected error {err:.2%}")
        if progress is not None:
            fr = [elapsed / settings.time_budget if settings.time_budget > 0 else 0.0,
                  (settings.quality / err) ** 2 if settings.quality > 0 and err > 0 else 0.0]
            progress(0.05 + 0.9 * min(1.0, max(fr)), f"{k * B:,} photons, expected error {err:.2%}")
        if settings.quality > 0 and err <= settings.quality:
            ended.append("quality")
        elif settings.time_budget > 0 and elapsed >= settings.time_budget:
            ended.append("time budget")
        elif (k + 1) * B > settings.max_photons:
            ended.append("photon cap")
        return bool(ended)

    hk = None  # the runs' channel-mean flux summed over the even and the odd runs (recentring's noise)
    if hasattr(runner, "runs"):  # (the cluster keeps the runs' sums: recentring's noise is left out there)
        total, k = runner.runs(targets, lambda j: tracer.plan(B, B, j + 1, weights), lambda j, err: rule(j + 1, err),
                               ctx, k_max=max(1, int(settings.max_photons) // B))
    else:
        runs, k, hk = FluxSum(), 0, np.zeros((2, len(targets)))
        while True:
            run = runner.sum(targets, tracer.plan(B, B, k + 1, weights), squares=qmc)
            hk[k % 2] += run.acc[:, :3].mean(axis=1)
            runs.add(k, run)
            k += 1
            total = runs.total()
            if rule(k, open_numbers(total, k, ctx)):
                break
    photons = open_photons(total, k, B, qmc)
    photons.stop = ended[0] if ended else "photon cap"
    if hk is not None and k > 1:
        photons.delta = half_difference(hk[0], hk[1], (k + 1) // 2, k // 2)
    return photons


def stage_quantities(discs, targets: Targets, area, noise: Noise, direct: Direct, delta, settings, through=None,
                     through_w=None, through_half=None):
    """The requested quantity and the relative noise per element of each target (a cut disc's value moved
    from its centroid to its centre, clipping.recentre; the direct light is taken at the centre), and
    recentring's factor on each disc's photon variance, measured on ``delta`` (Photons.delta; None: 1).
    Also, per target, the flux behind the values and ``delta`` as irradiance through the same recentring
    (None without delta), for the denoise stage."""
    acc, clip = noise.acc, targets.clip
    radii, centers, normals = targets.radii, targets.centers, targets.normals
    values, rel_noise, fluxes, deltas = [], [], [], []
    fac = np.ones(len(radii))  # recentring's factor on the photon variance (noise.recentre_noise)
    both = None if through is None else (np.abs(through) > 0).any(axis=1)  # both sides' mean (stage_clip)
    for ds, sl in zip(discs, target_slices(discs)):
        flux = acc[sl, :3]
        dE = None if delta is None else delta[sl] / np.maximum(area[sl], 1e-300)
        if clip is not None and settings.recentre and ds.neighbours is not None:
            off = centroid_offsets(clip[sl], radii[sl], normals[sl])
            E = flux / np.maximum(area[sl], 1e-300)[:, None]

            def rc(e, sl=sl, off=off, ds=ds):
                return recentre(e, centers[sl], normals[sl], off, ds.neighbours, max_offset=0.45 * radii[sl],
                                clip=clip[sl], radii=radii[sl], both=None if both is None else both[sl])

            if delta is None:
                flux = rc(E) * area[sl][:, None]
            else:
                # One call for the values, their mean and the mean +- the noise's perturbation: each column is
                # recentred on its own, the geometry's fit (the rings, the edge terms) is built once.
                Em, d = E.mean(axis=1)[:, None], dE[:, None]
                R = rc(np.concatenate([E, Em, Em + d, Em - d], axis=1))
                flux = R[:, :3] * area[sl][:, None]
                moved_dE = 0.5 * (R[:, 4] - R[:, 5])
                fac[sl] = recentre_factor(Em[:, 0], dE, R[:, 3], moved_dE)
                if settings.denoise:
                    dE = moved_dE
        if both is not None and settings.recentre and ds.neighbours is not None and both[sl].any():
            # A disc with a surface through it reads each side over a half-disc: its mean moved to the mean
            # of the two sides' limits at the line (clipping.through_limits), as Cycles bakes the vertex.
            a_sl = np.maximum(area[sl], 1e-300)[:, None]
            L, g = through_limits(flux / a_sl, centers[sl], radii[sl], through[sl], ds.neighbours,
                                  weight=None if through_w is None else through_w[sl],
                                  half=None if through_half is None else through_half[sl])
            flux = L * a_sl
            fac[sl] = fac[sl] * g * g
            if dE is not None:
                dE = dE * g  # the move's factor on the disc's own noise
        flux = flux + direct.flux[sl]  # taken at the centre: nothing to recentre
        fluxes.append(flux)
        deltas.append(dE)
        values.append(quantities.from_flux(flux, radii[sl], ds.albedo, settings.quantity, area[sl]))
        rel_noise.append(quantities.relative_noise(flux.mean(axis=1), acc[sl, 3] * fac[sl] + direct.var[sl]))
    return values, rel_noise, fac, (fluxes, deltas)


def exact_parts(discs, targets: Targets, area, noise: Noise, direct: Direct, uncovered, settings):
    """Each target's part of the values of next to no noise (Direct.exact), in the values' quantity and scaled
    by the share of each disc left uncovered, as the values are; and its share of each disc's variance (the
    photons' variance as the noise stage measured it, recentring's factor in it; 0 where the disc has none)."""
    vals, share = [], []
    for ds, sl in zip(discs, target_slices(discs)):
        vals.append(quantities.from_flux(direct.exact[sl] * uncovered[sl][:, None], targets.radii[sl], ds.albedo,
                                         settings.quantity, area[sl]))
        tot = noise.acc[sl, 3] + direct.var[sl]
        share.append(np.where(tot > 0, direct.exact_var[sl] / np.where(tot > 0, tot, 1.0), 0.0))
    return vals, share


SPLIT_DIRECT = True  # vertex targets: the photons' and the shadow rays' parts filtered apart (stage_denoise)
SPLIT_DIRECT_TEXELS = True  # ... and lightmaps' texels (the texel filter)


def stage_denoise(discs, vertex, targets: Targets, area, noise: Noise, direct: Direct, parts, values, rel_noise,
                  settings, log, through=None, uncovered=None):
    """Vertex targets denoised by the mesh filter, lightmaps by the texel filter (denoise.py), the noise they
    leave measured.

    The filter is linear once its weights are set, so its output's noise is the filter applied to the noise. It is
    measured by filtering D: ``delta`` (the held-out halves' difference, even minus odd batches or runs, through
    the same recentring: what the estimate's error is distributed like) plus a draw of the shadow rays' noise
    (independent per disc, of its measured variance). |W D| / |D| (at most 1) scales the undenoised noise, which
    the same halves calibrate (noise_scale); per element it takes the shape of sum W^2 v. What it leaves out: the
    weights read the values (the edge tests), which the fixed W does not see. Without halves (a cluster's
    open-ended bake, the random sampler's) the denoised noise is not measured: the undenoised figures stay,
    said so in the report. Returns (values, rel_noise, info, expected error of what is written).

    A colour-attribute target's photons' part and its shadow rays' part (``direct``) are filtered apart, each by
    its own noise and edge tests (SPLIT_DIRECT): the direct light is exact or nearly so except in penumbrae,
    and its edges (a lamp's peak, a sun's shadow) are sharp, while the photons' light is smooth away from the
    contact lines; one filter on their sum stopped at the direct light's edges the photons' noise needed to
    cross, or blurred them (docs/denoise.md). ``uncovered`` (M,): the share of each disc not under a coincident
    face, which scaled the fluxes (bake's covered step), so the direct part is taken the same way.

    A disc with a surface through it (``through``, stage_clip) is a contact line to the filter (a chord of
    its surface's in-plane normal that no centre lies beyond): its neighbours are those along the line, and
    its value, both sides' mean, is no one side's neighbour.
    """
    from . import denoise as dn

    clip_all = through_chords(targets.clip, through, len(targets))

    fluxes, deltas = parts
    acc = noise.acc
    a2 = np.maximum(area, 1e-300) ** 2
    vp = acc[:, 3] / a2  # photon variance of the channel-mean E (noise.acc has recentring's factor in it)
    vd = direct.var / a2
    out_v, out_n = list(values), list(rel_noise)
    E_all, var_all, filtered = [None] * len(discs), [None] * len(discs), []
    num = den = wsum = vsum = 0.0
    measured = all(d is not None for d in deltas)
    stats, modes = [], set()
    for m, (ds, sl) in enumerate(zip(discs, target_slices(discs))):
        E = fluxes[m] / np.maximum(area[sl], 1e-300)[:, None]
        var = vp[sl] + vd[sl]
        geo = (targets.centers[sl], targets.normals[sl], targets.radii[sl])
        ch = clip_all if vertex[m] else targets.clip  # (texels never have a surface through them)
        kw = dict(albedo=ds.albedo, clip=None if ch is None else ch[sl],
                  strength=float(settings.denoise_strength))
        sig = np.sqrt(var)
        Fd = None
        vdF, vdK = vd[sl], None  # the direct light's variance in F's input and in Fd's (None: none there)
        if vertex[m] and ds.neighbours is not None and len(ds) >= 2 and SPLIT_DIRECT:
            # The photons' part and the shadow rays' part filtered apart, each by its own noise: the direct
            # light's edges (shadows, a lamp's falloff) are sharp and its noise lives only in penumbrae, the
            # photons' light is smooth away from contact lines (docs/denoise.md).
            u = 1.0 if uncovered is None else uncovered[sl][:, None]
            Ed = direct.flux[sl] * u / np.maximum(area[sl], 1e-300)[:, None]
            Ep = E - Ed
            plan = mesh_plan(ds.neighbours, geo, kw)  # the two parts' neighbourhoods: one geometry
            F = plan.filter(Ep, np.sqrt(vp[sl]))
            Fd = plan.filter(Ed, np.sqrt(vd[sl])) if (vd[sl] > 0).any() else dn.MeshFilter.identity(len(ds))
            vdF, vdK = None, vd[sl]
            modes.add("MESH")
        elif vertex[m] and ds.neighbours is not None and len(ds) >= 2:
            F = mesh_plan(ds.neighbours, geo, kw).filter(E, sig)
            modes.add("MESH")
        elif not vertex[m] and ds.texel_island is not None and ds.texel_width > 0 and len(ds) >= 2:
            grid = (ds.element_to_disc, ds.texel_island, ds.texel_width, *geo)
            if SPLIT_DIRECT_TEXELS and direct.exact is not None and direct.exact[sl].any():
                # The quiet lights' light (Direct.exact: point and spot lights of radius 0, suns) passes as it
                # is, its edges sharp; the rest (the photons', a noisy light's) is filtered, as under OIDN
                # (bake_job.oidn_parts). One filter, as before: a second for an area light's own part would
                # double the stage's time for little (docs/denoise.md).
                u = 1.0 if uncovered is None else uncovered[sl][:, None]
                Ed = direct.exact[sl] * u / np.maximum(area[sl], 1e-300)[:, None]
                Ep = E - Ed
                vdF, vdK = np.maximum(vd[sl] - direct.exact_var[sl] / a2[sl], 0.0), direct.exact_var[sl] / a2[sl]
                F = dn.texel_filter(Ep, np.sqrt(vp[sl] + vdF), *grid, **kw)
                Fd = dn.MeshFilter.identity(len(ds))
            else:
                F = dn.texel_filter(E, sig, *grid, **kw)
            modes.add("TEXEL")
        else:
            E_all[m], var_all[m] = E.mean(axis=1), var
            continue
        if Fd is None:
            Ef = np.maximum(F.apply(E), 0.0)
            wp, wd = F.variance(vp[sl]), F.variance(vdF)
        else:
            Ef = np.maximum(F.apply(Ep), 0.0) + np.maximum(Fd.apply(Ed), 0.0)
            wp, wd = F.variance(vp[sl]), Fd.variance(vdK)
            if vdF is not None:
                wd = wd + F.variance(vdF)
        if measured:
            # The filter applied to a perturbation of the size of the noise: the held-out halves' difference for
            # the photons, plus a draw of the shadow rays' noise (independent per disc, of its variance): in F's
            # input where F filters it, else through Fd.
            rng = np.random.default_rng([int(settings.seed), 27, m])
            z = rng.standard_normal(len(ds))
            ok = area[sl] > 0
            if Fd is None:
                D = deltas[m] + np.sqrt(vdF) * z
                FD = F.apply(D)
            elif vdF is None:
                D = deltas[m] + np.sqrt(vd[sl]) * z
                FD = F.apply(deltas[m]) + Fd.apply(np.sqrt(vd[sl]) * z)
            else:
                zF = np.sqrt(vdF) * rng.standard_normal(len(ds))
                D = deltas[m] + zF + np.sqrt(vdK) * z
                FD = F.apply(deltas[m] + zF) + Fd.apply(np.sqrt(vdK) * z)
            num += float((FD[ok] ** 2).sum())
            den += float((D[ok] ** 2).sum())
            wsum += float((wp + wd)[ok].sum())
            vsum += float((vp[sl] + vd[sl])[ok].sum())
        filtered.append((m, sl, Ef, wp, wd))
        stats.append({"object": ds.name, **F.stats})
        if Fd is not None and Fd.stats.get("filtered"):
            stats[-1]["direct"] = Fd.stats  # the shadow rays' part's filter
    # The filter's measured effect on the noise, |F D| / |D|, scales the undenoised noise (which the same halves
    # calibrate, noise_scale); per element in the shape of sum W^2 v. Never above 1: QMC halves carry the
    # noise's smooth part (which no local filter removes) more than the noise does, and where that part
    # dominates the ratio reads about 1 whatever the filter does (docs/denoise.md).
    ratio2 = min(num / den, 1.0) if measured and den > 0 else 1.0
    c = ratio2 * vsum / wsum if measured and wsum > 0 else 1.0
    for m, sl, Ef, wp, wd in filtered:
        var = c * (wp + wd) if measured else vp[sl] + vd[sl]
        out_v[m] = quantities.from_flux(Ef * area[sl][:, None], targets.radii[sl], discs[m].albedo,
                                        settings.quantity, area[sl])
        if measured:
            out_n[m] = quantities.relative_noise(Ef.mean(axis=1), var)
        E_all[m], var_all[m] = Ef.mean(axis=1), var
    E_all = np.concatenate(E_all) if E_all else np.zeros(0)
    var_all = np.concatenate(var_all) if var_all else np.zeros(0)
    ok = area > 0
    terms = (np.where(ok, E_all, np.nan), var_all) if measured else None
    mean = E_all[ok].mean() if ok.any() else 0.0
    err = float(np.sqrt(np.mean(var_all[ok])) / mean) if mean > 0 else float("nan")
    info = {"mode": "+".join(sorted(modes)) if filtered else "OFF", "strength": float(settings.denoise_strength),
            "measured": bool(measured and filtered),
            "measured_from": ("held-out halves (even - odd batches or runs) through the filter"
                              if measured else "not measured (no held-out halves): undenoised figures"),
            "expected_relative_rmse_undenoised": float(noise.expected_error),
            "expected_relative_rmse": err if measured else None,
            "noise_ratio": round(float(np.sqrt(ratio2)), 4),  # measured: the filter's noise over the input's
            "noise_factor": round(c, 4),  # the filter's measured variance over the independent-neighbour W^2 v
            "objects": stats}
    if not filtered:
        info["note"] = "nothing to denoise"
    info["_terms"] = terms  # (taken out of the account by bake(): BakeReport.error_terms)
    log(f"denoised {sum(len(discs[m]) for m, *_ in filtered):,} elements: expected error "
        f"{noise.expected_error:.2%} -> " + (f"{err:.2%} (measured on the held-out halves)" if measured
                                               else "not measured"))
    return out_v, out_n, info, (err if measured else noise.expected_error)


def mesh_plan(neighbours, geo, kw):
    """denoise.MeshPlan of one vertex target (its neighbourhoods: they read only the discs, their mesh edges,
    albedo and clip chords), kept for the target's next bake with the same discs and settings (memo.cached)."""
    from . import denoise as dn

    consts = (dn.RADIUS_FACTOR, dn.MAX_RINGS, dn.CONTACT_BAND, dn.CONTACT_REACH, dn.CREASE_DEG, dn.ALBEDO_TOL,
              dn.ACROSS_TOL, dn.NO_CLIP, float(kw["strength"]))
    key = arrays_key(neighbours, *geo, kw["albedo"], kw["clip"], prefix=repr(("mesh_plan", consts)).encode())

    def make():
        return dn.MeshPlan(neighbours, *geo, **kw).pairs()

    return dn.MeshPlan(neighbours, *geo, **kw, pairs=cached(_SETUP, key, make))


def target_slices(discs: list[DiscSet]) -> list[slice]:
    """Each target's rows in the concatenated discs (``targets_of``), in order."""
    ends = np.cumsum([len(ds) for ds in discs], dtype=np.int64)
    return [slice(int(e - len(ds)), int(e)) for ds, e in zip(discs, ends)]


def with_radii(discs: list[DiscSet], radii) -> list[DiscSet]:
    """New DiscSets (the caller's are left alone) carrying the radii the estimate used."""
    return [dataclasses.replace(ds, radii=radii[sl].copy()) for ds, sl in zip(discs, target_slices(discs))]


def bake(scene: Scene, meshes: list[MeshArrays | DiscSet], settings: BakeSettings | None = None, *,
         progress: Callable[[float, str], None] | None = None,
         should_cancel: Callable[[], bool] | None = None,
         log: Callable[[str], None] | None = None,
         runner: Callable | None = None, noise_k2: float | None = None, until_noise: bool = False) -> BakeReport:
    """Bake the requested quantity at the discs of ``meshes``; raise Cancelled if asked to stop.

    Each target is a MeshArrays (discs are built from its vertices) or a ready DiscSet (texels, say).
    ``runner(tracer, backend, should_cancel)`` makes what sums the photon batches (default LocalBatches:
    in this process, one after the other; with ``settings.cluster_workers`` or ``settings.scheduler``,
    distributed.ClusterBatches on a Dask cluster, through distributed.bake_on_cluster).
    ``noise_k2``: the QMC noise factor measured over more discs than these (a lightmap's pieces, pieces.py);
    ``until_noise``: stop after the photon pass and return its noise_sums instead of a report (what the
    pieces add up for noise_k2).
    """
    settings = settings or BakeSettings()
    settings.validate()
    origin = local_origin(scene)
    if origin is not None:  # a scene far from the origin: baked in a frame local to it (frame.py)
        if log is not None:
            log(f"scene centred at ({origin[0]:.6g}, {origin[1]:.6g}, {origin[2]:.6g}): traced in a local frame")
        report = bake(scene_to_local(scene, origin), [target_to_local(m, origin) for m in meshes], settings,
                      progress=progress, should_cancel=should_cancel, log=log, runner=runner, noise_k2=noise_k2,
                      until_noise=until_noise)
        if until_noise:
            return report
        report.discs = [target_to_local(d, -origin) for d in report.discs]
        far = far_warning(scene, np.concatenate([d.radii for d in report.discs]))
        if far is not None:
            report.warnings.append(far)
        return report
    if runner is None and (int(settings.cluster_workers) > 0 or str(settings.scheduler).strip()):
        from .distributed import bake_on_cluster  # (dask is imported there, and only for these bakes)

        return bake_on_cluster(scene, meshes, settings, progress=progress, should_cancel=should_cancel, log=log)
    log = log or (lambda s: None)
    MEMO.resize(int(settings.cache_mb) << 20)
    timings = Clock()  # the stages' wall times, by name, for the report
    timed = timings.timed

    def check():
        if should_cancel is not None and should_cancel():
            raise Cancelled()

    # Discs.
    discs, scale, warnings = timed("discs", stage_discs, scene, meshes, settings)
    targets = targets_of(discs)
    inward = np.concatenate([d.inward if d.inward is not None else np.zeros((len(d), 3)) for d in discs])
    log(f"{len(targets):,} discs, radius {np.median(targets.radii):.4g} (median)"
        + (f", {scale:.2f} x the mesh spacing" if settings.radius <= 0 else ""))
    check()

    # The tracer, the flux backend and what runs the batches.
    with timings.section("tracer_setup"):
        tracer, shadowed = stage_tracer(scene, settings)
        backend = make_backend(settings, log, warnings)
        batches = (runner or LocalBatches)(tracer, backend, should_cancel)
    log(f"backend {backend.name}: {backend.renderer}")

    # The photon split over the lights (a pilot of each), then the automatic radius by photon density.
    weights, light_weights = tracer.weights, None
    if settings.importance and len(tracer.emitters) > 1:
        light_weights = timed("pilot", stage_light_split, tracer, batches, targets, settings, log)
        weights = np.asarray(light_weights)
    adaptive = settings.quality > 0 or settings.time_budget > 0
    vertex = np.concatenate([np.full(len(d), not isinstance(m, DiscSet)) for d, m in zip(discs, meshes)])
    if settings.radius <= 0 and settings.min_crossings > 0 and not adaptive and vertex.any():
        targets = timed("pilot_radius", stage_density_radii, tracer, batches, targets, weights, vertex, discs,
                        settings, log)

    # Faces in a disc's own plane over it, which the clipping cannot see (coincident.py): as in Cycles, a
    # point under such a face receives nothing (its value is scaled by the share of it left uncovered), a
    # partly covered disc takes its side (clip, shadow rays) from its uncovered part, and a warning.
    uncovered, cover_side = timed("coincident", stage_coverage, tracer, targets, inward)
    note = coincident_warning(discs, uncovered < 1)
    part = None
    if note is not None:
        warnings.append(note)
        log("warning: " + note)
        part = np.linalg.norm(cover_side, axis=1) > 0
        inward = np.where(part[:, None], cover_side * targets.radii[:, None], inward)

    # Discs cut against nearby walls; the direct light of shadow-rayed lamps.
    area, through, through_w = targets.area, None, None
    if settings.clip:
        # Which side of a surface through a vertex each of its faces is on; not for a partly covered disc,
        # whose covered corners read 0 (its uncovered side, scaled by its uncovered share, is that mean).
        offsets = np.concatenate([corner_offsets(m, d) if isinstance(m, MeshArrays) else np.zeros((len(d), 8, 3))
                                  for m, d in zip(meshes, discs)])
        if part is not None:
            offsets[part] = 0.0
        targets, area, through, through_w = timed("clip", stage_clip, tracer, targets, inward, log, offsets)
    targets, area = stage_strips(discs, targets, area, log)
    through_half = None
    if through is not None:
        targets, area, through_half = stage_through_strips(targets, area, through, log)
    if settings.flush_gather:
        targets = timed("flush", stage_flush, tracer, targets, log)
    direct = Direct.none(len(targets))
    if shadowed and not until_noise:  # (the noise factor's sums read the photons only)
        direct = timed("direct", stage_direct, tracer, shadowed, targets, area, inward, settings, log,
                       through, through_w)
        targets, area, direct = stage_line_steps(discs, targets, area, through, direct, log)
    check()

    # The photons: a fixed budget, or an open-ended one (quality, time) whose stop rule reads the noise.
    if not adaptive:
        photons = fixed_pass(tracer, batches, targets, area, weights, settings, progress, log)
    else:
        photons = open_pass(tracer, batches, targets, area, weights, direct, settings, progress, log)
        if photons.stop != "quality" and settings.quality > 0:
            warnings.append(f"stopped at the {photons.stop} with an expected error of "
                            f"{stage_noise(photons, area, direct).expected_error:.2%} "
                            f"(asked for {settings.quality:.2%})")
    timings["trace"] = batches.stats["trace_s"]  # every batch traced, the pilots' included
    timings["estimate"] = batches.stats["estimate_s"]

    if until_noise:
        return noise_sums(photons, area)

    # The noise, then the quantities.
    noise = stage_noise(photons, area, direct, noise_k2)
    values, rel_noise, fac, parts = timed("quantities", stage_quantities, discs, targets, area, noise, direct,
                                          photons.delta, settings, through, through_w, through_half)
    if (fac != 1).any():  # recentring's noise, in the expected error too
        acc = noise.acc.copy()
        acc[:, 3] *= fac
        noise = Noise(acc, noise.k2, expected_error(direct.added_to(acc), area))
    covered = uncovered < 1
    if covered.any():  # (the flux behind the values too, which the denoiser reads)
        fluxes, deltas = parts
        for k, sl in enumerate(target_slices(discs)):
            u = uncovered[sl]
            values[k] = values[k] * u[:, None]
            rel_noise[k] = np.where(u > 0, rel_noise[k], 0.0)
            fluxes[k] = fluxes[k] * u[:, None]
            if deltas[k] is not None:
                deltas[k] = deltas[k] * u
    denoise, written_error = None, noise.expected_error
    terms = None
    if settings.denoise:
        values, rel_noise, denoise, written_error = timed(
            "denoise", stage_denoise, discs, [not isinstance(m, DiscSet) for m in meshes], targets, area, noise,
            direct, parts, values, rel_noise, settings, log, through, uncovered)
        terms = denoise.pop("_terms", None)
        if covered.any():  # a point under a coincident face stays exactly 0, as Cycles reads it
            for k, sl in enumerate(target_slices(discs)):
                dark = uncovered[sl] <= 0
                values[k] = np.where(dark[:, None], 0.0, values[k])
                rel_noise[k] = np.where(dark, 0.0, rel_noise[k])
    if terms is None:  # (expected_error's own terms: noise.expected_error's)
        tot = direct.added_to(noise.acc)
        with np.errstate(invalid="ignore", divide="ignore"):
            terms = (np.where(area > 0, tot[:, :3].mean(axis=1) / area, np.nan), tot[:, 3] / (area * area))
    exact_direct = exact_share = None
    if direct.exact is not None and direct.exact.any() and not settings.denoise:  # (for a denoiser after it)
        exact_direct, exact_share = exact_parts(discs, targets, area, noise, direct, uncovered, settings)
    if progress is not None:
        progress(1.0, "estimated")
    warnings.extend(getattr(backend, "warnings", []))
    return BakeReport(with_radii(discs, targets.radii), values, rel_noise, dict(timings), photons.photons,
                      batches.stats["segments"], backend.name, backend.renderer, np.array(photons.emitted, float),
                      warnings, written_error, photons.stop, light_weights,
                      noise_factor=float(np.sqrt(noise.k2)), radius_scale=scale, denoise=denoise,
                      error_terms=terms, exact_direct=exact_direct, exact_share=exact_share)
