"""What reading materials as Cycles does costs: the Cornell box with textures, baked in each materials mode.

    .venv/bin/python bench/textures.py [--photons 1000000] [--repeats 2] [--backend GPU]

The demo's Cornell box (operators/demo_scene.py) with its floor's colour from a 512 x 512 packed sRGB image
(a checkerboard of 8 x 8 tiles with noise) and its back wall's from a procedural Noise Texture (a node graph
this bake does not evaluate, so FULL asks Cycles for its colour). Each mode bakes the five walls and two
blocks to vertex colours (LIGHTING, shadow rays, the extension's defaults); runs are alternated mode by mode
so the machine's load falls on each alike. The first FULL run includes the Cycles colour bake, the later
ones find it in the cache. Results: bench/results/textures.md and .json.
"""
import argparse
import json
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402


def textured_cornell():
    import bpy

    from detp_bake.operators.demo_scene import build_cornell_box

    objs = build_cornell_box()
    by = {o.name: o for o in objs}
    # Floor: an image texture through a UV map over the floor.
    W = 512
    img = bpy.data.images.new("FloorTiles", W, W, alpha=True, float_buffer=False)
    rng = np.random.default_rng(0)
    tile = ((np.arange(W)[None, :] // 64 + np.arange(W)[:, None] // 64) % 2).astype(np.float32)
    px = np.ones((W, W, 4), np.float32)
    base = np.where(tile[..., None] > 0, [0.85, 0.8, 0.7], [0.35, 0.2, 0.12]).astype(np.float32)
    px[..., :3] = np.clip(base * (0.85 + 0.3 * rng.random((W, W, 1))), 0, 1)
    img.pixels.foreach_set(px.ravel())
    img.pack()
    floor = by["Floor"]
    me = floor.data
    layer = me.uv_layers.new(name="UVMap")
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    cv = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", cv)
    layer.data.foreach_set("uv", ((co.reshape(-1, 3)[cv, :2] + 1.0) / 2.0).astype(np.float32).ravel())
    mat = bpy.data.materials.new("FloorTex")
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = 1.0
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = img
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    me.materials[0] = mat
    # Back wall: a procedural texture, which only Cycles evaluates.
    mat = bpy.data.materials.new("BackNoise")
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = 1.0
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    noise = nt.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 4.0
    nt.links.new(noise.outputs["Color"], bsdf.inputs["Base Color"])
    by["BackWall"].data.materials[0] = mat
    bpy.context.view_layer.update()
    return objs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--backend", default="GPU")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args()
    from speed_accuracy import _import_package  # puts this checkout first on sys.path; imports bpy

    _import_package()
    import bpy

    import detp_bake as pkg

    from detp_bake.operators import materials as M

    pkg.register()
    objs = textured_cornell()
    s = bpy.context.scene.detp
    s.photons, s.backend = args.photons, args.backend
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in objs)
    vl.objects.active = objs[0]
    M.clear_cache()
    modes = ("FULL", "TEXTURES", "FLAT")
    runs = {m: [] for m in modes}
    values = {}
    notes = {}
    for r in range(args.repeats):
        for m in modes:
            s.materials = m
            t = time.perf_counter()
            assert bpy.ops.detp.bake() == {"FINISHED"}
            total = time.perf_counter() - t
            j = json.loads(s.last_bake_json)
            runs[m].append({"total_s": round(total, 3), "extract_s": j["timings_s"]["extract"],
                            "trace_s": j["timings_s"]["trace"], "estimate_s": j["timings_s"]["estimate"],
                            "renderer": j["renderer"]})
            if r == 0:
                notes[m] = j["notes"]
                values[m] = np.concatenate([_values(o) for o in objs])
    # The tracing alone, where the lookups are (photons of the scene as each mode extracts it), alternated:
    # less noisy than whole bakes, whose estimate stage (the same in every mode) dominates.
    from detp_bake.detp_addon.photons import PhotonTracer
    from detp_bake.operators.extract import SceneMaterials, extract_scene

    trace = {m: [] for m in modes}
    scenes = {}
    for m in modes:
        scenes[m] = extract_scene(bpy.context.evaluated_depsgraph_get(), notes=set(),
                                  materials=SceneMaterials(m, set(), bpy.context))
    for r in range(3):
        for m in modes:
            tracer = PhotonTracer(scenes[m], max_bounces=4, seed=r)
            t = time.perf_counter()
            n = sum(len(seg) for seg in tracer.batches(args.photons))
            trace[m].append(round(time.perf_counter() - t, 3))
    # The lookup itself: the albedo at 10^6 random points of textured triangles, and the flat read.
    sc = scenes["FULL"]
    tex = np.nonzero(sc.surfaces.varying("albedo"))[0]
    rng = np.random.default_rng(0)
    prim = rng.choice(tex, 1_000_000)
    bary = rng.dirichlet(np.ones(3), 1_000_000)
    lookup = {}
    for name, fn in (("textured", lambda: sc.albedo_at(prim, bary)), ("flat", lambda: sc.albedo[prim])):
        best = np.inf
        for _ in range(3):
            t = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t)
        lookup[name] = round(best, 4)
    # How far the cheaper modes' bakes are from FULL's (same seed): what they give up.
    mean_full = values["FULL"].mean()
    diff = {m: float(np.sqrt(np.mean((values[m] - values["FULL"]) ** 2)) / mean_full) for m in modes}
    res = {"machine": platform.node(), "python": platform.python_version(), "photons": args.photons,
           "backend": args.backend, "vertices": int(sum(len(o.data.vertices) for o in objs)), "runs": runs,
           "trace_only_s": trace, "segments_last_trace": n, "lookup_1e6_hits_s": lookup,
           "rms_difference_from_full": diff, "notes": notes}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "textures.json"), "w") as f:
        json.dump(res, f, indent=1)
    lines = ["# Materials modes on the Cornell box with textures (bench/textures.py)", "",
             f"{res['vertices']:,} vertices, {args.photons:,} photons, backend {args.backend} "
             f"({runs['FULL'][0]['renderer']}), shadow rays; floor: a 512 x 512 image, back wall: a procedural "
             "Noise Texture. Runs alternated mode by mode on a shared 2-core machine (timings noisy); the first "
             "FULL run includes Cycles' colour bake of the back wall, later ones hit the cache.", "",
             "| mode | run | total s | extract s | trace s | estimate s |", "| --- | --- | --- | --- | --- | --- |"]
    for m in modes:
        for i, r in enumerate(runs[m]):
            lines.append(f"| {m} | {i + 1} | {r['total_s']:.2f} | {r['extract_s']:.2f} | {r['trace_s']:.2f} | "
                         f"{r['estimate_s']:.2f} |")
    lines += ["", f"Tracing alone ({args.photons:,} photons, 4 bounces, alternated, seconds): "
              + "; ".join(f"{m} {', '.join(f'{x:.2f}' for x in trace[m])}" for m in modes)]
    lines += ["", f"The albedo at 10^6 hits on the textured floor (best of 3): {lookup['textured']:.3f} s, "
              f"against {lookup['flat']:.3f} s for the flat per-triangle read."]
    lines += ["", "RMS difference from the FULL bake (same seed), over the mean: "
              + ", ".join(f"{m} {diff[m]:.1%}" for m in modes if m != "FULL"), "",
              "Notes of the first FULL bake:", ""] + [f"- {n}" for n in notes["FULL"]]
    with open(os.path.join(args.out, "textures.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def _values(obj):
    attr = obj.data.color_attributes["DETP_Lighting"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :3].astype(np.float64)


if __name__ == "__main__":
    main()
