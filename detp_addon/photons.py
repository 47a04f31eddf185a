# SPDX-License-Identifier: GPL-3.0-or-later
"""Photon tracing on Embree: every straight piece of a photon path is kept.

A batch of photons is emitted, then traced as a wavefront: all live photons
are intersected at once, every segment (origin, unit direction, length,
RGB power, bounce index) is recorded, and the survivors bounce:

- surfaces are hit from either side (as Blender renders them); the bounce
  leaves on the side the photon came from, cosine-weighted;
- the albedo is read at the hit (Scene.albedo_at: an image texture at the hit's UV, from Embree's
  barycentrics); a transparent surface (Alpha, a Transparent BSDF) is passed with the probability of its
  transparency, the segment running on through it (intersect_through), and a photon that stops there
  meets the opaque part, of albedo albedo / (1 - transparency);
- Russian roulette on albedo: survive with q = max(albedo), power * albedo / q;
- at most ``max_bounces`` diffuse bounces (segment bounce index 0..max_bounces);
- a photon that misses everything gets a long segment that leaves the scene's
  bounding sphere, so discs at open edges still see it.

Batches keep memory bounded: 10^7 photons are never held at once.
"""
from __future__ import annotations

import copy
import functools
import os
import threading
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from . import sampling as S
from .emission import (Bounds, build_emitters, scene_bounds, soft_disc_points, soft_falloff_factor,
                       soft_sample_factor)
from .cache_keys import arrays_key
from .memo import MEMO
from .errors import DetpError
from .scene import Scene, SceneError


@dataclass
class Segments:
    origins: np.ndarray  # (N, 3)
    directions: np.ndarray  # (N, 3) unit
    lengths: np.ndarray  # (N,)
    power: np.ndarray  # (N, 3)
    bounce: np.ndarray  # (N,) int
    hit: np.ndarray | None = None  # (N,) bool: the segment ends on a surface (False: it left the scene)
    # (N,) bool: a first segment (light to first hit) of a light in ``PhotonTracer.direct_lights``, whose
    # direct light is taken by shadow rays instead (see direct.py); None when there is none
    direct: np.ndarray | None = None
    # first segments of ``direct_lights`` traced but not kept (``trace_batch(..., drop_direct=True)``)
    dropped: int = 0
    # (N,) int32: the scene triangle the segment ended on (Embree's hit, in the scene's triangle indices),
    # -1 where it ends on none (it left the scene, or was absorbed where two faces coincide); the row of
    # ``PhotonTracer.faces`` the estimate reads (predicate.crossing_mask). None: not recorded
    end_face: np.ndarray | None = None

    def __len__(self):
        return len(self.lengths)


class Cancelled(Exception):
    """The caller asked the bake to stop."""


SAMPLERS = ("qmc", "random")

# Halton dimensions of a photon path: the emitter's draws first (at most EMIT_DIMS of them), then
# BOUNCE_DIMS per bounce (survival, then the two of the cosine-weighted direction).
EMIT_DIMS = 6
BOUNCE_DIMS = 3


def _threads():
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(int(n), 8))


class TracerUnavailable(DetpError):
    """Embree (the embreex package the extension bundles) cannot be loaded in this Python."""


def embree_missing(exc: BaseException, platform: str | None = None) -> str:
    """The reason a bake gives when embreex does not import (``exc``), with what to do on ``platform``
    (sys.platform by default): the zip's macOS wheel of embreex 4.4.0.post1 is built for macOS 13 or later
    (macosx_13_0_arm64), while Blender installs it on any macOS it runs on."""
    import sys

    plat = sys.platform if platform is None else platform
    what = (f"Embree, the ray tracer the bake needs (the embreex package this extension bundles), could not be "
            f"loaded here ({type(exc).__name__}: {exc}). ")
    if plat == "darwin":
        return what + "The bundled embreex needs macOS 13 or later on Apple Silicon; on an older macOS no bake can run"
    return what + ("Reinstall the extension from its zip for this Blender (Blender installs the wheels of its own "
                   "Python and platform), or install embreex 4.4.0.post1 into Blender's Python")


