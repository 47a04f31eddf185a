"""Issue 26's GPU goals as it asks them: the seed's case (10^5 random discs x 10^6 random rays, compute mode,
warm) as the median of 5 calls, and the GPU backend against the CPU backend on random cases of the seed's
kind, side by side, alternated, medians, with the machine's load stated.

    .venv/bin/python bench/seed_median.py [--calls 5] [--out bench/results/seed_median]

The scenes are bench/seed_table.py's (the same seeds). Wall seconds of one ``disc_flux`` call each; the two
backends alternate call by call, so a drift in the machine's speed falls on both. Here the GPU is whatever
the GL context opens: on this project's machine Mesa's llvmpipe on the same 2 CPU cores as the CPU backend
(the reply names the renderer), so these are not a hardware GPU's figures.
"""
import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import seed_table as T  # noqa: E402
from speed_accuracy import save_results  # noqa: E402

CASES = [(10 ** 5, 10 ** 5), (10 ** 5, 10 ** 6)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "seed_median"))
    a = ap.parse_args()
    estimate, context = T._import_package()
    gc = context.GPUContext.get()
    info = T.machine(gc)
    w = T.scene(200, 2000, 0)
    T.gpu_disc_flux(*w, mode="compute")  # warm: context, shaders
    res = {"machine": info, "calls": a.calls, "load": [os.getloadavg()[0]], "cases": [],
           "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    for M, N in CASES:
        sc = T.scene(M, N, seed=1000 + int(np.log10(M)) * 10 + N // M)  # seed_table.py's seeds
        gpu, cpu, agree = [], [], None
        for _ in range(a.calls):
            t = time.perf_counter()
            g = T.gpu_disc_flux(*sc, mode="compute")
            gpu.append(time.perf_counter() - t)
            t = time.perf_counter()
            c = estimate.disc_flux(*sc, backend="cpu")
            cpu.append(time.perf_counter() - t)
            agree = T.compare(g, c)
            print(M, N, f"GPU {gpu[-1]:.3f} s, CPU {cpu[-1]:.3f} s", flush=True)
        res["cases"].append({"discs": M, "rays": N, "gpu_s": gpu, "cpu_s": cpu, "gpu_median_s": float(np.median(gpu)),
                             "cpu_median_s": float(np.median(cpu)),
                             "speedup": float(np.median(cpu) / np.median(gpu)),
                             "max_rel_diff": agree[0], "share_off_1e-4": agree[1], "load_after": os.getloadavg()[0]})
    res["load"].append(os.getloadavg()[0])
    lines = ["# The seed's case and GPU against CPU, medians (issue 26)", "",
             f"Made by `bench/seed_median.py` on {res['started']}: {a.calls} calls of each backend, alternated, "
             f"warm; wall seconds of one `disc_flux` call. Machine: {info['nproc']} cores, {info['cpu_model']}; "
             f"GL renderer: `{info['gl_renderer']}` ({info['gl_version']}): the 'GPU' here runs on the same CPU "
             f"cores as the CPU backend. Load average (1 min) before and after: "
             f"{res['load'][0]:.2f}, {res['load'][1]:.2f}.", "",
             "| discs x rays | GPU compute, median (s) | each call | CPU backend, median (s) | each call | GPU / CPU speed-up | max rel. diff |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for c in res["cases"]:
        lines.append(f"| {c['discs']:.0e} x {c['rays']:.0e} | {c['gpu_median_s']:.3f} | "
                     + ", ".join(f"{x:.2f}" for x in c["gpu_s"]) + f" | {c['cpu_median_s']:.2f} | "
                     + ", ".join(f"{x:.1f}" for x in c["cpu_s"]) + f" | {c['speedup']:.1f}x | {c['max_rel_diff']:.1e} |")
    lines.append("")
    save_results(a.out, lines, res)


if __name__ == "__main__":
    main()
