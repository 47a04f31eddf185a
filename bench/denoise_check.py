"""The mesh filter (detp_addon/denoise.py) on the demo Cornell box: error against the committed Cycles
reference, denoised and not, at the same photons, and the denoised bake's expected error against its noise
measured from two seeds.

    .venv/bin/python bench/denoise_check.py [--photons 1000000] [--strengths 0.5,1,1.5] [--seeds 0,1]
        [--bounces 4] [--out bench/results/denoise_check.json]

The engine is called directly (CPU backend, the extension's settings: shadow rays, QMC photons), once per
seed; the denoise stage is re-run on the same bake for each strength (its inputs captured), so every row of
one seed shares its photons. Error: RMS over vertices of (value - reference) / mean(reference), red channel
(bench/speed_accuracy.py's metric), against Cycles at 2048 spp with the same bounce limit (4: the default;
64: the 64-bounce reference). "interior": without the contact-line vertices (speed_accuracy.contact_mask).
Times are not recorded here (a shared machine).
"""
import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, contact_mask  # noqa: E402  (links the package, imports bpy)

_import_package()
import bpy  # noqa: E402,F401

import scenes as S  # noqa: E402


def vertex_values(ds, values, obj):
    """Per-vertex values (M_k, 3) -> (V, 3): a CORNER-domain object's corners averaged, as point_values does."""
    idx = ds.element_to_disc
    elem = np.where(idx[:, None] >= 0, values[np.maximum(idx, 0)], 0.0)
    if ds.domain == "POINT":
        return elem
    return S.corners_to_vertices(obj, elem)


def rel(vals, refs, masks=None):
    v, r = np.concatenate(vals), np.concatenate(refs)
    if masks is not None:
        m = np.concatenate(masks)
        v, r = v[m], r[m]
    return float(np.sqrt(np.mean((v - r) ** 2)) / np.mean(r))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--strengths", default="0.5,1,1.5")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--bounces", type=int, default=4)
    ap.add_argument("--out", default=None)
    ap.add_argument("--sampler", default="qmc")
    ap.add_argument("--radius-scale", type=float, default=0.0, help="BakeSettings.radius_scale (0: automatic)")
    ap.add_argument("--scene", default="cornell", help="cornell, or a room of scenes.INTERIORS (no reference: "
                                                       "noise only)")
    ap.add_argument("--k", type=float, default=None, help="the statistical edge test's k (default denoise.EDGE_K)")
    args = ap.parse_args()
    from detp_bake.detp_addon import bake as B
    from detp_bake.operators.extract import extract_bake_mesh, extract_scene

    if args.k is not None:
        from detp_bake.detp_addon import denoise as D

        D.mesh_filter.__kwdefaults__["k"] = args.k
        D.MeshPlan.filter.__defaults__ = (args.k,)  # (the bake's vertex targets: bake.mesh_plan's plans)
    tag = "" if args.bounces == 4 else f"_{args.bounces}bounces"
    if args.scene == "cornell":
        objs, _ = S.SCENES["cornell"]()
        z = np.load(os.path.join(HERE, "refs", f"cornell_cycles_2048spp{tag}.npz"))
        refs = [z[f"o{i}"] for i in range(len(objs))]
        masks = contact_mask(objs)
    else:
        sc = S.INTERIORS[args.scene]()
        objs, refs, masks = sc["baked"], None, None
    dg = bpy.context.evaluated_depsgraph_get()
    scene = extract_scene(dg)
    meshes = [extract_bake_mesh(o, dg) for o in objs]
    strengths = [float(x) for x in args.strengths.split(",")]
    seeds = [int(x) for x in args.seeds.split(",")]
    captured = {}
    real = B.stage_denoise

    def capture(*a):
        captured["args"] = a
        return real(*a)

    B.stage_denoise = capture
    runs = {}  # label -> list over seeds of (per-object vertex values, expected error, info)
    for seed in seeds:
        s = B.BakeSettings(photons=args.photons, backend="CPU", direct="shadow_rays", seed=seed,
                           max_bounces=args.bounces, sampler=args.sampler, radius_scale=args.radius_scale, denoise=True, denoise_strength=strengths[0])
        rep = B.bake(scene, meshes, s)
        a = list(captured["args"])
        plain_vals = a[7]
        runs.setdefault("off", []).append(([vertex_values(d, v, o)[:, 0] for d, v, o in zip(rep.discs, plain_vals,
                                                                                                objs)],
                                           rep.denoise["expected_relative_rmse_undenoised"], None))
        for st in strengths:
            s2 = B.BakeSettings(**{**s.__dict__, "denoise_strength": st})
            a[next(i for i, x in enumerate(a) if isinstance(x, B.BakeSettings))] = s2  # (by type: the stage grew arguments)
            vals, _noise, info, err = real(*a)
            runs.setdefault(f"strength {st:g}", []).append(
                ([vertex_values(d, v, o)[:, 0] for d, v, o in zip(rep.discs, vals, objs)], err, info))
        print(f"seed {seed} baked", flush=True)
    rows = []
    for label, rs in runs.items():
        if refs is None:  # no reference: a zero one makes the figures meaningless; the noise rows stand alone
            refs0 = [np.ones_like(v) for v in rs[0][0]]
        else:
            refs0 = refs
        errs = [rel(v, refs0) for v, _e, _i in rs] if refs is not None else [float("nan")]
        interior = [rel(v, refs0, masks) for v, _e, _i in rs] if masks is not None else [float("nan")]
        contact = [rel(v, refs0, [~m for m in masks]) for v, _e, _i in rs] if masks is not None else [float("nan")]
        per_obj = ({o.name: float(np.mean([rel([v[k]], [refs[k]]) for v, _e, _i in rs])) for k, o in enumerate(objs)}
                   if refs is not None else {})
        row = {"mode": label, "error_vs_cycles": errs, "error_interior": interior, "error_contact": contact,
               "error_per_object": per_obj,
               "expected_error": [e for _v, e, _i in rs]}
        if len(rs) >= 2:
            a, b = np.concatenate(rs[0][0]), np.concatenate(rs[1][0])
            from detp_bake.detp_addon.noise import two_seed_noise

            row["measured_noise_two_seeds"] = two_seed_noise(a, b)
            row["mean_vs_reference"] = (float(0.5 * (a.mean() + b.mean()) / np.concatenate(refs).mean() - 1)
                                        if refs is not None else float("nan"))
            row["mean"] = float(0.5 * (a.mean() + b.mean()))
        if rs[0][2] is not None:
            row["filter"] = rs[0][2]["objects"]
        rows.append(row)
        print(f"{label:14s} error {np.mean(errs):.4f} (interior {np.mean(interior):.4f}, contact "
              f"{np.mean(contact):.4f})  expected "
              f"{np.mean(row['expected_error']):.4f}  measured {row.get('measured_noise_two_seeds', float('nan')):.4f}"
              f"  mean {row.get('mean_vs_reference', float('nan')):+.4f}", flush=True)
        print("   ", "  ".join(f"{k} {v:.4f}" for k, v in per_obj.items()), flush=True)
    out = {"scene": args.scene, "photons": args.photons, "seeds": seeds,
           "bounces": args.bounces, "reference": f"Cycles 2048 spp{tag} (bench/refs)" if refs is not None else None,
           "backend": "CPU", "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
