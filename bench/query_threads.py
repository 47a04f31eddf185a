"""Issue 26's estimate-stage goal (the estimate at most half the tracing's time on the demo): the plane
queries on threads (``planes.QUERY_THREADS``, the default) against one thread, side by side in one process,
alternated bake by bake: the demo Cornell box's vertex bake at the operator's defaults (1 M photons, the GPU
backend). The stage timings are the operator's (``last_bake_json``); the queries' own wall time is summed
over the bake's calls of ``planes.queries``. Medians. Both settings give the same arrays (tests/test_planes.py),
so the baked values hash the same.

    .venv/bin/python bench/query_threads.py [--rounds 5] [--out bench/results/query_threads]
"""
import argparse
import hashlib
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine, save_results  # noqa: E402

_import_package()
import bpy  # noqa: E402

import detp_bake  # noqa: E402
from detp_bake.detp_addon import planes  # noqa: E402
from backend_stages import demo_selected  # noqa: E402

_queries = planes.queries
SPENT = [0.0]


def _timed_queries(*a, **k):
    t = time.perf_counter()
    try:
        return _queries(*a, **k)
    finally:
        SPENT[0] += time.perf_counter() - t


def bake(threads):
    planes.QUERY_THREADS = threads
    SPENT[0] = 0.0
    objs = demo_selected()
    s = bpy.context.scene.detp
    s.target, s.backend = "VERTEX_COLORS", "GPU"
    t = time.perf_counter()
    r = bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    assert "FINISHED" in r, r
    info = json.loads(s.last_bake_json)
    h = hashlib.sha1()
    for o in objs:
        a = o.data.attributes["DETP_Lighting"]
        v = np.zeros(len(a.data) * 4, np.float32)
        a.data.foreach_get("color", v)
        h.update(v.tobytes())
    return {"seconds": dt, "queries": SPENT[0], "hash": h.hexdigest()[:12],
            **{k: info["timings_s"].get(k) for k in ("trace", "estimate", "total")}}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", default=os.path.join(HERE, "results", "query_threads"))
    a = p.parse_args()
    planes.queries = _timed_queries
    detp_bake.register()
    default = planes.QUERY_THREADS
    bake(default)  # warm: the GL context and shaders
    res = {"machine": machine(), "load": [os.getloadavg()[0]], "runs": {"threads": [], "one": []},
           "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "query_threads": default,
           "cpu_count": os.cpu_count()}
    for k in range(a.rounds):
        for lab in (("threads", "one") if k % 2 == 0 else ("one", "threads")):
            r = bake(default if lab == "threads" else 1)
            res["runs"][lab].append(r)
            print(lab, {x: round(v, 3) if isinstance(v, float) else v for x, v in r.items()}, flush=True)
        res["load"].append(os.getloadavg()[0])
    med = {lab: {x: float(np.median([r[x] for r in rs])) for x in ("queries", "estimate", "trace", "seconds")}
           for lab, rs in res["runs"].items()}
    res["medians"] = med
    same = len({r["hash"] for rs in res["runs"].values() for r in rs}) == 1
    lines = ["# The plane queries on threads against one thread (issue 26's estimate stage)", "",
             f"Made by `bench/query_threads.py` on {res['started']}: the demo Cornell box's vertex bake at the "
             f"operator's defaults (1 M photons, GPU backend), {a.rounds} rounds, the two settings alternated "
             f"in one process. Machine: {res['machine']}; the GPU backend is llvmpipe on the same cores. "
             f"Threads: min(chunks, {res['cpu_count']} cores, QUERY_THREADS {default}). Load average (1 min) "
             "at the start and after each round: " + ", ".join(f"{x:.2f}" for x in res["load"]) +
             ". Wall seconds, medians. The baked values " + ("hash the same in every bake." if same else
                                                               "DIFFER between bakes."), "",
             "| queries | plane queries | estimate stage | tracing | estimate / tracing | whole bake | "
             "each bake's estimate |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for lab, rs in res["runs"].items():
        m = med[lab]
        lines.append(f"| {'threads' if lab == 'threads' else 'one thread'} | {m['queries']:.3f} | "
                     f"{m['estimate']:.3f} | {m['trace']:.3f} | {m['estimate'] / m['trace']:.2f} | "
                     f"{m['seconds']:.2f} | " + ", ".join(f"{r['estimate']:.2f}" for r in rs) + " |")
    lines.append("")
    save_results(a.out, lines, res)


if __name__ == "__main__":
    main()
