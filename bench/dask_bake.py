"""The distributed bake's costs on this machine, and a model of a farm's: bench/results/distributed.{md,json}.

    .venv/bin/python bench/dask_bake.py [--resolution 512] [--batches 8] [--workers 4] [--quick]

(Not bench/distributed.py: bench/ is put on sys.path by scripts and tests, and a file of that name would
shadow the distributed package there.)

Scene: a 4 x 4 x 2.5 m room (grey walls, an area light on the ceiling and a point light), its floor baked to a
lightmap of resolution^2 texels (512^2: M = 262,144 discs), CPU backend, shadow-rayed direct light, the
default batch of 131,072 photons. Measured, side by side in one run:

- in process: the bake's stages; the per-batch time t_b (tracing + estimating one batch);
- on a LocalCluster of --workers processes (loopback): the same bake (checked bit for bit), its wall time,
  bytes sent / received / moved between workers, and the per-batch time on the workers;
- the scheduler's overhead per task: a few hundred no-op tasks through the bake's own task path.

The model (docs/distributed.md, README): a bake of N photons in n_b = ceil(N / B) batches on P machines of
w worker processes each,

    T(P) = T_client + T_start + P S / bw + ceil(n_b / (P w)) (t_b + R / bw) + 2 n_b o_s / (P w)
           + ceil(log2 n_b) (R / bw + t_add) + R / bw

T_client: the stages that stay on the client (discs, clip, direct light, pilot, quantities); T_start: reaching
the cluster and checking its workers; S: the scattered scene and discs (each machine gets a copy); t_b: one
batch; R: one batch's sum (M x 5 float64), moved once per addition in the tree and once to the client; o_s:
the scheduler's time per task (2 tasks per batch: trace+estimate, add); t_add: one addition of two sums.
The tail (the tree's last levels) is sequential. Fitted parameters are this machine's; the farm's network
bandwidth (bw) and cores per machine (w) are assumptions, printed with the table.
"""
import argparse
import dataclasses
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
import numpy as np  # noqa: E402


sys.path.insert(0, HERE)
from speed_accuracy import _import_package, machine  # noqa: E402  (puts this checkout first on sys.path)

_import_package()

from detp_bake.detp_addon import distributed as D  # noqa: E402
from detp_bake.detp_addon import texels as tx  # noqa: E402
from detp_bake.detp_addon.bake import BakeSettings, bake  # noqa: E402
from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene  # noqa: E402

BATCH = 1 << 17
FARM = {"photons": 10 ** 8, "resolution": 512, "machines": (1, 8, 64), "workers_per_machine": 16,
        "bandwidth_Bps": 1.25e9}  # 10 GbE


def room(resolution):
    """(Scene, [DiscSet of the floor's lightmap])."""
    W, D_, H = 4.0, 4.0, 2.5
    c = np.array([[x, y, z] for x in (0, W) for y in (0, D_) for z in (0, H)], float)
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    tris = []
    for a, b, cc, d in quads:
        tris += [(a, b, cc), (a, cc, d)]
    walls = c[np.array(tris)]
    floor = np.array([[[0, 0, 0], [W, 0, 0], [W, D_, 0]], [[0, 0, 0], [W, D_, 0], [0, D_, 0]]], float)
    floor_uv = floor[:, :, :2] / np.array([W, D_])
    keep = np.abs(walls[:, :, 2]).max(axis=1) > 0  # the box's own floor is the baked one
    tri = np.concatenate([floor, walls[keep]])
    albedo = np.concatenate([np.full((2, 3), 0.6), np.full((int(keep.sum()), 3), 0.7)])
    lights = [AreaLight(np.array([2.0, 2.0, 2.45]), np.array([0.5, 0, 0]), np.array([0, 0.5, 0]),
                        np.array([0, 0, -1.0]), np.array([200.0] * 3)),
              PointLight(np.array([0.8, 3.0, 1.6]), np.array([100.0, 80.0, 60.0]))]
    scene = Scene(tri, albedo, np.zeros((len(tri), 3)), lights=lights)
    nrm = np.tile([0.0, 0.0, 1.0], (2, 3, 1))
    r_min = tx.noise_floor_radius(float(scene.areas.sum()), BATCH * 8)
    td = tx.texel_discs("floor", floor, nrm, floor_uv, np.full((2, 3), 0.6), resolution, resolution,
                        tri_verts=np.array([[0, 1, 2], [0, 2, 3]]), min_radius=r_min)
    return scene, [td.discs]


