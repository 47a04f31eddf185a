# SPDX-License-Identifier: GPL-3.0-or-later
"""A bake's input and output as .npz files, for the worker process (no bpy, no pickle).

Arrays go in as arrays; everything else (light parameters, settings, names,
timings) goes in one JSON string stored under the key ``meta``. Files are
written and read with ``allow_pickle=False``, so they hold no Python objects
and a file written by one version of the add-on can be read by another as
long as the field names agree. Floats in JSON are written with ``repr``
precision, which round-trips float64 exactly, so a bake in the worker gives
the same numbers as a bake in Blender's process.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np

from .bake import BakeReport, BakeSettings
from .discs import DiscSet, MeshArrays
from .records import build, fields_of
from .scene import AreaLight, PointLight, Portal, Scene, SpotLight, SunLight
from .textures import Surfaces

FORMAT = 2  # 2: every record rebuilt by field name (records.build)
LIGHT_TYPES = {c.__name__: c for c in (PointLight, SpotLight, SunLight, AreaLight, Portal)}
MESH_ARRAYS = ("positions", "edges", "corner_verts", "corner_faces", "corner_normals", "face_albedo")
DISC_ARRAYS = ("centers", "normals", "radii", "albedo", "element_to_disc")


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _light_to_dict(light) -> dict:
    name = type(light).__name__
    if name not in LIGHT_TYPES:
        raise TypeError(f"cannot serialize a light of type {name}")
    d = {f.name: _jsonable(getattr(light, f.name)) for f in dataclasses.fields(light)}
    d["type"] = name
    return d


def _light_from_dict(d: dict):
    d = dict(d)
    cls = LIGHT_TYPES[d.pop("type")]
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            kw[f.name] = np.asarray(v, dtype=np.float64) if isinstance(v, list) else v
    return cls(**kw)


def _save(path, meta: dict, arrays: dict):
    arrays = dict(arrays)
    arrays["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _load(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown job file format {meta.get('format')!r}")
    return meta, arrays


DISC_META = ("name", "domain", "n_degenerate", "texel_width")  # a DiscSet's fields that are not arrays


def _disc_to(prefix, ds: DiscSet, arrays, meta_list):
    """A DiscSet's array fields as ``{prefix}_{field}`` arrays (None ones left out), the rest in meta_list."""
    meta = {"kind": "discs"}
    for k, v in fields_of(ds).items():
        if k in DISC_META:
            meta[k] = _jsonable(v)
        elif v is not None:
            arrays[f"{prefix}_{k}"] = np.asarray(v)
    meta_list.append(meta)


def _disc_from(prefix, m, arrays) -> DiscSet:
    values = {k: m[k] for k in DISC_META}
    for f in dataclasses.fields(DiscSet):
        if f.name not in DISC_META and f"{prefix}_{f.name}" in arrays:
            values[f.name] = arrays[f"{prefix}_{f.name}"]
    return build(DiscSet, values, where=prefix)


# -- the scene alone (also what a distributed bake sends its workers) -----------
def scene_to_arrays(scene: Scene) -> tuple[dict, dict]:
    """(meta, arrays): the scene as JSON-able fields and plain arrays; ``scene_from_arrays`` reverses it."""
    arrays = {"triangles": scene.triangles, "albedo": scene.albedo, "emission": scene.emission,
              "world": scene.world, "transparency": scene.transparency}
    meta = {"lights": [_light_to_dict(L) for L in scene.lights]}
    if scene.portals:
        meta["portals"] = [_light_to_dict(p) for p in scene.portals]
    if scene.surfaces is not None:
        smeta, sarrays = scene.surfaces.to_arrays()
        meta["surfaces"] = smeta
        arrays.update(sarrays)
    return meta, arrays


def scene_from_arrays(meta: dict, a: dict) -> Scene:
    surfaces = Surfaces.from_arrays(meta["surfaces"], a) if "surfaces" in meta else None
    return Scene(a["triangles"], a["albedo"], a["emission"],
                 lights=[_light_from_dict(d) for d in meta["lights"]], world=a["world"],
                 transparency=a.get("transparency"), surfaces=surfaces,
                 portals=[_light_from_dict(d) for d in meta.get("portals", [])])


# -- the job: scene, targets, settings ----------------------------------------
SOURCE_ARRAYS = ("tri_pos", "tri_nrm", "tri_uv", "tri_albedo", "tri_verts")  # a pieces.TexelSource's
SOURCE_META = ("name", "width", "height", "radius", "radius_scale", "min_radius")


