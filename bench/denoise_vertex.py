"""What the Cornell vertex bake's error is made of, denoised and not (issue 27's vertex goal: at most 1.4%
against Cycles at 4096 spp, 64 bounces): the demo Cornell box baked at the extension's defaults (CPU backend,
shadow rays, QMC, 1 M photons) at 64 bounces with two seeds, and at more photons (8 M) with the same discs
(the radius scale the 1 M bake takes), against the 4096-spp reference (bench/cornell_ref4096.py: two 2048-spp
halves, whose difference gives its own noise).

    .venv/bin/python bench/denoise_vertex.py [--photons 1000000] [--big 8000000] [--seeds 0,1] [--big-seeds 0]
        [--out bench/results/denoise_vertex.json] [--keep /tmp/dv]

Error: RMS over vertices of (value - reference) / mean(reference), red channel (bench/speed_accuracy.py's
metric). Split, per region (all vertices, the contact lines and box edges of speed_accuracy.contact_mask, the
rest), into
- noise: the seeds' difference, sqrt(mean((a - b)^2) / 2);
- bias: what the two seeds' mean leaves against the reference once its noise (noise^2 / 2) and the
  reference's own are taken out; and the same from the 8 M bake (its noise from the 1 M seeds' over 8, or from
  its own seeds when there are two).
``--keep DIR``: the denoise stage's inputs of each bake pickled there, so filter variants can be rerun on the
same photons (``rerun``). Times are not recorded (a shared machine).
"""
import argparse
import inspect
import json
import os
import pickle
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, contact_mask  # noqa: E402  (links the package, imports bpy)

_import_package()
import bpy  # noqa: E402,F401

import scenes as S  # noqa: E402
import cornell_ref4096 as R4  # noqa: E402
from denoise_check import vertex_values  # noqa: E402


def bake_captured(scene, meshes, settings):
    """The bake, and the denoise stage's arguments (by name) as it was called."""
    from detp_bake.detp_addon import bake as B

    real, got = B.stage_denoise, {}
    sig = inspect.signature(real)

    def capture(*a, **k):
        got.update(sig.bind(*a, **k).arguments)
        return real(*a, **k)

    B.stage_denoise = capture
    try:
        rep = B.bake(scene, meshes, settings)
    finally:
        B.stage_denoise = real
    return rep, got


def rerun(args, **settings):
    """stage_denoise on captured arguments with some settings changed: (values per target, info)."""
    from detp_bake.detp_addon import bake as B

    a = dict(args)
    a["settings"] = B.BakeSettings(**{**a["settings"].__dict__, **settings})
    a["log"] = lambda *_: None
    vals, _noise, info, _err = B.stage_denoise(**a)
    return vals, info


def red(discs, vals, objs):
    return [vertex_values(d, v, o)[:, 0] for d, v, o in zip(discs, vals, objs)]


def rms(x):
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def regions(objs, masks, clipped):
    """name -> (V,) bool over all vertices: all, speed_accuracy's contact lines and the rest, the vertices of a
    clipped disc (a wall within its radius) and the rest, each object."""
    n = [len(m) for m in masks]
    allm = np.ones(sum(n), bool)
    c, k = np.concatenate(masks), np.concatenate(clipped)
    out = {"all": allm, "contact": ~c, "interior": c, "clipped": k, "unclipped": ~k}
    ends = np.cumsum(n)
    for o, e, nn in zip(objs, ends, n):
        m = np.zeros(sum(n), bool)
        m[e - nn:e] = True
        out[o.name] = m
    return out


