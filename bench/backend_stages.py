"""Issue 26: the GPU backend against the CPU backend on the bakes' own estimate stage, side by side: the demo
Cornell box's vertex bake (1 M photons, the defaults) and its 512² lightmaps (the operator's defaults), the
two backends alternated, ``--rounds`` each; the operator's stage timings (``last_bake_json``), medians.

    .venv/bin/python bench/backend_stages.py [--rounds 2] [--out bench/results/backend_stages]
"""
import argparse
import json
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine, save_results  # noqa: E402

_import_package()
import bpy  # noqa: E402

import detp_bake  # noqa: E402
from detp_bake.operators.demo_scene import build_cornell_box  # noqa: E402


def demo_selected():
    """The demo Cornell box built anew, its objects selected and the first active; returns them."""
    objs = build_cornell_box()
    vl = bpy.context.view_layer
    vl.update()
    for o in vl.objects:
        o.select_set(o in objs)
    vl.objects.active = objs[0]
    return objs


def bake(target, backend):
    demo_selected()
    s = bpy.context.scene.detp
    s.target, s.backend = target, backend
    s.output_dir = tempfile.mkdtemp() + os.sep
    t = time.perf_counter()
    r = bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    info = json.loads(s.last_bake_json)
    assert "FINISHED" in r, r
    return {"seconds": dt, "backend": info.get("backend"), "renderer": info.get("renderer"),
            **{k: info["timings_s"].get(k) for k in ("trace", "estimate", "total")}}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--targets", default="VERTEX_COLORS,IMAGE_TEXTURES")
    p.add_argument("--out", default=os.path.join(HERE, "results", "backend_stages"))
    a = p.parse_args()
    detp_bake.register()
    bake("VERTEX_COLORS", "GPU")  # warm: the GL context and shaders
    res = {"machine": machine(), "load": [os.getloadavg()[0]], "runs": {},
           "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    for k in range(a.rounds):
        for target in a.targets.split(","):
            for backend in (("GPU", "CPU") if k % 2 == 0 else ("CPU", "GPU")):
                r = bake(target, backend)
                res["runs"].setdefault(f"{target} {backend}", []).append(r)
                print(target, backend, {x: round(v, 2) if isinstance(v, float) else v for x, v in r.items()},
                      flush=True)
        res["load"].append(os.getloadavg()[0])
    lines = ["# The GPU backend against the CPU backend on the bakes' estimate stage (issue 26)", "",
             f"Made by `bench/backend_stages.py` on {res['started']}: the demo Cornell box at the operator's "
             f"defaults (1 M photons), {a.rounds} rounds, the backends alternated. Machine: {res['machine']}; "
             "the GPU backend is llvmpipe on the same 2 cores. Load average (1 min) at the start and after each "
             "round: " + ", ".join(f"{x:.2f}" for x in res["load"]) + ". Wall seconds, medians.", "",
             "| bake | backend | estimate stage | tracing | whole bake | each round's estimate |",
             "| --- | --- | --- | --- | --- | --- |"]
    for lab, rs in res["runs"].items():
        target, backend = lab.split()
        med = {x: float(np.median([r[x] for r in rs])) for x in ("estimate", "trace", "seconds")}
        lines.append(f"| {target} | {backend} ({rs[0]['backend']}) | {med['estimate']:.2f} | {med['trace']:.2f} | "
                     f"{med['seconds']:.2f} | " + ", ".join(f"{r['estimate']:.2f}" for r in rs) + " |")
    lines.append("")
    save_results(a.out, lines, res)


if __name__ == "__main__":
    main()
