"""Error against time, with and without denoising, beside Cycles (issue 27): bench/lightmap_error.py's five-wall
box (the "128² Cornell lightmap" of the issue), 128² lightmaps, against a converged Cycles lightmap (1024 spp, the
mean of two 512-spp bakes, cached in bench/cache/ as lightmap_error.py caches it).

    .venv/bin/python bench/denoise_chart.py [--photons 250000,500000,1000000,2000000] [--spp 16,32,64,128,256]
        [--res 128] [--ref-spp 1024] [--backend CPU] [--out bench/results/denoise_chart]

For each photon count, one bake (seed 1) per mode:
- ``OFF``: the estimate as it is;
- ``TEXEL``: the extension's texel filter (denoise ON, the default);
- ``OIDN``: the extension's Denoise 'OIDN': discs of half the texel spacing (no noise floor), then Open Image
  Denoise through Blender's compositor (operators/oidn.py) guided by the texels' albedo and normals; its time
  includes OIDN's.
Cycles: its DIFFUSE (DIRECT+INDIRECT) bake at each spp (seed 1), 4 bounces, as lightmap_error.py bakes it.

Error: RMS over the five walls' texels of (value - ref) / mean(ref), red channel; ``corrected``: the reference's
own noise (from its two halves) taken out in quadrature. Time: the bake's wall time (detp: prepare + run, as
the operator spends it less the write; Cycles: the five bakes), on a machine shared with other sessions: the
times are side by side in one run, not claims.
"""
import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import lightmap_error as LE  # noqa: E402  (links the package, imports bpy)
import bpy  # noqa: E402

U = LE.U


def bake_modes(objs, res, photons, mode, seed, backend, channel=0):
    """One bake through the operator's steps (prepare, run, and for OIDN the writer's denoising,
    bake_job._oidn) at denoise ``mode`` (OFF, ON = the texel filter, OIDN); returns (images of one channel or
    all three (None), seconds, expected error reported, median disc radius)."""
    from detp_bake.operators import bake_job as BJ

    s = bpy.context.scene.detp
    s.target, s.resolution, s.uv_map, s.margin = "IMAGE_TEXTURES", res, "UVMap", 16
    s.photons, s.direct, s.backend, s.radius, s.max_bounces, s.seed = (photons, "SHADOW_RAYS", backend, 0.0,
                                                                        LE.BOUNCES, seed)
    s.quantity = "LIGHTING"
    s.denoise = mode
    U.select_only(objs)
    t = time.perf_counter()
    job = BJ.prepare(bpy.context)
    rep = BJ.run(job)
    values = BJ._oidn(job, rep) if job.oidn else rep.values
    dt = time.perf_counter() - t
    ch = slice(None) if channel is None else channel
    imgs = np.stack([BJ.lightmap_pixels(td, v, job.margin)[..., ch] for td, v in zip(job.texels, values)])
    r = float(np.median(np.concatenate([td.discs.radii for td in job.texels])))
    BJ.discard(job)
    return imgs, dt, rep.denoise.get("expected_relative_rmse") if rep.denoise else rep.expected_error, r, \
        (rep.denoise or {}).get("oidn_s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--photons", default="250000,500000,1000000,2000000")
    ap.add_argument("--spp", default="16,32,64,128,256")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--backend", default="CPU")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "denoise_chart"))
    ap.add_argument("--replot", action="store_true", help="redraw the chart and table from the JSON")
    args = ap.parse_args()
    if args.replot:
        with open(args.out + ".json") as f:
            z = json.load(f)
        chart(z["rows"], z["meta"], args.out + ".png")
        table(z["rows"], z["meta"], args.out + ".md")
        return
    import detp_bake

    detp_bake.register()
    objs = LE.build_box()
    a, b, ref_s, hit = LE.cached_reference(objs, args.res, args.ref_spp, os.path.join(HERE, "cache"))
    ref = (a + b) / 2
    ref_noise = float(np.sqrt(np.mean(((a - b) / 2) ** 2)) / ref.mean())
    print(f"reference {args.ref_spp} spp ({'cached' if hit else f'{ref_s:.0f} s'}), own noise {ref_noise:.4f}",
          flush=True)

    def score(img):
        e = LE.rrmse(img, ref)
        return e, float(np.sqrt(max(e * e - ref_noise ** 2, 0.0)))

    rows = []
    load0 = LE.load()
    for n in [int(x) for x in args.photons.split(",") if x]:
        for mode in ("OFF", "ON", "OIDN"):
            img, sec, expected, radius, oidn_s = bake_modes(objs, args.res, n, mode, args.seed, args.backend)
            e, c = score(img)
            row = {"method": {"ON": "TEXEL"}.get(mode, mode), "photons": n, "seconds": round(sec, 2), "error": e,
                   "corrected": c, "expected_error": expected, "mean_over_ref": float(img.mean() / ref.mean()),
                   "radius_median": radius, "oidn_s": oidn_s, "load": LE.load()}
            rows.append(row)
            print(row, flush=True)
    for spp in [int(x) for x in args.spp.split(",") if x]:
        img, sec = LE.cycles(objs, args.res, spp, args.seed)
        e, c = score(img)
        row = {"method": "CYCLES", "spp": spp, "seconds": round(sec, 2), "error": e, "corrected": c,
               "mean_over_ref": float(img.mean() / ref.mean()), "load": LE.load()}
        rows.append(row)
        print(row, flush=True)
    meta = {"scene": "bench/lightmap_error.py's five-wall box, 5 walls of 128² texels (one quad each)",
            "res": args.res, "ref_spp": args.ref_spp, "ref_noise": ref_noise, "backend": args.backend,
            "seed": args.seed, "machine": LE.machine(), "load_start": load0, "load_end": LE.load(),
            "time_note": "side by side in one run on a machine shared with other sessions: not claims"}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1)
    chart(rows, meta, args.out + ".png")
    table(rows, meta, args.out + ".md")


