"""Scenes as users build them (issue 23), each baked by the extension at its defaults (Shadow Rays, 1 M photons,
the GPU backend, 4 bounces) and by Cycles' own DIFFUSE bake (DIRECT + INDIRECT, E/pi) at 4 diffuse bounces.

    .venv/bin/python bench/user_scenes.py [--spp 64] [--photons 1000000] [--scenes far,lights,...]

The corpus (built here, in code):
- ``far``: an open 2 m box (floor and four walls, 20 x 20 faces each, grey 0.8, each its own object rotated
  into place), a 60 W point light, at the origin and moved by (D, D, 0), D = 1 km, 10 km, 1000 km: the bake
  against the same bake at the origin (Cycles at the origin is the reference for the first row);
- ``lights``: that box under a point light of radius 3 m (it encloses the box) with and without soft
  falloff, and of radius 0.5 m with soft falloff;
- ``scale``: a lit grid scaled to z = 0, and one mirrored (scale x = -1);
- ``slabs``: a floor under two facing-down coplanar slabs that overlap in a 0.4 m strip, a point light
  between (the mechanism of the issue's overlapping roof slabs);
- ``flush``: a 500 W point light inside a closed 0.4 m cube standing exactly on a floor (the floor must stay
  dark), and a 60 W light over a floor with the cube flush on it (the floor's outline);
- ``negative``: a -30 W light beside a +60 W one (refused by name).
Per surface: the mean over its vertices (RGB), the ratio to Cycles' (or to the origin's bake), and the bake's
warnings. Tables to bench/results/user_scenes.md and .json.
"""
import argparse
import json
import math
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine  # noqa: E402  (puts this checkout first on sys.path)

_import_package()
import bpy  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "tests"))
import blender_util as U  # noqa: E402

open_box = U.open_box_walls


def detp(objs, photons):
    U.select_only(objs)
    s = bpy.context.scene.detp
    s.photons = photons
    t = time.perf_counter()
    try:
        bpy.ops.detp.bake()
    except RuntimeError as e:
        return None, str(e).splitlines()[0], time.perf_counter() - t
    info = json.loads(s.last_bake_json) if s.last_bake_json else {}
    vals = [U.point_values(o, "DETP_Lighting")[:, :3] for o in objs]
    return vals, "; ".join(w[:120] for w in info.get("warnings", [])), time.perf_counter() - t


def row(rows, scene, objs, ref, got, note, secs, ref_name="Cycles"):
    if got is None or ref is None:  # the bake failed: its message
        rows.append({"scene": scene, "surface": "(all)", "ref": ref_name, "ref_mean": None, "detp_mean": None,
                     "ratio": None, "detp_max": None, "ref_max": None, "warnings": "FAILED: " + note,
                     "detp_s": round(secs, 2)})
        return
    for o, r, g in zip(objs, ref, got):
        rows.append({"scene": scene, "surface": o.name, "ref": ref_name, "ref_mean": float(r.mean()),
                     "detp_mean": float(g.mean()), "ratio": float(g.mean() / r.mean()) if r.mean() > 0 else None,
                     "detp_max": float(g.max()), "ref_max": float(r.max()), "warnings": note, "detp_s": round(secs, 2)})


def run_far(rows, a):
    U.reset()
    objs = open_box(0.0)
    U.add_light("POINT", location=(0, 0, 1.5), energy=60.0, shadow_soft_size=0.0)
    cyc = U.cycles_vertex_bake(objs, samples=a.spp, bounces=4)
    base, note, secs = detp(objs, a.photons)
    row(rows, "far: origin", objs, cyc, base, note, secs)
    for D in (1e3, 1e4, 1e6):
        U.reset()
        objs = open_box(D)
        U.add_light("POINT", location=(D, D, 1.5), energy=60.0, shadow_soft_size=0.0)
        got, note, secs = detp(objs, a.photons)
        row(rows, f"far: {D / 1e3:g} km", objs, base, got, note, secs, "detp at the origin")


def run_lights(rows, a):
    for name, R, soft in (("sphere R 3 m", 3.0, False), ("soft falloff R 3 m", 3.0, True),
                          ("soft falloff R 0.5 m", 0.5, True)):
        U.reset()
        objs = open_box(0.0)
        light = U.add_light("POINT", location=(0, 0, 1.5), energy=60.0, shadow_soft_size=R)
        light.data.use_soft_falloff = soft
        cyc = U.cycles_vertex_bake(objs, samples=a.spp, bounces=4)
        got, note, secs = detp(objs, a.photons)
        row(rows, f"lights: {name}", objs, cyc, got, note, secs)


