"""Interiors against Cycles (issue 11): each room of ``scenes.INTERIORS`` baked by the extension with its defaults
(the operator: Shadow Rays, 1 M photons, the GPU backend, 4 bounces) to vertex colours and to lightmaps, and by
Cycles' own DIFFUSE bake (DIRECT + INDIRECT, which writes E/pi) at the same bounce limit (4 diffuse bounces,
Cycles' default; 12 in all).

    .venv/bin/python bench/interiors.py [--scenes sun_opening,neighbour] [--ref-spp 1024] [--lm-res 64]

Per baked surface: the mean over its vertices (and RGB) against a high-sample Cycles vertex bake, and the mean
over its texels against a Cycles lightmap of the same UV map and resolution. Per scene: the relative RMSE over
the vertices (RMS(value - reference) / mean(reference)) of the extension and of Cycles at 64 spp, both against
the same reference; a dark room's largest vertex and texel. The Cycles bakes are cached in bench/cache/interiors/
(a cached bake is used only if its scene has the same vertex count); the tables go to bench/results/interiors/.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine  # noqa: E402  (puts this checkout first on sys.path)

_import_package()
import bpy  # noqa: E402

import scenes as S  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "tests"))
import blender_util as U  # noqa: E402  (the Cycles bakes and attribute/pixel readers the tests use)

GOAL_MEAN = 0.03


def cycles_vertices(objs, samples, seed):
    """Cycles' DIFFUSE vertex bake at the extension's bounce limit (4 by default on both sides)."""
    t = time.perf_counter()
    vals = U.cycles_vertex_bake(objs, samples, name="CyclesBake", bounces=bpy.context.scene.detp.max_bounces,
                                seed=seed)
    return vals, time.perf_counter() - t


def cycles_lightmap(obj, res, samples, seed, margin=16):
    obj.data.uv_layers.active = obj.data.uv_layers["UVMap"]
    t = time.perf_counter()
    try:
        px = U.cycles_image_bake(obj, res, samples, margin, bounces=bpy.context.scene.detp.max_bounces,
                                 seed=seed, name="CyclesLM")
        return px, time.perf_counter() - t
    finally:
        img = bpy.data.images.get("CyclesLM")
        if img is not None:
            bpy.data.images.remove(img)


def cached(path, sizes, make):
    """make() -> (list of arrays, seconds), cached as .npz; recomputed if the arrays' lengths differ."""
    if os.path.exists(path):
        z = np.load(path)
        vals = [z[f"o{i}"] for i in range(len(sizes))] if all(f"o{i}" in z for i in range(len(sizes))) else None
        if vals is not None and [len(v) for v in vals] == list(sizes):
            return vals, float(z["seconds"]), True
    vals, dt = make()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez_compressed(path, seconds=dt, **{f"o{i}": v for i, v in enumerate(vals)})
    return vals, dt, False


def texel_mask(obj, res):
    """Texels whose centre lies on the panel (not in its hole): the texels both renderers sample."""
    c = (np.arange(res) + 0.5) / res
    U, V = np.meshgrid(c, c)  # row 0 = v at the bottom, as the images' rows
    m = np.ones((res, res), dtype=bool)
    h = list(obj.get("uv_hole", []))
    if h:
        m &= ~((U > h[0]) & (U < h[1]) & (V > h[2]) & (V < h[3]))
    return m