def _task_overhead(cluster, n=400):
    """Wall seconds per task of n no-op tasks through the bake's task path (cluster_entry.call by value)."""
    client = cluster.client
    futs = [client.submit(D._CALL, D._PKG, D._ROOT, "w_echo", i, key=f"detp-echo-warm-{i}", pure=False)
            for i in range(20)]
    client.gather(futs)
    del futs
    t = time.perf_counter()
    futs = [client.submit(D._CALL, D._PKG, D._ROOT, "w_echo", i, key=f"detp-echo-{i}", pure=False) for i in range(n)]
    client.gather(futs)
    wall = time.perf_counter() - t
    import pickle

    spec = len(pickle.dumps(D._CALL)) + len(pickle.dumps((D._PKG, D._ROOT, "w_batch")))
    return wall / n, spec


def model(p, T_client, T_start, S, t_b, R, o_s, t_add, n_b, P, w, bw):
    levels = int(np.ceil(np.log2(max(n_b, 1))))
    return (T_client + T_start + P * S / bw + np.ceil(n_b / (P * w)) * (t_b + R / bw)
            + 2 * n_b * o_s / (P * w) + levels * (R / bw + t_add) + R / bw)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="128^2 texels, 4 batches, 2 workers (a smoke run)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "distributed"))
    ap.add_argument("--markdown-only", action="store_true", help="rewrite OUT.md from OUT.json")
    a = ap.parse_args()
    if a.markdown_only:
        with open(a.out + ".json") as f, open(a.out + ".md", "w") as g:
            g.write(markdown(json.load(f)))
        return
    if a.quick:
        a.resolution, a.batches, a.workers = 128, 4, 2
    scene, discs = room(a.resolution)
    M = len(discs[0])
    settings = BakeSettings(photons=a.batches * BATCH, batch_size=BATCH, backend="CPU", seed=1,
                            direct="shadow_rays", importance=False, radius=float(np.median(discs[0].radii)))
    load0 = os.getloadavg()
    print(f"{machine()}; load {load0[0]:.1f}; {M:,} texel discs; {a.batches} batches of {BATCH:,} photons")

    t = time.perf_counter()
    ref = bake(scene, discs, settings)
    wall_in = time.perf_counter() - t
    tm = ref.timings
    t_b = (tm["trace"] + tm["estimate"]) / a.batches
    T_client = wall_in - tm["trace"] - tm["estimate"]
    print(f"in process: {wall_in:.1f} s, t_b {t_b:.2f} s, client stages {T_client:.1f} s: "
          + ", ".join(f"{k} {v:.2f}" for k, v in tm.items()))

    t = time.perf_counter()
    cluster = D.Cluster.open(workers=a.workers)
    T_start = time.perf_counter() - t
    try:
        runners = []

        def runner(*args):
            runners.append(D.ClusterBatches(cluster, settings, *args))
            return runners[-1]

        t = time.perf_counter()
        got = bake(scene, discs, settings, runner=runner)
        wall_cl = time.perf_counter() - t
        info = runners[0].info()
        runners[0].close()
        same = bool(np.array_equal(got.values[0], ref.values[0]) and np.array_equal(got.noise[0], ref.noise[0]))
        t_b_workers = (got.timings["trace"] + got.timings["estimate"]) / a.batches
        o_s, spec = _task_overhead(cluster)
        t = time.perf_counter()
        x = np.zeros((M, 5))
        for _ in range(5):
            x = x + x
        t_add = (time.perf_counter() - t) / 5
    finally:
        cluster.close()
    load1 = os.getloadavg()
    R = M * 5 * 8
    S = max(info["bytes_sent"] - 6000 * info["tasks"], 0)  # the scatter, sent once (the tasks are ~6 kB each)
    print(f"{a.workers} workers: {wall_cl:.1f} s (+ {T_start:.1f} s start), same bits: {same}; t_b on the workers "
          f"{t_b_workers:.2f} s; {info}")
    print(f"scheduler overhead {o_s * 1e3:.2f} ms/task, task spec {spec} B, t_add {t_add * 1e3:.1f} ms")

    # The check at the small end: this machine, P = 1. (a) with the in-process t_b and min(workers, cores)
    # idle cores: what a quiet machine would give; (b) with the per-batch time the workers measured in this
    # run (the cores were shared with the load): checks the model's structure and overhead terms.
    cores = os.cpu_count() or 1
    w_eff = min(a.workers, cores)
    pred_idle = model(None, T_client, 0.0, S, t_b, R, o_s, t_add, a.batches, 1, w_eff, 5e9)
    pred_load = model(None, T_client, 0.0, S, t_b_workers, R, o_s, t_add, a.batches, 1, a.workers, 5e9)
    print(f"model for this run: {pred_idle:.1f} s on {w_eff} idle cores, {pred_load:.1f} s with the workers' own "
          f"per-batch time; measured {wall_cl:.1f} s")

    farm = []
    n_b = int(np.ceil(FARM["photons"] / BATCH))
    M_f = FARM["resolution"] ** 2
    R_f = M_f * 5 * 8
    S_f = S * M_f / M  # the scatter is mostly the discs: scaled to the farm's lightmap (exact when M = M_f)
    if M != M_f:
        print(f"warning: the farm table takes t_b and the client stages measured at {M:,} discs, not {M_f:,}")
    for P in FARM["machines"]:
        T = model(None, T_client, 5.0, S_f, t_b, R_f, o_s, t_add * M_f / M, n_b, P, FARM["workers_per_machine"],
                  FARM["bandwidth_Bps"])
        farm.append({"machines": P, "workers": P * FARM["workers_per_machine"], "batches": n_b,
                     "batches_per_worker": int(np.ceil(n_b / (P * FARM["workers_per_machine"]))),
                     "predicted_s": round(float(T), 1)})
        print(f"  {P:3d} machines: {T / 60:.1f} min")
    farm_inputs = {"T_client_s": round(T_client, 2), "T_start_s": 5.0, "S_bytes": int(S_f), "t_b_s": round(t_b, 3),
                   "R_bytes": R_f, "o_s_s": round(o_s, 5), "t_add_s": round(t_add * M_f / M, 4), "n_b": n_b}

    res = {"machine": machine(), "load_before": round(load0[0], 2), "load_after": round(load1[0], 2),
           "resolution": a.resolution, "discs": M, "batches": a.batches, "batch_size": BATCH,
           "in_process": {"wall_s": round(wall_in, 2), "per_batch_s": round(t_b, 3),
                          "client_stages_s": round(T_client, 2), "timings_s": {k: round(v, 3) for k, v in tm.items()}},
           "cluster": {"workers": a.workers, "start_s": round(T_start, 2), "wall_s": round(wall_cl, 2),
                       "same_bits": same, "per_batch_on_workers_s": round(t_b_workers, 3), **info},
           "bytes_per_batch": {"task": spec + 400, "result": R}, "bytes_per_bake": info["bytes_sent"]
           + info["bytes_between_workers"] + info["bytes_received"],
           "scheduler_overhead_s_per_task": round(o_s, 5), "t_add_s": round(t_add, 4),
           "check": {"idle_cores": w_eff, "predicted_idle_s": round(float(pred_idle), 2),
                     "predicted_with_workers_t_b_s": round(float(pred_load), 2), "measured_s": round(wall_cl, 2)},
           "farm": {**{k: v for k, v in FARM.items() if k != "machines"}, "inputs": farm_inputs, "table": farm}}
    with open(a.out + ".json", "w") as f:
        json.dump(res, f, indent=2)
    with open(a.out + ".md", "w") as f:
        f.write(markdown(res))
    print(f"wrote {a.out}.json and {a.out}.md")


