"""The texel filter (detp_addon/denoise.py, texel_filter) on bench/lightmap_error.py's five-wall box: the
lightmaps' noise denoised and not, at the same photons, and the denoised bake's expected error against the noise
measured from two seeds. Optionally against a Cycles reference (``--ref-spp``, cached in bench/cache/ as
lightmap_error.py caches it; none is committed).

    .venv/bin/python bench/denoise_lightmap.py [--res 128] [--backend CPU] [--ref-spp 0] [--out FILE]

Noise: RMS over texels of (seed 1 - seed 2) / sqrt 2 over the mean (red channel). "shift": the denoised bakes'
mean over the undenoised bakes' (the filter's bias, averaged). Times are recorded but a shared machine's, not
claims.
"""
import argparse
import json
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import lightmap_error as LE  # noqa: E402  (links the package, imports bpy)
import bpy  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--backend", default="CPU")
    ap.add_argument("--ref-spp", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import detp_bake

    detp_bake.register()
    objs = LE.build_box()
    out = tempfile.mkdtemp(prefix="detp_denoise_lm_")
    ref = None
    if args.ref_spp:
        a, b, _s, _hit = LE.cached_reference(objs, args.res, args.ref_spp, os.path.join(HERE, "cache"))
        ref = (a + b) / 2
        # The reference's own noise, RMS((a - b) / 2) over its mean: taken out of each error in quadrature.
        ref_noise = float(np.sqrt(np.mean(((a - b) / 2) ** 2)) / ref.mean())
    rows = {}
    for mode in ("OFF", "ON"):
        bpy.context.scene.detp.denoise = mode
        runs = [LE.detp(objs, args.res, seed, out, backend=args.backend) for seed in (1, 2)]
        d1, d2 = runs[0][0], runs[1][0]
        m = 0.5 * (d1.mean() + d2.mean())
        info = runs[0][2]
        row = {"noise_two_seeds": float(np.sqrt(np.mean((d1 - d2) ** 2) / 2) / m), "mean": float(m),
               "expected_error": [r[2].get("expected_relative_rmse") for r in runs],
               "denoise": info.get("denoise"), "timings_s (shared machine, not a claim)": info.get("timings_s")}
        if ref is not None:
            row["error_vs_cycles"] = [LE.rrmse(d, ref) for d in (d1, d2)]
            row["error_vs_cycles_reference_noise_removed"] = [
                float(np.sqrt(max(e * e - ref_noise * ref_noise, 0.0))) for e in row["error_vs_cycles"]]
        rows[mode] = row
        print(mode, {k: v for k, v in row.items() if k != "denoise"}, flush=True)
    rows["ON"]["shift"] = rows["ON"]["mean"] / rows["OFF"]["mean"] - 1
    print("noise ratio", rows["OFF"]["noise_two_seeds"] / rows["ON"]["noise_two_seeds"], "shift", rows["ON"]["shift"])
    if args.out:
        doc = {"scene": "lightmap_error.py's five-wall box", "res": args.res, "backend": args.backend,
               "photons": 1_000_000, "rows": rows}
        if ref is not None:
            doc["reference"] = (f"Cycles {args.ref_spp} spp (two {args.ref_spp // 2}-spp bakes, seeds 101 and 102; "
                                "bench/lightmap_error.py cached_reference), 4 bounces")
            doc["reference_noise"] = ref_noise
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