def contact_masks(objs, tol=1e-4):
    """Per baked object, the vertices within ``tol`` of another object's surface (instances included): contact
    lines, where a vertex bake is ill-defined. Cycles averages its face corners' samples, so a floor vertex at
    the foot of a wardrobe (floor faces on both sides of it) reads about half the open floor; detp's clipped
    disc reads the side it is lit from. The tables give the RMSE over the other vertices too."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    dg = bpy.context.evaluated_depsgraph_get()
    parts = []
    for inst in dg.object_instances:
        ob = inst.object
        if ob.type != "MESH":
            continue
        me = ob.to_mesh()
        M = np.array(inst.matrix_world)
        co = np.array([v.co for v in me.vertices], dtype=np.float64).reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
        me.calc_loop_triangles()
        tris = [tuple(t.vertices) for t in me.loop_triangles]
        parts.append((ob.original.name if not inst.is_instance else None, co, tris))
        ob.to_mesh_clear()
    out = []
    for o in objs:
        others = [(co, tris) for n, co, tris in parts if n != o.name and len(tris)]
        verts, faces, off = [], [], 0
        for co, tris in others:
            verts += [Vector(c) for c in co]
            faces += [tuple(i + off for i in t) for t in tris]
            off += len(co)
        bvh = BVHTree.FromPolygons(verts, faces)
        P = S.world_vertices(o)
        out.append(np.array([bvh.find_nearest(Vector(p), tol)[0] is not None for p in P], dtype=bool))
    return out


def detp_bake(objs, target, res=None, out_dir=None):
    props = bpy.context.scene.detp
    props.target = target
    if target == "IMAGE_TEXTURES":
        props.resolution, props.uv_map, props.output_dir = res, "UVMap", out_dir + os.sep
    U.select_only(objs)
    t = time.perf_counter()
    r = bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    if r != {"FINISHED"}:
        raise RuntimeError(f"detp bake returned {r}")
    info = json.loads(props.last_bake_json)
    if target == "VERTEX_COLORS":
        return [U.point_values(o, props.attribute) for o in objs], dt, info
    return [U.image_pixels(bpy.data.images[f"{o.name}_DETP"]) for o in objs], dt, info


def rel(a, b):
    return float(a / b - 1) if b > 0 else (0.0 if a == 0 else float("inf"))


def run_scene(name, args, cache):
    print(f"== {name}", flush=True)
    sc = S.INTERIORS[name]()
    baked, lm, dark = sc["baked"], sc["lightmap"], set(o.name for o in sc["dark"])
    sizes = [len(o.data.vertices) for o in baked]
    ref, ref_s, hit = cached(os.path.join(cache, f"{name}_vertex_{args.ref_spp}spp.npz"), sizes,
                             lambda: cycles_vertices(baked, args.ref_spp, 12345))
    print(f"  Cycles {args.ref_spp} spp reference: {ref_s:.1f} s{' (cached)' if hit else ''}", flush=True)
    c64, c64_s, hit = cached(os.path.join(cache, f"{name}_vertex_64spp.npz"), sizes,
                             lambda: cycles_vertices(baked, 64, 7))
    print(f"  Cycles 64 spp: {c64_s:.1f} s{' (cached)' if hit else ''}", flush=True)
    det, det_s, info = detp_bake(baked, "VERTEX_COLORS")
    print(f"  detp vertex bake: {det_s:.2f} s ({info['backend']})", flush=True)
    out = {"vertices": int(sum(sizes)), "reference": f"Cycles {args.ref_spp} spp ({ref_s:.0f} s)",
           "cycles64_s": c64_s, "detp_vertex_s": det_s, "detp_backend": info["backend"],
           "detp_photons": info.get("photons"), "surfaces": {}}
    lit = [i for i, o in enumerate(baked) if o.name not in dark]
    cat = lambda xs: np.concatenate([xs[i].ravel() for i in lit])  # noqa: E731
    R, D, C = cat(ref), cat(det), cat(c64)
    out["rmse_detp"] = float(np.sqrt(np.mean((D - R) ** 2)) / R.mean())
    out["rmse_cycles64"] = float(np.sqrt(np.mean((C - R) ** 2)) / R.mean())
    cm = contact_masks(baked)
    keep = np.concatenate([np.repeat(~cm[i], 3) for i in lit])
    out["contact_vertices"] = int(sum(cm[i].sum() for i in lit))
    out["rmse_detp_off_contact"] = float(np.sqrt(np.mean((D - R)[keep] ** 2)) / R[keep].mean())
    out["rmse_cycles64_off_contact"] = float(np.sqrt(np.mean((C - R)[keep] ** 2)) / R[keep].mean())
    # The reference's own noise in the scores above: per vertex, Cycles-64's variance x 64 / ref_spp.
    out["rmse_reference_noise"] = out["rmse_cycles64"] * np.sqrt(64 / args.ref_spp)
    for i, o in enumerate(baked):
        r_mean = ref[i].mean()
        # Standard error of the reference's surface mean, from Cycles-64's scatter about it (independent vertices).
        se = np.sqrt(np.mean((c64[i] - ref[i]) ** 2) * 64 / args.ref_spp / ref[i].size) / r_mean if r_mean > 0 else 0
        out["surfaces"][o.name] = {"vertices": sizes[i], "ref_mean": float(r_mean),
                                   "detp_vertex": rel(det[i].mean(), r_mean), "cycles64": rel(c64[i].mean(), r_mean),
                                   "ref_se": float(se), "dark": o.name in dark,
                                   "detp_vertex_max": float(det[i].max()), "ref_max": float(ref[i].max()),
                                   "detp_vertex_nonzero": int((det[i].max(axis=1) > 0).sum())}
    print(f"  vertex rel. RMSE: detp {out['rmse_detp']:.4f}, Cycles 64 spp {out['rmse_cycles64']:.4f}", flush=True)
    if args.lm_res and lm:
        lref, lref_s = [], 0.0
        for o in lm:
            # The file names the panel's vertex count: a changed panel (a window moved) gets a new bake.
            key = f"{name}_{o.name}_{len(o.data.vertices)}v_lightmap{args.lm_res}_{args.lm_spp}spp.npz"
            (px,), dt, hit = cached(os.path.join(cache, key),
                                    [args.lm_res], lambda o=o: _timed_lm(o, args))
            lref.append(px)
            lref_s += dt
        print(f"  Cycles lightmaps {args.lm_res}^2 at {args.lm_spp} spp: {lref_s:.1f} s", flush=True)
        with tempfile.TemporaryDirectory(prefix="detp_interiors_") as tmp:
            lm_det, lm_s, lm_info = detp_bake(lm, "IMAGE_TEXTURES", args.lm_res, tmp)
        print(f"  detp lightmaps: {lm_s:.2f} s ({lm_info['backend']})", flush=True)
        out.update(lightmap_res=args.lm_res, lightmap_ref=f"Cycles {args.lm_spp} spp ({lref_s:.0f} s)",
                   detp_lightmap_s=lm_s, detp_lightmap_backend=lm_info["backend"])
        for o, c, d in zip(lm, lref, lm_det):
            m = texel_mask(o, args.lm_res)
            s = out["surfaces"][o.name]
            s["detp_texel"] = rel(d[m].mean(), c[m].mean())
            s["ref_texel_mean"] = float(c[m].mean())
            s["detp_texel_max"] = float(d[m].max())
            s["detp_texel_nonzero"] = int((d[m].max(axis=1) > 0).sum())
    return out


def _timed_lm(o, args):
    px, dt = cycles_lightmap(o, args.lm_res, args.lm_spp, 12345)
    return [px], dt


def verdicts(sc):
    lit = [s for s in sc["surfaces"].values() if not s["dark"]]
    dark = [s for s in sc["surfaces"].values() if s["dark"]]
    v = {"means_vertex": max(abs(s["detp_vertex"]) for s in lit),
         "rmse_ok": sc["rmse_detp"] <= sc["rmse_cycles64"],
         "rmse_off_contact_ok": sc["rmse_detp_off_contact"] <= sc["rmse_cycles64_off_contact"]}
    if any("detp_texel" in s for s in lit):
        v["means_texel"] = max(abs(s["detp_texel"]) for s in lit if "detp_texel" in s)
    if dark:
        v["dark_vertex_max"] = max(s["detp_vertex_max"] for s in dark)
        v["dark_vertex_nonzero"] = sum(s["detp_vertex_nonzero"] for s in dark)
        if any("detp_texel_max" in s for s in dark):
            v["dark_texel_max"] = max(s["detp_texel_max"] for s in dark)
            v["dark_texel_nonzero"] = sum(s["detp_texel_nonzero"] for s in dark)
    return v


def write(res, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "interiors.json"), "w") as f:
        json.dump(res, f, indent=1)
    L = ["# Interiors against Cycles", "",
         f"Machine: {res['machine']}. Made by `{res['command']}` at {res['git']}.",
         "The extension with its defaults (operator; Shadow Rays, 1 M photons, GPU backend = llvmpipe here, 4 "
         "bounces) against Cycles' DIFFUSE bake (DIRECT + INDIRECT = E/pi), 4 diffuse bounces (12 in all), no "
         "adaptive sampling, no denoising. Differences are (detp mean / Cycles mean - 1) per surface; "
         "`ref SE` is the reference mean's own standard error (from Cycles-64's scatter about it).", "",
         "## Summary", "",
         "| scene | vertices | worst surface mean, vertices | worst surface mean, texels | rel. RMSE detp | "
         "rel. RMSE Cycles 64 spp | the same off contact lines (detp / Cycles 64) | detp s (vertex / lightmap) | "
         "Cycles 64 spp s | dark room max (vertex / texel) |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, sc in res["scenes"].items():
        v = sc["verdicts"]
        dk = (f"{v['dark_vertex_max']:.3g} ({v['dark_vertex_nonzero']} vertices) / "
              f"{v.get('dark_texel_max', float('nan')):.3g} ({v.get('dark_texel_nonzero', '-')} texels)"
              if "dark_vertex_max" in v else "")
        L.append(f"| {name} | {sc['vertices']:,} | {v['means_vertex']:.1%} | {v.get('means_texel', float('nan')):.1%} "
                 f"| {sc['rmse_detp']:.1%} | {sc['rmse_cycles64']:.1%} | {sc['rmse_detp_off_contact']:.1%} / "
                 f"{sc['rmse_cycles64_off_contact']:.1%} ({sc['contact_vertices']} left out) | {sc['detp_vertex_s']:.1f} / "
                 f"{sc.get('detp_lightmap_s', float('nan')):.1f} | {sc['cycles64_s']:.1f} | {dk} |")
    L += ["", f"Goals (issue 11): every surface mean within {GOAL_MEAN:.0%}; detp's vertex RMSE no worse than "
          "Cycles at 64 spp; a closed dark room 0 at every vertex and texel.", ""]
    for name, sc in res["scenes"].items():
        L += [f"## {name}", "", f"Reference: {sc['reference']}; lightmaps {sc.get('lightmap_res', '-')}^2 against "
              f"{sc.get('lightmap_ref', '-')}; detp backend {sc['detp_backend']} (vertices), "
              f"{sc.get('detp_lightmap_backend', '-')} (lightmaps). Reference noise in the RMSE: "
              f"{sc['rmse_reference_noise']:.1%}.", "",
              "| surface | vertices | Cycles mean E/pi | detp vertices | detp texels | Cycles 64 spp | ref SE |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
        for sn, s in sc["surfaces"].items():
            if s["dark"]:
                L.append(f"| {sn} (dark) | {s['vertices']} | {s['ref_mean']:.3g} (max {s['ref_max']:.3g}) | max "
                         f"{s['detp_vertex_max']:.3g} ({s['detp_vertex_nonzero']} > 0) | max "
                         f"{s.get('detp_texel_max', float('nan')):.3g} ({s.get('detp_texel_nonzero', '-')} > 0) | | |")
            else:
                tx = f"{s['detp_texel']:+.1%}" if "detp_texel" in s else "-"
                L.append(f"| {sn} | {s['vertices']} | {s['ref_mean']:.4g} | {s['detp_vertex']:+.1%} | {tx} | "
                         f"{s['cycles64']:+.1%} | {s['ref_se']:.1%} |")
        L.append("")
    with open(os.path.join(out_dir, "interiors.md"), "w") as f:
        f.write("\n".join(L))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scenes", default=",".join(S.INTERIORS))
    p.add_argument("--ref-spp", type=int, default=1024)
    p.add_argument("--lm-res", type=int, default=64, help="lightmap resolution (0: vertex colours only)")
    p.add_argument("--lm-spp", type=int, default=256)
    p.add_argument("--out", default=os.path.join(HERE, "results", "interiors"))
    p.add_argument("--rewrite", action="store_true", help="only rewrite the table from the JSON")
    a = p.parse_args()
    if a.rewrite:
        write(json.load(open(os.path.join(a.out, "interiors.json"))), a.out)
        return
    import detp_bake

    detp_bake.register()
    cache = os.path.join(HERE, "cache", "interiors")
    path = os.path.join(a.out, "interiors.json")
    res = json.load(open(path)) if os.path.exists(path) else {"scenes": {}}
    res.update(machine=machine(), command=" ".join(["bench/interiors.py"] + sys.argv[1:]),
               git=subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                                  text=True).stdout.strip())
    for name in a.scenes.split(","):
        sc = run_scene(name, a, cache)
        sc["verdicts"] = verdicts(sc)
        sc["git"] = res["git"]
        res["scenes"][name] = sc
        write(res, a.out)  # after each scene, so a long run leaves its tables as it goes


if __name__ == "__main__":
    main()
