# SPDX-License-Identifier: GPL-3.0-or-later
"""A bake in three steps: prepare (read Blender), run (engine, no bpy), write.

The operator, the command line and the modal bake all go through these, so
they validate the same way and write the same way. Nothing touches the
user's data before ``write``, and ``write`` is all or nothing.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import numpy as np

from ..detp_addon.bake import BakeReport, BakeSettings, bake
from ..detp_addon.discs import MeshArrays
from ..detp_addon.scene import Scene
from .extract import ExtractError, check_bake_objects, extract_bake_mesh, extract_scene
from .write import ColorAttributeWriter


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


def settings_from(props, prefs=None) -> BakeSettings:
    """The engine's settings from ``scene.detp`` and the add-on preferences (defaults if not installed)."""
    from .preferences import batch_size_for, get_prefs

    prefs = prefs if prefs is not None else get_prefs()
    backend = prefs.default_backend if props.backend == "DEFAULT" else props.backend
    return BakeSettings(photons=int(props.photons), max_bounces=int(props.max_bounces),
                        radius=float(props.radius), backend=backend, quantity=props.quantity,
                        seed=int(props.seed), batch_size=batch_size_for(prefs.memory_mb),
                        quality=float(props.quality), time_budget=float(props.time_budget),
                        max_photons=int(props.photons) if props.quality > 0 or props.time_budget > 0
                        else 50_000_000)


def prepare(context, objects=None) -> BakeJob:
    """Validate the selection and read the scene; raises ExtractError/SceneError with a user message."""
    props = context.scene.detp
    objects = list(context.selected_objects if objects is None else objects)
    check_bake_objects(objects)
    if props.target == "IMAGE_TEXTURES":
        raise ExtractError("the Image Textures target is not available yet: bake to a Color Attribute")
    if not props.attribute.strip():
        raise ExtractError("the attribute name is empty")
    settings = settings_from(props)
    settings.validate()
    t = time.perf_counter()
    depsgraph = context.evaluated_depsgraph_get()
    notes: set[str] = set()
    scene = extract_scene(depsgraph, notes=notes)
    scene.validate()
    meshes = [extract_bake_mesh(o, depsgraph) for o in objects]
    return BakeJob(scene, objects, meshes, settings, props.target, props.attribute, notes,
                   time.perf_counter() - t, bool(props.write_noise))


def run(job: BakeJob, *, progress=None, should_cancel=None, log=None) -> BakeReport:
    return bake(job.scene, job.meshes, job.settings, progress=progress, should_cancel=should_cancel, log=log)


def write(job: BakeJob, report: BakeReport) -> list[str]:
    """Write every object's result; returns one line per object."""
    writers = [ColorAttributeWriter(job.attribute)]
    if job.write_noise:
        writers.append(ColorAttributeWriter(job.attribute + "_noise"))
    lines = []
    for obj, ds, values, noise in zip(job.objects, report.discs, report.values, report.noise):
        idx = ds.element_to_disc
        elem = np.where(idx[:, None] >= 0, values[np.maximum(idx, 0)], 0.0)
        writers[0].stage(obj.data, ds.domain, elem)
        if job.write_noise:
            nz = np.where(np.isfinite(noise), noise, 1.0)  # no crossing at all: 100%
            writers[1].stage(obj.data, ds.domain, np.where(idx[:, None] >= 0, nz[np.maximum(idx, 0), None], 1.0)
                             * np.ones(3))
        lines.append(f"{obj.name}: {len(ds):,} discs -> {ds.domain.lower()} attribute '{job.attribute}'")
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
    return lines


def summary_json(job: BakeJob, report: BakeReport, total_s: float) -> str:
    s = report.summary()
    s["timings_s"] = {"extract": round(job.extract_s, 4), **s["timings_s"], "total": round(total_s, 4)}
    s.update(quantity=job.settings.quantity, radius=job.settings.radius, seed=job.settings.seed,
             max_bounces=job.settings.max_bounces, target=job.target, attribute=job.attribute,
             objects=[o.name for o in job.objects], notes=sorted(job.notes))
    return json.dumps(s)


def summary_line(report: BakeReport, total_s: float) -> str:
    err = report.expected_error
    noise = f"expected error {err:.1%}" if np.isfinite(err) else "no light reached the baked objects"
    return f"{total_s:.2f} s, {report.photons:,} photons, {report.backend} ({report.renderer}), {noise}"
