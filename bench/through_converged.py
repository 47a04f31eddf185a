"""The through room (bench/user_scenes.py's ``through``) per vertex against a converged Cycles (issue 23's goal:
no vertex above 1.5x its converged value at 8 M photons).

    .venv/bin/python bench/through_converged.py [--objects column:32768,wall_x1:8192,wall_x0:8192]
        [--photons 8000000] [--own 32000000] [--cache DIR] [--out through_converged]

Cycles' DIFFUSE vertex bake (4 bounces) of each named object alone, at its spp twice (seeds 0 and 1): their mean
is the reference, half their difference its noise (per vertex, relative). Baking one object keeps Cycles' time
to the object's vertices (the column's 128 take ~50 s at 32,768 spp on this machine; the whole room at 512 spp
took 83 s), so the reference can be 64-128x the 512 spp user_scenes.md used. The extension at its defaults (all
the room's objects baked, as a user would) at ``--photons`` for seeds 0 and 1, and at ``--own`` (seed 0): its
own converged value. Per region (user_scenes.through_regions' rows and the column), the mean ratio and the worst
and lowest vertex ratio, against the reference and against the own value. ``--cache``: keep and reuse each bake's
values (JSON) there. Tables to bench/results/<out>.md and .json.
"""
import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import user_scenes as US  # noqa: E402  (imports bpy, this checkout first)
from speed_accuracy import machine  # noqa: E402

import bpy  # noqa: E402

U = US.U
MAX_REF_NOISE = 0.1  # per-vertex ratios only where the reference's own relative noise is under this


def cached(cache, name, make):
    path = cache and os.path.join(cache, name + ".json")
    if path and os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    t = time.perf_counter()
    out = make()
    out["_seconds"] = time.perf_counter() - t
    if path:
        with open(path, "w") as f:
            json.dump(out, f)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", default="column:32768,wall_x1:8192,wall_x0:8192")
    p.add_argument("--photons", type=int, default=8_000_000)
    p.add_argument("--own", type=int, default=32_000_000)
    p.add_argument("--cache", default=None)
    p.add_argument("--out", default="through_converged")
    a = p.parse_args()
    import detp_bake

    detp_bake.register()
    if a.cache:
        os.makedirs(a.cache, exist_ok=True)
    U.reset()
    o = US.through_room()
    names = list(o)
    objs = [o[k] for k in names]
    regions = US.through_regions(o)
    want = [x.split(":") for x in a.objects.split(",")]
    ref, ref_noise, spp_of = {}, {}, {}
    for k, spp in want:
        spp = int(spp)
        spp_of[k] = spp
        c = [np.array(cached(a.cache, f"cycles_{k}_{spp}_{seed}", lambda seed=seed: {
            "v": U.cycles_vertex_bake([o[k]], samples=spp, bounces=4, seed=seed)[0].mean(axis=1).tolist()})["v"])
             for seed in (0, 1)]
        ref[k] = 0.5 * (c[0] + c[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            ref_noise[k] = 0.5 * np.abs(c[0] - c[1]) / ref[k]

    def detp(photons, seed):
        def make():
            bpy.context.scene.detp.seed = seed
            got, note, secs = US.detp(objs, photons)
            if got is None:
                raise SystemExit(f"the bake failed: {note}")
            return {k: g.mean(axis=1).tolist() for k, g in zip(names, got)}
        return {k: np.array(v) for k, v in cached(a.cache, f"detp_{photons}_{seed}", make).items()
                if not k.startswith("_")}

    runs = {f"{a.photons:,} seed {s}": detp(a.photons, s) for s in (0, 1)}
    own = detp(a.own, 0) if a.own else None
    Z = U.world_vertices(o["column"])[:, 2]
    sel = dict(regions)
    sel["column: inside"] = ("column", (Z > 0) & (Z < 2.6))
    rows = []
    for label, (k, m) in sel.items():
        if k not in ref:
            continue
        m = np.asarray(m) & (ref[k] > 0)
        # Per vertex only where the reference is known to MAX_REF_NOISE (dim vertices, the floor behind the
        # walls at 3e-4 of the sun patch, read 30-100% noise in Cycles): their count is said.
        mw = m & (ref_noise[k] < MAX_REF_NOISE)
        for run, got in runs.items():
            q = got[k][mw] / ref[k][mw]
            row = {"region": label, "run": run, "vertices": int(m.sum()), "per_vertex": int(mw.sum()),
                   "ref_spp": f"2 x {spp_of[k]:,}", "ref_noise_rms": float(np.sqrt(np.mean(ref_noise[k][m] ** 2))),
                   "mean_ratio": float(got[k][m].mean() / ref[k][m].mean()),
                   "worst": float(q.max()) if len(q) else float("nan"),
                   "lowest": float(q.min()) if len(q) else float("nan"),
                   "rms": float(np.sqrt(np.mean((q - 1) ** 2))) if len(q) else float("nan")}
            if own is not None:
                mo = mw & (own[k] > 0)
                qo = got[k][mo] / own[k][mo]
                row.update(own_worst=float(qo.max()) if len(qo) else float("nan"),
                           own_mean_ratio=float(own[k][m].mean() / ref[k][m].mean()))
            rows.append(row)
    out = os.path.join(HERE, "results")
    with open(os.path.join(out, a.out + ".json"), "w") as f:
        json.dump({"machine": machine(), "objects": a.objects, "photons": a.photons, "own": a.own, "rows": rows},
                  f, indent=1)
    lines = [f"# The through room per vertex against a converged Cycles ({a.photons:,} photons, the defaults)", "",
             f"Made by `bench/through_converged.py --objects {a.objects}`. Machine: {machine()}. Cycles' DIFFUSE "
             "vertex bake (4 bounces) of each object alone, twice (seeds 0 and 1): the reference is their mean, "
             "its noise half their difference (relative RMS over the region). 'own' is this bake at "
             f"{a.own:,} photons (seed 0), its own converged value. The per-vertex columns (worst, lowest, RMS, worst "
             f"over own) take only the vertices whose reference noise is under {100 * MAX_REF_NOISE:.0f}% (their count "
             "in brackets).", "",
             "| region | run | vertices (per vertex) | reference | its noise (RMS) | mean / reference | "
             "worst vertex / reference | lowest | RMS | own mean / reference | worst vertex / own |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['region']} | {r['run']} | {r['vertices']} ({r['per_vertex']}) | Cycles {r['ref_spp']} spp | "
                     f"{100 * r['ref_noise_rms']:.1f}% | {r['mean_ratio']:.3f} | {r['worst']:.3f} | "
                     f"{r['lowest']:.3f} | {100 * r['rms']:.1f}% | {r.get('own_mean_ratio', float('nan')):.3f} | "
                     f"{r.get('own_worst', float('nan')):.3f} |")
    with open(os.path.join(out, a.out + ".md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
