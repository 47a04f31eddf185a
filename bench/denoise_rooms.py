"""The denoisers on the rooms of the interiors corpus (issue 27's goal: at least 1.5x lower error than
undenoised at the same photons), each room baked by the extension at 1 M photons (its defaults: shadow rays,
QMC, 4 bounces) with and without denoising, against Cycles (two halves of different seeds, whose difference
gives the reference's own noise, taken out in quadrature: *corrected*).

    .venv/bin/python bench/denoise_rooms.py [--scenes sun_opening,window,...] [--what lightmaps,vertices]
        [--res 64] [--lm-ref-spp 256] [--v-ref-spp 1024] [--backend CPU] [--out bench/results/denoise_rooms]

- **lightmaps** (bench/denoise_room.py's setup: interiors.py's UV maps, res², the texels both renderers sample,
  RGB): undenoised (``OFF``), the texel filter (``TEXEL``: Denoise 'ON'), and the default (``OIDN``: half-spacing
  discs, then Blender's OIDN). Each mode is its own bake (OIDN's discs differ), seed 1.
- **vertices** (RGB per vertex, interiors.py's baked objects): undenoised and the mesh filter (the default for
  colour attributes) from one bake (the denoise stage's input and output), seeds 0 and 1; over all vertices
  and off contact lines (interiors.contact_masks).

Error: RMS of (value - ref) / mean(ref). The Cycles halves are cached in bench/cache/interiors/. Times are not
recorded (a shared machine). Writes OUT.json and OUT.md.
"""
import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import interiors as IN  # noqa: E402  (links the package, imports bpy)
import denoise_chart as DC  # noqa: E402
import scenes as S  # noqa: E402
import bpy  # noqa: E402

U = IN.U
CACHE = os.path.join(HERE, "cache", "interiors")
SEEDS = (101, 102)


def quad(e, n):
    return float(np.sqrt(max(e * e - n * n, 0.0)))


