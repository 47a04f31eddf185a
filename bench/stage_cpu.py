"""CPU seconds per stage of a vertex bake of the Cornell box (issue 26: the defaults' fixed cost), for one
checkout or two side by side.

    .venv/bin/python bench/stage_cpu.py [--photons 30000,1000000] [--reps 2] [--bounces 64]
    .venv/bin/python bench/stage_cpu.py --compare OLD_CHECKOUT NEW_CHECKOUT [--rounds 3] [--out bench/results]
    .venv/bin/python bench/stage_cpu.py --compare OLD NEW --wall --bounces 0 --photons 1000000   (the demo's
        estimate / trace goal: wall times, the defaults, on a quiet machine)

Each stage's time is CPU time (``time.process_time``: this process's threads, llvmpipe's included), not wall
time: the bake's Clock is pointed at process_time for the run, so a machine shared with other work still gives
figures to compare (wall times there are not). ``extract`` (the operator's, outside the bake) stays wall time.
The first bake of a process (GL context, shader compiles) is reported apart. ``--compare`` runs the two
checkouts alternately, one process each per round, and writes <name>.{md,json}: medians per stage, and
whether the baked values hash the same (bit for bit) in both.
"""
import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
import types

HERE = os.path.dirname(os.path.abspath(__file__))
STAGES = ["extract", "discs", "tracer_setup", "coincident", "clip", "flush", "direct", "trace", "estimate",
          "quantities", "denoise"]


def child(photons, reps, bounces, backend="GPU", wall=False):
    import numpy as np

    import detp_bake
    from detp_bake.detp_addon import batches, clock

    if not wall:
        cpu = types.SimpleNamespace(**{k: getattr(time, k) for k in dir(time) if not k.startswith("__")})
        cpu.perf_counter = time.process_time  # the stages' clocks read CPU time
        clock.time = batches.time = cpu
    sys.path.insert(0, HERE)
    import bpy
    import scenes as S

    detp_bake.register()
    objs, _ = S.SCENES["cornell"]()
    if bounces:
        bpy.context.scene.detp.max_bounces = bounces
    runs = []
    for p in photons:
        for _ in range(reps):
            c = time.process_time()
            vals, _, info = S.detp_run(objs, p, backend, seed=3)
            if os.environ.get("DETP_STAGE_VALUES"):  # the last bake's values, for --values
                np.save(os.environ["DETP_STAGE_VALUES"] + f"_{p}.npy", np.concatenate(vals))
            t = {k: info["timings_s"].get(k, 0.0) for k in STAGES}
            t.update(cpu_total=time.process_time() - c, photons=p, first=not runs,
                     hash=hashlib.sha1(np.concatenate(vals).tobytes()).hexdigest()[:12])
            runs.append(t)
    return {"checkout": os.path.realpath(os.path.dirname(detp_bake.__file__)), "runs": runs,
            "bounces": int(bpy.context.scene.detp.max_bounces), "renderer": runs and info.get("renderer")}


def run_checkout(checkout, args):
    with tempfile.TemporaryDirectory() as tmp:
        os.symlink(os.path.abspath(checkout), os.path.join(tmp, "detp_bake"))
        env = dict(os.environ, PYTHONPATH=tmp)
        if args.values:
            name = os.path.basename(os.path.abspath(checkout))
            env["DETP_STAGE_VALUES"] = os.path.join(os.path.abspath(args.out), f"values_{name}")
        cmd = [sys.executable, os.path.abspath(__file__), "--photons", args.photons, "--reps", str(args.reps),
               "--bounces", str(args.bounces), "--backend", args.backend, "--child"] + (["--wall"] if args.wall else [])
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=HERE).stdout
    line = [x for x in out.splitlines() if x.startswith("RESULT ")]
    if not line:
        sys.exit(f"no result from {checkout}:\n{out[-2000:]}")
    return json.loads(line[-1][7:])


