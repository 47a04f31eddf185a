# SPDX-License-Identifier: GPL-3.0-or-later
"""Corrupt .blend files through ``python -m detp_bake bake``: every seed must end with a README exit code.

A small scene (a 20 x 20 grid plane, 441 vertices, and a point light) is saved UNCOMPRESSED (a zstd file
with changed bytes fails its checksum and is refused cleanly; an uncompressed one is read as it is). Each
seed changes 3 random bytes anywhere in the file and bakes it (CPU, 2,000 photons). Counted per seed: the
exit code, whether a traceback was printed, whether anything was written beside the input on a failure,
whether the input changed. The goals (issue 24): no exit code but 0, 1 or 2 (no 3, no signal: 139 is a
segfault), nothing written on a failure, the input never changed.

    nice .venv/bin/python bench/fuzz_blend.py --seeds 200 [--first 0] [--pkg DIR] [--out bench/results/fuzz_blend.md]

``--pkg DIR``: a folder whose ``detp_bake`` is the code to test (default: this checkout), so an older
commit can be run the same way (``git archive`` it into DIR/detp_bake).
"""
from __future__ import annotations

import argparse
import collections
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLIPS = 3


def base_file(path):
    """The scene, saved without compression (built in a child: this script does not import bpy)."""
    code = f"""
import sys, bpy
sys.path.insert(0, {os.path.join(ROOT, 'tests')!r})
import blender_util as U
U.reset()
p = U.grid_plane(size=2.0, cuts=20, color=(0.5, 0.5, 0.5))
U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
U.select_only([p])
bpy.ops.wm.save_as_mainfile(filepath={path!r}, compress=False)
"""
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def corrupt(data: bytes, seed: int) -> bytes:
    rng = random.Random(seed)
    b = bytearray(data)
    for _ in range(FLIPS):
        i = rng.randrange(len(b))
        b[i] = (b[i] + rng.randrange(1, 256)) % 256  # (always a different byte)
    return bytes(b)


def run_seed(pkg, data, seed, work, timeout):
    d = os.path.join(work, f"s{seed}")
    os.makedirs(d)
    src = os.path.join(d, "in.blend")
    bad = corrupt(data, seed)
    with open(src, "wb") as f:
        f.write(bad)
    env = dict(os.environ, PYTHONPATH=pkg)
    t = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "detp_bake", "bake", src, "--out", os.path.join(d, "out.blend"),
                            "--json", os.path.join(d, "out.json"), "--backend", "CPU", "--photons", "2000"],
                           capture_output=True, text=True, env=env, timeout=timeout, cwd=d)
        rc, out, err = r.returncode, r.stdout, r.stderr
    except subprocess.TimeoutExpired:
        rc, out, err = "timeout", "", ""
    wall = time.perf_counter() - t
    written = sorted(set(os.listdir(d)) - {"in.blend"})
    with open(src, "rb") as f:
        same = f.read() == bad
    errs = [ln.replace(src, "IN") for ln in err.splitlines() if ln.startswith("error:")]
    shutil.rmtree(d, ignore_errors=True)
    return {"seed": seed, "rc": rc, "traceback": "Traceback" in err, "written": written, "input_same": same,
            "error": errs[-1] if errs else "", "error_lines": len(errs), "wall": wall}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--pkg", default=None, help="folder whose detp_bake is the code to test")
    ap.add_argument("--timeout", type=float, default=300)
    ap.add_argument("--out", default=None, help="write the results table (markdown) here")
    args = ap.parse_args()
    work = tempfile.mkdtemp(prefix="detp_fuzz_")
    pkg = args.pkg
    if pkg is None:
        pkg = os.path.join(work, "pkg")
        os.makedirs(pkg)
        os.symlink(ROOT, os.path.join(pkg, "detp_bake"))
    base = os.path.join(work, "base.blend")
    base_file(base)
    data = open(base, "rb").read()
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        r = run_seed(pkg, data, seed, work, args.timeout)
        rows.append(r)
        print(f"seed {seed}: rc {r['rc']}{' TRACEBACK' if r['traceback'] else ''}"
              f"{' WROTE ' + ','.join(r['written']) if r['written'] and r['rc'] != 0 else ''}"
              f"{' INPUT CHANGED' if not r['input_same'] else ''} {r['error'][:120]}", flush=True)
    shutil.rmtree(work, ignore_errors=True)
    counts = collections.Counter(r["rc"] for r in rows)
    bad_rc = [r for r in rows if r["rc"] not in (0, 1, 2)]
    wrote = [r for r in rows if r["rc"] != 0 and r["written"]]
    lines = [f"{len(rows)} seeds ({args.first}..{args.first + len(rows) - 1}), {FLIPS} bytes changed in a "
             f"{len(data):,}-byte uncompressed .blend (a 441-vertex plane and a point light), "
             "`python -m detp_bake bake --backend CPU --photons 2000`.", "",
             "| exit code | seeds |", "| --- | --- |"]
    for rc, n in sorted(counts.items(), key=lambda kv: str(kv[0])):
        lines.append(f"| {rc} | {n} |")
    lines += ["", f"- exit codes other than 0, 1, 2 (3, a signal, a timeout): {len(bad_rc)}"
              + (f" (seeds {', '.join(str(r['seed']) for r in bad_rc)})" if bad_rc else ""),
              f"- a file written on a failure: {len(wrote)}",
              f"- the input changed: {sum(not r['input_same'] for r in rows)}",
              f"- a traceback printed: {sum(r['traceback'] for r in rows)}",
              f"- more than one error line: {sum(r['error_lines'] > 1 for r in rows)}", "",
              "The refusals seen (exit code: first words of the message, seeds):", ""]
    msgs = collections.defaultdict(list)
    for r in rows:
        if r["rc"] != 0:
            msgs[(r["rc"], r["error"][6:96].strip() or "(no error line)")].append(r["seed"])
    for (rc, m), seeds in sorted(msgs.items(), key=lambda kv: (str(kv[0][0]), -len(kv[1]))):
        lines.append(f"- {rc}: `{m}` ({len(seeds)}: {', '.join(map(str, seeds[:12]))}"
                     f"{' ...' if len(seeds) > 12 else ''})")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    return 1 if bad_rc or wrote else 0


if __name__ == "__main__":
    sys.exit(main())
