"""The bake's expected error against its measured noise, on every bench scene and light type (issue 13).

    .venv/bin/python bench/noise_check.py [--photons 100000] [--cornell-photons 100000,1000000] [--out DIR]

Each scene of ``scenes.SCENES`` and ``scenes.INTERIORS`` (and variants for the light types they lack: the
Cornell box under a sun of angle 0 and of 10 degrees through a hole in no ceiling, i.e. the open-top box,
an emissive quad instead of its area light, a grey world) is prepared by the extension's operator path
(its defaults: shadow rays, automatic direct samples, the GPU backend) and baked by the engine with seeds 1
to 4. The measured noise is ``noise.pooled_noise`` over the pairs (1, 2) and (3, 4): the RMS over discs of
(a - b) / sqrt 2 relative to the mean (expected_error's weighting), with the measurement's own standard
error. Goal: expected / measured within 1 +- 0.25. A vertex bake of a lightmap (64^2 texel discs) is
checked on the Cornell box too.
"""
import argparse
import copy
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine  # noqa: E402

_import_package()
import bpy  # noqa: E402

import scenes as S  # noqa: E402


def _objs(out):
    return out[0] if isinstance(out, tuple) else out["baked"]


def _cornell_variant(kind):
    """The Cornell box with its area light replaced: 'sun0' / 'sun10' (a sun of angle 0 / 10 degrees; the box's
    ceiling is left out of the scene so it gets in), 'emissive' (a 0.5 m emissive quad under the ceiling),
    'world' (a grey world, no ceiling)."""
    def build():
        objs, _ = S.SCENES["cornell"]()
        light = bpy.data.objects["CeilingLight"]
        bpy.data.objects.remove(light, do_unlink=True)
        if kind in ("sun0", "sun10", "world"):
            ceil = bpy.data.objects["Ceiling"]
            objs = [o for o in objs if o is not ceil]
            bpy.data.objects.remove(ceil, do_unlink=True)
        if kind.startswith("sun"):
            S.light("SUN", (0, 0, 5), (0.35, 0.2, 0.0), energy=3.0, angle=np.radians(10.0) if kind == "sun10" else 0.0)
        elif kind == "emissive":
            bpy.ops.mesh.primitive_plane_add(size=0.5, location=(0, 0, 1.97))
            lamp = bpy.context.active_object
            mat = bpy.data.materials.new("Lamp")
            mat.use_nodes = True
            nt = mat.node_tree
            nt.nodes.clear()
            em = nt.nodes.new("ShaderNodeEmission")
            em.inputs["Strength"].default_value = 40.0
            nt.links.new(em.outputs[0], nt.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
            lamp.data.materials.append(mat)
        elif kind == "world":
            S.grey_world(1.0)
        bpy.context.view_layer.update()
        return objs, None
    return build


def cases():
    out = {f"{k}": S.SCENES[k] for k in S.SCENES}
    out.update({f"interior_{k}": S.INTERIORS[k] for k in S.INTERIORS})
    out.update({f"cornell_{k}": _cornell_variant(k) for k in ("sun0", "sun10", "emissive", "world")})
    import portal_rooms  # (late: it imports this module's measure) the rooms lit through openings, issue 26

    out.update({f"portal_{k}": S._synced(f) for k, f in portal_rooms.SCENES.items()})
    return out


LIGHTS = {"cornell": "area", "sphere_inside": "point (inside a sphere, 40 bounces)", "thin_wall": "point",
          "open_plane": "point", "concave_edge": "point", "interior_sun_opening": "sun 0.53 deg + world",
          "interior_window": "area (outside a window)", "interior_ceiling_area": "area",
          "interior_neighbour": "point", "interior_furniture": "area", "interior_instances": "spot",
          "cornell_sun0": "sun, angle 0", "cornell_sun10": "sun, 10 deg", "cornell_emissive": "emissive mesh",
          "cornell_world": "world", "portal_window": "sun + world through a window portal",
          "portal_corridor": "area (through a door)", "portal_courtyard": "sun + world, portal under an overhang",
          "portal_courtyard_tight": "sun + world, portal on the opening"}


def measure(name, builder, photons, target="VERTEX_COLORS", resolution=64):
    from detp_bake.detp_addon.bake import bake
    from detp_bake.detp_addon.noise import pooled_noise
    from detp_bake.operators import bake_job

    objs = _objs(builder())
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in objs)
    vl.objects.active = objs[0]
    props = bpy.context.scene.detp
    props.photons, props.radius, props.target, props.resolution = photons, 0.0, target, resolution
    job = bake_job.prepare(bpy.context)
    vals, errs, secs = [], [], []
    for seed in (1, 2, 3, 4):
        st = copy.deepcopy(job.settings)
        st.seed = seed
        targets = [copy.deepcopy(t) for t in job.meshes]  # (bake() writes the radii it used into DiscSets)
        t = time.perf_counter()
        rep = bake(job.scene, targets, st)
        secs.append(time.perf_counter() - t)
        vals.append(np.concatenate([v.mean(axis=1) for v in rep.values]))
        errs.append(rep.expected_error)
    props.target = "VERTEX_COLORS"
    if target == "IMAGE_TEXTURES":
        bake_job.discard(job)
    c = np.concatenate([d.centers for d in rep.discs])
    r = np.concatenate([d.radii for d in rep.discs])
    if not np.any(np.abs(vals[0] - vals[1]) > 0):
        noise, se = 0.0, float("nan")
    else:
        noise, se = pooled_noise([(vals[0], vals[1]), (vals[2], vals[3])], r > 0, c, r)
    exp = float(np.mean(errs))
    row = {"case": name, "light": LIGHTS.get(name, ""), "target": target, "photons": photons, "discs": int(len(r)),
           "expected": exp, "measured": noise, "measured_se": se,
           "ratio": exp / noise if noise > 0 else (1.0 if exp == 0 else float("inf")),
           "seconds": float(np.median(secs)), "noise_factor": rep.noise_factor}
    print(f"  {name:24s} {target[:6]} {photons:>9,}: expected {exp:.4f} measured {noise:.4f} (se {se:.3f}) "
          f"ratio {row['ratio']:.2f}  {row['seconds']:.2f} s", flush=True)
    return row