def machine():
    cpu = "unknown CPU"
    try:
        cpu = next(x.split(":", 1)[1].strip() for x in open("/proc/cpuinfo") if x.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{os.cpu_count()} cores, {cpu}"


def median(xs):
    xs = sorted(xs)
    n = len(xs)
    return 0.5 * (xs[(n - 1) // 2] + xs[n // 2]) if n else float("nan")


def write(res, out_dir, name="stage_cpu"):
    rows = {}
    for label, d in res["runs"]:
        for r in d["runs"]:
            rows.setdefault((r["photons"], r["first"], label), []).append(r)
    bounces = res["runs"][0][1]["bounces"] if res["runs"] else res["bounces"]
    bounces = f"{bounces}" + (" (the default)" if not res["bounces"] else "")
    wall = res.get("wall", False)
    what = ("wall time per stage (perf_counter: for a quiet machine)" if wall else
            "CPU time (process_time, every thread of the process) per stage, not wall time")
    lines = [f"# {'Wall' if wall else 'CPU'} seconds per stage: Cornell box vertex bake", "",
             f"Made by `bench/stage_cpu.py --compare` ({res['rounds']} rounds, the two checkouts alternated, one "
             f"process each a round; {res['reps']} bakes per photon count a process). Bounces: {bounces}. "
             f"Backend: {res.get('backend', 'GPU')}. "
             f"GL renderer: {res['runs'][0][1].get('renderer')}. "
             f"Machine: {res['machine']}; load average (1 min) {res['load'][0]:.1f} at the start, "
             f"{res['load'][1]:.1f} at the end; {what}; extract is wall time. Medians; estimate / trace is the "
             "median of each bake's ratio.", "",
             f"old: {res['old']}; new: {res['new']}.", "",
             "| photons | bake | checkout | n | " + " | ".join(STAGES) + " | CPU total | estimate / trace | values (sha1) |",
             "| --- | --- | --- | --- | " + " | ".join("---" for _ in STAGES) + " | --- | --- | --- |"]
    for (p, first, label), rs in sorted(rows.items(), key=lambda x: (x[0][0], not x[0][1], x[0][2] != "old")):
        med = [median([r[k] for r in rs]) for k in STAGES + ["cpu_total"]]
        lines.append(f"| {p:,} | {'first' if first else 'warm'} | {label} | {len(rs)} | "
                     + " | ".join(f"{v:.3f}" for v in med)
                     + f" | {median([r['estimate'] / r['trace'] for r in rs if r['trace'] > 0]):.3f}"
                     + f" | {', '.join(sorted({r['hash'] for r in rs}))} |")
    lines.append("")
    with open(os.path.join(out_dir, name + ".md"), "w") as f:
        f.write("\n".join(lines))
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
        json.dump(res, f, indent=1)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--photons", default="30000,1000000")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--bounces", type=int, default=64, help="0: the scene's default")
    p.add_argument("--compare", nargs=2, metavar=("OLD", "NEW"))
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    p.add_argument("--name", default="stage_cpu", help="the results' file name, without .md / .json")
    p.add_argument("--rewrite", metavar="JSON", help="only write the table again from this results JSON")
    p.add_argument("--backend", default="GPU", choices=("GPU", "CPU"))
    p.add_argument("--values", action="store_true", help="save each checkout's last bake's values (.npy in --out)")
    p.add_argument("--wall", action="store_true",
                   help="the stages' wall times instead of CPU times (for a quiet machine: the estimate/trace goal)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    photons = [int(float(x)) for x in a.photons.split(",") if x]
    if a.rewrite:
        write(json.load(open(a.rewrite)), a.out, a.name)
        return
    if not a.compare:
        print("RESULT " + json.dumps(child(photons, a.reps, a.bounces, a.backend, a.wall)), flush=True)
        return
    res = {"old": a.compare[0], "new": a.compare[1], "rounds": a.rounds, "reps": a.reps, "bounces": a.bounces,
           "backend": a.backend, "wall": a.wall,
           "machine": machine(), "load": [os.getloadavg()[0]], "runs": []}
    for _ in range(a.rounds):
        for label, co in (("old", a.compare[0]), ("new", a.compare[1])):
            res["runs"].append((label, run_checkout(co, a)))
    res["load"].append(os.getloadavg()[0])
    os.makedirs(a.out, exist_ok=True)
    write(res, a.out, a.name)


if __name__ == "__main__":
    main()