def decompose(runs, big, ref, ref_half, regs, big_factor):
    """Per region: error (mean over seeds), noise, bias (from the seeds' mean, and from the big bake)."""
    r = np.concatenate(ref)
    mr = r.mean()
    out = {}
    for region, m in regs.items():
        x = [np.concatenate(v)[m] for v in runs]
        rr, nref = r[m], rms(np.concatenate(ref_half)[m]) / mr
        e = [rms(v - rr) / mr for v in x]
        row = {"vertices": int(m.sum()), "error": e, "reference_noise": nref}
        if len(x) >= 2:
            noise = rms(x[0] - x[1]) / np.sqrt(2) / mr
            mean_err = rms(0.5 * (x[0] + x[1]) - rr) / mr
            row["noise"] = noise
            row["bias"] = float(np.sqrt(max(mean_err ** 2 - noise ** 2 / 2 - nref ** 2, 0.0)))
        if big:
            xb = [np.concatenate(v)[m] for v in big]
            eb = [rms(v - rr) / mr for v in xb]
            row["big_error"] = eb
            if len(xb) >= 2:
                nb = rms(xb[0] - xb[1]) / np.sqrt(2) / mr
            else:
                nb = row.get("noise", float("nan")) / np.sqrt(big_factor)
            row["big_noise"] = nb
            row["big_bias"] = float(np.sqrt(max(np.mean(np.square(eb)) - nb ** 2 - nref ** 2, 0.0)))
        out[region] = row
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--big", type=int, default=8_000_000, help="the converged bake's photons (0: none)")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--big-seeds", default="0")
    ap.add_argument("--bounces", type=int, default=64)
    ap.add_argument("--out", default=None)
    ap.add_argument("--keep", default=None, help="pickle the denoise stage's inputs of each bake here")
    ap.add_argument("--radius-scale", type=float, default=0.0, help="the 1 M bakes' (0: automatic)")
    ap.add_argument("--analyse", action="store_true", help="no bakes: the values kept in --keep")
    args = ap.parse_args()
    from detp_bake.detp_addon import bake as B
    from detp_bake.operators.extract import extract_bake_mesh, extract_scene

    objs, _ = S.cornell()
    ref, ref_half = R4.reference(len(objs))
    masks = contact_mask(objs)
    dg = bpy.context.evaluated_depsgraph_get()
    scene = extract_scene(dg)
    meshes = [extract_bake_mesh(o, dg) for o in objs]
    scale = args.radius_scale or B.auto_radius_scale(args.photons)
    plan = [("small", int(s), args.photons, args.radius_scale) for s in args.seeds.split(",")]
    if args.big:
        plan += [("big", int(s), args.big, scale) for s in args.big_seeds.split(",") if s != ""]
    got = {"small": {"off": [], "on": []}, "big": {"off": [], "on": []}}
    clipped = None
    for kind, seed, photons, rs in ([] if args.analyse else plan):
        s = B.BakeSettings(photons=photons, backend="CPU", direct="shadow_rays", seed=seed,
                           max_bounces=args.bounces, sampler="qmc", radius_scale=rs, denoise=True)
        rep, a = bake_captured(scene, meshes, s)
        got[kind]["off"].append(red(rep.discs, a["values"], objs))
        got[kind]["on"].append(red(rep.discs, rep.values, objs))
        if clipped is None and kind == "small":
            from detp_bake.detp_addon.bake import target_slices

            cl = (a["targets"].clip[..., 3] < 1e29).any(axis=1).astype(float)
            clipped = [vertex_values(d, np.repeat(cl[sl, None], 3, axis=1), o)[:, 0] > 0
                       for d, sl, o in zip(rep.discs, target_slices(rep.discs), objs)]
        if args.keep:
            os.makedirs(args.keep, exist_ok=True)
            a = {k: v for k, v in a.items() if k != "log"}
            with open(os.path.join(args.keep, f"{kind}_{photons}_s{seed}.pkl"), "wb") as f:
                pickle.dump(a, f)
        print(f"{kind} seed {seed} ({photons:,} photons, radius scale {rep.radius_scale:.3f}) baked: denoise "
              f"{rep.denoise.get('mode')}, expected {rep.denoise.get('expected_relative_rmse_undenoised'):.4f} -> "
              f"{rep.denoise.get('expected_relative_rmse')}", flush=True)
    if args.keep:
        path = os.path.join(args.keep, "vertex_values.pkl")
        if args.analyse:
            with open(path, "rb") as f:
                got, clipped = pickle.load(f)
        else:
            with open(path, "wb") as f:
                pickle.dump((got, clipped), f)
    regs = regions(objs, masks, clipped)
    res = {}
    for mode in ("off", "on"):
        res[mode] = decompose(got["small"][mode], got["big"][mode], ref, ref_half, regs, args.big / args.photons
                              if args.big else 1.0)
        for region, row in res[mode].items():
            print(f"{mode:3s} {region:10s} ({row['vertices']:5d}) error {np.mean(row['error']):.4f} noise {row.get('noise', np.nan):.4f} "
                  f"bias {row.get('bias', np.nan):.4f} | big error {np.mean(row.get('big_error', [np.nan])):.4f} "
                  f"big bias {row.get('big_bias', np.nan):.4f} (ref noise {row['reference_noise']:.4f})",
                  flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"scene": "cornell (demo)", "photons": args.photons, "big": args.big, "seeds": args.seeds,
                       "big_seeds": args.big_seeds, "bounces": args.bounces, "radius_scale_big": scale,
                       "reference": "Cycles 4096 spp, 64 bounces (two 2048-spp halves, bench/cornell_ref4096.py)",
                       "backend": "CPU", "results": res}, f, indent=1)


if __name__ == "__main__":
    main()
