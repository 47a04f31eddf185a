"""Where the Cornell vertex bake's edge bias lives (issue 27): the rows of the back wall and the ceiling next to
the edge they share, Cycles' indirect light alone (pass INDIRECT) beside its total, against this bake's two
parts (the photons' part, which is the indirect light, and the shadow rays' direct part) before the denoiser.

    .venv/bin/python bench/cornell_edge_rows.py [--spp 2048] [--photons 1000000] [--out bench/results/cornell_edge_rows]

- Cycles: the demo box at 64 bounces, DIFFUSE with pass INDIRECT on BackWall and Ceiling only (cached in
  bench/cache/), beside bench/refs' 4096-spp total (cornell_ref4096.reference): their difference is the direct
  light.
- detp: the extension's defaults (CPU backend, shadow rays, QMC) at 64 bounces, seeds 0 and 1 (their mean), the
  denoise stage's input split as the stage splits it (bake.stage_denoise: the photons' part and the direct part),
  recentred, undenoised.
- Rows: the vertices at each distance from the shared edge (y = 1 on the ceiling, z = 2 on the back wall),
  the middle 70% along it (away from the side walls' corners), means. The values are E / pi (Cycles' DIFFUSE).
Writes OUT.md and OUT.json. No times.
"""
import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package  # noqa: E402  (links the package, imports bpy)

_import_package()
import bpy  # noqa: E402

import scenes as S  # noqa: E402
import cornell_ref4096 as R4  # noqa: E402
from denoise_check import vertex_values  # noqa: E402
from denoise_vertex import bake_captured  # noqa: E402

CACHE = os.path.join(HERE, "cache")
EDGES = {"BackWall": (2, 2.0), "Ceiling": (1, 1.0)}  # (axis, coordinate) of the edge the two share


def cycles_indirect(objs, names, spp):
    path = os.path.join(CACHE, f"cornell_indirect_{'_'.join(names)}_{spp}spp_64bounces.npz")
    if os.path.exists(path):
        z = np.load(path)
        return {n: z[n] for n in names}
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = spp
    sc.cycles.use_adaptive_sampling = False
    sc.cycles.use_denoising = False
    sc.cycles.seed = 7
    sc.cycles.diffuse_bounces = sc.cycles.max_bounces = 64
    sc.render.bake.target = "VERTEX_COLORS"
    sel = [o for o in objs if o.name in names]
    for ob in sel:
        ca = ob.data.color_attributes
        if ca.get("Indirect") is None:
            ca.new("Indirect", "FLOAT_COLOR", "POINT")
        ca.active_color = ca["Indirect"]
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in sel)
    vl.objects.active = sel[0]
    bpy.ops.object.bake(type="DIFFUSE", pass_filter={"INDIRECT"}, target="VERTEX_COLORS")
    out = {o.name: S.point_values(o, "Indirect")[:, 0] for o in sel}
    os.makedirs(CACHE, exist_ok=True)
    np.savez_compressed(path, **out)
    return out


def detp_parts(objs, photons, seed):
    """{object: (photons' part, direct part)} per vertex, red, E / pi, recentred and undenoised."""
    from detp_bake.detp_addon import bake as B
    from detp_bake.operators.extract import extract_bake_mesh, extract_scene

    dg = bpy.context.evaluated_depsgraph_get()
    scene = extract_scene(dg)
    meshes = [extract_bake_mesh(o, dg) for o in objs]
    s = B.BakeSettings(photons=photons, backend="CPU", direct="shadow_rays", seed=seed, max_bounces=64,
                       sampler="qmc", denoise=True)
    rep, a = bake_captured(scene, meshes, s)
    fluxes, _ = a["parts"]
    area, direct, unc = a["area"], a["direct"], a.get("uncovered")
    out = {}
    for m, (ds, sl) in enumerate(zip(rep.discs, B.target_slices(rep.discs))):
        u = 1.0 if unc is None else unc[sl][:, None]
        A = np.maximum(area[sl], 1e-300)[:, None]
        Ed = direct.flux[sl] * u / A
        E = fluxes[m] / A
        out[ds.name] = (vertex_values(ds, (E - Ed) / np.pi, objs[m])[:, 0],
                        vertex_values(ds, Ed / np.pi, objs[m])[:, 0])
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spp", type=int, default=2048)
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--rows", type=int, default=6)
    ap.add_argument("--dump", default=None, help="also save every row (npz) here")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "cornell_edge_rows"))
    a = ap.parse_args()
    import detp_bake

    detp_bake.register()
    objs, _ = S.cornell()
    names = [o.name for o in objs]
    ref, _half = R4.reference(len(objs))
    runs = [detp_parts(objs, a.photons, seed) for seed in (0, 1)]
    ind = cycles_indirect(objs, list(EDGES), a.spp)
    res = {"spp": a.spp, "photons": a.photons, "objects": {}}
    dump = {}
    lines = ["# The Cornell box's rows at the back wall's edge with the ceiling (issue 27)", "",
             f"`bench/cornell_edge_rows.py`: 64 bounces; Cycles' indirect light (pass INDIRECT, {a.spp} spp) "
             "beside its 4096-spp total; this bake's photons' part (the indirect light) and shadow rays' part, "
             f"recentred, undenoised, {a.photons:,} photons, seeds 0 and 1 averaged (CPU backend, defaults). "
             "E / pi, red, mean over each row's middle 70%.", ""]
    for n, (axis, at) in EDGES.items():
        k = names.index(n)
        P = S.world_vertices(objs[k])
        other = [x for x in range(3) if x != axis and np.ptp(P[:, x]) > 1e-6][0]
        lo, hi = P[:, other].min(), P[:, other].max()
        mid = (P[:, other] > lo + 0.15 * (hi - lo)) & (P[:, other] < hi - 0.15 * (hi - lo))
        d = np.round(np.abs(P[:, axis] - at), 4)
        dp = np.mean([r[n][0] for r in runs], axis=0)
        dd = np.mean([r[n][1] for r in runs], axis=0)
        rows = []
        lines += [f"## {n} (edge at {'xyz'[axis]} = {at})", "",
                  "| distance (m) | Cycles total | Cycles indirect | Cycles direct | detp indirect | "
                  "over Cycles' | detp direct | over Cycles' |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for x in np.unique(d)[:a.rows]:
            m = (d == x) & mid
            t, i, p, q = (float(v[m].mean()) for v in (ref[k], ind[n], dp, dd))
            rows.append({"distance": float(x), "cycles_total": t, "cycles_indirect": i, "detp_indirect": p,
                         "detp_direct": q, "vertices": int(m.sum())})
            cd = t - i
            lines.append(f"| {x:.3f} | {t:.3f} | {i:.3f} | {cd:.3f} | {p:.3f} | {p / i:.3f} | {q:.3f} | "
                         + (f"{q / cd:.3f}" if cd > 0.02 else "-") + " |")
        lines.append("")
        res["objects"][n] = rows
        if a.dump:
            xs = np.unique(d)
            dump[n] = np.array([[x] + [float(v[(d == x) & mid].mean()) for v in (ref[k], ind[n], dp, dd)]
                                for x in xs])
    if a.dump:
        np.savez(a.dump, **dump)
    with open(a.out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
