"""The denoisers on a room of the interiors corpus (issue 27): its lightmaps (bench/interiors.py's UV maps and
texel mask) baked by the extension at 1 M photons, undenoised, with the texel filter, and with Denoise 'OIDN'
(discs of half the texel spacing, then Blender's OIDN: operators/oidn.py), against a Cycles lightmap of 1024 spp (two halves of 512 spp, seeds
101 and 102, cached in bench/cache/interiors/), whose own noise is taken out in quadrature (*corrected*).

    .venv/bin/python bench/denoise_room.py [--scene window] [--res 64] [--ref-spp 1024] [--backend CPU]
        [--out bench/results/denoise_room.json]

Error: RMS over the texels both renderers sample (interiors.texel_mask) and RGB of (value - ref) / mean(ref).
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="window")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--backend", default="CPU")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "denoise_room.json"))
    args = ap.parse_args()
    import detp_bake

    detp_bake.register()
    sc = S.INTERIORS[args.scene]()
    lm = sc["lightmap"]
    cache = os.path.join(HERE, "cache", "interiors")
    halves = []
    for seed in (101, 102):
        h = []
        for o in lm:
            key = f"{args.scene}_{o.name}_{len(o.data.vertices)}v_lightmap{args.res}_{args.ref_spp // 2}spp_s{seed}.npz"
            (px,), dt, hit = IN.cached(os.path.join(cache, key), [args.res],
                                       lambda o=o, seed=seed: (lambda r: ([r[0]], r[1]))(
                                           IN.cycles_lightmap(o, args.res, args.ref_spp // 2, seed)))
            h.append(px)
        halves.append(h)
    masks = [IN.texel_mask(o, args.res) for o in lm]
    pick = lambda imgs: np.concatenate([im[m].ravel() for im, m in zip(imgs, masks)])  # noqa: E731
    a, b = pick(halves[0]), pick(halves[1])
    ref = (a + b) / 2
    ref_noise = float(np.sqrt(np.mean(((a - b) / 2) ** 2)) / ref.mean())
    print(f"{args.scene}: {len(lm)} lightmaps {args.res}², reference {args.ref_spp} spp, own noise {ref_noise:.4f}",
          flush=True)
    rows = {}
    for mode in ("OFF", "ON", "OIDN"):
        # the extension's defaults; the UV map and margin as interiors.py bakes them
        imgs, sec, expected, radius, oidn_s = DC.bake_modes(lm, args.res, args.photons, mode, 1, args.backend,
                                                            channel=None)
        d = pick(list(imgs))
        e = float(np.sqrt(np.mean((d - ref) ** 2)) / ref.mean())
        rows[{"ON": "TEXEL"}.get(mode, mode)] = {
            "error": e, "corrected": float(np.sqrt(max(e * e - ref_noise ** 2, 0.0))),
            "seconds (shared machine)": round(sec, 2), "oidn_s": oidn_s, "expected_error": expected,
            "mean_over_ref": float(d.mean() / ref.mean()), "radius_median": radius}
        print(mode, rows[{"ON": "TEXEL"}.get(mode, mode)], flush=True)
    with open(args.out, "w") as f:
        json.dump({"scene": args.scene, "res": args.res, "lightmaps": [o.name for o in lm], "ref_spp": args.ref_spp,
                   "ref_noise": ref_noise, "photons": args.photons, "backend": args.backend, "rows": rows}, f,
                  indent=1)


if __name__ == "__main__":
    main()
