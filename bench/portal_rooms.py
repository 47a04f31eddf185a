"""Rooms lit through openings (issue 26), with and without Cycles light portals, against Cycles' DIFFUSE bake.

    .venv/bin/python bench/portal_rooms.py [--scenes window,corridor,courtyard] [--ref-spp 1024]
        [--photons 62500,125000,250000,500000,1000000] [--spp 64,256] [--noise-photons 250000]

The scenes (built here, from bench/scenes.py's panels and boxes; Principled materials, roughness 1, no specular):
- ``window``: a 4 x 3 x 2.5 m room, a 1.2 x 1.04 m window in its east wall, a sun (3 W/m^2, 0.53 degrees)
  and a grey sky (radiance 0.3) through it; a portal (an area light with Cycles' Portal on) in the window;
- ``corridor``: the same room with a 0.8 x 2.08 m door in its north wall to a 6 x 1.5 m corridor lit by a
  300 W area light under the corridor's ceiling. No sun, no sky: a portal has nothing to guide (Cycles' portals
  guide the world only); both bakes are the same, the row says what the door costs;
- ``courtyard``: a 6 x 6 m courtyard (3 m walls, no roof) under a 1.2 m overhang (slabs at 3.0-3.15 m, not
  baked), sun and sky; a 6 x 6 m portal just under the overhang, so the overhang shadows it (the portal's
  shadow rays); ``courtyard_tight``: the same with the portal the 3.6 x 3.6 m opening, on the slabs.
The baked objects are the room's (the courtyard's) inner panels. Per scene: the relative RMSE over their
vertices (RMS(value - reference) / mean(reference), red channel) against a Cycles bake at ``--ref-spp``
with the portals (cached in bench/cache/portal_rooms/), of this extension (its defaults: shadow rays, the
GPU backend, 4 bounces; radius automatic; seed 1) at each photon count with and without the portals, and of
Cycles at ``--spp`` with the portals (Cycles' DIFFUSE bake at the same 4 diffuse bounces); the seconds of
each bake. "time to Cycles-64's error": the bake's seconds interpolated (log-log) to Cycles-64's error, over
Cycles-64's seconds. The noise check (bench/noise_check.measure: seeds 1-4, expected over measured) runs on
each scene with the portals at ``--noise-photons``. Tables and a figure to bench/results/portal_rooms.*.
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

from speed_accuracy import _import_package, machine, rel_rmse  # noqa: E402

_import_package()
import bpy  # noqa: E402
from mathutils import Vector  # noqa: E402

import scenes as S  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "tests"))
import blender_util as U  # noqa: E402

LOAD_NOTE = ("the window room rerun alone on the quiet machine (2026-12-24 22:40 UTC, load 0.8 before it); the "
             "corridor and courtyards measured while 5 other engineers shared the 2 cores: their time ratios only "
             "indicative (the photon counts are not)")


def sun(direction, strength=3.0, angle=math.radians(0.53)):
    ob = S.light("SUN", (0, 0, 6), energy=strength, angle=angle)
    ob.rotation_euler = Vector(direction).normalized().to_track_quat("-Z", "Y").to_euler()
    return ob


def portal(name, loc, rot, size, size_y):
    """An area light with Cycles' Portal flag (``Light.cycles.is_portal``); its -Z faces into the room."""
    ob = S.light("AREA", loc, rot, shape="RECTANGLE", size=size, size_y=size_y, energy=0.0)
    ob.name = name
    ob.data.cycles.is_portal = True
    return ob


def hole_of(ob, u_len, v_len):
    """(u0, u1, v0, v1) in metres of a panel's snapped hole."""
    h = list(ob["uv_hole"])
    return h[0] * u_len, h[1] * u_len, h[2] * v_len, h[3] * v_len


def window_room():
    """4 x 3 x 2.5 m (x -2..2, y -1.5..1.5), a window in the east wall (x = 2), sun and sky."""
    S.reset()
    w, g = S.principled("Plaster", S.WHITE), S.principled("Floor", S.WARM)
    # East panel: origin (2, 1.5, 0), u = (0, -3, 0), v = (0, 0, 2.5); 15 x 12 cells of 0.2 x 0.208 m.
    r = S.room("", (-2, -1.5, 0), (2, 1.5, 2.5), 0.2, w, mats={"Floor": g},
               holes={"East": (4 / 15, 10 / 15, 0.4, 0.8)})
    u0, u1, v0, v1 = hole_of(r["East"], 3.0, 2.5)
    yc, zc = 1.5 - 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    # Local -Z to -x (into the room): rotated +90 degrees about y, local x is then -z (height), local y is y.
    portal("WindowPortal", (2.0, yc, zc), (0, math.pi / 2, 0), v1 - v0, u1 - u0)
    sun((-1.0, 0.15, -0.8))  # the patch on the floor, clear of the walls (no shadow edge along a contact line)
    S.grey_world(0.3)
    return dict(baked=list(r.values()), portals=["WindowPortal"])


