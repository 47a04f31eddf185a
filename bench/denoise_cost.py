"""The vertex denoiser's CPU cost (issue 26: the small Cornell bake's fixed cost), and a check that a change to
it computes the same filter: ``mesh_filter`` over every call one bake's ``stage_denoise`` makes, and the stage
itself, on the stage's inputs kept by ``bench/denoise_vertex.py --keep DIR`` (e.g. ``--photons 15000 --big 0
--seeds 0 --bounces 64``: the demo box, 7,857 vertices, 13 mesh_filter calls).

    .venv/bin/python bench/denoise_cost.py DIR/small_15000_s0.pkl [--other OLD/denoise.py] [--reps 7]

Prints a hash of the filters (rows, cols, weights, stats of every call) and of the stage's values and noise,
and CPU seconds (time.process_time: the machine may be shared), the median of --reps repetitions. ``--other``:
another version of detp_addon/denoise.py (say ``git show main:detp_addon/denoise.py > /tmp/old.py``), loaded
beside the package's and timed alternately with it, its hashes printed too.
"""
import argparse
import hashlib
import importlib.util
import pickle
import sys
import time

import numpy as np

import detp_bake.detp_addon.denoise as pkg
from detp_bake.detp_addon import bake as B


def load_other(path):
    spec = importlib.util.spec_from_file_location("detp_bake.detp_addon._denoise_other", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def capture(args):
    """The mesh_filter calls stage_denoise makes on these inputs: [(args, kwargs)]."""
    calls, real = [], pkg.mesh_filter

    def cap(*x, **k):
        calls.append((x, k))
        return real(*x, **k)

    pkg.mesh_filter = cap
    try:
        B.stage_denoise(**args)
    finally:
        pkg.mesh_filter = real
    return calls


def filters_hash(mod, calls):
    h = hashlib.sha256()
    for x, k in calls:
        F = mod.mesh_filter(*x, **k)
        for a in (F.rows, F.cols, F.weights):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(repr(F.stats).encode())
    return h.hexdigest()[:16]


def stage(mod, args):
    """(CPU seconds, hash of values and noise) of stage_denoise with mod's mesh_filter."""
    real = pkg.mesh_filter
    pkg.mesh_filter = mod.mesh_filter
    try:
        t = time.process_time()
        vals, noise, _info, _err = B.stage_denoise(**args)
        dt = time.process_time() - t
    finally:
        pkg.mesh_filter = real
    h = hashlib.sha256()
    for v in list(vals) + list(noise):
        h.update(np.ascontiguousarray(v).tobytes())
    return dt, h.hexdigest()[:16]


def filters_time(mod, calls):
    t = time.process_time()
    for x, k in calls:
        mod.mesh_filter(*x, **k)
    return time.process_time() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("inputs", help="a stage_denoise pickle of denoise_vertex.py --keep")
    ap.add_argument("--other", default=None, help="another denoise.py to compare with")
    ap.add_argument("--reps", type=int, default=7)
    a = ap.parse_args()
    with open(a.inputs, "rb") as f:
        args = pickle.load(f)
    args["log"] = lambda *_: None
    calls = capture(args)
    mods = {"package": pkg}
    if a.other:
        mods["other"] = load_other(a.other)
    print(f"{len(calls)} mesh_filter calls, {sum(len(c[0][0]) for c in calls)} elements")
    for name, mod in mods.items():
        print(f"{name}: filters hash {filters_hash(mod, calls)}, stage values+noise hash {stage(mod, args)[1]}")
    times = {f"{n} {w}": [] for n in mods for w in ("mesh_filter", "stage_denoise")}
    for _ in range(a.reps):
        for name, mod in mods.items():
            times[f"{name} mesh_filter"].append(filters_time(mod, calls))
            times[f"{name} stage_denoise"].append(stage(mod, args)[0])
    for k, v in times.items():
        print(f"{k}: median {np.median(v):.3f} s CPU ({' '.join(f'{x:.3f}' for x in v)})")


if __name__ == "__main__":
    main()
