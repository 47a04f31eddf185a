# SPDX-License-Identifier: GPL-3.0-or-later
"""Reproduce the 2008 seed's tables (not a timed test).

    python bench/seed_table.py [--quick] [--cpu-limit SECONDS] [--out DIR]

Random scene as in the seed: disc centres uniform in the unit cube, normals
uniform on the sphere, radii uniform in [0.005, 0.015]; ray origins uniform in
the cube, directions uniform, lengths uniform in [0.1, 1]; RGB powers uniform
in [0, 1]; fixed seeds. Times are wall seconds of one ``disc_flux`` call
(input validation, CPU preparation, upload, GPU work and read-back; not the
GL context creation or shader compilation, done by a warm-up call first).
The phase split runs the fragment mode again with ``profile=True`` (a
``ctx.finish()`` after every phase, timed with ``perf_counter``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def check_engine():
    """The engine by its fixed name (the venv's editable install of this checkout: make), checked to be
    this checkout's (the benches' one check); returns the package."""
    import detp_bake

    if os.path.realpath(os.path.dirname(detp_bake.__file__)) != os.path.realpath(ROOT):
        sys.exit(f"detp_bake imports from {os.path.dirname(detp_bake.__file__)}, not {ROOT}: use this "
                 "checkout's venv (make)")
    return detp_bake


def _import_package():
    check_engine()
    from detp_bake.detp_addon import estimate
    from detp_bake.gpu import context

    return estimate, context


def gpu_disc_flux(*args, **kwargs):
    """The GPU backend on disc_flux's arguments (detp_addon.backends, of the package _import_package put
    on the path)."""
    from detp_bake.detp_addon.backends import gpu_disc_flux as run

    return run(*args, **kwargs)


SEED_TABLE = {  # (discs, rays): (GPU 8800GTX, CPU SSE) seconds, from the 2008 talk
    (10 ** 4, 10 ** 4): (0.82, 0.18),
    (10 ** 5, 10 ** 5): (1.9, 8.6),
    (10 ** 5, 5 * 10 ** 5): (7.3, 37.6),
    (10 ** 5, 10 ** 6): (13.2, 88.8),
}
SEED_SPLIT = {"total": 13.2, "ray_node": 0.053, "disc_node": 0.017, "ray_disc": 11.8, "reduction": 0.380,
              "scatter": 0.032}


def scene(M, N, seed):
    rng = np.random.default_rng(seed)
    c = rng.random((M, 3))
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    r = rng.uniform(0.005, 0.015, M)
    o = rng.random((N, 3))
    d = rng.normal(size=(N, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    L = rng.uniform(0.1, 1.0, N)
    P = rng.random((N, 3))
    return o, d, L, P, c, n, r


def machine(gc):
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        nproc = int(subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip())
    except Exception:
        nproc = os.cpu_count()
    return {"nproc": nproc, "cpu_model": model, "platform": platform.platform(),
            "gl_renderer": gc.renderer if gc else None, "gl_version": gc.gl_version if gc else None,
            "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "(unset: llvmpipe uses one thread per core)"),
            "python": platform.python_version(), "numpy": np.__version__}


def slope(xs, ys):
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def _cpu_seconds():
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)  # all threads, llvmpipe's included
    return r.ru_utime + r.ru_stime


CPU_TIMES = {}


def timed(fn, repeat=1, cap=20.0, key=None):
    """Best wall time of `repeat` calls (only one when a call takes more than `cap` s).

    The process CPU time (user + system, all threads) of the best call goes to
    CPU_TIMES[key]: on a shared machine it is steadier than the wall time.
    """
    best, out, best_cpu = math.inf, None, None
    for k in range(repeat):
        c = _cpu_seconds()
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        if dt < best:
            best, best_cpu = dt, _cpu_seconds() - c
        if dt > cap:
            break
    if key is not None:
        CPU_TIMES[key] = best_cpu
    return best, out


def compare(a, b):
    """Max relative difference of per-disc totals, and the share of discs off by > 1e-4 relative."""
    sa, sb = a.sum(axis=1), b.sum(axis=1)
    den = np.maximum(np.abs(sb), 1e-12)
    rel = np.abs(sa - sb) / den
    return float(rel.max()), float(np.mean(rel > 1e-4))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, a minute or so")
    ap.add_argument("--cpu-limit", type=float, default=300.0,
                    help="extrapolate the CPU backend linearly in rays when a run would take longer (s)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--repeat", type=int, default=2,
                    help="GPU runs per size, best time kept (one only past 20 s); the CPU backend runs once")
    ap.add_argument("--fragment-options", default="{}", help="JSON options for mode='fragment'")
    ap.add_argument("--compute-options", default="{}", help="JSON options for mode='compute'")
    args = ap.parse_args(argv)
    estimate, context = _import_package()
    fopt = json.loads(args.fragment_options)
    copt = json.loads(args.compute_options)
    try:
        gc = context.GPUContext.get()
    except context.GPUUnavailable as e:
        print(f"GPU unavailable: {e}")
        gc = None
    info = machine(gc)
    print(json.dumps(info, indent=1))
    if args.quick:
        sizes = [(10 ** 3, 10 ** 3), (10 ** 4, 10 ** 4), (10 ** 4, 5 * 10 ** 4), (10 ** 4, 10 ** 5)]
    else:
        sizes = list(SEED_TABLE)
    rows = []
    if gc:  # warm-up: context, shader compilation
        w = scene(200, 2000, 0)
        for mode in ("fragment", "compute"):
            gpu_disc_flux(*w, mode=mode)
    cpu_measured = {}
    for (M, N) in sizes:
        sc = scene(M, N, seed=1000 + int(math.log10(M)) * 10 + N // M)
        row = {"discs": M, "rays": N}
        res = {}
        if gc:
            T = {}
            row["gpu_fragment_s"], res["fragment"] = timed(
                lambda: gpu_disc_flux(*sc, mode="fragment", timings=T, **fopt), args.repeat,
                key="gpu_fragment_cpu_s")
            row["fragment_stats"] = {k: v for k, v in T.items()}
            T = {}
            row["gpu_compute_s"], res["compute"] = timed(
                lambda: gpu_disc_flux(*sc, mode="compute", timings=T, **copt), args.repeat,
                key="gpu_compute_cpu_s")
            row["compute_stats"] = T
        # CPU: measure unless the linear-in-rays estimate from a smaller run with these discs is too long.
        prev = [(n_, t_) for (m_, n_), t_ in cpu_measured.items() if m_ == M]
        est = max((t_ * N / n_ for n_, t_ in prev), default=0.0)
        if est > args.cpu_limit:
            n_, t_ = max(prev)
            row["cpu_s"] = t_ * N / n_
            row["cpu_extrapolated_from"] = [M, n_, t_]
        else:
            row["cpu_s"], res["cpu"] = timed(lambda: estimate.disc_flux(*sc, backend="cpu"), key="cpu_cpu_s")
            cpu_measured[(M, N)] = row["cpu_s"]
        row["process_cpu_s"] = dict(CPU_TIMES)
        CPU_TIMES.clear()
        row["load_average"] = os.getloadavg()[0]
        if (M, N) in SEED_TABLE:
            row["seed_gpu_s"], row["seed_sse_s"] = SEED_TABLE[(M, N)]
        ref = res.get("cpu")
        if ref is not None:
            for mode in ("fragment", "compute"):
                if mode in res:
                    row[f"{mode}_vs_cpu"] = dict(zip(("max_rel_diff", "share_off_1e-4"), compare(res[mode], ref)))
        row["total_flux"] = float(next(iter(res.values())).sum())
        rows.append(row)
        print({k: v for k, v in row.items() if not k.endswith("_stats")}, flush=True)

    split = None
    if gc:
        M, N = sizes[-1]
        sc = scene(M, N, seed=1000 + int(math.log10(M)) * 10 + N // M)
        T = {}
        t, _ = timed(lambda: gpu_disc_flux(*sc, mode="fragment", profile=True, timings=T,
                                                **fopt))
        split = {"discs": M, "rays": N, "total_s": t, **T}
        print("split", split, flush=True)

    fits = {}
    big = [r for r in rows if r["discs"] == sizes[-1][0]]
    small = rows[0]
    for key in ("gpu_fragment_s", "gpu_compute_s", "cpu_s", "seed_gpu_s", "seed_sse_s"):
        pts = [(r["rays"], r[key]) for r in big if key in r and not (key == "cpu_s" and "cpu_extrapolated_from" in r)]
        if len(pts) >= 2:
            b = slope([p[0] for p in pts], [p[1] for p in pts])
            f = {"vs_rays": b}
            # Discs and rays both x10 between the first two rows: the combined slope minus the ray slope.
            eq = [r for r in rows if r["discs"] == r["rays"] and key in r]
            if len(eq) >= 2:
                comb = slope([eq[0]["rays"], eq[1]["rays"]], [eq[0][key], eq[1][key]])
                f["vs_discs_derived"] = comb - b
                f["combined_discs_and_rays"] = comb
            fits[key] = f

    os.makedirs(args.out, exist_ok=True)
    name = "seed_table_quick" if args.quick else "seed_table"
    data = {"machine": info, "rows": rows, "fragment_split": split, "loglog_slopes": fits,
            "fragment_options": fopt, "compute_options": copt,
            "timing": "wall seconds of one disc_flux call after a warm-up call (context and shaders ready); GPU "
                      "columns best of --repeat runs (one past 20 s), CPU one run",
            "repeat": args.repeat, "load_average_at_end": os.getloadavg()}
    with open(os.path.join(args.out, name + ".json"), "w") as f:
        json.dump(data, f, indent=1)
    with open(os.path.join(args.out, name + ".md"), "w") as f:
        f.write(render_md(data))
    print(render_md(data))


def _fmt(x):
    return "—" if x is None else (f"{x:.3g}" if x < 10 else f"{x:.1f}")


def render_md(data):
    m = data["machine"]
    out = ["# The seed's table on this machine", "",
           f"Machine: {m['nproc']} cores, {m['cpu_model']}; GL renderer: `{m['gl_renderer']}` ({m['gl_version']}); "
           f"LP_NUM_THREADS: {m['LP_NUM_THREADS']}.", "",
           "Wall seconds of one `disc_flux` call (after a warm-up call: context and shaders ready; GPU columns "
           f"best of {data.get('repeat', 1)} runs, one only past 20 s; CPU backend one run). "
           "Seed columns: the 2008 talk, Nvidia 8800GTX and an Athlon 64 5200+ with SSE.", "",
           "| discs × rays | GPU fragment | GPU compute | CPU backend | seed GPU | seed CPU (SSE) | compute speed-up vs CPU |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in data["rows"]:
        cpu = _fmt(r["cpu_s"]) + (" (extrapolated)" if "cpu_extrapolated_from" in r else "")
        sp = r["cpu_s"] / r["gpu_compute_s"] if r.get("gpu_compute_s") else None
        out.append(f"| {r['discs']:.0e} × {r['rays']:.0e} | {_fmt(r.get('gpu_fragment_s'))} | "
                   f"{_fmt(r.get('gpu_compute_s'))} | {cpu} | {_fmt(r.get('seed_gpu_s'))} | "
                   f"{_fmt(r.get('seed_sse_s'))} | {_fmt(sp)}× |")
    out += ["", "Process CPU seconds (user + system, all threads, llvmpipe's included) of the same calls, and the "
                "1-minute load average after each row (the machine is shared: wall times above grow when other "
                "work runs, CPU seconds much less):", "",
            "| discs × rays | GPU fragment CPU s | GPU compute CPU s | CPU backend CPU s | compute speed-up (CPU s) | load |",
            "| --- | --- | --- | --- | --- | --- |"]
    for r in data["rows"]:
        pc = r.get("process_cpu_s", {})
        cc = pc.get("cpu_cpu_s")
        gcpu = pc.get("gpu_compute_cpu_s")
        sp = cc / gcpu if (cc and gcpu) else None
        out.append(f"| {r['discs']:.0e} × {r['rays']:.0e} | {_fmt(pc.get('gpu_fragment_cpu_s'))} | {_fmt(gcpu)} | "
                   f"{_fmt(cc)} | {_fmt(sp)}{'×' if sp else ''} | {r.get('load_average', 0):.1f} |")
    for r in data["rows"]:
        if "cpu_extrapolated_from" in r:
            M, n_, t_ = r["cpu_extrapolated_from"]
            out.append(f"\nCPU at {r['discs']:.0e} × {r['rays']:.0e}: extrapolated linearly in rays from "
                       f"{t_:.1f} s measured at {M:.0e} × {n_:.0e}.")
    agree = [(r["discs"], r["rays"], r.get("fragment_vs_cpu"), r.get("compute_vs_cpu")) for r in data["rows"]]
    out += ["", "Agreement with the CPU backend (per-disc totals; max relative difference, share of discs off by "
                "more than 1e-4 relative):", ""]
    for M, N, f, c in agree:
        if f or c:
            out.append(f"- {M:.0e} × {N:.0e}: fragment {f}, compute {c}")
    s = data.get("fragment_split")
    if s:
        out += ["", f"## Fragment-mode time split at {s['discs']:.0e} × {s['rays']:.0e}", "",
                "`ctx.finish()` after every phase, wall time with `perf_counter` (so the total is a little slower "
                "than the unprofiled run).", "",
                "| phase | here (s) | seed (s) |", "| --- | --- | --- |"]
        for k, lab in (("ray_node_s", "ray-node tests"), ("disc_node_s", "disc-node tests"),
                       ("ray_disc_s", "ray-disc"), ("reduction_s", "reduction (3 passes, incl. count read-backs)"),
                       ("scatter_s", "scatter")):
            out.append(f"| {lab} | {s.get(k, 0):.3f} | {SEED_SPLIT[k[:-2]]:.3f} |")
        out.append(f"| total | {s['total_s']:.2f} | {SEED_SPLIT['total']:.1f} |")
        out += ["", f"Octree: {s.get('nodes')} nodes, {s.get('leaves')} leaves, depth {s.get('max_depth')}, "
                    f"{s.get('pair_tests', 0):.3g} ray-disc tests, {s.get('draws')} draw calls, "
                    f"{s.get('readbacks')} count read-backs taking {s.get('readback_s', 0):.3f} s in "
                    f"`read()` (each waits for the GPU work queued before it)."]
    fits = data["loglog_slopes"]
    if fits:
        out += ["", "## Log-log slopes", "",
                "Time ∝ rays^b at the largest disc count (b fitted over the rows with those discs); the disc "
                "exponent a is derived from the first two rows (discs and rays both ×10: slope a + b) minus b.", "",
                "| column | b (rays) | a (discs, derived) |", "| --- | --- | --- |"]
        for k, f in fits.items():
            a = f.get("vs_discs_derived")
            out.append(f"| {k} | {f['vs_rays']:.2f} | {'—' if a is None else f'{a:.2f}'} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