def corridor_room():
    """The 4 x 3 x 2.5 m room with a door in its north wall (y = 1.5) to a corridor (y 1.6..3.1, a 0.1 m
    wall between) lit by an area light; the door's reveal closes the gap between the two walls."""
    S.reset()
    w, g = S.principled("Plaster", S.WHITE), S.principled("Floor", S.WARM)
    door = (0.4, 0.6, 0.0, 0.8)
    r = S.room("", (-2, -1.5, 0), (2, 1.5, 2.5), 0.2, w, mats={"Floor": g}, holes={"North": door})
    x0, x1, _, z1 = hole_of(r["North"], 4.0, 2.5)
    x0, x1 = x0 - 2.0, x1 - 2.0
    # The corridor: 6 x 1.5 x 2.5 m, its south wall (y = 1.6) with the same door (u runs -x there: mirrored).
    c = S.room("C", (-3, 1.6, 0), (3, 3.1, 2.5), 0.25, w, skip=("South",))
    S.panel("CSouthW", (x0, 1.6, 0), (-3 - x0, 0, 0), (0, 0, 2.5), 0.25, w)
    S.panel("CSouthE", (3, 1.6, 0), (x1 - 3, 0, 0), (0, 0, 2.5), 0.25, w)
    S.panel("CSouthTop", (x1, 1.6, z1), (x0 - x1, 0, 0), (0, 0, 2.5 - z1), 0.25, w)
    # The door's reveal (jambs and head) between the two walls, facing into the opening.
    S.panel("RevealW", (x0, 1.5, 0), (0, 0.1, 0), (0, 0, z1), 0.1, w)
    S.panel("RevealE", (x1, 1.6, 0), (0, -0.1, 0), (0, 0, z1), 0.1, w)
    S.panel("RevealTop", (x0, 1.5, z1), (0, 0.1, 0), (x1 - x0, 0, 0), 0.1, w)
    S.light("AREA", (2.0, 2.35, 2.45), energy=300.0, size=1.0)
    del c
    return dict(baked=list(r.values()), portals=[])


def courtyard(tight=False):
    """A 6 x 6 m courtyard, 3 m walls, a 1.2 m overhang (slabs 3.0-3.15 m), sun and sky; a 6 x 6 m portal
    at 2.98 m, under the overhang (``tight``: the 3.6 x 3.6 m opening itself, on top of the slabs)."""
    S.reset()
    w, g = S.principled("Plaster", S.WHITE), S.principled("Floor", S.WARM)
    r = S.room("", (-3, -3, 0), (3, 3, 3), 0.25, w, skip=("Ceiling",), mats={"Floor": g})
    slab = S.principled("Slab", S.GREY)
    o = 3.0 - 1.2
    for k, (lo, hi) in enumerate([((-3, -3), (3, -o)), ((-3, o), (3, 3)), ((-3, -o), (-o, o)), ((o, -o), (3, o))]):
        S.box(f"Overhang{k}", (*lo, 3.0), (*hi, 3.15), slab)
    if tight:
        portal("CourtPortal", (0, 0, 3.15), (0, 0, 0), 2 * o, 2 * o)
    else:
        portal("CourtPortal", (0, 0, 2.98), (0, 0, 0), 6.0, 6.0)
    sun((-0.45, 0.3, -0.84))
    S.grey_world(0.3)
    return dict(baked=list(r.values()), portals=["CourtPortal"])


SCENES = {"window": window_room, "corridor": corridor_room, "courtyard": courtyard,
          "courtyard_tight": lambda: courtyard(tight=True)}


def set_portals(names, on):
    for n in names:
        ob = bpy.data.objects[n]
        ob.hide_render = not on


def detp(objs, photons, seed=1):
    U.select_only(objs)
    s = bpy.context.scene.detp
    s.photons, s.seed, s.radius = photons, seed, 0.0
    t = time.perf_counter()
    bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    info = json.loads(s.last_bake_json)
    return [U.point_values(o, "DETP_Lighting")[:, 0] for o in objs], dt, info


