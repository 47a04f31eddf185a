"""The end-point gather's cell size (crossings.GATHER_CELL) side by side in one process (issue 13).

    .venv/bin/python bench/gather_cell.py [--res 256] [--cells 0.75,0.5,0.35] [--photons 1e6]

The five-wall box of bench/lightmap_limits.py, GPU backend: per cell size the whole bake's time, the gather's
candidate pairs, its GPU / numpy prep / grid seconds, and the largest difference from the first row's bake
(relative to the largest texel). The cell size only changes which pairs are tested, not the predicate.
Appends one JSON line to bench/results/gather_cell.json.
"""
import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

import numpy as np  # noqa: E402

from speed_accuracy import _import_package  # noqa: E402

_import_package()


def load():
    return os.getloadavg()[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--cells", default="0.75,0.5,0.35")
    ap.add_argument("--photons", type=float, default=1e6)
    a = ap.parse_args()
    import copy

    from detp_bake.detp_addon import crossings as X
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from test_gpu_limits import box_lightmap

    photons = int(a.photons)
    scene, meshes = box_lightmap(a.res, photons)
    rows, ref = [], None
    for cell in [float(x) for x in a.cells.split(",")]:
        X.GATHER_CELL = cell
        X._CACHE.clear()
        T = {}
        s = BakeSettings(photons=photons, backend="GPU", direct="shadow_rays", gpu_options={"timings": T})
        l0 = load()
        t = time.perf_counter()
        rep = bake(scene, copy.deepcopy(meshes), s)
        total = time.perf_counter() - t
        v = np.concatenate(rep.values)
        if ref is None:
            ref = v
        row = {"res": a.res, "cell": cell, "total_s": round(total, 2),
               "estimate_s": round(float(rep.timings.get("estimate", float("nan"))), 2),
               "gather_pairs": T.get("gather_pairs"), "gather_gpu_s": round(T.get("gather_gpu_s", 0.0), 2),
               "gather_prep_s": round(T.get("gather_prep_s", 0.0), 2),
               "gather_grid_s": round(T.get("gather_grid_s", 0.0), 2),
               "max_diff_rel": float(np.abs(v - ref).max() / np.abs(ref).max()), "load": [l0, load()]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "gather_cell.json"), "a") as f:
        f.write(json.dumps({"rows": rows}) + "\n")


if __name__ == "__main__":
    main()
