"""Scenes as users build them (issue 23), each baked by the extension at its defaults (Shadow Rays, 1 M photons,
the GPU backend, 4 bounces) and by Cycles' own DIFFUSE bake (DIRECT + INDIRECT, E/pi) at 4 diffuse bounces.

    .venv/bin/python bench/user_scenes.py [--spp 64] [--photons 1000000] [--scenes far,lights,...]

The corpus (built here, in code):
- ``far``: an open 2 m box (floor and four walls, 20 x 20 faces each, grey 0.8, each its own object rotated
  into place), a 60 W point light, at the origin and moved by (D, D, 0), D = 1 km, 10 km, 1000 km: the bake
  against the same bake at the origin (Cycles at the origin is the reference for the first row);
- ``lights``: that box under a point light of radius 3 m (it encloses the box) with and without soft
  falloff, and of radius 0.5 m with soft falloff;
- ``spots``: that box under a 200 W spot (70 degrees, blend 0.2, tilted 0.3 rad) of radius 3 m and 0.5 m,
  soft falloff on and off (the CPU backend);
- ``scale``: a lit grid scaled to z = 0, and one mirrored (scale x = -1);
- ``slabs``: a floor under two facing-down coplanar slabs that overlap in a 0.4 m strip, a point light
  between (the mechanism of the issue's overlapping roof slabs);
- ``flush``: a 500 W point light inside a closed 0.4 m cube standing exactly on a floor (the floor must stay
  dark), and a 60 W light over a floor with the cube flush on it (the floor's outline);
- ``negative``: a -30 W light beside a +60 W one (refused by name);
- ``through``: surfaces through surfaces, as level designers build rooms (issue 23's case 2): a 4 x 4 x 2.6 m
  room lit by a sun through a window; one floor plane (0.1 m faces) runs on under the walls and 1 m out
  into the sun; the walls are single planes from 0.3 m below the floor to 3 m, through a roof at 2.6 m
  that overhangs by 0.5 m; a smooth-shaded low-poly column (16 sides of 0.047 m x 0.47 m quads) passes
  through floor and roof in the sun patch, and a 0.6 m block is sunk 0.2 m into the floor. Reported by
  region: the floor's band along the walls (vertices 0 < d <= 0.2 m inside), the floor's vertices under
  the walls (d = 0), the walls' rows at the floor and at the roof (the lines they pass through) and the
  rows next to them, the column's mean and its worst vertex over Cycles', at the photon count and at 8 M.
  Cycles at ``--through-spp`` (512: the band's indirect light is 5% of the sun patch's).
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


BACKEND = None  # --backend: the bake's backend (None: the extension's default, GPU)


def detp(objs, photons):
    U.select_only(objs)
    s = bpy.context.scene.detp
    s.photons = photons
    if BACKEND:
        s.backend = BACKEND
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


def run_spots(rows, a):
    """The open box under a 200 W spot (70 degrees, blend 0.2) 1.5 m up, tilted 0.3 rad, of radius 3 m (wider
    than the box) and 0.5 m, soft falloff on and off; the CPU backend (as docs/user_scenes.md's spot table)."""
    for R, soft in ((3.0, True), (0.5, True), (3.0, False), (0.5, False)):
        U.reset()
        objs = open_box(0.0)
        spot = U.add_light("SPOT", location=(0, 0, 1.5), rotation=(0, 0.3, 0), energy=200.0,
                           spot_size=math.radians(70), spot_blend=0.2, shadow_soft_size=R)
        spot.data.use_soft_falloff = soft
        cyc = U.cycles_vertex_bake(objs, samples=a.spp, bounces=4)
        bpy.context.scene.detp.backend = "CPU"
        got, note, secs = detp(objs, a.photons)
        row(rows, f"spot: R {R:g} m, soft falloff {'on' if soft else 'off'}", objs, cyc, got, note, secs)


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


def _grid_rect(name, p0, du, dv, nu, nv, color=(0.8, 0.8, 0.8)):
    """A grid of nu x nv quads from corner p0 spanning du, dv (facing du x dv), its own object."""
    p0, du, dv = (np.asarray(x, float) for x in (p0, du, dv))
    V = [tuple(p0 + du * i / nu + dv * j / nv) for j in range(nv + 1) for i in range(nu + 1)]
    F = [(j * (nu + 1) + i, j * (nu + 1) + i + 1, (j + 1) * (nu + 1) + i + 1, (j + 1) * (nu + 1) + i)
         for j in range(nv) for i in range(nu)]
    return _mesh_object(name, V, F, color)


def _mesh_object(name, V, F, color=(0.8, 0.8, 0.8), smooth=False):
    me = bpy.data.meshes.new(name)
    me.from_pydata(V, [], F)
    me.update()
    for poly in me.polygons:
        poly.use_smooth = smooth
    me.materials.append(U.diffuse_material(name + "Mat", color))
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def through_room(h=0.1):
    """The ``through`` scene (module doc); returns {name: object}, the sun added."""
    n = (lambda L: max(1, int(round(L / h))))
    z0, z1, L = -0.3, 3.0, 4.6
    o = {"floor": _grid_rect("floor", (-3, -3, 0), (6, 0, 0), (0, 6, 0), n(6), n(6))}
    o["wall_x0"] = _grid_rect("wall_x0", (-2, -2.3, z0), (0, L, 0), (0, 0, z1 - z0), n(L), n(z1 - z0))
    o["wall_x1"] = _grid_rect("wall_x1", (2, 2.3, z0), (0, -L, 0), (0, 0, z1 - z0), n(L), n(z1 - z0))
    o["wall_y1"] = _grid_rect("wall_y1", (-2.3, 2, z0), (L, 0, 0), (0, 0, z1 - z0), n(L), n(z1 - z0))
    for name, xa, xb, za, zb in (("win_left", -2.3, -0.8, z0, z1), ("win_right", 0.8, 2.3, z0, z1),
                                 ("win_below", -0.8, 0.8, z0, 0.8), ("win_above", -0.8, 0.8, 2.0, z1)):
        o[name] = _grid_rect(name, (xb, -2, za), (-(xb - xa), 0, 0), (0, 0, zb - za), n(xb - xa), n(zb - za))
    o["roof"] = _grid_rect("roof", (-2.5, -2.5, 2.6), (0, 5, 0), (5, 0, 0), n(5), n(5))
    sides, rings, R, cx, cy = 16, 7, 0.12, -0.4, -0.5
    V = [(cx + R * math.cos(2 * math.pi * s / sides), cy + R * math.sin(2 * math.pi * s / sides),
          z0 + (z1 - z0) * k / rings) for k in range(rings + 1) for s in range(sides)]
    F = [(k * sides + s, k * sides + (s + 1) % sides, (k + 1) * sides + (s + 1) % sides, (k + 1) * sides + s)
         for k in range(rings) for s in range(sides)]
    o["column"] = _mesh_object("column", V, F, smooth=True)
    bpy.ops.mesh.primitive_cube_add(size=0.6, location=(-0.8, 0.7, 0.1))
    o["block"] = bpy.context.active_object
    o["block"].name = "block"
    o["block"].data.materials.append(U.diffuse_material("BlockMat", (0.8, 0.8, 0.8)))
    U.add_light("SUN", rotation=(math.radians(50), 0, math.radians(20)), energy=5.0, angle=0.0)
    return o


def through_regions(o):
    """{region: (object name, vertex mask)} of the ``through`` scene (module doc)."""
    P = U.world_vertices(o["floor"])
    d = 2 - np.max(np.abs(P[:, :2]), axis=1)
    reg = {"floor: band along the walls (0 < d <= 0.2 m)": ("floor", (d > 1e-6) & (d < 0.2 + 1e-6)),
           "floor: under the walls (d = 0)": ("floor", np.abs(d) < 1e-6),
           "floor: inside": ("floor", d > 1e-6), "floor: outside": ("floor", d < -1e-6)}
    for w in ("wall_x0", "wall_x1", "wall_y1"):
        W = U.world_vertices(o[w])
        z = W[:, 2]
        inr = np.minimum(np.abs(W[:, 0]), np.abs(W[:, 1])) < 2 - 1e-6
        for zz, what in ((0.0, "at the floor"), (0.1, "next to the floor"), (2.5, "next to the roof"),
                         (2.6, "at the roof")):
            reg[f"{w}: row {what} (z = {zz})"] = (w, inr & (np.abs(z - zz) < 1e-3))
        reg[f"{w}: inside"] = (w, inr & (z > -1e-6) & (z < 2.6 + 1e-6))
    Z = U.world_vertices(o["column"])[:, 2]
    reg["column: inside"] = ("column", (Z > 0) & (Z < 2.6))
    return reg


def run_through(rows, a):
    U.reset()
    o = through_room()
    names = list(o)
    objs = [o[k] for k in names]
    t = time.perf_counter()
    cyc = dict(zip(names, (c.mean(axis=1) for c in U.cycles_vertex_bake(objs, samples=a.through_spp, bounces=4))))
    cyc_s = time.perf_counter() - t
    reg = through_regions(o)
    for photons in (a.photons, 8_000_000):
        got, note, secs = detp(objs, photons)
        if got is None:
            row(rows, f"through ({photons:,} photons)", objs, None, None, note, secs)
            continue
        got = {k: g.mean(axis=1) for k, g in zip(names, got)}
        for label, (k, m) in reg.items():
            rows.append({"scene": f"through ({photons:,} photons)", "surface": label,
                         "ref": f"Cycles {a.through_spp} spp ({cyc_s:.0f} s)", "ref_mean": float(cyc[k][m].mean()),
                         "detp_mean": float(got[k][m].mean()), "ratio": float(got[k][m].mean() / cyc[k][m].mean()),
                         "detp_max": float(got[k][m].max()), "ref_max": float(cyc[k][m].max()), "warnings": note,
                         "detp_s": round(secs, 2)})
        m = reg["column: inside"][1]
        worst = float((got["column"][m] / np.maximum(cyc["column"][m], 1e-12)).max())
        rows.append({"scene": f"through ({photons:,} photons)", "surface": "column: worst vertex / Cycles'",
                     "ref": f"Cycles {a.through_spp} spp", "ref_mean": None, "detp_mean": None, "ratio": worst,
                     "detp_max": None, "ref_max": None, "warnings": "", "detp_s": round(secs, 2)})


RUNS = {"far": run_far, "lights": run_lights, "spots": run_spots, "scale": run_scale, "slabs": run_slabs,
        "flush": run_flush, "negative": run_negative, "through": run_through}


def fmt(x, spec):
    return "" if x is None else format(x, spec)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--photons", type=int, default=1_000_000)
    p.add_argument("--backend", choices=("GPU", "CPU"), help="the bake's backend (default: the extension's, GPU)")
    p.add_argument("--scenes", default=",".join(RUNS))
    p.add_argument("--through-spp", type=int, default=512, help="Cycles' samples for the through scene")
    p.add_argument("--out", default="user_scenes", help="the tables' file name in bench/results (no suffix)")
    a = p.parse_args()
    global BACKEND
    BACKEND = a.backend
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
             f"bounces), {a.photons:,} photons" + (f", {a.backend} backend" if a.backend else ""), "",
             f"Machine: {machine()}", "",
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