def cycles(objs, spp, seed=0):
    t = time.perf_counter()
    vals = U.cycles_vertex_bake(objs, samples=spp, bounces=bpy.context.scene.detp.max_bounces, seed=seed)
    return [v[:, 0] for v in vals], time.perf_counter() - t


def reference(name, objs, spp):
    path = os.path.join(HERE, "cache", "portal_rooms", f"{name}_cycles_{spp}spp.npz")
    sizes = [len(o.data.vertices) for o in objs]
    if os.path.exists(path):
        z = np.load(path)
        vals = [z[f"o{i}"] for i in range(len(objs))]
        if [len(v) for v in vals] == sizes:
            return vals, float(z["seconds"])
    vals, dt = cycles(objs, spp, seed=12345)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez_compressed(path, seconds=dt, command=f"bench/portal_rooms.py: Cycles DIFFUSE vertex bake, {spp} spp, "
                        "seed 12345, portals on", **{f"o{i}": v for i, v in enumerate(vals)})
    return vals, dt


def time_at(points, err):
    """Seconds at error ``err`` interpolated log-log on (seconds, error) points (None: outside their range)."""
    pts = sorted(points, key=lambda p: p[0])
    for (t0, e0), (t1, e1) in zip(pts, pts[1:]):
        if (e0 - err) * (e1 - err) <= 0 and e0 != e1:
            f = (math.log(err) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return math.exp(math.log(t0) + f * (math.log(t1) - math.log(t0)))
    return None


def ratios(out):
    """Per Cycles row and bake mode: the bake's seconds at Cycles' clean error over Cycles' seconds, or where
    even the fewest photons are below that error, an upper bound (their seconds over Cycles'; ``_bound``);
    for the errors over all vertices and (``_off``) off the contact lines."""
    for m in ("", "_off"):
        if any(f"error{m}_clean" not in c for c in out["cycles"]):
            continue
        for c in out["cycles"]:
            for label, rows in out["detp"].items():
                key = f"{label}{m}"
                pts = [(r["seconds"], r[f"error{m}_clean"]) for r in rows]
                t = time_at(pts, c[f"error{m}_clean"])
                c[f"time_ratio_{key}"] = None if t is None else t / c["seconds"]
                c[f"time_ratio_{key}_bound"] = False
                if t is None and all(e < c[f"error{m}_clean"] for _, e in pts):
                    c[f"time_ratio_{key}"] = min(t for t, _ in pts) / c["seconds"]
                    c[f"time_ratio_{key}_bound"] = True
                # The photons to that error (the load does not move these).
                c[f"photons_{key}"] = time_at([(r["photons"], r[f"error{m}_clean"]) for r in rows],
                                              c[f"error{m}_clean"])


def off_contact(objs):
    """Per object, its vertices that no other baked object has a vertex at (within 0.1 mm): off the contact
    lines where the two renderers differ by definition (docs/leaks.md), so the error there is the noise's."""
    keys = [{tuple(k) for k in np.round(S.world_vertices(o) / 1e-4).astype(np.int64)} for o in objs]
    out = []
    for i, o in enumerate(objs):
        others = set().union(*(k for j, k in enumerate(keys) if j != i))
        q = np.round(S.world_vertices(o) / 1e-4).astype(np.int64)
        out.append(np.array([tuple(k) not in others for k in q]))
    return out


def run_scene(name, a):
    sc = SCENES[name]()
    bpy.context.view_layer.update()
    objs = sc["baked"]
    set_portals(sc["portals"], True)
    ref, ref_s = reference(name, objs, a.ref_spp)
    off = off_contact(objs)
    out = {"scene": name, "ref_spp": a.ref_spp, "ref_seconds": ref_s, "vertices": int(sum(len(r) for r in ref)),
           "reference_mean": float(np.concatenate(ref).mean()), "cycles": [], "detp": {}}
    for spp in a.spp:
        vals, dt = cycles(objs, spp, seed=7)
        out["cycles"].append({"spp": spp, "seconds": dt, "error": rel_rmse(vals, ref),
                              "error_off": rel_rmse(vals, ref, off)})
        print(f"{name}: Cycles {spp} spp {dt:.2f} s error {out['cycles'][-1]['error']:.2%}", flush=True)
    modes = [("portals", True), ("no portals", False)] if sc["portals"] else [("no portals", False)]
    out["detp"] = {label: [] for label, _ in modes}
    for n in a.photons:  # the modes alternate, so a change in the machine's load falls on both
        for label, on in modes:
            set_portals(sc["portals"], on)
            vals, dt, info = detp(objs, n)
            rows = out["detp"][label]
            rows.append({"photons": n, "seconds": dt, "error": rel_rmse(vals, ref),
                         "error_off": rel_rmse(vals, ref, off), "segments": info["segments"],
                         "expected": info["expected_relative_rmse"], "mean_ratio":
                         float(np.concatenate(vals).mean() / np.concatenate(ref).mean())})
            print(f"{name} {label}: {n:,} photons {dt:.2f} s error {rows[-1]['error']:.2%} segments "
                  f"{info['segments']:,} mean/ref {rows[-1]['mean_ratio']:.4f}", flush=True)
    set_portals(sc["portals"], True)
    # The reference's own noise: Cycles' error against it is e^2 = k / spp + k / ref_spp (independent seeds), so
    # its variance is e^2 (1 / ref) / (1 / spp + 1 / ref); every error below also has it removed (in quadrature).
    out["off_contact_vertices"] = int(sum(m.sum() for m in off))
    for m in ("", "_off"):
        r2 = float(np.mean([c[f"error{m}"] ** 2 * (1 / a.ref_spp) / (1 / c["spp"] + 1 / a.ref_spp)
                            for c in out["cycles"]]))
        out[f"reference_noise{m}"] = math.sqrt(r2)
        for x in out["cycles"] + [r for rows in out["detp"].values() for r in rows]:
            x[f"error{m}_clean"] = math.sqrt(max(x[f"error{m}"] ** 2 - r2, 0.0))
    ratios(out)
    if a.noise_photons:
        import noise_check as N

        out["noise"] = N.measure(f"portal_{name}", S._synced(SCENES[name]), a.noise_photons)
    return out


def write(results, a):
    for r in results:
        ratios(r)
    res_dir = os.path.join(HERE, "results")
    os.makedirs(res_dir, exist_ok=True)
    with open(os.path.join(res_dir, "portal_rooms.json"), "w") as f:
        json.dump({"machine": machine(), "note": LOAD_NOTE, "results": results}, f, indent=1)
    L = ["# Rooms lit through openings: portals (issue 26)", "", f"Machine: {machine()}. **{LOAD_NOTE}.**", "",
         f"Errors: relative RMSE over the baked vertices against Cycles at {a.ref_spp} spp with the portals "
         "(DIFFUSE, 4 diffuse bounces on both sides); the bake at its defaults (shadow rays, 4 bounces, "
         "automatic radius), seed 1. Seconds are the whole bake's (operator) and Cycles' bake call (Cycles' include "
         "its fixed start, several seconds here under load). 'clean': the error with the reference's own noise "
         "taken out in quadrature (that noise from Cycles' errors: e^2 = k/spp + k/ref_spp); the time ratios "
         "use the clean errors. 'off contact lines': the vertices no other baked object has a vertex at (the "
         "panels' borders, where the two renderers differ by definition: docs/leaks.md), so that error is the "
         "noise's and the disc blur's.", ""]
    for r in results:
        L += [f"## {r['scene']}", "", f"{r['vertices']} vertices ({r.get('off_contact_vertices', '?')} off the "
              f"contact lines); reference {r['ref_seconds']:.1f} s, its own noise {r['reference_noise']:.2%} "
              f"({r.get('reference_noise_off', float('nan')):.2%} off the contact lines).", "",
              "| renderer | photons / spp | seconds | error | error, clean | off contact lines, clean | segments | "
              "expected error | mean / reference |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for c in r["cycles"]:
            L.append(f"| Cycles (portals) | {c['spp']} spp | {c['seconds']:.2f} | {c['error']:.2%} | "
                     f"{c['error_clean']:.2%} | {c.get('error_off_clean', float('nan')):.2%} | | | |")
        for label, rows in r["detp"].items():
            for x in rows:
                exp = "" if x["expected"] is None else f"{x['expected']:.2%}"
                L.append(f"| detp, {label} | {x['photons']:,} | {x['seconds']:.2f} | {x['error']:.2%} | "
                         f"{x['error_clean']:.2%} | {x.get('error_off_clean', float('nan')):.2%} | "
                         f"{x['segments']:,} | {exp} | {x['mean_ratio']:.4f} |")
        L.append("")
        for m, what in (("", "all vertices"), ("_off", "off the contact lines")):
            if f"error{m}_clean" not in r["cycles"][0]:
                continue
            for c in r["cycles"]:
                parts = []
                for label in r["detp"]:
                    k = f"{label}{m}"
                    v, bound = c.get(f"time_ratio_{k}"), c.get(f"time_ratio_{k}_bound")
                    parts.append(f"{label}: " + ("not reached in the measured range" if v is None else
                                 ("at most " if bound else "") + f"**{v:.3f}x**"
                                 + (" (the fewest photons are already below it)" if bound else "")))
                L.append(f"- {what}: time to Cycles-{c['spp']}'s clean error ({c[f'error{m}_clean']:.2%}) over "
                         f"Cycles-{c['spp']}'s time: " + "; ".join(parts))
                ph = [f"{label} {c[f'photons_{label}{m}']:,.0f}" for label in r["detp"]
                      if c.get(f"photons_{label}{m}")]
                if ph:
                    L.append("  - photons to that error (interpolated): " + ", ".join(ph))
        if "noise" in r:
            n = r["noise"]
            L.append(f"- Noise check ({n['photons']:,} photons, seeds 1-4): expected {n['expected']:.2%}, measured "
                     f"{n['measured']:.2%} (se {n['measured_se']:.1%}): expected / measured **{n['ratio']:.2f}**")
        L.append("")
    with open(os.path.join(res_dir, "portal_rooms.md"), "w") as f:
        f.write("\n".join(L) + "\n")
    print("\n".join(L))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(2, len(results), figsize=(5 * len(results), 8), squeeze=False)
    for ax, r in zip(axes[1], results):  # against photons: the machine's load does not move these
        for label, rows in r["detp"].items():
            ax.loglog([x["photons"] for x in rows], [max(x["error_clean"], 1e-4) for x in rows], "o-",
                      label=f"detp, {label}")
            if "error_off_clean" in rows[0]:  # (points under the reference's own noise left out)
                ok = [x for x in rows if x["error_off_clean"] > 0]
                ax.loglog([x["photons"] for x in ok], [x["error_off_clean"] for x in ok], ".:",
                          label=f"detp, {label}, off contact lines")
        ax.set_title(r["scene"] + ": against photons")
        ax.set_xlabel("photons")
        ax.set_ylabel("relative RMSE (reference noise removed)")
        ax.legend(fontsize=7)
    for ax, r in zip(axes[0], results):
        for label, rows in r["detp"].items():
            ax.loglog([x["seconds"] for x in rows], [max(x["error_clean"], 1e-4) for x in rows], "o-",
                      label=f"detp, {label}")
        ax.loglog([c["seconds"] for c in r["cycles"]], [max(c["error_clean"], 1e-4) for c in r["cycles"]], "s--",
                  label="Cycles (portals)")
        ax.set_title(r["scene"])
        ax.set_xlabel("seconds")
        ax.set_ylabel("relative RMSE (reference noise removed)")
        ax.legend(fontsize=8)
    fig.suptitle("error against time (" + LOAD_NOTE.split(":")[0] + ")", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(res_dir, "portal_rooms.png"), dpi=90)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--ref-spp", type=int, default=1024)
    p.add_argument("--photons", default="62500,125000,250000,500000,1000000")
    p.add_argument("--spp", default="64,256")
    p.add_argument("--noise-photons", type=int, default=250_000)
    p.add_argument("--rewrite", action="store_true", help="only remake the tables and figure from the JSON")
    p.add_argument("--merge", action="store_true", help="replace only these scenes' results in the JSON")
    a = p.parse_args()
    path = os.path.join(HERE, "results", "portal_rooms.json")
    if a.rewrite or a.merge:
        with open(path) as f:
            old = json.load(f)["results"]
    if a.rewrite:
        a.ref_spp = old[0]["ref_spp"]
        write(old, a)
        return
    a.photons = [int(x) for x in a.photons.split(",")]
    a.spp = [int(x) for x in a.spp.split(",")]
    import detp_bake

    detp_bake.register()
    results = list(old) if a.merge else []
    for n in a.scenes.split(","):
        r = run_scene(n, a)
        results = [x for x in results if x["scene"] != n] + [r]
        results.sort(key=lambda x: list(SCENES).index(x["scene"]))
        write(results, a)


if __name__ == "__main__":
    main()