class EmbreeTracer:
    """Closest-hit and occlusion queries on the scene's triangles.

    Large queries are split over one thread per core (``threads``, at most 8): embreex releases the GIL
    while Embree traces, and each ray's result does not depend on the split, so the bits are the same.
    """

    THREAD_MIN = 1 << 15  # rays per thread below which a query stays on one thread

    def __init__(self, scene: Scene, threads: int | None = None):
        try:
            from embreex import mesh_construction, rtcore_scene  # deferred: heavy import
        except ImportError as exc:  # (a wheel this machine cannot load: a user's problem to fix, not a bug)
            raise TracerUnavailable(embree_missing(exc)) from exc

        tris = scene.triangles
        keep = scene.areas > 0
        self.prim_map = np.nonzero(keep)[0]
        self.scene = rtcore_scene.EmbreeScene()
        if self.prim_map.size:
            verts = tris[keep].reshape(-1, 3).astype(np.float32)
            faces = np.arange(len(verts), dtype=np.int32).reshape(-1, 3)
            self._mesh = mesh_construction.TriangleMesh(self.scene, verts, faces)
        self.empty = self.prim_map.size == 0
        self.threads = _threads() if threads is None else max(1, int(threads))

    def _run(self, o, d, dists=None, keys=None, **kw):
        """``EmbreeScene.run`` on float32 copies, split over threads where the query is large; of a result
        dict (``output=1``), only ``keys`` (default all) are joined."""
        o = np.ascontiguousarray(o, np.float32)
        d = np.ascontiguousarray(d, np.float32)
        n = len(o)
        k = min(self.threads, n // self.THREAD_MIN)
        if k <= 1:
            return self.scene.run(o, d, dists=dists, **kw)
        cut = np.linspace(0, n, k + 1).astype(np.int64)
        parts = [None] * k

        def work(i):
            a, b = cut[i], cut[i + 1]
            parts[i] = self.scene.run(o[a:b], d[a:b], dists=None if dists is None else dists[a:b], **kw)

        pool = [threading.Thread(target=work, args=(i,)) for i in range(1, k)]
        for th in pool:
            th.start()
        try:
            work(0)
        finally:
            for th in pool:
                th.join()
        if any(p is None for p in parts):
            raise RuntimeError("an Embree query thread failed")
        if isinstance(parts[0], dict):
            return {key: np.concatenate([p[key] for p in parts]) for key in (keys or parts[0])}
        return np.concatenate(parts)

    def _closest(self, o, d, keys=("primID", "tfar")):
        """(t, prim, Embree's result dict: ``keys`` at least) of the closest hits; t inf and prim -1 for a miss."""
        res = self._run(o, d, output=1, keys=keys)
        prim = res["primID"].astype(np.int64)
        hit = prim >= 0
        t = np.where(hit, res["tfar"].astype(np.float64), np.inf)
        return t, np.where(hit, self.prim_map[np.maximum(prim, 0)], -1), res

    def intersect(self, o, d):
        """(t, prim) per ray; prim -1 for a miss (prims index the scene's triangles). The hits of
        ``intersect_bary`` without their barycentrics (cheaper: the disc clipping's probes, 21 M rays at 512²)."""
        n = len(o)
        if self.empty or n == 0:
            return np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
        return self._closest(o, d)[:2]

    def intersect_bary(self, o, d):
        """(t, prim, barycentrics (N, 3)) per ray, from Embree's hit (u, v): p = (1-u-v) v0 + u v1 + v v2."""
        n = len(o)
        if self.empty or n == 0:
            return np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros((n, 3))
        t, prim, res = self._closest(o, d, ("primID", "tfar", "u", "v"))
        u, v = res["u"].astype(np.float64), res["v"].astype(np.float64)
        bary = np.clip(np.column_stack([1.0 - u - v, u, v]), 0.0, 1.0)
        return t, prim, bary

    def maybe_occluded(self, o, d, t_max):
        """(N,) bool: True where the ray may meet a triangle at t < t_max (float64, inf allowed), False
        where it surely does not. Embree's occlusion query (any hit, not the closest: much cheaper) with its
        far end one float32 step past t_max, so every hit whose float32 t is below t_max is kept."""
        n = len(o)
        if self.empty or n == 0:
            return np.zeros(n, bool)
        far = np.asarray(t_max, np.float64)
        far = np.nextafter(np.minimum(far, 3e38).astype(np.float32), np.float32(np.inf))
        res = self._run(o, d, dists=np.ascontiguousarray(far, np.float32), query="OCCLUDED")
        return np.asarray(res) != -1


TRANSPARENT_MAX = 8  # transparent surfaces one ray may pass (Cycles' default Transparent bounce limit)


def intersect_through(tracer: EmbreeTracer, scene: Scene, o, d, rng, eps, max_layers=TRANSPARENT_MAX):
    """Closest hit of each ray that stops it: a surface of transparency T (scene.transparency_at) is passed
    with probability t = mean(T), the ray's power then times T / t (1 for a white Transparent BSDF), so the
    expected transmitted power is T, as Cycles' stochastic choice of the Transparent closure gives.

    Returns (t, prim, bary, weight (N, 3)); a ray that passed ``max_layers`` surfaces stops at the next.
    A scene with no transparent triangle costs one closest-hit query.
    """
    t, prim, bary = tracer.intersect_bary(o, d)
    weight = np.ones((len(o), 3))
    clear = scene.maybe_transparent
    if not clear.any():
        return t, prim, bary, weight
    idx = np.nonzero((prim >= 0) & clear[np.maximum(prim, 0)])[0]
    for _ in range(max_layers):
        if not len(idx):
            break
        T = scene.transparency_at(prim[idx], bary[idx])
        tp = T.mean(axis=1)
        go = rng.random(len(idx)) < tp
        j = idx[go]
        if not len(j):
            break
        weight[j] *= T[go] / tp[go, None]
        start = t[j] + eps + 1e-6 * t[j]
        t2, p2, b2 = tracer.intersect_bary(o[j] + start[:, None] * d[j], d[j])
        t[j] = np.where(p2 >= 0, start + t2, np.inf)
        prim[j], bary[j] = p2, b2
        idx = j[(p2 >= 0) & clear[np.maximum(p2, 0)]]
    return t, prim, bary, weight


class SkipTransparent:
    """``intersect(o, d)`` as EmbreeTracer's, passing every triangle light may pass (scene.maybe_transparent):
    with ``transmittance`` below, a shadow ray's weight is visible(SkipTransparent) x transmittance, which
    is Cycles' transparent shadows without the noise of StochasticShadows' coin flips."""

    def __init__(self, tracer: EmbreeTracer, scene: Scene, eps):
        self.tracer, self.eps = tracer, eps
        self.clear = scene.maybe_transparent

    def intersect(self, o, d):
        t, prim, _ = self.tracer.intersect_bary(o, d)
        if not self.clear.any():
            return t, prim
        idx = np.nonzero((prim >= 0) & self.clear[np.maximum(prim, 0)])[0]
        for _ in range(4 * TRANSPARENT_MAX):
            if not len(idx):
                break
            start = t[idx] + self.eps + 1e-6 * t[idx]
            t2, p2, _ = self.tracer.intersect_bary(o[idx] + start[:, None] * d[idx], d[idx])
            t[idx] = np.where(p2 >= 0, start + t2, np.inf)
            prim[idx] = p2
            idx = idx[(p2 >= 0) & self.clear[np.maximum(p2, 0)]]
        return t, prim


def transmittance(tracer: EmbreeTracer, scene: Scene, o, d, dist, eps, max_layers=TRANSPARENT_MAX):
    """(N, 3) the product of the transparency of every transparent surface the segments o + s d, s in
    (0, dist) cross (dist inf: the whole ray); opaque triangles are left to the visibility test (see
    SkipTransparent). More than ``max_layers`` transparent surfaces block the ray, as Cycles' Transparent
    bounce limit does. For direct.py: multiply each shadow ray's value by this."""
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    dist = np.broadcast_to(np.asarray(dist, dtype=np.float64), (len(o),))
    w = np.ones((len(o), 3))
    clear = scene.maybe_transparent
    if not clear.any() or not len(o):
        return w
    idx = np.arange(len(o))
    start = np.zeros(len(o))
    layers = np.zeros(len(o), dtype=np.int64)
    for _ in range(4 * max_layers + 4):
        if not len(idx):
            break
        t, prim, bary = tracer.intersect_bary(o[idx] + start[idx, None] * d[idx], d[idx])
        t = t + start[idx]
        on = (prim >= 0) & (t < dist[idx] * (1.0 - 1e-6) - eps)
        idx, t, prim, bary = idx[on], t[on], prim[on], bary[on]
        tr = clear[prim]
        if tr.any():
            w[idx[tr]] *= scene.transparency_at(prim[tr], bary[tr])
            layers[idx[tr]] += 1
        w[idx[layers[idx] > max_layers]] = 0.0
        start[idx] = t + eps + 1e-6 * t
        idx = idx[(w[idx].max(axis=1) > 0)]
    return w


class StochasticShadows:
    """``intersect(o, d)`` as EmbreeTracer's, where transparent surfaces are passed at random with their
    transparency (intersect_through): a shadow ray through an alpha-cut leaf is visible with the
    probability Cycles' transparent shadows weight it by (exact for a white Transparent BSDF). Hand it to
    direct.direct_light as its tracer."""

    def __init__(self, tracer: EmbreeTracer, scene: Scene, eps, seed=0):
        self.tracer, self.scene, self.eps = tracer, scene, eps
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7_001]))

    def intersect(self, o, d):
        t, prim, _ = self.intersect_weighted(o, d)
        return t, prim

    def intersect_weighted(self, o, d):
        """(t, prim, weight (N, 3)): intersect's hits and the colour the passed surfaces left on each ray
        (T / mean(T) per surface passed: 1 for grey transparency, (1.6, 0.4, 0.4) for red glass of T =
        (0.8, 0.2, 0.2)), so a shadow ray's expected colour is T channel by channel, as Cycles'."""
        t, prim, _, weight = intersect_through(self.tracer, self.scene, o, d, self.rng, self.eps)
        return t, prim, weight


