"""What the light-leak fixes (issue 11) cost on the Cornell box: before and after, side by side.

    .venv/bin/python bench/leaks_cost.py --before COMMIT [--rounds 3] [--photons 50000,300000,1000000]

"Before" is the package at COMMIT (extracted with git archive into a temporary folder), "after" this
working tree. Each round runs one worker process per version, alternated (this machine's speed drifts by
up to 2x over minutes), each baking the Cornell box of the demo scene with the extension's defaults
(shadow rays, automatic radius, clipping and recentring on) at each photon count (after one warm-up bake per backend), on the GPU backend
(llvmpipe here) and the CPU backend. Reported per run: the bake's stage times (clip: the probes; direct:
the shadow rays; estimate: the disc flux), its total, and the relative RMSE against the Cycles 2048 spp
reference (bench/refs). Results: bench/results/leaks_cost.md and .json.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def worker(pkg_parent, photons, backends):
    sys.path.insert(0, pkg_parent)
    sys.path.insert(0, HERE)
    import numpy as np
    import bpy  # noqa: F401  (before scenes: bmesh needs bpy loaded)

    import detp_bake
    import scenes as S

    detp_bake.register()
    objs, _ = S.SCENES["cornell"]()
    refs, _ = S.cached_cycles_reference("cornell", objs, 2048, os.path.join(HERE, "refs"))
    out = []
    for backend in backends:
        for i, n in enumerate([photons[0]] + photons):  # the first bake warms the backend up (GL, shaders)
            vals, dt, info = S.detp_run(objs, n, backend)
            v, r = np.concatenate(vals), np.concatenate(refs)
            err = float(np.sqrt(np.mean((v - r) ** 2)) / np.mean(r))
            if i == 0:
                continue
            out.append({"backend": info["backend"], "photons": n, "seconds": dt, "error": err,
                        "timings": info["timings_s"], "package": detp_bake.__file__})
    print("RESULT " + json.dumps(out), flush=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--before", help="commit of the 'before' package")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--photons", default="50000,300000,1000000")
    p.add_argument("--backends", default="GPU,CPU")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    a = p.parse_args()
    photons = [int(x) for x in a.photons.split(",")]
    backends = a.backends.split(",")
    if a.worker:
        return worker(a.worker, photons, backends)
    tmp = tempfile.mkdtemp(prefix="leaks-before-")
    os.makedirs(os.path.join(tmp, "detp_bake"))
    subprocess.run(f"git -C {ROOT} archive {a.before} | tar -x -C {tmp}/detp_bake", shell=True, check=True)
    here_parent = tempfile.mkdtemp(prefix="leaks-after-")
    os.symlink(ROOT, os.path.join(here_parent, "detp_bake"))
    runs = {"before": [], "after": []}
    for k in range(a.rounds):
        for label, parent in (("before", tmp), ("after", here_parent)) if k % 2 == 0 else (
                ("after", here_parent), ("before", tmp)):
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", parent, "--photons", a.photons,
                   "--backends", a.backends]
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE)
            line = [x for x in res.stdout.splitlines() if x.startswith("RESULT ")]
            if not line:
                sys.exit(f"worker failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
            runs[label].append(json.loads(line[0][7:]))
            print(label, k, [(r["backend"], r["photons"], round(r["seconds"], 2), round(r["error"], 4),
                              r["timings"].get("clip"), r["timings"].get("direct")) for r in runs[label][-1]],
                  flush=True)
    write(runs, a)


def write(runs, a):
    import numpy as np

    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "leaks_cost.json"), "w") as f:
        json.dump({"before": a.before, "runs": runs}, f, indent=1)
    lines = ["# Light-leak fixes: cost on the Cornell box", "",
             f"Made by `bench/leaks_cost.py --before {a.before} --rounds {a.rounds}`: the package before the fixes "
             f"and after, {a.rounds} rounds alternated in separate processes, medians (seconds) per stage; "
             "error: relative RMSE of E/pi against Cycles 2048 spp. Extension defaults (shadow rays).", "",
             "| backend | photons | version | clip s | direct s | estimate s | total s | rel. RMSE |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    n = len(runs["after"][0])
    for i in range(n):
        for label in ("before", "after"):
            rs = [r[i] for r in runs[label]]
            med = lambda key: float(np.median([x["timings"].get(key, 0.0) for x in rs]))  # noqa: E731
            lines.append(f"| {rs[0]['backend']} | {rs[0]['photons']:,} | {label} | {med('clip'):.3f} | "
                         f"{med('direct'):.3f} | {med('estimate'):.3f} | "
                         f"{float(np.median([x['seconds'] for x in rs])):.2f} | "
                         f"{float(np.median([x['error'] for x in rs])):.4f} |")
    with open(os.path.join(HERE, "results", "leaks_cost.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