def chart(rows, meta, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.6))
    style = {"OFF": ("o-", "detp, undenoised (Denoise Off)"), "TEXEL": ("s-", "detp + texel filter (Denoise On)"),
             "OIDN": ("^-", "detp + Blender's OIDN on discs of half the spacing (the default)"),
             "CYCLES": ("D-", "Cycles bake (no denoising)")}
    for m, (mk, label) in style.items():
        rr = sorted([r for r in rows if r["method"] == m], key=lambda r: r.get("photons", r.get("spp")))
        if not rr:
            continue
        ax.plot([r["seconds"] for r in rr], [100 * r["corrected"] for r in rr], mk, label=label)
        for r in rr:
            tag = f"{r['photons'] / 1e6:g}M" if m != "CYCLES" else f"{r['spp']}"
            if m in ("OFF", "CYCLES", "OIDN"):
                ax.annotate(tag, (r["seconds"], 100 * r["corrected"]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
    ax.axhline(2.7, color="grey", lw=0.8, ls=":")
    ax.text(0.01, 2.75, "goal 2.7%", fontsize=7, color="grey", transform=ax.get_yaxis_transform())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("bake time, s (shared 2-core machine, one run)")
    ax.set_ylabel("texel error vs Cycles-%d, %% (its noise taken out)" % meta["ref_spp"])
    ax.set_title("128² five-wall box lightmaps: error against time (labels: photons / spp)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def table(rows, meta, path):
    lines = [f"# Error against time, with and without denoising, beside Cycles (`bench/denoise_chart.py`)", "",
             f"{meta['scene']}; against Cycles at {meta['ref_spp']} spp (own noise {meta['ref_noise']:.2%}, "
             f"taken out in quadrature: *corrected*); detp {meta['backend']} backend, seed {meta['seed']}; "
             f"{meta['machine']}, load {meta['load_start']:.1f} → {meta['load_end']:.1f}: "
             f"{meta['time_note']}. Chart: `denoise_chart.png`.", "",
             "| method | photons / spp | time | error | corrected | mean / ref | expected (reported) | disc radius |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        q = f"{r['photons']:,}" if "photons" in r else f"{r['spp']} spp"
        ex = r.get("expected_error")
        lines.append(f"| {r['method']} | {q} | {r['seconds']:.1f} s"
                     + (f" (OIDN {r['oidn_s']:.1f} s)" if r.get("oidn_s") else "")
                     + f" | {r['error']:.2%} | {r['corrected']:.2%} | {r['mean_over_ref']:.4f} | "
                     + (f"{ex:.2%}" if ex else "") + " | "
                     + (f"{100 * r['radius_median']:.2f} cm" if r.get("radius_median") else "") + " |")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