_EMBREE = MEMO.space("photons.embree")  # a scene's Embree structure, kept for its next bake


def embree_of(scene: Scene) -> EmbreeTracer:
    """The scene's EmbreeTracer, kept (memo.MEMO, keyed by the triangles' bytes) for the next bake of the same
    triangles: it reads nothing else of the scene, and its queries read it only (embreex's committed scene),
    so bakes may share it. Building it took 0.03 s of CPU a bake on the Cornell box (15,016 triangles)."""
    tris = np.ascontiguousarray(scene.triangles)
    key = arrays_key(tris)
    hit = _EMBREE.get(key)
    if hit is None:
        hit = _EMBREE.put(key, EmbreeTracer(scene), 4 * tris.nbytes)  # (its float32 copy and the BVH, about)
    return hit


class PhotonTracer:
    """Emits and traces photons from a Scene; iterate ``batches()`` for Segments."""

    def __init__(self, scene: Scene, *, max_bounces: int = 4, seed: int = 0, weights=None, sampler: str = "qmc",
                 direct_lights=()):
        scene.validate()
        if max_bounces < 0:
            raise SceneError("max_bounces must be >= 0")
        self.scene = scene
        self.max_bounces = int(max_bounces)
        self.seed = int(seed)
        if sampler not in SAMPLERS:
            raise SceneError(f"sampler must be one of {', '.join(SAMPLERS)}, not {sampler!r}")
        self.sampler = sampler
        self.bounds: Bounds = scene_bounds(scene)
        self.emitters = build_emitters(scene, self.bounds)
        if not self.emitters:
            raise SceneError("the scene has no light with power > 0")
        # Photons per emitter in proportion to these weights (default: its power). Any split is unbiased:
        # each emitter's photons carry its power over their count. An emitter of weight 0 emits nothing.
        self.weights = np.array([e.scalar_power for e in self.emitters] if weights is None else weights, float)
        self.tracer = embree_of(scene)
        self.normals = scene.face_normals
        self.albedo = scene.albedo
        self.any_transparent = bool(scene.maybe_transparent.any())
        self.eps = 1e-6 * max(self.bounds.radius, 1.0) + 1e-5 * self.bounds.radius
        self._cover = _CoverTable(scene.triangles)
        self.emitted_power = np.zeros(3)
        # Emitters whose first segments are flagged ``Segments.direct`` (their direct light is shadow-rayed).
        self.direct_lights: set[int] = set(int(e) for e in direct_lights)

    @functools.cached_property
    def faces(self) -> np.ndarray:
        """(T + 1, 6) the scene's triangles' unit normals and first vertices, and a NaN row for end face -1
        (predicate.face_table): what ``Segments.end_face`` indexes for the estimate. Made once, on first use."""
        from .predicate import face_table

        return face_table(self.scene.triangles)

    @property
    def total_power(self) -> np.ndarray:
        return np.sum([e.power for e in self.emitters], axis=0)

    @property
    def coincident_pairs(self):
        """(I, J): the scene's coincident triangle pairs (coincident.coincident_pairs of its triangles), found
        once, when the tracer is made."""
        return self._cover.pairs

    def intersect(self, o, d):
        """(t, prim) of the closest hit of each ray on the scene's triangles (prim -1: a miss)."""
        return self.tracer.intersect(o, d)

    def shadow_rayed(self, lights) -> "PhotonTracer":
        """A tracer sharing this one's scene, lights and ray-tracing structure whose photons' first segments
        from ``lights`` (emitter indices) are flagged ``Segments.direct`` (their direct light is shadow-rayed
        instead, direct.py)."""
        other = copy.copy(self)
        other.direct_lights = set(int(e) for e in lights)
        other.emitted_power = np.zeros(3)
        return other

    def visibility(self, seed: int = 0):
        """The ``intersect(o, d)`` object shadow rays use (direct.direct_light): the scene's triangles, or,
        with transparent surfaces, StochasticShadows (passed at random with their transparency)."""
        if self.any_transparent:
            return StochasticShadows(self.tracer, self.scene, self.eps, seed)
        return self.tracer

    def _clear_back(self, o, d, which):
        """(N, 3) 1 where photon i (``which``) sees nothing from o back along -d to infinity (the colour of
        transparent surfaces on the way, as direct.py's shadow rays), 0 where it meets geometry; 1 where not
        ``which``."""
        w = np.ones((len(o), 3))
        idx = np.flatnonzero(which)
        if not len(idx):
            return w
        ob, db = o[idx], -d[idx]
        if self.any_transparent:
            _, prim = SkipTransparent(self.tracer, self.scene, self.eps).intersect(ob, db)
            vis = (prim < 0)[:, None] * transmittance(self.tracer, self.scene, ob, db, np.inf, self.eps)
        else:
            vis = (~self.tracer.maybe_occluded(ob, db, np.full(len(idx), np.inf)))[:, None] * np.ones((1, 3))
        w[idx] = vis
        return w

    def _box_exit(self, o, d, normals=False):
        """(t, |d . face normal|) where rays from inside the scene's box (triangles and lights) leave it; with
        ``normals`` also that face's unit normal facing back inside (towards the rays' origins)."""
        lo, hi = self.scene.bounds()
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
        axis = np.argmin(tx, axis=1)
        rows = np.arange(len(o))
        t = np.maximum(tx[rows, axis], 0.0)
        if not normals:
            return t, np.abs(d[rows, axis])
        n = np.zeros((len(o), 3))
        n[rows, axis] = -np.sign(d[rows, axis])
        return t, np.abs(d[rows, axis]), n

    def _escape_length(self, o, d):
        """Distance from o along d to leave a sphere of 2.5 R around the scene."""
        R = 2.5 * self.bounds.radius
        oc = o - self.bounds.center
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - R * R
        return -b + np.sqrt(np.maximum(b * b - c, 0.0)) + 1e-3 * R

    def plan(self, n_photons: int, batch_size: int = 1 << 17, stream: int = 0, weights=None) -> "PhotonPlan":
        """The PhotonPlan of ``n_photons`` photons split over the emitters by ``weights`` (default: this
        tracer's, by power)."""
        from .batches import PhotonPlan

        w = self.weights if weights is None else weights
        return PhotonPlan(int(n_photons), int(batch_size), int(stream), tuple(float(x) for x in w))

    def trace_batch(self, plan: "PhotonPlan", i: int, drop_direct: bool = False) -> tuple[Segments, np.ndarray]:
        """Batch ``i`` of ``plan``, traced alone: (its Segments, the power it emitted (3,)).

        ``drop_direct``: the first segments of ``direct_lights`` (whose direct light is shadow-rayed) are not
        kept, only counted (``Segments.dropped``; ``direct`` is None): the segments flagged otherwise, in
        the same order, without a copy of the whole batch to take them out.

        Depends only on (seed, plan, i): the random stream is the i-th child of SeedSequence([seed,
        stream]) and each emitter's Halton sequence starts at the plan's offset for it (the photons of
        the earlier batches), so any batch can be traced on its own, in any order, on any machine, and
        gives the bits ``batches()`` gives for it. Nothing on the tracer changes.
        """
        if len(plan.weights) != len(self.emitters):
            raise SceneError(f"the plan splits photons over {len(plan.weights)} lights; the scene has "
                             f"{len(self.emitters)}")
        i = int(i)
        counts, offsets, totals = plan.counts(i), plan.offsets(i), plan.totals
        stream = int(plan.stream)
        rng = np.random.default_rng(plan.seed_sequence(self.seed, i))
        active = [(e, int(k), int(totals[ei])) for ei, (e, k) in enumerate(zip(self.emitters, counts)) if k > 0]
        if self.sampler == "qmc":
            # One scrambled Halton sequence per emitter and stream; batch i takes its points from the
            # emitter's offset on, so the batches together are the sequence's first points; a path's index
            # follows it.
            parts, index = [], []
            for ei, k in enumerate(counts):
                if k > 0:
                    idx = int(offsets[ei]) + np.arange(int(k))
                    qs = S.HaltonStream((self.seed, stream, ei), idx)
                    parts.append(self.emitters[ei].sample(qs, int(k), int(totals[ei])))
                    if qs.dim > EMIT_DIMS:  # its draws would run into the bounces' dimensions
                        raise RuntimeError(f"emitter {self.emitters[ei].name} drew {qs.dim} dimensions; "
                                           f"EMIT_DIMS is {EMIT_DIMS}")
                    index.append(np.stack([np.full(int(k), ei), idx], axis=1))
            paths = np.concatenate(index)
        else:
            parts = [e.sample(rng, k, tot) for e, k, tot in active]
            paths = None
        o = np.concatenate([p[0] for p in parts])
        d = S.normalize(np.concatenate([p[1] for p in parts]))
        phi = np.concatenate([p[2] for p in parts])
        # A soft-falloff light's photons: their emitter's index (-1 for the others' photons).
        src = np.concatenate([np.full(k, self.emitters.index(e) if getattr(e, "centre_soft", 0.0) > 0 else -1)
                              for e, k, _ in active])
        extra = [p[3] if len(p) > 3 else {} for p in parts]
        tmax = None
        if any("tmax" in e for e in extra):  # a sphere light's inward photons end at its far side
            tmax = np.concatenate([e.get("tmax", np.full(len(p[0]), np.inf)) for e, p in zip(extra, parts)])
        disc_uv = None
        if any("disc_uv" in e for e in extra):  # a soft-falloff light's disc point per photon
            disc_uv = np.concatenate([e.get("disc_uv", np.full((len(p[0]), 2), 0.5)) for e, p in zip(extra, parts)])
        first_seg = None
        if self.direct_lights:
            # Photons are in emitter order, each emitter's k of this batch.
            first_seg = np.concatenate([np.full(int(k), ei in self.direct_lights)
                                        for ei, k in enumerate(counts) if k > 0])
        if any("clear" in e for e in extra):
            # Portal photons (emission.PortalSet): a shadow ray from each start back towards its light; one
            # that meets geometry carries nothing (that light is the disc photons', which end at the portal).
            clear = np.concatenate([e.get("clear", np.zeros(len(p[0]), bool)) for e, p in zip(extra, parts)])
            phi = phi * self._clear_back(o, d, clear)
            keep = phi.max(axis=1) > 0
            if not keep.all():
                emitted = phi.sum(axis=0)
                o, d, phi, src = o[keep], d[keep], phi[keep], src[keep]
                paths = None if paths is None else paths[keep]
                first_seg = None if first_seg is None else first_seg[keep]
                tmax = None if tmax is None else tmax[keep]
                disc_uv = None if disc_uv is None else disc_uv[keep]
                return self._trace(rng, o, d, phi, paths, stream, first_seg,
                                   src if src.max(initial=-1) >= 0 else None, tmax, disc_uv, drop_direct), emitted
        emitted = phi.sum(axis=0)
        return self._trace(rng, o, d, phi, paths, stream, first_seg,
                           src if src.max(initial=-1) >= 0 else None, tmax, disc_uv, drop_direct), emitted

    def batches(self, n_photons: int, batch_size: int = 1 << 17,
                progress: Callable[[float, str], None] | None = None,
                should_cancel: Callable[[], bool] | None = None, stream: int = 0) -> Iterator[Segments]:
        """Segments of ``n_photons`` photons whose powers add up to the lights' power: ``trace_batch`` of
        each batch of ``plan(n_photons, batch_size, stream)`` in turn, their emitted power added to
        ``emitted_power``.

        ``stream`` picks an independent random stream (for runs of several such calls).
        """
        if n_photons <= 0:
            raise SceneError("the photon count must be > 0")
        plan = self.plan(n_photons, batch_size, stream)
        done = 0
        for bi in range(plan.n_batches):
            if should_cancel is not None and should_cancel():
                raise Cancelled()
            seg, emitted = self.trace_batch(plan, bi)
            self.emitted_power += emitted
            yield seg
            done += int(plan.sizes[bi])
            if progress is not None:
                progress(done / n_photons, f"traced {done:,} of {int(n_photons):,} photons")

    def _draws(self, rng, paths, stream, bounce):
        """The random source of one bounce: the batch's Generator, or the paths' Halton dimensions."""
        if paths is None:
            return rng
        # Paths of different emitters follow different sequences: one stream per emitter, gathered.
        return _PathDraws(self.seed, stream, paths, EMIT_DIMS + BOUNCE_DIMS * bounce)

    def _soft_weights(self, o, d, t, prim, hit, src, disc_uv):
        """(N,) the first-hit weights of soft-falloff lights' photons (``src``: their emitter, -1 for others',
        whose weight is 1). They leave the light's centre; each takes, at its first hit x, one sample of
        Cycles' disc facing x (emission.PointEmitter): a point y of the disc, its weight
        (emission.soft_sample_factor) times a shadow ray from x to y, times a spot's cone mask of the
        direction from y to x (emission.SpotEmitter.soft_mask).

        A photon that leaves the scene (a long segment, for the discs over open edges) is weighed where it
        leaves the scene's box, as if that face were the surface (the discs it can cross lie at the scene's
        border), without a shadow ray: a point light's by the disc's mean there (emission.soft_falloff_factor),
        a spot's by one sample of the disc with the mask."""
        f = np.ones(len(o))
        for ei in np.unique(src[src >= 0]):
            e = self.emitters[int(ei)]
            R = float(e.centre_soft)
            mask = getattr(e, "soft_mask", None)
            hs = np.flatnonzero((src == ei) & hit)  # hits: one sample of the disc, with its shadow ray
            if len(hs):
                ng = self.normals[prim[hs]]
                dn = np.einsum("ij,ij->i", d[hs], ng)
                n_l = ng * np.where(dn < 0, 1.0, -1.0)[:, None]  # the side the photon came from
                x = o[hs] + t[hs, None] * d[hs]
                y = soft_disc_points(o[hs], d[hs], t[hs], R, disc_uv[hs])
                w = soft_sample_factor(x, y, n_l, t[hs], dn, R)
                if mask is not None:
                    w = w * mask(x, y)
                go = np.flatnonzero(w > 0)
                if len(go):
                    xo = x[go] + self.eps * n_l[go]
                    ray = y[go] - xo
                    L = np.linalg.norm(ray, axis=1)
                    th, ph_ = self.tracer.intersect(xo, ray / np.maximum(L, 1e-300)[:, None])
                    w[go] *= ((ph_ < 0) | (th >= L * (1.0 - 1e-6) - self.eps))
                f[hs] = w
            ms = np.flatnonzero((src == ei) & ~hit)  # photons leaving the scene
            if len(ms):
                dist, cos_a, n_box = self._box_exit(o[ms], d[ms], normals=True)
                if mask is None:
                    f[ms] = soft_falloff_factor(dist, cos_a, R)
                else:
                    # (a photon that leaves the box where it starts, dist 0, can cross no disc: 0)
                    f[ms[dist <= 0]] = 0.0
                    out = dist > 0
                    ms, dist, cos_a, n_box = ms[out], dist[out], cos_a[out], n_box[out]
                    x = o[ms] + dist[:, None] * d[ms]
                    y = soft_disc_points(o[ms], d[ms], dist, R, disc_uv[ms])
                    f[ms] = soft_sample_factor(x, y, n_box, dist, cos_a, R) * mask(x, y)
        return f

    def _trace(self, rng, o, d, phi, paths=None, stream=0, first=None, src=None,
               tmax=None, disc_uv=None, drop_direct=False) -> Segments:
        segs, flags = [], []
        dropped = 0
        bounce = 0
        while len(o):
            t, prim, bary, w = intersect_through(self.tracer, self.scene, o, d, rng, self.eps)
            phi = phi * w
            absorbed = None
            if bounce == 0 and tmax is not None:
                # A sphere light's inward photon that meets nothing before the sphere's far side ends there
                # (Cycles' sphere is seen from inside as radiance L, not twice that: see emission.py).
                absorbed = np.isfinite(tmax) & ((prim < 0) | (t > tmax))
                prim = np.where(absorbed, -1, prim)
            hit = prim >= 0
            if bounce == 0 and src is not None:
                phi = phi * self._soft_weights(o, d, t, prim, hit, src, disc_uv)[:, None]
            length = np.where(hit, t, 0.0)
            if self._cover.any and hit.any():
                # A photon that lands where two faces coincide (coincident.py) is absorbed there, as in Cycles,
                # whose rays from such a point meet the other face at distance 0; its segment stops just short
                # of the plane, so no disc there counts it (a point under a coincident face receives nothing).
                hi = np.flatnonzero(hit)
                cov = self._cover.covered(prim[hi], o[hi] + t[hi, None] * d[hi])
                if cov.any():
                    gone = hi[cov]
                    length[gone] = t[gone] * (1.0 - 1e-3)
                    hit = hit.copy()
                    hit[gone] = False
            if not hit.all():
                miss = ~hit
                if absorbed is not None:
                    miss &= ~absorbed
                    length[absorbed] = tmax[absorbed]
                if self._cover.any:
                    miss &= prim < 0
                length[miss] = self._escape_length(o[miss], d[miss])
            row = (o, d, length, phi, np.full(len(o), bounce, dtype=np.int16), hit,
                   np.where(hit, prim, -1).astype(np.int32))
            if drop_direct and first is not None and bounce == 0:
                keep = ~first
                dropped = int(first.sum())
                segs.append(tuple(x[keep] for x in row))
            else:
                segs.append(row)
                if first is not None and not drop_direct:
                    flags.append(first if bounce == 0 else np.zeros(len(o), bool))
            if bounce >= self.max_bounces:
                break
            o, d, t, prim, phi, bary = o[hit], d[hit], t[hit], prim[hit], phi[hit], bary[hit]
            if paths is not None:
                paths = paths[hit]
            draws = self._draws(rng, paths, stream, bounce)
            rho = self.scene.albedo_at(prim, bary)
            if self.any_transparent:
                # The photon stopped here, so it met the opaque part: its albedo over (1 - transparency).
                tp = self.scene.transparency_at(prim, bary).mean(axis=1)
                rho = np.clip(rho / np.maximum(1.0 - tp, 1e-12)[:, None], 0.0, 1.0)
            q = rho.max(axis=1)
            live = draws.random(len(q)) < q
            o, d, t, prim, phi, rho, q = o[live], d[live], t[live], prim[live], phi[live], rho[live], q[live]
            if paths is not None:
                paths = paths[live]
                draws.keep(live)
            phi = phi * rho / q[:, None]
            ng = self.normals[prim]
            side = np.where(np.einsum("ij,ij->i", d, ng) < 0, 1.0, -1.0)
            n_side = ng * side[:, None]
            p = o + t[:, None] * d
            d = S.cosine_hemisphere(draws, n_side)
            o = p + self.eps * n_side
            bounce += 1
        if not segs:
            z = np.zeros((0, 3))
            return Segments(z, z, np.zeros(0), z, np.zeros(0, dtype=np.int16), np.zeros(0, dtype=bool),
                            end_face=np.zeros(0, dtype=np.int32))
        return Segments(*(np.concatenate([s[i] for s in segs]) for i in range(6)),
                        direct=np.concatenate(flags) if flags else None, dropped=dropped,
                        end_face=np.concatenate([s[6] for s in segs]))


