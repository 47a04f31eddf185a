"""Issue 13's lightmap goal: texel error against a converged Cycles lightmap no worse than Cycles at 64 spp.

    .venv/bin/python bench/lightmap_error.py [--res 64,128] [--ref-spp 1024] [--out bench/results] [--append]

(The committed results: ``--res 64,128``, then ``--res 256 --ref-spp 256 --append``, then (after the lattice
gather) ``--res 256,512 --ref-spp 256 --append --cpu``.)

The five-wall open box of ``bench/lightmap_limits.py`` (2 m walls, white 0.8, red and green side walls, 100 W
point light of radius 0 at (0, 0, 1.5)) built in Blender, one object per wall, each a single quad whose UV map
covers the whole 0..1 square, so every texel of its RES x RES lightmap is covered by a face (there are no margin
texels to exclude; margin 16 on both sides anyway). 4 bounces on both sides (detp max_bounces = 4; Cycles
diffuse_bounces = 4, max_bounces 12).

- detp: the extension's operator at its defaults (1 M photons, shadow rays, GPU backend, automatic radius),
  seeds 1 and 2, Lighting (E/pi) read from each wall's ``<wall>_DETP`` image;
- Cycles: ``bpy.ops.object.bake(type='DIFFUSE', pass_filter={'DIRECT', 'INDIRECT'})`` into a float image on the
  same UV map (Extend margin 16, CPU, no adaptive sampling, no denoising), one wall at a time, 64 spp with seeds
  1 and 2;
- reference: the mean of two Cycles bakes of REF_SPP/2 spp each (seeds 101 and 102) = REF_SPP spp; its own
  noise (of that mean, relative to its mean) is RMS((a - b) / 2) / mean. Cached in bench/cache/.

Score: relative RMSE = RMS(value - ref) / mean(ref) over all texels of the five walls (red channel). The
reference's noise adds in quadrature, so ``*_corrected`` = sqrt(RMSE^2 - ref_noise^2) is given too.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine  # noqa: E402

_import_package()
import bpy  # noqa: E402

import blender_util as U  # noqa: E402
from detp_bake.detp_addon.texels import noise_floor_radius  # noqa: E402

WALLS = [  # (origin, u, v): quad o, o+u, o+u+v, o+v, normal u x v into the box (as tests/test_gpu_limits.py)
    ((-1, -1, 0), (2, 0, 0), (0, 2, 0)), ((-1, -1, 2), (0, 2, 0), (2, 0, 0)),
    ((-1, 1, 0), (2, 0, 0), (0, 0, 2)), ((-1, -1, 0), (0, 2, 0), (0, 0, 2)),
    ((1, -1, 0), (0, 0, 2), (0, 2, 0))]
COLS = [(0.8, 0.8, 0.8)] * 3 + [(0.8, 0.1, 0.1), (0.1, 0.8, 0.1)]
BOUNCES = 4


def build_box():
    U.reset()
    objs = []
    for k, ((o, u, v), col) in enumerate(zip(WALLS, COLS)):
        o, u, v = (np.asarray(x, float) for x in (o, u, v))
        me = bpy.data.meshes.new(f"wall{k}")
        me.from_pydata([o, o + u, o + u + v, o + v], [], [(0, 1, 2, 3)])
        uv = me.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
        me.materials.append(U.diffuse_material(f"wall{k}Mat", col))
        ob = bpy.data.objects.new(f"wall{k}", me)
        bpy.context.scene.collection.objects.link(ob)
        objs.append(ob)
    U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    bpy.context.scene.detp.max_bounces = BOUNCES
    return objs


def cycles(objs, res, spp, seed):
    t = time.perf_counter()
    out = [U.cycles_image_bake(o, res, samples=spp, margin=16, bounces=BOUNCES, seed=seed)[..., 0] for o in objs]
    return np.stack(out), time.perf_counter() - t


def cached_reference(objs, res, spp, cache):
    path = os.path.join(cache, f"lightmap_error_box_{res}_cycles_{spp}spp_{BOUNCES}b.npz")
    if os.path.exists(path):
        z = np.load(path)
        return z["a"], z["b"], float(z["seconds"]), True
    a, ta = cycles(objs, res, spp // 2, 101)
    b, tb = cycles(objs, res, spp // 2, 102)
    os.makedirs(cache, exist_ok=True)
    np.savez_compressed(path, a=a, b=b, seconds=ta + tb)
    return a, b, ta + tb, False


def detp(objs, res, seed, out_dir, backend="GPU"):
    s = bpy.context.scene.detp
    s.target, s.resolution, s.uv_map, s.margin = "IMAGE_TEXTURES", res, "UVMap", 16
    s.photons, s.direct, s.backend, s.radius, s.max_bounces, s.seed = 1_000_000, "SHADOW_RAYS", backend, 0.0, BOUNCES, seed
    s.quantity = "LIGHTING"
    s.output_dir = out_dir + os.sep
    U.select_only(objs)
    t = time.perf_counter()
    r = bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    if r != {"FINISHED"}:
        raise RuntimeError(f"detp bake returned {r}")
    info = json.loads(s.last_bake_json)
    return np.stack([U.image_pixels(bpy.data.images[f"{o.name}_DETP"])[..., 0] for o in objs]), dt, info


def rrmse(x, ref):
    return float(np.sqrt(np.mean((x - ref) ** 2)) / ref.mean())


def load():
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def run(res, ref_spp, cache, out_dir, cpu=False):
    print(f"== {res}^2", flush=True)
    objs = build_box()
    row = {"res": res, "texels": 5 * res * res, "load_start": round(load(), 2)}
    a, b, ref_s, hit = cached_reference(objs, res, ref_spp, cache)
    ref = (a + b) / 2
    ref_noise = float(np.sqrt(np.mean(((a - b) / 2) ** 2)) / ref.mean())
    print(f"  reference {ref_spp} spp: {ref_s:.1f} s{' (cached)' if hit else ''}, own noise {ref_noise:.4f}",
          flush=True)
    row.update(ref_spp=ref_spp, ref_seconds=round(ref_s, 1), ref_cached=hit, ref_noise=ref_noise,
               ref_mean=float(ref.mean()))
    cyc, det = [], []
    for seed in (1, 2):
        c, tc = cycles(objs, res, 64, seed)
        d, td, info = detp(objs, res, seed, out_dir)
        print(f"  seed {seed}: Cycles 64 spp {tc:.1f} s rrmse {rrmse(c, ref):.4f}; detp {td:.1f} s "
              f"({info.get('backend')}) rrmse {rrmse(d, ref):.4f}", flush=True)
        cyc.append((c, tc))
        det.append((d, td, info))
    if cpu:  # the CPU backend, seed 1, after the GPU pairs (same operator, same defaults otherwise)
        d, td, info = detp(objs, res, 1, out_dir, backend="CPU")
        print(f"  CPU backend seed 1: {td:.1f} s rrmse {rrmse(d, ref):.4f}", flush=True)
        row["detp_cpu"] = {"seed": 1, "seconds": round(td, 2), "rrmse": rrmse(d, ref), "backend": info.get("backend"),
                           "timings_s": info.get("timings_s")}
    row["load_end"] = round(load(), 2)
    corr = lambda e: float(np.sqrt(max(e ** 2 - ref_noise ** 2, 0.0)))  # noqa: E731
    row["cycles64"] = [{"seed": s, "seconds": round(t, 2), "rrmse": rrmse(c, ref), "rrmse_corrected": corr(rrmse(c, ref)),
                        "mean_ratio": float(c.mean() / ref.mean())} for s, (c, t) in zip((1, 2), cyc)]
    row["detp"] = [{"seed": s, "seconds": round(t, 2), "rrmse": rrmse(d, ref), "rrmse_corrected": corr(rrmse(d, ref)),
                    "mean_ratio": float(d.mean() / ref.mean()), "backend": info.get("backend"),
                    "renderer": info.get("renderer"), "expected_error": info.get("expected_relative_rmse"),
                    "timings_s": info.get("timings_s"),
                    "median_relative_noise": info.get("median_relative_noise")}
                   for s, (d, t, info) in zip((1, 2), det)]
    # Each side's own noise per run, from its two seeds: RMS((x1 - x2)) / sqrt 2 / mean(ref).
    row["cycles64_noise"] = float(np.sqrt(np.mean((cyc[0][0] - cyc[1][0]) ** 2) / 2) / ref.mean())
    row["detp_noise"] = float(np.sqrt(np.mean((det[0][0] - det[1][0]) ** 2) / 2) / ref.mean())
    # Bias of detp (blur, wall corrections): the RMSE of its two-seed mean beyond what noise explains.
    dm = (det[0][0] + det[1][0]) / 2
    row["detp_mean2_rrmse"] = rrmse(dm, ref)
    row["detp_bias_rms"] = float(np.sqrt(max(rrmse(dm, ref) ** 2 - row["detp_noise"] ** 2 / 2 - ref_noise ** 2, 0)))
    # Per wall, for the table.
    row["walls"] = {o.name: {"ref_mean": float(ref[i].mean()),
                             "detp_rrmse": float(np.mean([rrmse(d[i], ref[i]) for d, _, _ in det])),
                             "cycles64_rrmse": float(np.mean([rrmse(c[i], ref[i]) for c, _ in cyc]))}
                    for i, o in enumerate(objs)}
    return row


def write_md(rows, path, meta):
    L = ["# Lightmap texel error against converged Cycles (issue 13)", "",
         "`bench/lightmap_error.py`: the five-wall open box of `bench/lightmap_limits.py` (one quad per wall, UVs "
         "covering the whole image, so every texel is covered by a face: no margin texels), 4 bounces on both "
         "sides (detp `max_bounces` 4; Cycles `diffuse_bounces` 4). Lighting = E/pi on both sides (red channel). "
         "Reference: Cycles DIFFUSE (DIRECT+INDIRECT) image bake, mean of two seeds of half the reference's spp "
         "(1024 spp = 2 x 512 unless the table says otherwise); its noise from those two seeds. detp at the extension's defaults (1 M photons, shadow rays, GPU backend, "
         "automatic radius), seeds 1 and 2; Cycles 64 spp, seeds 1 and 2 (CPU, no adaptive sampling, no "
         "denoising, Extend margin 16). Relative RMSE = RMS(value - ref) / mean(ref) over all texels of the five "
         "walls; *corrected* subtracts the reference's own noise in quadrature.", "",
         f"Machine: {meta['machine']}; GPU backend renderer: {meta['renderer']}. Load average during the runs: "
         f"{meta['loads']} (2 cores shared with other sessions: the times are side by side in one run, "
         "noisy).", "",
         "| res | texels | ref spp, noise | detp rRMSE (seed 1, 2) | corrected | Cycles 64 spp rRMSE (seed 1, 2) | "
         "corrected | detp time | Cycles 64 time | error goal met (corrected detp / Cycles) |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        d, c = r["detp"], r["cycles64"]
        dm = np.mean([x["rrmse_corrected"] for x in d])
        cm = np.mean([x["rrmse_corrected"] for x in c])
        L.append(f"| {r['res']}² | {r['texels']:,} | {r['ref_spp']}, {r['ref_noise']:.4f} | {d[0]['rrmse']:.4f}, {d[1]['rrmse']:.4f} | "
                 f"{dm:.4f} | {c[0]['rrmse']:.4f}, {c[1]['rrmse']:.4f} | {cm:.4f} | "
                 f"{d[0]['seconds']:.1f} s, {d[1]['seconds']:.1f} s | {c[0]['seconds']:.1f} s, {c[1]['seconds']:.1f} s | "
                 f"{'yes' if dm <= cm else 'no'} ({dm / cm:.2f}x error) |")
    L += ["", "Time, side by side in the same run (detp: the whole operator, Blender's side included; Cycles: the "
          "five bakes):", "",
          "| res | detp GPU backend (mean of 2) | detp CPU backend (seed 1) | Cycles 64 spp (mean of 2) | detp / Cycles "
          "(GPU, CPU) |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        dg = np.mean([x["seconds"] for x in r["detp"]])
        cc = np.mean([x["seconds"] for x in r["cycles64"]])
        cp = r.get("detp_cpu")
        L.append(f"| {r['res']}² | {dg:.1f} s | {cp['seconds']:.1f} s (rRMSE {cp['rrmse']:.4f}) | {cc:.1f} s | "
                 f"{dg / cc:.2f}x, {cp['seconds'] / cc:.2f}x |" if cp else
                 f"| {r['res']}² | {dg:.1f} s | not run | {cc:.1f} s | {dg / cc:.2f}x |")
    L += ["", "Noise and bias (relative to the reference mean):", "",
          "| res | detp noise per run | detp mean of 2 rRMSE | detp bias (RMS, noise removed) | detp mean / ref | "
          "Cycles 64 noise per run | Cycles mean / ref | detp radius r = max(footprint, floor) | reference time |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        rm = max(2.0 / r["res"], noise_floor_radius(20.0, 1_000_000))  # r = max(footprint, floor); 20 m^2
        L.append(f"| {r['res']}² | {r['detp_noise']:.4f} | {r['detp_mean2_rrmse']:.4f} | {r['detp_bias_rms']:.4f} | "
                 f"{np.mean([x['mean_ratio'] for x in r['detp']]):.4f} | {r['cycles64_noise']:.4f} | "
                 f"{np.mean([x['mean_ratio'] for x in r['cycles64']]):.4f} | "
                 f"{rm * 100:.2f} cm | {r['ref_seconds']:.0f} s"
                 f"{' (cached)' if r['ref_cached'] else ''} |")
    L += ["", "Per wall (mean of the two seeds' rRMSE, each wall against its own reference mean):", "",
          "| res | wall | ref mean (E/pi) | detp rRMSE | Cycles 64 rRMSE |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        for n, w in r["walls"].items():
            L.append(f"| {r['res']}² | {n} | {w['ref_mean']:.3f} | {w['detp_rrmse']:.4f} | {w['cycles64_rrmse']:.4f} |")
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", default="64,128")
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--cache", default=os.path.join(HERE, "cache"))
    ap.add_argument("--cpu", action="store_true", help="also bake seed 1 on the CPU backend")
    ap.add_argument("--append", action="store_true",
                    help="keep the rows of the other resolutions already in OUT/lightmap_error.json")
    a = ap.parse_args()
    import detp_bake

    detp_bake.register()
    rows, old, loads = [], [], []
    jpath = os.path.join(a.out, "lightmap_error.json")
    if a.append and os.path.exists(jpath):
        with open(jpath) as f:
            prev = json.load(f)
        old, loads = prev["rows"], [prev["meta"]["loads"]]
    with tempfile.TemporaryDirectory() as tmp:
        for res in [int(x) for x in a.res.split(",")]:
            rows.append(run(res, a.ref_spp, a.cache, tmp, a.cpu))
            done = {r["res"] for r in rows}
            allrows = sorted([r for r in old if r["res"] not in done] + rows, key=lambda r: r["res"])
            meta = {"machine": machine(), "renderer": rows[0]["detp"][0]["renderer"],
                    "loads": ", ".join(loads + [f"{r['load_start']}-{r['load_end']} ({r['res']}²)" for r in rows]),
                    "commit": subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"],
                                             capture_output=True, text=True).stdout.strip()}
            os.makedirs(a.out, exist_ok=True)
            with open(os.path.join(a.out, "lightmap_error.json"), "w") as f:
                json.dump({"meta": meta, "rows": allrows}, f, indent=1)
            write_md(allrows, os.path.join(a.out, "lightmap_error.md"), meta)
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "walls"}), flush=True)


if __name__ == "__main__":
    main()