def quality_run(builder, quality, cap=20_000_000):
    """A quality bake of the Cornell box (the extension's defaults, photon cap ``cap``), seeds 1 and 2: the
    photons it traced, its expected error at the stop, and the noise measured from the two."""
    from detp_bake.detp_addon.bake import bake
    from detp_bake.detp_addon.noise import two_seed_noise
    from detp_bake.operators import bake_job

    objs = _objs(builder())
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in objs)
    props = bpy.context.scene.detp
    props.photons, props.radius, props.quality = cap, 0.0, quality
    job = bake_job.prepare(bpy.context)
    props.quality = 0.0
    vals, reps, secs = [], [], []
    for seed in (1, 2):
        st = copy.deepcopy(job.settings)
        st.seed = seed
        t = time.perf_counter()
        rep = bake(job.scene, job.meshes, st)
        secs.append(time.perf_counter() - t)
        vals.append(np.concatenate([v.mean(axis=1) for v in rep.values]))
        reps.append(rep)
    r = np.concatenate([d.radii for d in reps[0].discs])
    row = {"quality": quality, "photons": [x.photons for x in reps], "stop": [x.stop_reason for x in reps],
           "expected": [x.expected_error for x in reps], "measured": two_seed_noise(vals[0], vals[1], r > 0),
           "seconds": secs}
    print(f"  quality {quality}: photons {row['photons']}, expected {row['expected']}, measured "
          f"{row['measured']:.4f}, {row['stop']}", flush=True)
    return row


def write(res, out):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "noise_check.json"), "w") as f:
        json.dump(res, f, indent=1)
    lines = ["# Expected error against measured noise", "",
             f"Machine: {res['machine']}. Made by `{res['command']}` at {res['git']}.", "",
             "Each case is baked four times (seeds 1-4) with the extension's defaults (shadow rays, automatic "
             "direct samples, GPU backend); measured = the noise of the differences of the pairs (1, 2) and (3, 4) "
             "(`noise.pooled_noise`: RMS over discs of (a - b)/sqrt 2 over the mean, expected_error's weighting); "
             "se = that measurement's own relative standard error. Goal (issue 13): expected / measured within "
             "0.75-1.25. Scenes lit only by direct light of single rays have no noise at all: both read 0.", "",
             "| case | light | target | photons | discs | expected | measured (se) | expected / measured |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["rows"]:
        se = "" if not np.isfinite(r["measured_se"]) else f" ({r['measured_se']:.1%})"
        lines.append(f"| {r['case']} | {r['light']} | {r['target'].lower()} | {r['photons']:,} | {r['discs']:,} | "
                     f"{r['expected']:.2%} | {r['measured']:.2%}{se} | **{r['ratio']:.2f}** |")
    ok = [r["ratio"] for r in res["rows"] if r["measured"] > 0]
    if ok:
        lines += ["", f"Range over the cases with noise: {min(ok):.2f} to {max(ok):.2f}."]
    for q in res.get("quality", []):
        lines += ["", f"Quality bake of the Cornell box, `quality = {q['quality']}` (seeds 1 and 2): stopped on "
                  f"{' and '.join(q['stop'])} after {' and '.join(f'{n:,}' for n in q['photons'])} photons in "
                  f"{' and '.join(f'{t:.1f}' for t in q['seconds'])} s, expected error "
                  f"{' and '.join(f'{e:.2%}' for e in q['expected'])}; measured noise {q['measured']:.2%}."]
    with open(os.path.join(out, "noise_check.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--photons", type=int, default=100_000)
    p.add_argument("--cornell-photons", default="100000,1000000")
    p.add_argument("--cases", default="")
    p.add_argument("--lightmap", action="store_true", default=True)
    p.add_argument("--no-lightmap", dest="lightmap", action="store_false")
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    p.add_argument("--quality", default="0.03", help="quality bakes of the Cornell box to run ('' for none)")
    a = p.parse_args()
    import detp_bake

    detp_bake.register()
    all_cases = cases()
    names = a.cases.split(",") if a.cases else list(all_cases)
    rows = []
    for name in names:
        counts = [int(float(x)) for x in a.cornell_photons.split(",")] if name == "cornell" else [a.photons]
        for n in counts:
            rows.append(measure(name, all_cases[name], n))
    if a.lightmap and "cornell" in names:
        rows.append(measure("cornell", all_cases["cornell"], a.photons, target="IMAGE_TEXTURES"))
    quality = [quality_run(all_cases["cornell"], float(x)) for x in a.quality.split(",") if x]
    res = {"quality": quality, "machine": machine(), "command": " ".join(["bench/noise_check.py"] + sys.argv[1:]), "rows": rows,
           "git": subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True).stdout.strip()}
    write(res, a.out)


if __name__ == "__main__":
    main()