def lightmap_rows(scene, lm, res, ref_spp, photons, backend):
    halves = []
    for seed in SEEDS:
        h = []
        for o in lm:
            key = f"{scene}_{o.name}_{len(o.data.vertices)}v_lightmap{res}_{ref_spp // 2}spp_s{seed}.npz"
            (px,), _dt, _hit = IN.cached(os.path.join(CACHE, key), [res],
                                         lambda o=o, seed=seed: (lambda r: ([r[0]], r[1]))(
                                             IN.cycles_lightmap(o, res, ref_spp // 2, seed)))
            h.append(px)
        halves.append(h)
    masks = [IN.texel_mask(o, res) for o in lm]
    pick = lambda imgs: np.concatenate([im[m].ravel() for im, m in zip(imgs, masks)])  # noqa: E731
    a, b = pick(halves[0]), pick(halves[1])
    ref = (a + b) / 2
    ref_noise = float(np.sqrt(np.mean(((a - b) / 2) ** 2)) / ref.mean())
    rows = {}
    for mode in ("OFF", "ON", "OIDN"):
        imgs, _sec, expected, radius, _oidn_s = DC.bake_modes(lm, res, photons, mode, 1, backend, channel=None)
        d = pick(list(imgs))
        e = float(np.sqrt(np.mean((d - ref) ** 2)) / ref.mean())
        rows[{"ON": "TEXEL"}.get(mode, mode)] = {"error": e, "corrected": quad(e, ref_noise),
                                                 "expected_error": expected,
                                                 "mean_over_ref": float(d.mean() / ref.mean()),
                                                 "radius_median": radius}
    return {"maps": len(lm), "res": res, "ref_spp": ref_spp, "ref_noise": ref_noise, "rows": rows}


def vertex_rows(scene, objs, ref_spp, photons, backend, seeds=(0, 1)):
    from denoise_vertex import bake_captured
    from denoise_check import vertex_values
    from detp_bake.detp_addon import bake as B
    from detp_bake.operators.extract import extract_bake_mesh, extract_scene

    nv = [len(o.data.vertices) for o in objs]
    halves = []
    for seed in SEEDS:
        key = f"{scene}_vertices_{sum(nv)}v_{ref_spp // 2}spp_s{seed}.npz"
        vals, _dt, _hit = IN.cached(os.path.join(CACHE, key), nv,
                                    lambda seed=seed: IN.cycles_vertices(objs, ref_spp // 2, seed))
        halves.append(np.concatenate(vals))
    a, b = halves
    ref = (a + b) / 2
    mr = ref.mean()
    contact = np.concatenate(IN.contact_masks(objs))
    regions = {"all": np.ones(len(ref), bool), "off contact lines": ~contact}
    ref_noise = {k: float(np.sqrt(np.mean(((a - b) / 2)[m] ** 2)) / mr) for k, m in regions.items()}
    dg = bpy.context.evaluated_depsgraph_get()
    sc = extract_scene(dg)
    meshes = [extract_bake_mesh(o, dg) for o in objs]
    got = {"OFF": [], "MESH": []}
    for seed in seeds:
        s = B.BakeSettings(photons=photons, backend=backend, direct="shadow_rays", seed=seed,
                           max_bounces=bpy.context.scene.detp.max_bounces, sampler="qmc", denoise=True)
        rep, cap = bake_captured(sc, meshes, s)
        for mode, vals in (("OFF", cap["values"]), ("MESH", rep.values)):
            got[mode].append(np.concatenate([vertex_values(d, v, o) for d, v, o in zip(rep.discs, vals, objs)]))
    rows = {}
    for mode, runs in got.items():
        rows[mode] = {}
        for k, m in regions.items():
            e = [float(np.sqrt(np.mean((x[m] - ref[m]) ** 2)) / mr) for x in runs]
            noise = float(np.sqrt(np.mean((runs[0][m] - runs[1][m]) ** 2) / 2) / mr) if len(runs) > 1 else None
            rows[mode][k] = {"error": e, "corrected": [quad(x, ref_noise[k]) for x in e], "noise_two_seeds": noise,
                             "mean_over_ref": float(np.mean([x[m].mean() for x in runs]) / ref[m].mean())}
    return {"vertices": int(len(ref)), "contact_vertices": int(contact.sum()), "ref_spp": ref_spp,
            "ref_noise": ref_noise, "rows": rows}


def table(out):
    lines = ["# Denoising on the interiors corpus (issue 27)", "",
             f"`bench/denoise_rooms.py`: each room at {out['photons']:,} photons, the extension's defaults "
             f"({out['backend']} backend), against Cycles (two halves of seeds {SEEDS[0]} and {SEEDS[1]}, their "
             "noise taken out in quadrature). Error: RMS of (value - ref) / mean(ref), RGB. Ratio: undenoised "
             "over denoised (corrected figures). No times (a shared machine).", ""]
    if any("lightmaps" in r for r in out["rooms"].values()):
        lines += ["## Lightmaps", "",
                  "| room | maps | Cycles ref (its noise) | undenoised | texel filter | OIDN (the default) | "
                  "ratio OIDN | ratio texel filter |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, r in out["rooms"].items():
            if "lightmaps" not in r:
                continue
            L = r["lightmaps"]
            o, t, d = (L["rows"][k]["corrected"] for k in ("OFF", "TEXEL", "OIDN"))
            lines.append(f"| {name} | {L['maps']} × {L['res']}² | {L['ref_spp']} spp ({L['ref_noise']:.2%}) | "
                         f"{o:.2%} | {t:.2%} | {d:.2%} | **{o / d:.2f}×** | {o / t:.2f}× |")
        lines.append("")
    if any("vertices" in r for r in out["rooms"].values()):
        lines += ["## Vertices (the mesh filter; seeds 0 and 1, the mean of their errors)", "",
                  "| room | vertices (on contact lines) | Cycles ref (its noise) | undenoised | mesh filter | ratio | "
                  "off contact lines: undenoised | mesh filter | ratio | noise (two seeds): undenoised → filter |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, r in out["rooms"].items():
            if "vertices" not in r:
                continue
            V = r["vertices"]
            f = lambda mode, k: float(np.mean(V["rows"][mode][k]["corrected"]))  # noqa: E731
            o, m, oc, mc = f("OFF", "all"), f("MESH", "all"), f("OFF", "off contact lines"), \
                f("MESH", "off contact lines")
            lines.append(f"| {name} | {V['vertices']} ({V['contact_vertices']}) | {V['ref_spp']} spp "
                         f"({V['ref_noise']['all']:.2%}) | {o:.2%} | {m:.2%} | **{o / m:.2f}×** | {oc:.2%} | "
                         f"{mc:.2%} | {oc / mc:.2f}× | {V['rows']['OFF']['all']['noise_two_seeds']:.2%} → "
                         f"{V['rows']['MESH']['all']['noise_two_seeds']:.2%} |")
        lines.append("")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default=",".join(S.INTERIORS))
    ap.add_argument("--what", default="lightmaps,vertices")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--lm-ref-spp", type=int, default=256)
    ap.add_argument("--v-ref-spp", type=int, default=1024)
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--backend", default="CPU")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "denoise_rooms"))
    args = ap.parse_args()
    import detp_bake

    detp_bake.register()
    what = args.what.split(",")
    out = {"photons": args.photons, "backend": args.backend, "rooms": {}}
    if os.path.exists(args.out + ".json"):  # rooms run before are kept (a run per room is fine)
        with open(args.out + ".json") as f:
            out["rooms"] = json.load(f).get("rooms", {})
    for name in args.scenes.split(","):
        sc = S.INTERIORS[name]()
        r = out["rooms"].setdefault(name, {})
        if "lightmaps" in what:
            r["lightmaps"] = lightmap_rows(name, sc["lightmap"], args.res, args.lm_ref_spp, args.photons,
                                           args.backend)
            print(name, "lightmaps", json.dumps(r["lightmaps"]), flush=True)
        if "vertices" in what:
            sc = S.INTERIORS[name]()  # (a fresh scene: the lightmap bakes left images and settings behind)
            r["vertices"] = vertex_rows(name, sc["baked"], args.v_ref_spp, args.photons, args.backend)
            print(name, "vertices", json.dumps(r["vertices"]), flush=True)
        with open(args.out + ".json", "w") as f:
            json.dump(out, f, indent=1)
        with open(args.out + ".md", "w") as f:
            f.write(table(out))


if __name__ == "__main__":
    main()
