# SPDX-License-Identifier: GPL-3.0-or-later
"""A bake in three steps: prepare (read Blender), run (engine, no bpy), write.

The operator, the command line and the modal bake all go through these, so
they validate the same way and write the same way. Nothing touches the
user's data before ``write``, and ``write`` is all or nothing.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import numpy as np

from ..detp_addon.bake import EXTENSION_DEFAULTS, BakeReport, BakeSettings, bake
from ..detp_addon import memory_budget, ranges
from ..detp_addon import texels as tx
from ..detp_addon.discs import MeshArrays, disc_count
from ..detp_addon.pieces import TexelSource, at_once, bake_lightmaps, halo_rows
from ..detp_addon.quantities import UNITS
from ..detp_addon.scene import Scene
from ..detp_addon.errors import OutputError
from .extract import ExtractError, SceneMaterials, check_bake_objects, extract_bake_mesh, extract_scene
from .preferences import batch_size_for, get_prefs
from .write import ColorAttributeWriter, LightmapWriter, openexr_module


@dataclass
class BakeJob:
    scene: Scene
    objects: list
    meshes: list[MeshArrays]
    settings: BakeSettings
    target: str
    attribute: str
    notes: set = field(default_factory=set)
    extract_s: float = 0.0
    write_noise: bool = False
    # Image target only.
    texels: list = field(default_factory=list)  # TexelDiscs per object (a map baked in pieces: once run)
    # A lightmap too large for one piece of the bake memory budget (detp_addon/pieces.py): its TexelSources,
    # made into texels a piece at a time by ``run``; empty when every map is made in ``prepare`` (meshes).
    sources: list = field(default_factory=list)
    piece_texels: int = 0
    uv_maps: list = field(default_factory=list)  # UV map name per object
    # The UV maps this bake made, as (object name, mesh session_uid, UV name, previously active UV): names and
    # ids, not references, which undo or loading a file would leave dangling while a modal bake runs.
    created_uv: list = field(default_factory=list)
    margin: int = 16
    output_dir: str = ""
    warnings: list = field(default_factory=list)
    images: list = field(default_factory=list)  # image names written
    exrs: list = field(default_factory=list)  # EXR paths written
    created_uv_done: list = field(default_factory=list)  # created_uv, once the bake has been written
    oidn: bool = False  # lightmaps through Blender's Open Image Denoise before they are written (operators/oidn.py)


def cluster_from(prefs, override: dict | None = None) -> dict:
    """The distributed bake the preferences ask for, or ``override`` (the command line's --workers /
    --scheduler, which win): BakeSettings' cluster_workers and scheduler; a scheduler's address wins over
    local workers."""
    if override:
        return {"cluster_workers": int(override.get("cluster_workers", 0) or 0),
                "scheduler": str(override.get("scheduler", "") or "").strip()}
    scheduler = str(getattr(prefs, "scheduler", "") or "").strip()
    return {"cluster_workers": 0 if scheduler else int(getattr(prefs, "cluster_workers", 0) or 0),
            "scheduler": scheduler}


def settings_from(props, prefs=None, cluster: dict | None = None) -> BakeSettings:
    """The engine's settings from ``scene.detp`` and the add-on preferences (defaults if not installed);
    ``cluster``: the command line's distributed bake, over the preferences' (``cluster_from``)."""
    prefs = prefs if prefs is not None else get_prefs()
    backend = prefs.default_backend if props.backend == "DEFAULT" else props.backend
    return BakeSettings(photons=int(props.photons), max_bounces=int(props.max_bounces),
                        radius=float(props.radius), radius_scale=float(props.radius_scale),
                        sampler=props.sampler.lower(), backend=backend, quantity=props.quantity,
                        direct=props.direct.lower(), direct_samples=int(props.direct_samples),
                        seed=int(props.seed), batch_size=batch_size_for(prefs.memory_mb),
                        quality=float(props.quality), time_budget=float(props.time_budget),
                        denoise=engine_denoise(props), denoise_strength=float(props.denoise_strength),
                        max_photons=int(props.photons) if props.quality > 0 or props.time_budget > 0
                        else EXTENSION_DEFAULTS["max_photons"], cache_mb=cache_mb_for(prefs),
                        **cluster_from(prefs, cluster))


def engine_denoise(props) -> bool:
    """Whether the engine's own filter runs: ON; OIDN on color attributes (the mesh filter), on lightmaps where
    this Blender cannot run OIDN (the texel filter instead), or where OIDN runs after the texel filter
    (oidn.AFTER_TEXEL_FILTER)."""
    from . import oidn

    if props.denoise == "OIDN":
        return props.target != "IMAGE_TEXTURES" or oidn.AFTER_TEXEL_FILTER or not oidn.available()[0]
    return props.denoise == "ON"


def cache_mb_for(prefs) -> int:
    """The engine's one cache budget (BakeSettings.cache_mb, detp_addon/memo.py) from the preference Bake
    Memory, the one memory setting a user has: what the estimators keep between batches stays within what
    the bake may use (capped at the engine's default, 2 GB)."""
    total, _ = memory_budget.budget(getattr(prefs, "bake_memory_mb", 0))
    return int(min(BakeSettings().cache_mb, total >> 20))


def check_props(props):
    """scene.detp's numbers against their ranges (detp_addon.ranges, the command line's and the engine's
    check), before any work: its properties clamp to the same ranges, so this refuses what slipped past them
    (a NaN)."""
    ranges.check_all({name: getattr(props, name) for name in ranges.RANGES if hasattr(props, name)})


def prepare(context, objects=None, cluster: dict | None = None, log=None) -> BakeJob:
    """Validate the selection and read the scene; raises a DetpError (ExtractError, SceneError, ...) with a
    user message. ``cluster``: see ``settings_from``. ``log(line)``: progress while a lightmap's texels are
    made (a large map takes minutes there)."""
    props = context.scene.detp
    check_props(props)
    mode = getattr(context, "mode", "OBJECT")
    if mode.startswith("EDIT"):
        raise ExtractError("baking needs Object Mode: leave Edit Mode (Tab) and bake again; nothing was written")
    if mode != "OBJECT":  # the paint and sculpt modes
        name = {"PAINT_VERTEX": "Vertex Paint", "PAINT_WEIGHT": "Weight Paint", "PAINT_TEXTURE": "Texture Paint",
                "SCULPT": "Sculpt Mode"}.get(mode, mode.replace("_", " ").title())
        raise ExtractError(f"baking needs Object Mode, not {name}: switch to Object Mode and bake again; "
                           "nothing was written")
    objects = list(context.selected_objects if objects is None else objects)
    # Refused, not skipped: the selection says what to write, and a light in it is most often a slip (or the
    # belief that selecting a light limits the bake to it); a bake that writes only part of what was selected
    # would be a surprise. Lights light the bake whether they are selected or not.
    lights = [o.name for o in objects if o.type == "LIGHT"]
    if lights:
        raise ExtractError(f"'{lights[0]}' is a light, not a mesh: only meshes are baked (lights light the bake "
                           "whether selected or not): deselect it")
    check_bake_objects(objects)
    if props.target == "IMAGE_TEXTURES":
        return _prepare_images(context, props, objects, cluster, log)
    if not props.attribute.strip():
        raise ExtractError("the attribute name is empty")
    settings = settings_from(props, cluster=cluster)
    settings.validate()
    t = time.perf_counter()
    depsgraph = context.evaluated_depsgraph_get()
    notes: set[str] = set()
    mats = SceneMaterials(props.materials, notes, context)
    scene = extract_scene(depsgraph, notes=notes, materials=mats)
    scene.validate()
    depsgraph = context.evaluated_depsgraph_get()
    meshes = [extract_bake_mesh(o, depsgraph, mats) for o in objects]
    memory_budget.check_discs({m.name: disc_count(m) for m in meshes},
                              *memory_budget.budget(getattr(get_prefs(), "bake_memory_mb", 0)))
    return BakeJob(scene, objects, meshes, settings, props.target, props.attribute, notes,
                   time.perf_counter() - t, bool(props.write_noise))


def _prepare_images(context, props, objects, cluster=None, log=None) -> BakeJob:
    """The lightmap target: UV maps (created where missing), texel discs per object."""
    from . import lightmap

    settings = settings_from(props, cluster=cluster)
    settings.validate()
    openexr_module()  # (the EXRs' writer: refused now, not after the bake)
    from . import oidn

    use_oidn = props.denoise == "OIDN" and oidn.available()[0]
    mem = memory_budget.budget(getattr(get_prefs(), "bake_memory_mb", 0))
    if props.texels_per_meter <= 0:  # (before any UV map is made: a refusal within a second)
        memory_budget.check([(int(props.resolution),) * 2] * len(objects), *mem)
    t = time.perf_counter()
    job = BakeJob(None, objects, [], settings, props.target, "", set(), margin=int(props.margin),
                  output_dir=lightmap.output_dir(props.output_dir), oidn=use_oidn)
    if props.denoise == "OIDN" and not use_oidn:
        job.notes.add(f"Open Image Denoise is not available here ({oidn.available()[1]}): the lightmaps get the "
                      "texel filter")
    try:
        for obj in objects:
            name = lightmap.resolve_uv(obj, props.uv_map.strip())
            if name is None:
                prev = obj.data.uv_layers.active.name if obj.data.uv_layers.active else None
                name = lightmap.create_lightmap_uv(context, obj, int(props.resolution))
                job.created_uv.append((obj.name, obj.data.session_uid, name, prev))
                job.notes.add(f"'{obj.name}' had no UV map: created '{name}' with Smart UV Project")
            job.uv_maps.append(name)
        depsgraph = context.evaluated_depsgraph_get()
        mats = SceneMaterials(props.materials, job.notes, context)
        job.scene = extract_scene(depsgraph, notes=job.notes, materials=mats)
        job.scene.validate()
        depsgraph = context.evaluated_depsgraph_get()
        r_min = tx.noise_floor_radius(float(job.scene.areas.sum()), settings.photons)
        arrays = [lightmap.texel_mesh_arrays(obj, depsgraph, uv, mats) for obj, uv in zip(objects, job.uv_maps)]
        if props.texels_per_meter > 0:
            sizes = [tx.resolution_for(a[0], a[2], props.texels_per_meter) for a in arrays]
            memory_budget.check([(r, r) for r in sizes], *mem, texels_per_meter=float(props.texels_per_meter))
        else:
            sizes = [int(props.resolution)] * len(objects)
        scale = settings.radius_scale or 1.0
        job.piece_texels = memory_budget.piece_texels([(r, r) for r in sizes], mem[0])

        def sources(scale, r_min):
            return [TexelSource(obj.name, pos, nrm, uvs, alb, res, res, tri_verts=tv, radius=settings.radius,
                                radius_scale=scale, min_radius=r_min, surfaces=surf)
                    for obj, (pos, nrm, uvs, alb, tv, surf), res in zip(objects, arrays, sizes)]

        job.sources = sources(scale, r_min)
        one_piece = at_once(job.sources, job.piece_texels)
        if job.oidn and not one_piece:  # (OIDN reads a whole map; pieces.py denoises a piece and its halo)
            job.notes.add("Open Image Denoise left out: the lightmaps are past the bake memory budget at once, so "
                          "they are baked in pieces of rows, each denoised by the texel filter")
            job.oidn = False
            job.settings = settings = dataclasses.replace(settings, denoise=True)
        memory_budget.check_halo([(r, r) for r in sizes], [halo_rows(src, settings) for src in job.sources], *mem)
        if one_piece:  # one piece: the texels made here
            tds = None
            if job.oidn:  # OIDN wants noise independent from texel to texel: discs that do not overlap (oidn.py)
                tds = [src.discs(progress=texel_progress(src, log)) for src in sources(scale * oidn.RADIUS_SCALE, 0.0)]
                r = float(np.median(np.concatenate([td.discs.radii for td in tds]))) if tds else 0.0
                if settings.radius <= 0 and r < oidn.MIN_FLOOR_RATIO * r_min:
                    # Too few photons for the texels: discs of half their spacing would get so few crossings
                    # (their noise about 1 / sqrt(crossings)) that the texel filter does better than OIDN.
                    crossings = tx.TARGET_CROSSINGS * (r / r_min) ** 2
                    job.notes.add(f"Open Image Denoise left out: at {settings.photons:,} photons discs of half the "
                                  f"texel spacing would get about {crossings:.1f} photon crossings each (noise about "
                                  f"{1 / np.sqrt(max(crossings, 1e-9)):.0%}), where the texel filter does as well or "
                                  "better (docs/denoise.md): the texel filter instead; more photons or a lower "
                                  "resolution bring OIDN back")
                    job.oidn = False
                    job.settings = settings = dataclasses.replace(settings, denoise=True)
                    # The same texels at the texel filter's radii (the radius is all the two differ by: a
                    # 512² demo map set made twice spent 2 s of its 35)
                    tds = [td.with_radius(settings.radius, scale, r_min) for td in tds]
            if tds is None:
                tds = [src.discs(progress=texel_progress(src, log)) for src in job.sources]
            for td in tds:
                td.spacing = None  # (only with_radius reads it; the bake holds the texels to the end)
                job.texels.append(td)
                job.meshes.append(td.discs)
                job.warnings.extend(td.warnings)
            job.sources = []
    except BaseException:
        discard(job)
        raise
    job.extract_s = time.perf_counter() - t
    return job


def texel_progress(src, log, every_s: float = 2.0):
    """A ``progress(done)`` for ``texel_discs`` that logs "texels of 'Floor' (2048 x 2048): 40% prepared" at
    most every ``every_s`` seconds (None without a log)."""
    if log is None:
        return None
    last = [time.perf_counter()]

    def progress(done):
        now = time.perf_counter()
        if now - last[0] >= every_s:
            last[0] = now
            log(f"texels of '{src.name}' ({src.width} x {src.height}): {100 * done:.0f}% prepared")
    return progress


def discard(job: BakeJob):
    """Undo what ``prepare`` changed in the file (the UV maps it created); for every ending but success.

    Safe to call more than once, and after the user renamed or deleted the objects, undid, or loaded another
    file while the bake ran: each mesh is found again by its session id (a deleted one took its UV map along).
    """
    import bpy

    from . import lightmap

    # (In place: a job copied by dataclasses.replace shares the list, and both must see it emptied.)
    todo = list(job.created_uv)
    job.created_uv.clear()
    if not todo:
        return
    meshes = {m.session_uid: m for m in bpy.data.meshes}
    for _obj_name, uid, name, prev in reversed(todo):
        me = meshes.get(uid)
        if me is not None:
            lightmap.remove_uv(me, name, prev)


def run(job: BakeJob, *, progress=None, should_cancel=None, log=None) -> BakeReport:
    if job.sources:  # a map past one piece of the budget: its texels made and baked a piece at a time
        report, job.texels = bake_lightmaps(job.scene, job.sources, job.settings, piece_texels=job.piece_texels,
                                            progress=progress, should_cancel=should_cancel, log=log)
    else:
        report = bake(job.scene, job.meshes, job.settings, progress=progress, should_cancel=should_cancel, log=log)
    report.warnings[:0] = job.warnings
    return report


def lightmap_pixels(td, values, margin):
    """(H, W, 3) image of a TexelDiscs' values, row 0 at the bottom, islands extended by ``margin`` texels."""
    img = td.image(values)
    img, _ = tx.fill_margin(img, td.island.reshape(td.height, td.width), margin, copy=False)
    return img


def _radius_rule(job: BakeJob) -> str:
    s = job.settings
    if s.radius > 0:
        return "fixed"
    if job.oidn:
        from . import oidn

        return (f"auto: {(s.radius_scale or 1.0) * oidn.RADIUS_SCALE:g} x sqrt(world area per texel), no noise "
                "floor (Open Image Denoise)")
    return f"auto: max({s.radius_scale or 1.0:g} x sqrt(world area per texel), noise floor)"


def exr_header(job: BakeJob, report: BakeReport, obj, td, uv) -> dict:
    s = job.settings
    r = td.discs.radii
    return {"detpQuantity": s.quantity, "detpUnits": UNITS[s.quantity], "detpPhotons": int(report.photons),
            "detpRadius": float(s.radius), "detpRadiusRule": _radius_rule(job),
            "detpRadiusMedian": float(np.median(r)), "detpSeed": int(s.seed), "detpBounces": int(s.max_bounces),
            "detpObject": obj.name, "detpUVMap": uv, "detpMargin": int(job.margin)}


def _write_images(job: BakeJob, report: BakeReport) -> list[str]:
    from . import lightmap

    writer = LightmapWriter()
    lines, paths = [], []
    values_all = report.values
    if job.oidn:
        values_all = _oidn(job, report)
    for obj, td, uv, values in zip(job.objects, job.texels, job.uv_maps, values_all):
        path = lightmap.exr_path(job.output_dir, obj)
        if path in paths:
            raise ExtractError(f"two objects would write {path}: rename one of them")
        paths.append(path)
        writer.stage(f"{obj.name}_DETP", lightmap_pixels(td, values, job.margin), path,
                     exr_header(job, report, obj, td, uv))
    try:
        writer.commit()
    except OSError as exc:  # a folder in the way, no permission, a full disk: the user's to fix
        discard(job)
        raise OutputError(f"cannot write the lightmaps: {exc}; nothing was written") from exc
    except Exception:
        discard(job)
        raise
    job.images, job.exrs = list(writer.created_images), paths
    for obj, td, uv, img, path in zip(job.objects, job.texels, job.uv_maps, job.images, paths):
        lines.append(f"{obj.name}: {td.stats['texels']:,} texels of {td.width} x {td.height} through UV map "
                     f"'{uv}' -> image '{img}', {path}")
    job.created_uv_done = list(job.created_uv)  # the bake is done: keep them (emptied in place, as in discard)
    job.created_uv.clear()
    return lines


def oidn_parts(report: BakeReport):
    """What Open Image Denoise reads and what is added back after it, per lightmap: (the values less ``kept``,
    ``kept``), ``kept`` the light of the shadow-rayed lights of next to no noise (report.exact_direct: point and
    spot lights of radius 0, suns), None where there is none. That part has sharp edges (a column's shadow, a
    sun patch): OIDN on the sum blurred them and left the photons' noise around them (docs/denoise.md). A noisy
    light's (an area light in a room) goes through OIDN with the photons'."""
    if report.exact_direct is None:
        return list(report.values), None
    kept = [np.asarray(k, dtype=np.float64) for k in report.exact_direct]
    return [np.asarray(v, dtype=np.float64) - k for v, k in zip(report.values, kept)], kept


def oidn_noise(job: BakeJob, report: BakeReport, denoised) -> float | None:
    """The noise Open Image Denoise leaves, measured: OIDN run once more, on what it denoised (oidn_parts: the
    values less the quiet shadow-rayed part, which is added back after) plus a draw of its noise (each texel's
    measured standard error, report.noise, less the kept part's share of its variance, report.exact_share;
    independent per texel since the discs under OIDN do not overlap); its output's change,
    RMS over the covered texels of the channel mean, with the kept part's own variance added (it is written
    undenoised), over the mean of what is written (``denoised``). OIDN is not linear, so this is its response to
    one noise-sized perturbation around the bake (as the mesh filter's is measured on the held-out halves),
    checked against the noise of bakes that differ in the seed (tests/test_oidn_blender.py). None where the bake
    has no finite noise figure."""
    from . import oidn

    rng = np.random.default_rng([int(job.settings.seed), 27, 2])
    inputs, kept = oidn_parts(report)
    shares = report.exact_share if kept is not None and report.exact_share is not None else [None] * len(inputs)
    plus, extra, ok = [], [], True
    for v, x, n, sh in zip(report.values, inputs, report.noise, shares):
        v = np.asarray(v, dtype=np.float64)
        n = np.asarray(n, dtype=np.float64)
        ok &= bool(np.isfinite(n[v.mean(axis=1) > 0]).all())
        n = np.where(np.isfinite(n), n, 0.0)
        sh = np.zeros(len(v)) if sh is None else np.clip(np.asarray(sh, dtype=np.float64), 0.0, 1.0)
        sig = (n * np.sqrt(1.0 - sh))[:, None] * v
        plus.append(np.asarray(x, dtype=np.float64) + sig * rng.standard_normal(len(v))[:, None])
        extra.append(sh * (n * v.mean(axis=1)) ** 2)  # the kept part's variance of the channel mean
    if not ok:
        return None
    moved = oidn.denoise_lightmaps(job.texels, plus)
    if kept is not None:
        moved = [a + k for a, k in zip(moved, kept)]
    d2 = np.concatenate([(a - b).mean(axis=1) ** 2 + e for a, b, e in zip(moved, denoised, extra)])
    m = float(np.concatenate([np.asarray(b).mean(axis=1) for b in denoised]).mean())
    return float(np.sqrt(np.mean(d2)) / m) if m > 0 and len(d2) else None


def _oidn(job: BakeJob, report: BakeReport) -> list:
    """The lightmaps' values through Blender's OIDN (operators/oidn.py): the shadow rays' exact part set aside
    and added back after (oidn_parts); the report's denoise entry says so. Where it fails after the bake,
    the bake is written undenoised, with a warning (not lost)."""
    from . import oidn

    t = time.perf_counter()
    before = dict(report.denoise or {"mode": "OFF"})
    inputs, kept = oidn_parts(report)
    try:
        values = oidn.denoise_lightmaps(job.texels, inputs)
    except oidn.OIDNError as exc:
        report.warnings.append(f"Open Image Denoise failed ({exc}): the lightmaps are written "
                               + ("with the texel filter only" if before.get("mode") != "OFF" else "undenoised"))
        return report.values
    if kept is not None:
        values = [a + k for a, k in zip(values, kept)]
    inner = before.get("mode", "OFF")
    before.setdefault("expected_relative_rmse_undenoised", float(report.expected_error))
    err = None
    try:
        err = oidn_noise(job, report, values)
    except oidn.OIDNError as exc:
        report.warnings.append(f"Open Image Denoise's noise was not measured ({exc})")
    measured = err is not None
    if measured:
        # per texel in the shape of its input's noise, scaled to the measurement (as the mesh filter's is)
        scale = err / report.expected_error if report.expected_error > 0 else 1.0
        report.noise = [np.asarray(n, dtype=np.float64) * scale for n in report.noise]
        report.expected_error = err
    report.denoise = {**before, "mode": "OIDN" if inner == "OFF" else f"{inner}+OIDN", "measured": measured,
                      "expected_relative_rmse": err, "oidn_s": round(time.perf_counter() - t, 4),
                      "measured_from": ("Open Image Denoise run again on the lightmaps plus a draw of their "
                                        "measured noise (independent per texel: the discs do not overlap); the "
                                        "change of its output, RMS over the texels" if measured else
                                        "not measured: the expected error is that of its input"),
                      "oidn": {"route": "Blender's compositor Denoise node (bundled OIDN), HDR, no prefilter, "
                                        "high quality", "guides": "albedo and normal in texel space",
                               "input": ("the lightmaps less the direct light of the shadow-rayed lights of "
                                         "next to no noise (point and spot lights of radius 0, suns), added back "
                                         "after" if kept is not None else "the lightmaps"),
                               "dilate_texels": oidn.DILATE,
                               "radius": f"automatic radius x {oidn.RADIUS_SCALE:g}, no noise floor: discs that "
                                         "do not overlap, so the texels' noise is independent"}}
    return values


def write(job: BakeJob, report: BakeReport) -> list[str]:
    """Write every object's result; returns one line per object."""
    if job.target == "IMAGE_TEXTURES":
        return _write_images(job, report)
    try:
        writers = [ColorAttributeWriter(job.attribute)]
        if job.write_noise:
            writers.append(ColorAttributeWriter(job.attribute + "_noise"))
    except ValueError as exc:  # the attribute name: empty, or reserved by Blender
        raise OutputError(str(exc)) from exc
    lines = []
    for obj, ds, values, noise in zip(job.objects, report.discs, report.values, report.noise):
        idx = ds.element_to_disc
        elem = np.where(idx[:, None] >= 0, values[np.maximum(idx, 0)], 0.0)
        writers[0].stage(obj.data, ds.domain, elem)
        if job.write_noise:
            nz = np.where(np.isfinite(noise), noise, 1.0)  # no crossing at all: 100%
            writers[1].stage(obj.data, ds.domain, np.where(idx[:, None] >= 0, nz[np.maximum(idx, 0), None], 1.0)
                             * np.ones(3))
    # The attribute is made active, so the noise (written first) leaves the result active.
    done = []
    try:
        for w in reversed(writers):
            w.commit()
            done.append(w)
    except Exception:
        for w in done:
            w.rollback()
        raise
    for obj, ds in zip(job.objects, report.discs):
        for w in writers:  # a name taken by an attribute that is not a colour: Blender's '<name>.001'
            got = w.written.get(obj.data.name, w.name)
            if got != w.name:
                report.warnings.append(f"'{obj.name}': the name '{w.name}' is taken by an attribute that is "
                                       f"not a colour attribute, so the result went to '{got}'")
        got = writers[0].written.get(obj.data.name, job.attribute)
        lines.append(f"{obj.name}: {len(ds):,} discs -> {ds.domain.lower()} attribute '{got}'")
    return lines


def summary_json(job: BakeJob, report: BakeReport, total_s: float) -> str:
    s = report.summary()
    s["timings_s"] = {"extract": round(job.extract_s, 4), **s["timings_s"], "total": round(total_s, 4)}
    s.update(quantity=job.settings.quantity, radius=job.settings.radius, seed=job.settings.seed,
             max_bounces=job.settings.max_bounces, target=job.target, attribute=job.attribute,
             objects=[o.name for o in job.objects], notes=sorted(job.notes))
    if job.target == "IMAGE_TEXTURES":
        s.update(images=job.images, exr=job.exrs, uv_maps=job.uv_maps, margin=job.margin,
                 resolution=[[t.width, t.height] for t in job.texels],
                 texels=[t.stats["texels"] for t in job.texels],
                 created_uv_maps=[f"{o}:{n}" for o, _uid, n, _prev in job.created_uv_done])
    return json.dumps(s)


def summary_line(report: BakeReport, total_s: float) -> str:
    err = report.expected_error
    noise = f"expected error {err:.1%}" if np.isfinite(err) else "no light reached the baked objects"
    d = getattr(report, "denoise", None) or {}
    if np.isfinite(err) and "OIDN" in str(d.get("mode", "")):
        noise = (f"expected error {d.get('expected_relative_rmse_undenoised', err):.1%} -> {err:.1%} after Open "
                 "Image Denoise (measured)" if d.get("measured") else
                 f"expected error {err:.1%} before Open Image Denoise (after it: not measured)")
    return f"{total_s:.2f} s, {report.photons:,} photons, {report.backend} ({report.renderer}), {noise}"
