# SPDX-License-Identifier: GPL-3.0-or-later
"""The fragment mode of this checkout against another commit's, side by side (not a timed test).

    python bench/fragment_side_by_side.py [--ref COMMIT] [--sizes 1e5x1e5,1e5x5e5] [--repeat 3] [--out FILE]

Both packages are imported in one process (the other commit from ``git
archive``, under another package name, with its own GL context) and run
``disc_flux(mode="fragment")`` on bench/seed_table.py's scenes, alternating
A, B, A, B, ... so that a change of the machine's load hits both alike. It
reports each one's best and median wall seconds and process CPU seconds
(user + system, all threads) per size, their ratio, and whether the two
fluxes are identical.
"""
from __future__ import annotations

import argparse
import importlib
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

from seed_table import scene  # noqa: E402


def _package(path, name):
    """Import the checkout at ``path`` as the package ``name``."""
    link_dir = tempfile.mkdtemp(prefix="detp_bake_side_")
    os.symlink(path, os.path.join(link_dir, name))
    sys.path.insert(0, link_dir)
    return importlib.import_module(f"{name}.gpu.estimate"), importlib.import_module(f"{name}.gpu.context")


def _export(ref):
    out = tempfile.mkdtemp(prefix="detp_bake_ref_")
    archive = subprocess.run(["git", "-C", ROOT, "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", out], input=archive, check=True)
    return out


def _cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="HEAD", help="the other commit (default HEAD: the last commit)")
    ap.add_argument("--sizes", default="1e5x1e5,1e5x5e5", help="discs x rays, comma separated")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None, help="markdown file for the table")
    args = ap.parse_args(argv)
    import numpy as np

    ref = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", args.ref], check=True, capture_output=True,
                         text=True).stdout.strip()
    pkgs = {f"ref {ref}": _package(_export(args.ref), "detp_bake_ref"),
            "this checkout": _package(ROOT, "detp_bake_new")}
    ctxs = {k: ctx.GPUContext.get() for k, (_, ctx) in pkgs.items()}
    warm = scene(200, 2000, 0)
    for k, (est, _) in pkgs.items():
        est.disc_flux(*warm, end_tolerance=1e-4, mode="fragment", context=ctxs[k])
    rows = []
    for size in args.sizes.split(","):
        M, N = (int(float(x)) for x in size.lower().split("x"))
        sc = scene(M, N, seed=1000 + int(math.log10(M)) * 10 + N // M)
        wall = {k: [] for k in pkgs}
        cpu = {k: [] for k in pkgs}
        res = {}
        for _ in range(args.repeat):
            for k, (est, _) in pkgs.items():
                c, t = _cpu(), time.perf_counter()
                res[k] = est.disc_flux(*sc, end_tolerance=1e-4, mode="fragment", context=ctxs[k])
                wall[k].append(time.perf_counter() - t)
                cpu[k].append(_cpu() - c)
        a, b = list(pkgs)
        same = bool(np.array_equal(res[a], res[b]))
        row = {"discs": M, "rays": N, "identical": same, "load": os.getloadavg()[0]}
        for k in pkgs:
            row[k] = (min(wall[k]), statistics.median(wall[k]), min(cpu[k]))
        rows.append(row)
        print(row, flush=True)
    a, b = list(pkgs)
    lines = [f"# Fragment mode: this checkout against {ref}, side by side", "",
             f"{os.cpu_count()} cores, renderer `{ctxs[b].renderer}`; {args.repeat} runs each, alternating; "
             "wall seconds best / median, process CPU seconds best; load = 1-minute load average after the size.",
             "", f"| discs × rays | {a} wall | {b} wall | {a} CPU s | {b} CPU s | best wall {b} / {a} | "
                 "identical flux | load |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['discs']:.0e} × {r['rays']:.0e} | {r[a][0]:.2f} / {r[a][1]:.2f} | "
                     f"{r[b][0]:.2f} / {r[b][1]:.2f} | {r[a][2]:.2f} | {r[b][2]:.2f} | {r[b][0] / r[a][0]:.3f} | "
                     f"{'yes' if r['identical'] else 'NO'} | {r['load']:.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
