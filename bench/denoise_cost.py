"""The vertex denoiser's CPU cost (issue 26: the small Cornell bake's fixed cost), and a check that a change to
it computes the same filter: ``mesh_filter`` over every call one bake's ``stage_denoise`` makes (from scratch:
a first bake's), and the stage itself (the package's with its plans kept: a re-bake's, bake.mesh_plan), on the stage's inputs kept by ``bench/denoise_vertex.py --keep DIR`` (e.g. ``--photons 15000 --big 0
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
import os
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


class _Calls:
    """bake.mesh_plan stood in for: each vertex target's plan, whose filter calls are recorded as the
    mesh_filter calls they are (values, sigma, edges, positions, normals, radii, **kw), and made by ``mod``'s
    mesh_filter (a module without MeshPlan, such as an earlier denoise.py: its filter from scratch each call)."""

    def __init__(self, mod, calls=None):
        self.mod, self.calls = mod, calls

    def __call__(self, neighbours, geo, kw):
        outer = self

        class Plan:
            def filter(self, values, sigma, k=pkg.EDGE_K):
                x, kk = (values, sigma, neighbours, *geo), {**kw, "k": k}
                if outer.calls is not None:
                    outer.calls.append((x, kk))
                return outer.mod.mesh_filter(*x, **kk)

        return Plan()


def capture(args):
    """The mesh_filter calls stage_denoise makes on these inputs (through its plans): [(args, kwargs)]."""
    calls, real = [], B.mesh_plan
    B.mesh_plan = _Calls(pkg, calls)
    try:
        B.stage_denoise(**args)
    finally:
        B.mesh_plan = real
    return calls


def filters_hash(mod, calls):
    h = hashlib.sha256()
    for x, k in calls:
        F = mod.mesh_filter(*x, **k)
        for a in (F.rows, F.cols, F.weights):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(repr(F.stats).encode())
    return h.hexdigest()[:16]


def stage_first(args):
    """stage(pkg, args) with no plan kept (a scene's first bake: bake.mesh_plan makes each target's)."""
    B._SETUP.clear()
    return stage(pkg, args)


def stage(mod, args):
    """(CPU seconds, hash of values and noise) of stage_denoise with mod's mesh_filter: the package's as a
    bake makes it (its plans kept between bakes: bake.mesh_plan, memo.cached, so a re-bake's), another
    module's from scratch in each call."""
    real = B.mesh_plan
    if mod is not pkg:
        B.mesh_plan = _Calls(mod)
    try:
        t = time.process_time()
        vals, noise, _info, _err = B.stage_denoise(**args)
        dt = time.process_time() - t
    finally:
        B.mesh_plan = real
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
    ap.add_argument("--out", default=None, help="also write the printed lines to this markdown file")
    a = ap.parse_args()
    lines = []

    def say(x):
        print(x, flush=True)
        lines.append(x)

    with open(a.inputs, "rb") as f:
        args = pickle.load(f)
    args["log"] = lambda *_: None
    calls = capture(args)
    mods = {"package": pkg}
    if a.other:
        mods["other"] = load_other(a.other)
    say(f"{len(calls)} mesh_filter calls, {sum(len(c[0][0]) for c in calls)} elements; load average (1 min) "
        f"{os.getloadavg()[0]:.2f}")
    for name, mod in mods.items():
        say(f"{name}: filters hash {filters_hash(mod, calls)}, stage values+noise hash {stage(mod, args)[1]}")
    times = {f"{n} {w}": [] for n in mods for w in ("mesh_filter", "stage_denoise")}
    times["package stage_denoise, first bake"] = []
    for _ in range(a.reps):
        for name, mod in mods.items():
            times[f"{name} mesh_filter"].append(filters_time(mod, calls))
            times[f"{name} stage_denoise"].append(stage(mod, args)[0])
            if mod is pkg:
                times["package stage_denoise, first bake"].append(stage_first(args)[0])
    for k, v in times.items():
        say(f"{k}: median {np.median(v):.3f} s CPU ({' '.join(f'{x:.3f}' for x in v)})")
    say(f"load average (1 min) at the end {os.getloadavg()[0]:.2f}")
    if a.out:
        with open(a.out, "w") as f:
            f.write("# The vertex denoiser's CPU cost\n\nMade by `bench/denoise_cost.py " + " ".join(sys.argv[1:])
                    + "` (CPU seconds, time.process_time; repetitions alternated).\n\n"
                    + "\n".join(f"- {x}" for x in lines) + "\n")


if __name__ == "__main__":
    main()