def save_job(path, scene: Scene, meshes: list, settings: BakeSettings, sources=(), piece_texels: int = 0):
    """The bake's input; ``sources`` (pieces.TexelSource): lightmaps made and baked in pieces of
    ``piece_texels`` texels by the worker (``load_pieces``)."""
    smeta, arrays = scene_to_arrays(scene)
    pieces = []
    for i, src in enumerate(sources):
        m = {k: _jsonable(getattr(src, k)) for k in SOURCE_META}
        for k in SOURCE_ARRAYS:
            if getattr(src, k) is not None:
                arrays[f"s{i}_{k}"] = np.asarray(getattr(src, k))
        if src.surfaces is not None:
            m["surfaces"], sarrays = src.surfaces.to_arrays(prefix=f"s{i}_surf")
            arrays.update(sarrays)
        pieces.append(m)
    targets = []
    for i, m in enumerate(meshes):
        if isinstance(m, DiscSet):
            _disc_to(f"t{i}", m, arrays, targets)
        else:
            for k in MESH_ARRAYS:
                arrays[f"t{i}_{k}"] = np.asarray(getattr(m, k))
            if m.corner_albedo is not None:
                arrays[f"t{i}_corner_albedo"] = np.asarray(m.corner_albedo)
            targets.append({"kind": "mesh", "name": m.name})
    meta = {"format": FORMAT, **smeta, "targets": targets,
            "settings": {k: _jsonable(v) for k, v in dataclasses.asdict(settings).items()}}
    if pieces:
        meta.update(sources=pieces, piece_texels=int(piece_texels))
    _save(path, meta, arrays)


def load_pieces(path):
    """(sources, piece_texels) of a job file (([], 0) where it has none): the lightmaps to bake in pieces."""
    from .pieces import TexelSource

    meta, a = _load(path)
    out = []
    for i, m in enumerate(meta.get("sources", [])):
        surf = Surfaces.from_arrays(m["surfaces"], a, prefix=f"s{i}_surf") if "surfaces" in m else None
        out.append(TexelSource(**{k: m[k] for k in SOURCE_META}, **{k: a.get(f"s{i}_{k}") for k in SOURCE_ARRAYS},
                               surfaces=surf))
    return out, int(meta.get("piece_texels", 0))


def load_job(path):
    """Return (scene, meshes, settings) as save_job got them."""
    meta, a = _load(path)
    scene = scene_from_arrays(meta, a)
    meshes = []
    for i, t in enumerate(meta["targets"]):
        if t["kind"] == "discs":
            meshes.append(_disc_from(f"t{i}", t, a))
        else:
            meshes.append(MeshArrays(t["name"], *(a[f"t{i}_{k}"] for k in MESH_ARRAYS),
                                     corner_albedo=a.get(f"t{i}_corner_albedo")))
    settings = build(BakeSettings, meta["settings"], where="the job's settings")
    return scene, meshes, settings


# -- the result: a BakeReport --------------------------------------------------
REPORT_LISTS = ("discs", "values", "noise")  # a BakeReport's per-mesh lists (arrays d{i}_*)
OPTIONAL_LISTS = ("exact_direct", "exact_share")  # ... and those that may be None (no d{i}_* arrays then)


def save_report(path, report: BakeReport):
    """Every field of ``report`` by name: the per-mesh lists as arrays ``d{i}_*``, array fields as arrays
    ``r_{name}``, the rest as JSON under ``report`` (non-finite floats too: Python's JSON keeps NaN)."""
    arrays, discs, fields = {}, [], {}
    for i, (ds, v, n) in enumerate(zip(report.discs, report.values, report.noise)):
        _disc_to(f"d{i}", ds, arrays, discs)
        arrays[f"d{i}_values"] = np.asarray(v)
        arrays[f"d{i}_noise"] = np.asarray(n)
    for k in OPTIONAL_LISTS:
        for i, v in enumerate(getattr(report, k) or []):
            arrays[f"d{i}_{k}"] = np.asarray(v)
    for k, v in fields_of(report).items():
        if k in REPORT_LISTS or k in OPTIONAL_LISTS or k == "error_terms":  # (error_terms: the pieces' sums,
            continue  # read in the process that baked)
        if isinstance(v, np.ndarray):
            arrays[f"r_{k}"] = v
        else:
            fields[k] = _jsonable(v)
    _save(path, {"format": FORMAT, "discs": discs, "report": fields}, arrays)


def load_report(path) -> BakeReport:
    meta, a = _load(path)
    n = len(meta["discs"])
    values = {"discs": [_disc_from(f"d{i}", m, a) for i, m in enumerate(meta["discs"])],
              "values": [a[f"d{i}_values"] for i in range(n)], "noise": [a[f"d{i}_noise"] for i in range(n)],
              **meta["report"], **{k[2:]: v for k, v in a.items() if k.startswith("r_")}}
    for k in OPTIONAL_LISTS:
        values[k] = [a[f"d{i}_{k}"] for i in range(n)] if n and f"d0_{k}" in a else None
    return build(BakeReport, values, where=str(path))