def markdown(r):
    c, i, f = r["cluster"], r["in_process"], r["farm"]
    mb = 1e6
    lines = [
        "# The distributed bake: measured costs and the farm model (bench/dask_bake.py)", "",
        f"{r['machine']}; load average {r['load_before']} before, {r['load_after']} after (2 cores shared with "
        "other work: wall times are several times a quiet machine's; compare only within this run).", "",
        f"Scene: the floor of a 4 x 4 x 2.5 m room baked to a {r['resolution']}^2 lightmap ({r['discs']:,} texel "
        f"discs), CPU backend, shadow-rayed direct light, {r['batches']} batches of {r['batch_size']:,} photons.", "",
        "| | in process | " + f"LocalCluster, {c['workers']} workers |", "| --- | --- | --- |",
        f"| wall time of the bake | {i['wall_s']:.1f} s | {c['wall_s']:.1f} s (+ {c['start_s']:.1f} s to start "
        "and check the workers) |",
        f"| per batch (trace + estimate) | {i['per_batch_s']:.2f} s | {c['per_batch_on_workers_s']:.2f} s "
        "(on the workers, sharing the cores) |",
        f"| client stages (discs, clip, direct, quantities) | {i['client_stages_s']:.1f} s | the same, on the "
        "client |",
        f"| same bits as in process | | {c['same_bits']} |",
        f"| bytes sent by the client | | {c['bytes_sent'] / mb:.1f} MB (the scene and the discs once, the "
        "tasks) |",
        f"| bytes moved between workers | | {c['bytes_between_workers'] / mb:.1f} MB (the tree's additions, the "
        "scatter's copies) |",
        f"| bytes received by the client | | {c['bytes_received'] / mb:.1f} MB (one sum per pass) |",
        f"| tasks | | {c['tasks']} |", "",
        f"Per batch: a task of {r['bytes_per_batch']['task'] / 1e3:.1f} kB (the by-value entry function, the "
        f"plan, the settings) and a result of {r['bytes_per_batch']['result'] / mb:.1f} MB (M x 5 float64), "
        "moved once to the worker that adds it. Per bake: "
        f"{r['bytes_per_bake'] / mb:.1f} MB in all. Scheduler overhead: "
        f"{r['scheduler_overhead_s_per_task'] * 1e3:.2f} ms per task (no-op tasks through the same path); one "
        f"addition of two sums {r['t_add_s'] * 1e3:.1f} ms.", "",
        "## Model", "",
        "    T(P) = T_client + T_start + P S / bw + ceil(n_b / (P w)) (t_b + R / bw) + 2 n_b o_s / (P w)",
        "           + ceil(log2 n_b) (R / bw + t_add) + R / bw", "",
        "Check at the small end (this machine, P = 1, the workers sharing its cores): predicted "
        f"{r['check']['predicted_idle_s']:.1f} s from the in-process t_b with w = {r['check']['idle_cores']} (the "
        f"cores), {r['check']['predicted_with_workers_t_b_s']:.1f} s from the per-batch time the workers "
        f"themselves measured with w = {c['workers']}; measured {r['check']['measured_s']:.1f} s. (The first "
        "figure holds only while the load stays as it was during the in-process bake: in an earlier run the "
        "load rose from 5.7 to 10.8 between the two and it read 97 s against 271 s measured.)", "",
        f"A {f['resolution']}^2 lightmap of {f['photons']:.0e} photons ({f['inputs']['n_b']} batches of "
        f"{r['batch_size']:,}), machines of {f['workers_per_machine']} worker processes each as fast per core as "
        f"this one's in-process run (at this load: a quiet core is faster), CPU backend, "
        f"{f['bandwidth_Bps'] * 8 / 1e9:.0f} Gbit/s between them; inputs "
        f"{f['inputs']}:", "",
        "| machines | workers | batches per worker | predicted |", "| --- | --- | --- | --- |"]
    for row in f["table"]:
        lines.append(f"| {row['machines']} | {row['workers']} | {row['batches_per_worker']} | "
                     f"{row['predicted_s'] / 60:.1f} min |")
    lines += ["", "With more workers than batches the batch size caps the speed-up: past P w = n_b, smaller "
              "batches (a smaller Ray Memory preference) give each worker work.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
