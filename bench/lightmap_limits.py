"""The default lightmap bake that segfaulted (issue 13), on arrays: five-wall open Cornell box (2 m walls, 100 W
point light of radius 0 at 1.5 m, white 0.8 with red and green side walls), one RES x RES lightmap per wall,
shadow rays for the direct light, the radius floor of a real bake (texels.noise_floor_radius).

    python bench/lightmap_limits.py [--res 512] [--photons 1e6] [--backend GPU] [--limits max_ssbo_bytes=...]

Prints the stages' times and the compute mode's pages, and writes a JSON line to --out if given.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from detp_bake.detp_addon.bake import BakeSettings, bake  # noqa: E402
from test_gpu_limits import box_lightmap  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--photons", type=float, default=1e6)
    ap.add_argument("--backend", default="GPU")
    ap.add_argument("--mode", default=None, help="GPU mode (default: auto)")
    ap.add_argument("--limits", default="", help="GPU limit overrides, name=value,...")
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    photons = int(a.photons)
    scene, meshes = box_lightmap(a.res, photons)
    T = {}
    opts = {"timings": T}
    if a.mode:
        opts["mode"] = a.mode
    if a.limits:
        opts["limits"] = a.limits
    s = BakeSettings(photons=photons, backend=a.backend, direct="shadow_rays", gpu_options=opts)
    t = time.perf_counter()
    rep = bake(scene, meshes, s, log=lambda m: print(m, flush=True))
    total = time.perf_counter() - t
    row = {"res": a.res, "photons": photons, "discs": int(sum(len(m) for m in meshes)), "backend": rep.backend,
           "renderer": rep.renderer, "total_s": round(total, 2),
           "stages_s": {k: round(v, 2) for k, v in rep.timings.items()},
           "gpu": {k: (round(v, 2) if isinstance(v, float) else v) for k, v in T.items()},
           "expected_error": round(float(rep.expected_error), 4), "warnings": rep.warnings,
           "values_sum": float(np.concatenate(rep.values).sum())}
    print(json.dumps(row))
    if a.out:
        with open(a.out, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
