"""The end-point gather against the walk (issue 13), side by side in one process on this machine.

    .venv/bin/python bench/crossings.py [--cases vertex,lm256,lm512,lattice512] [--photons 150000] [--walk-512]

- ``vertex``: the demo Cornell box (the operator's scene, 8,405 vertices), vertex bake, 150 k photons, bounce
  limit 64 (the reference's), GPU backend: trace and estimate seconds with the gather (the default) and
  with every disc walked (``flush_gather=False``), and the largest difference between the two bakes.
- ``lm256`` / ``lm512``: the five-wall open box of ``bench/lightmap_limits.py`` (5 lightmaps of RES^2,
  1 M photons, shadow rays), total and per stage. The walk at 512^2 takes minutes: only with --walk-512.
- ``lattice512``: the same box at 512^2, GPU backend with the lattice gather (the default), GPU backend with
  every plane row tested on the GPU (``gpu_options={"lattice": False}``), CPU backend (the lattice in numpy),
  then the GPU default again; at the default batch (524,288 photons) and, with --small-batch, at 131,072.

Writes bench/results/crossings.json and crossings.md (appending the runs to the JSON).
"""
import argparse
import copy
import json
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402

from speed_accuracy import _import_package  # noqa: E402

_import_package()


def load():
    try:
        return float(open("/proc/loadavg").read().split()[0])
    except OSError:
        return float("nan")


def engine_bake(scene, meshes, settings):
    from detp_bake.detp_addon.bake import bake

    T = {}
    settings.gpu_options = dict(settings.gpu_options, timings=T)
    t = time.perf_counter()
    rep = bake(scene, copy.deepcopy(meshes), settings)
    total = time.perf_counter() - t
    return rep, total, T


def row(name, rep, total, T, flush):
    st = {k: round(float(v), 3) for k, v in rep.timings.items()}
    return {"case": name, "gather": flush, "backend": rep.backend, "renderer": rep.renderer,
            "total_s": round(total, 2), "stages_s": st, "segments": int(rep.segments) if hasattr(rep, "segments")
            else None, "gpu": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in T.items()
                               if not isinstance(v, list)},
            "expected_error": round(float(rep.expected_error), 4), "load": load()}


def vertex_case(photons):
    import bpy  # noqa: F401
    import detp_bake
    from detp_bake.operators import bake_job
    from detp_bake.operators.demo_scene import build_cornell_box

    detp_bake.register()
    objs = build_cornell_box()
    for o in bpy.context.view_layer.objects:
        o.select_set(o in objs)
    bpy.context.view_layer.objects.active = objs[0]
    props = bpy.context.scene.detp
    props.photons, props.max_bounces, props.backend = photons, 64, "GPU"
    job = bake_job.prepare(bpy.context)
    out, vals = [], {}
    # A warm-up bake (GL context, shader compilation), then the walk and the gather, then both again.
    for flush in (True, False, True, False):
        s = copy.deepcopy(job.settings)
        s.flush_gather = flush
        rep, total, T = engine_bake(job.scene, job.meshes, s)
        vals[flush] = np.concatenate(rep.values)
        out.append(row("vertex", rep, total, T, flush))
        print(json.dumps(out[-1]), flush=True)
    diff = float(np.abs(vals[True] - vals[False]).max() / np.abs(vals[False]).max())
    return out, diff


def lightmap_case(res, photons, walk):
    from detp_bake.detp_addon.bake import BakeSettings
    from test_gpu_limits import box_lightmap

    scene, meshes = box_lightmap(res, photons)
    out, vals = [], {}
    for flush in ((True, False) if walk else (True,)):
        s = BakeSettings(photons=photons, backend="GPU", direct="shadow_rays", flush_gather=flush)
        rep, total, T = engine_bake(scene, meshes, s)
        vals[flush] = np.concatenate(rep.values)
        out.append(row(f"lightmap {res}^2", rep, total, T, flush))
        print(json.dumps(out[-1]), flush=True)
    diff = (float(np.abs(vals[True] - vals[False]).max() / np.abs(vals[False]).max()) if walk else None)
    return out, diff


def lattice_case(photons, batch):
    from detp_bake.detp_addon.bake import BakeSettings
    from test_gpu_limits import box_lightmap

    scene, meshes = box_lightmap(512, photons)
    out, vals = [], {}
    for name, backend, lat in (("GPU, lattice", "GPU", True), ("GPU, pairs on the GPU", "GPU", False),
                               ("CPU, lattice", "CPU", True), ("GPU, lattice (again)", "GPU", True)):
        s = BakeSettings(photons=photons, backend=backend, direct="shadow_rays", batch_size=batch,
                         gpu_options={"lattice": lat})
        rep, total, T = engine_bake(scene, meshes, s)
        vals[name] = np.concatenate(rep.values)
        out.append(dict(row(f"lightmap 512^2, {name}, batch {batch}", rep, total, T, True), batch=batch))
        print(json.dumps(out[-1]), flush=True)
    ref = vals["GPU, lattice"]
    diff = {k: float(np.abs(v - ref).max() / np.abs(ref).max()) for k, v in vals.items()}
    return out, diff


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="vertex,lm256,lm512")
    ap.add_argument("--photons", type=int, default=150_000)
    ap.add_argument("--lm-photons", type=int, default=1_000_000)
    ap.add_argument("--walk-512", action="store_true")
    ap.add_argument("--small-batch", action="store_true", help="lattice512 also at 131,072 photons a batch")
    a = ap.parse_args()
    res = {"machine": f"{platform.node()} {os.cpu_count()} cores", "rows": [], "diffs": {}}
    cases = a.cases.split(",")
    if "vertex" in cases:
        rows, diff = vertex_case(a.photons)
        res["rows"] += rows
        res["diffs"]["vertex"] = diff
    for k, rr in (("lm256", 256), ("lm512", 512)):
        if k in cases:
            rows, diff = lightmap_case(rr, a.lm_photons, rr == 256 or a.walk_512)
            res["rows"] += rows
            res["diffs"][k] = diff
    if "lattice512" in cases:
        for b in ((1 << 19, 1 << 17) if a.small_batch else (1 << 19,)):
            rows, diff = lattice_case(a.lm_photons, b)
            res["rows"] += rows
            res["diffs"][f"lattice512 batch {b}"] = diff
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "crossings.json"), "a") as f:
        f.write(json.dumps(res) + "\n")
    print(json.dumps(res["diffs"]))


if __name__ == "__main__":
    main()