class _CoverTable:
    """The scene's coincident triangle pairs (coincident.coincident_pairs) as a partner table: ``covered(prim,
    p)`` says which hit points p on triangles prim lie strictly inside one of their partners."""

    def __init__(self, triangles):
        from .coincident import INSIDE_EPS, coincident_pairs

        self.eps = INSIDE_EPS
        I, J = coincident_pairs(triangles)
        self.pairs = (I, J)  # (the bake's coincident check reads them too: bake.bake, coincident.coverage)
        self.any = bool(len(I))
        if not self.any:
            return
        T = len(triangles)
        a, b = np.concatenate([I, J]), np.concatenate([J, I])
        order = np.argsort(a, kind="stable")
        self.partner = b[order]
        self.start = np.searchsorted(a[order], np.arange(T + 1))
        tri = np.asarray(triangles, np.float64)
        self.v0 = tri[:, 0]
        self.e1, self.e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        d00, d01, d11 = (self.e1 ** 2).sum(1), (self.e1 * self.e2).sum(1), (self.e2 ** 2).sum(1)
        self.d00, self.d01, self.d11 = d00, d01, d11
        self.den = np.where(d00 * d11 - d01 * d01 > 0, d00 * d11 - d01 * d01, np.inf)

    def covered(self, prim, p):
        out = np.zeros(len(prim), bool)
        cnt = self.start[prim + 1] - self.start[prim]
        if not cnt.any():
            return out
        row = np.repeat(np.arange(len(prim)), cnt)
        k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        q = self.partner[self.start[prim][row] + k]
        w = p[row] - self.v0[q]
        d20, d21 = (w * self.e1[q]).sum(1), (w * self.e2[q]).sum(1)
        v = (self.d11[q] * d20 - self.d01[q] * d21) / self.den[q]
        u = (self.d00[q] * d21 - self.d01[q] * d20) / self.den[q]
        inside = (u > self.eps) & (v > self.eps) & (u + v < 1 - self.eps)
        out[row[inside]] = True
        return out


class _PathDraws:
    """Halton draws for paths of several emitters: each path's emitter sequence, at the path's index."""

    def __init__(self, seed, stream, paths, dim0):
        self.paths = paths
        self.streams = {int(e): S.HaltonStream((seed, stream, int(e)), paths[paths[:, 0] == e, 1], dim0)
                        for e in np.unique(paths[:, 0])}

    def keep(self, mask):
        for e, qs in self.streams.items():
            qs.index = qs.index[mask[self.paths[:, 0] == e]]
        self.paths = self.paths[mask]

    def random(self, size=None):
        k = len(self.paths)
        shape = (k,) if size is None else tuple(np.atleast_1d(size))
        out = np.empty(shape)
        for e, qs in self.streams.items():
            m = self.paths[:, 0] == e
            out[m] = qs.random((int(m.sum()), *shape[1:]))
        return out

    def uniform(self, low=0.0, high=1.0, size=None):
        return low + (high - low) * self.random(size)