def run_scale(rows, a):
    for name, scale in (("grid at scale z = 0", (1, 1, 0)), ("grid mirrored (x = -1)", (-1, 1, 1))):
        U.reset()
        plane = U.grid_plane("Plane", size=2.0, cuts=20, color=(0.8, 0.8, 0.8))
        plane.scale = scale
        U.add_light("POINT", location=(0.3, 0.2, 1.0), energy=50.0, shadow_soft_size=0.0)
        cyc = U.cycles_vertex_bake([plane], samples=a.spp, bounces=4)
        got, note, secs = detp([plane], a.photons)
        row(rows, f"scale: {name}", [plane], cyc, got, note, secs)


def run_slabs(rows, a):
    U.reset()
    floor = U.grid_plane("Floor", size=2.0, cuts=20, color=(0.8, 0.8, 0.8))
    sa = U.grid_plane("SlabA", size=1.2, cuts=12, location=(-0.4, 0, 1.5), rotation=(math.pi, 0, 0), color=(0.8,) * 3)
    sb = U.grid_plane("SlabB", size=1.2, cuts=12, location=(0.4, 0, 1.5), rotation=(math.pi, 0, 0), color=(0.8,) * 3)
    U.add_light("POINT", location=(0, 0, 0.7), energy=100.0, shadow_soft_size=0.0)
    objs = [floor, sa, sb]
    cyc = U.cycles_vertex_bake(objs, samples=a.spp, bounces=4)
    got, note, secs = detp(objs, a.photons)
    row(rows, "slabs: overlapping coplanar", objs, cyc, got, note, secs)


def run_flush(rows, a):
    for name, inside in (("light inside the cube", True), ("light over the floor", False)):
        U.reset()
        floor = U.grid_plane("Floor", size=2.0, cuts=20, color=(0.8, 0.8, 0.8))
        bpy.ops.mesh.primitive_cube_add(size=0.4, location=(0.1, 0.1, 0.2))
        cube = bpy.context.active_object
        cube.data.materials.append(U.diffuse_material("CubeMat", (0.8, 0.8, 0.8)))
        if inside:
            U.add_light("POINT", location=(0.1, 0.1, 0.2), energy=500.0, shadow_soft_size=0.0)
        else:
            U.add_light("POINT", location=(-0.5, -0.4, 1.2), energy=60.0, shadow_soft_size=0.0)
        cyc = U.cycles_vertex_bake([floor], samples=a.spp, bounces=4)
        got, note, secs = detp([floor], a.photons)
        row(rows, f"flush cube: {name}", [floor], cyc, got, note, secs)


def run_negative(rows, a):
    U.reset()
    objs = open_box(0.0, cuts=10)
    U.add_light("POINT", location=(0, 0, 1.5), energy=60.0, shadow_soft_size=0.0)
    U.add_light("POINT", location=(0, 0, 1.5), energy=-30.0, shadow_soft_size=0.0).name = "Minus"
    got, note, secs = detp(objs, a.photons)
    rows.append({"scene": "negative light", "surface": "(all)", "ref": "-", "ref_mean": None, "detp_mean": None,
                 "ratio": None, "detp_max": None, "ref_max": None, "warnings": note if got is None else "baked",
                 "detp_s": round(secs, 2)})


RUNS = {"far": run_far, "lights": run_lights, "scale": run_scale, "slabs": run_slabs, "flush": run_flush,
        "negative": run_negative}


def fmt(x, spec):
    return "" if x is None else format(x, spec)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--photons", type=int, default=1_000_000)
    p.add_argument("--scenes", default=",".join(RUNS))
    p.add_argument("--out", default="user_scenes", help="the tables' file name in bench/results (no suffix)")
    a = p.parse_args()
    import detp_bake

    detp_bake.register()
    rows = []
    for name in a.scenes.split(","):
        RUNS[name](rows, a)
    out = os.path.join(HERE, "results")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, a.out + ".json"), "w") as f:
        json.dump({"machine": machine(), "spp": a.spp, "photons": a.photons, "rows": rows}, f, indent=1)
    lines = [f"# Scenes as users build them (issue 23): the extension's defaults against Cycles ({a.spp} spp, 4 "
             f"bounces), {a.photons:,} photons", "", f"Machine: {machine()}", "",
             "| scene | surface | reference | reference mean | detp mean | detp / reference | detp max | reference max | warnings |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['surface']} | {r['ref']} | {fmt(r['ref_mean'], '.4g')} | "
                     f"{fmt(r['detp_mean'], '.4g')} | {fmt(r['ratio'], '.4f')} | {fmt(r['detp_max'], '.4g')} | "
                     f"{fmt(r['ref_max'], '.4g')} | {r['warnings'] or ''} |")
    with open(os.path.join(out, a.out + ".md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
