"""Speed against accuracy: detp_bake (GPU, CPU), a hit-point photon map and Cycles, on five scenes.

    .venv/bin/python bench/speed_accuracy.py [--quick] [--scenes cornell,open_plane] [--backends CPU,GPU]

Error metric: relative RMSE = RMS over vertices of (value - reference) / mean(reference), on LIGHTING (E/pi).
References: closed forms (docs/reference.md), and for the Cornell box a Cycles vertex bake at 2048 spp (kept in
bench/refs/ with the command that made it), at Cycles' default bounce limits (4 diffuse, as detp's default) and
at 64 (the converged light: the table's last column, with a detp and a Cycles row at 64 bounces). On the Cornell box an "interior" error leaves out the vertices
on contact lines (floor at the walls and under the blocks' edges), where a vertex bake is ill-defined.
All methods run in this one process, on this machine, named in the output.
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

from seed_table import check_engine as _import_package  # noqa: E402  (the benches' one check)


_import_package()
import bpy  # noqa: E402

import scenes as S  # noqa: E402
from scenes import detp_run  # noqa: E402
import photon_map  # noqa: E402


def save_results(path, lines, res):
    """A benchmark's table (``lines``) to ``path``.md and its results to ``path``.json; the table printed."""
    with open(path + ".md", "w") as f:
        f.write("\n".join(lines))
    with open(path + ".json", "w") as f:
        json.dump(res, f, indent=1)
    print("\n".join(lines))


def machine():
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {cpu}, {platform.system()} {platform.release()}"


def rel_rmse(vals, refs, masks=None):
    v = np.concatenate(vals)
    r = np.concatenate(refs)
    if masks is not None:
        m = np.concatenate(masks)
        v, r = v[m], r[m]
    return float(np.sqrt(np.mean((v - r) ** 2)) / np.mean(r))


def photon_map_run(objs, photons, seed=0):
    from detp_bake.detp_addon.bake import AUTO_GROW_CAP, auto_radius_scale
    from detp_bake.detp_addon.discs import build_discs
    from detp_bake.detp_addon.emission import scene_bounds
    from detp_bake.detp_addon.photons import PhotonTracer
    from detp_bake.operators.extract import extract_bake_mesh, extract_scene

    t = time.perf_counter()
    dg = bpy.context.evaluated_depsgraph_get()
    scene = extract_scene(dg)
    meshes = [extract_bake_mesh(o, dg) for o in objs]
    # The radius detp's automatic rule gives at this photon count (scaled spacing, capped), so both
    # estimators see the same neighbourhood.
    cap = AUTO_GROW_CAP * scene_bounds(scene).radius
    radii = np.concatenate([build_discs(m, radius_scale=auto_radius_scale(photons), grow_cap=cap).radii
                            for m in meshes])
    r = float(np.median(radii))
    tracer = PhotonTracer(scene, max_bounces=bpy.context.scene.detp.max_bounces, seed=seed)
    segs = list(tracer.batches(photons))
    pts, pw, dirs = photon_map.hit_points(segs)
    out = []
    for o in objs:
        E = photon_map.estimate(pts, pw, dirs, S.world_vertices(o), S.vertex_normals(o), r)
        out.append(E[:, 0] / np.pi)
    return out, time.perf_counter() - t, r


def region_error(name, vals, refs):
    """The failure-case figure of a scene: mean relative bias in its region, or the leak (see scenes.REGIONS)."""
    if name not in S.REGIONS:
        return None
    _, masks = S.REGIONS[name]
    v = np.concatenate([x[m] for x, m in zip(vals, masks)])
    r = np.concatenate([x[m] for x, m in zip(refs, masks)])
    if name == "thin_wall":
        return float(v.mean() / np.concatenate(refs).mean() * 2)  # the lit floor is half the vertices
    return float(v.mean() / r.mean() - 1)


def contact_mask(objs):
    """Vertices of the Cornell box that lie on a contact line (a wall's edge, or a block's base on the floor)."""
    masks = []
    for o in objs:
        P = S.world_vertices(o)
        on_edge = (np.abs(np.abs(P) - np.array([1.0, 1.0, 1.0])) < 1e-4).any(axis=1) & (o.name != "TallBlock") & (
            o.name != "ShortBlock")
        on_floor = np.zeros(len(P), dtype=bool)
        if o.name in ("TallBlock", "ShortBlock"):
            on_floor = P[:, 2] < 1e-4
        floor_edge = (np.abs(P[:, 2]) < 1e-4) | (np.abs(P[:, 2] - 2) < 1e-4)
        masks.append(~(on_edge | on_floor | (floor_edge & (o.name in ("LeftWall", "RightWall", "BackWall")))))
    return masks


def run(args):
    cache = os.path.join(HERE, "cache")
    import detp_bake

    detp_bake.register()
    q = args.quick
    photon_counts = [30_000, 100_000] if q else [30_000, 40_000, 50_000, 100_000, 300_000, 1_000_000, 3_000_000]
    if args.photons:
        photon_counts = args.photons
    cycles_samples = [4, 16] if q else [4, 16, 64, 256, 1024]
    # Cycles' rows from an earlier run's JSON (same scenes, same machine): Cycles at high spp costs minutes.
    committed = json.load(open(args.cycles_from)) if args.cycles_from else None
    results = {"machine": machine(), "renderer": None, "metric": "relative RMSE of E/pi vs reference",
               "scenes": {}}
    for name in args.scenes:
        print(f"== {name}", flush=True)
        objs, refs = S.SCENES[name]()
        masks = ref64 = None
        rows = []
        if refs is None:
            ref_spp = 256 if q else 2048
            ref_dir = os.path.join(HERE, "refs") if not q else cache
            refs, ref_s = S.cached_cycles_reference(name, objs, ref_spp, ref_dir)
            masks = contact_mask(objs)
            results["scenes"].setdefault(name, {})["reference"] = f"Cycles {ref_spp} spp ({ref_s:.1f} s)"
            if name == "cornell" and args.ref64:
                # The same at Cycles' bounce limits raised to 64 (diffuse and total): the converged light, which
                # a 4-bounce bake of either renderer reads a few per cent below.
                ref64, ref64_s = S.cached_cycles_reference(name, objs, ref_spp, ref_dir, bounces=64)
                results["scenes"][name]["reference64"] = f"Cycles {ref_spp} spp, 64 bounces ({ref64_s:.1f} s)"
        else:
            results["scenes"].setdefault(name, {})["reference"] = "closed form"
        nverts = int(sum(len(o.data.vertices) for o in objs))
        for backend in args.backends:
            for n in photon_counts:
                if backend == "CPU" and n > args.cpu_max_photons:
                    continue
                vals, dt, info = detp_run(objs, n, backend)
                if info["backend"] != backend:
                    print(f"  detp {backend} fell back to {info['backend']}; skipped", flush=True)
                    break
                results["renderer"] = results["renderer"] or info["renderer"]
                row = {"method": f"detp {backend}", "param": n, "seconds": dt, "error": rel_rmse(vals, refs),
                       "timings": info["timings_s"]}
                if masks is not None:
                    row["error_interior"] = rel_rmse(vals, refs, masks)
                row["region"] = region_error(name, vals, refs)
                row["_vals"] = vals
                rows.append(row)
                print(f"  detp {backend} {n:>9,} photons: {dt:7.2f} s  error {row['error']:.4f}", flush=True)
        for n in ([x for x in photon_counts if 50_000 <= x <= 300_000][:3] or photon_counts[:3]) if args.photon_map else []:
            vals, dt, r = photon_map_run(objs, n)
            row = {"method": "photon map", "param": n, "seconds": dt, "error": rel_rmse(vals, refs), "radius": r}
            if masks is not None:
                row["error_interior"] = rel_rmse(vals, refs, masks)
            row["region"] = region_error(name, vals, refs)
            row["_vals"] = vals
            rows.append(row)
            print(f"  photon map {n:>9,} photons: {dt:7.2f} s  error {row['error']:.4f}", flush=True)
        if committed is not None:
            old = committed["scenes"][name]["rows"]
            for r in old:
                if r["method"] == "Cycles" and r["param"] in cycles_samples:
                    rows.append(dict(r, committed=args.cycles_from, committed_machine=committed.get("machine", "")))
                    print(f"  Cycles {r['param']:>5} spp: {r['seconds']:7.2f} s  error {r['error']:.4f} (from "
                          f"{args.cycles_from})", flush=True)
        for spp in (cycles_samples if committed is None else []):
            vals, dt = S.cycles_bake(objs, spp, seed=7)
            row = {"method": "Cycles", "param": spp, "seconds": dt, "error": rel_rmse(vals, refs)}
            if masks is not None:
                row["error_interior"] = rel_rmse(vals, refs, masks)
            row["region"] = region_error(name, vals, refs)
            row["_vals"] = vals
            rows.append(row)
            print(f"  Cycles {spp:>5} spp: {dt:7.2f} s  error {row['error']:.4f}", flush=True)
        if ref64 is not None:
            rows += bounce_rows(objs, refs, masks)
            for r in rows:
                r["error_ref64"] = rel_rmse(r.pop("_vals"), ref64) if "_vals" in r else None
        for r in rows:
            r.pop("_vals", None)
        results["scenes"][name].update(vertices=nverts, rows=rows, region=S.REGIONS.get(name, ("",))[0])
        if name == "cornell" and 64 in cycles_samples and "GPU" in args.backends:
            results["scenes"][name]["side_by_side"] = side_by_side(objs, refs, rows)
        if name == "cornell" and 1024 in cycles_samples and 64 in cycles_samples and "GPU" in args.backends \
                and args.side_1024:
            results["scenes"][name]["side_by_side_1024"] = side_by_side(objs, refs, rows, rounds=2, spp=1024,
                                                                        time_spp=64)
        if name in args.bias_variance:
            results["scenes"][name]["bias_variance"] = bias_variance(objs, refs, args, q)
            results["scenes"][name]["bias_variance_photons"] = 100_000 if q else 300_000
    return results


def bounce_rows(objs, refs, masks, photons=1_000_000, spp=64):
    """detp (GPU) and Cycles with their bounce limits raised to 64, for the table against the 64-bounce
    reference; the scene's limits are restored afterwards."""
    props, cyc = bpy.context.scene.detp, bpy.context.scene.cycles
    old = props.max_bounces, cyc.diffuse_bounces, cyc.max_bounces
    out = []
    try:
        props.max_bounces = 64
        vals, dt, _ = detp_run(objs, photons, "GPU")
        out.append({"method": "detp GPU, 64 bounces", "param": photons, "seconds": dt, "_vals": vals})
        vals, dt = S.cycles_bake(objs, spp, seed=7, bounces=64)
        out.append({"method": "Cycles, 64 bounces", "param": spp, "seconds": dt, "_vals": vals})
    finally:
        props.max_bounces, cyc.diffuse_bounces, cyc.max_bounces = old
    for r in out:
        r["error"] = rel_rmse(r["_vals"], refs)
        r["error_interior"] = rel_rmse(r["_vals"], refs, masks)
        r["region"] = None
        print(f"  {r['method']} {r['param']:,}: {r['seconds']:.2f} s", flush=True)
    return out


def side_by_side(objs, refs, rows, rounds=3, spp=64, time_spp=None):
    """Issue 5's goal measured side by side: Cycles at ``spp`` (64) and detp (GPU) at the photon count where
    the table's curve reaches Cycles' error, alternated ``rounds`` times (this machine's speed drifts by up to
    2x over minutes, so the two are timed in turns); medians of the times, and each run's error.

    ``time_spp``: Cycles is baked at that sample count instead and its time scaled by the table's ratio of
    the two counts' times (Cycles' time is linear in spp: 2.70, 10.53, 42.18 s at 64, 256, 1024 here), so
    Cycles-1024's time is measured beside detp without baking 1024 spp again; its error is the table's."""
    crow = next(r for r in rows if r["method"] == "Cycles" and r["param"] == spp)
    target = crow["error"]
    scale = 1.0
    if time_spp is not None:
        trow = next(r for r in rows if r["method"] == "Cycles" and r["param"] == time_spp)
        scale = crow["seconds"] / trow["seconds"]
    # The photon count where detp's error curve crosses Cycles' (log-log between the table's counts),
    # rounded up to 5,000: a count of the table would overshoot or miss by a seed's noise.
    n = at_error([r for r in rows if r["method"] == "detp GPU"], target, "param")
    if n is None:
        return None
    n = int(-(-n // 5000) * 5000)
    out = {"photons": n, "cycles_spp": spp, "time_spp": time_spp, "time_scale": scale, "detp": [], "cycles": []}
    for k in range(rounds):
        vals, dt, _ = detp_run(objs, n, "GPU", seed=100 + k)
        out["detp"].append({"seconds": dt, "error": rel_rmse(vals, refs)})
        vals, dt = S.cycles_bake(objs, time_spp or spp, seed=100 + k)
        err = rel_rmse(vals, refs) if time_spp is None else target
        out["cycles"].append({"seconds": dt * scale, "error": err, "baked_seconds": dt})
        print(f"  side by side {k}: detp {n:,} photons {out['detp'][-1]['seconds']:.2f} s "
              f"({out['detp'][-1]['error']:.4f}), Cycles {time_spp or spp} spp {dt:.2f} s"
              + (f" (x {scale:.2f} = {spp} spp)" if time_spp else f" ({err:.4f})"), flush=True)
    out["detp_median_s"] = float(np.median([x["seconds"] for x in out["detp"]]))
    out["cycles_median_s"] = float(np.median([x["seconds"] for x in out["cycles"]]))
    out["ratio"] = out["detp_median_s"] / out["cycles_median_s"]
    return out


def bias_variance(objs, refs, args, quick):
    """Bias^2 and variance of detp over the disc radius (scale of the automatic radius), two seeds each."""
    from detp_bake.operators import bake_job

    out = []
    n = 100_000 if quick else 300_000
    props = bpy.context.scene.detp
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in objs)
    for scale in (0.5, 1.0, 2.0, 3.0):
        runs = []
        for seed in (1, 2):
            props.photons, props.backend, props.seed, props.radius = n, args.backends[0], seed, 0.0
            job = bake_job.prepare(bpy.context)
            job.settings.radius_scale = scale
            rep = bake_job.run(job)
            runs.append([v[np.maximum(ds.element_to_disc, 0), 0] if ds.domain == "POINT" else None
                         for ds, v in zip(rep.discs, rep.values)])
        ok = [i for i, v in enumerate(runs[0]) if v is not None]
        a = np.concatenate([runs[0][i] for i in ok])
        b = np.concatenate([runs[1][i] for i in ok])
        r = np.concatenate([refs[i] for i in ok])
        # Two seeds: var of one run = E[(a-b)^2]/2; the mean of two has half that, so bias^2 = MSE(mean) - var/2.
        var = float(np.mean((a - b) ** 2) / 2) / np.mean(r) ** 2
        mse = float(np.mean(((a + b) / 2 - r) ** 2)) / np.mean(r) ** 2
        bias2 = max(mse - var / 2, 0.0)
        out.append({"radius_scale": scale, "bias2": bias2, "variance": var, "rmse": float(np.sqrt(bias2 + var))})
        print(f"  radius x{scale}: bias^2 {bias2:.2e} variance {var:.2e}", flush=True)
    return out


def at_error(rows, target, key="seconds"):
    """``key`` (seconds, photons) at which a method's (key, error) curve reaches ``target``, log-log
    interpolated; its first point if that is already there, None if the curve never gets there."""
    rows = sorted(rows, key=lambda r: r[key])
    for a, b in zip(rows, rows[1:]):
        if a["error"] > target >= b["error"]:
            f = np.log(a["error"] / target) / np.log(a["error"] / b["error"])
            return float(np.exp(np.log(a[key]) + f * np.log(b[key] / a[key])))
    if rows and rows[0]["error"] <= target:
        return float(rows[0][key])
    return None


def goal_line(rows):
    """Issue 5's goal on the Cornell box: detp at Cycles-64's error in at most a fifth of Cycles' time."""
    cyc = [r for r in rows if r["method"] == "Cycles" and r["param"] == 64]
    if not cyc:
        return None
    c = cyc[0]
    if c.get("committed"):
        # Cycles' times are from another run (another load, maybe another machine): no time ratio here; the
        # side-by-side lines below are the measured ones.
        out = ["Cycles' rows are from an earlier run, so the table's times are not compared here (see the "
               "side-by-side lines)."]
        for spp in (64, 256, 1024):
            cc = [r for r in rows if r["method"] == "Cycles" and r["param"] == spp]
            n = at_error([r for r in rows if r["method"] == "detp GPU"], cc[0]["error"], "param") if cc else None
            t = at_error([r for r in rows if r["method"] == "detp GPU"], cc[0]["error"]) if cc else None
            if n is not None:
                out.append(f"detp GPU reaches Cycles-{spp}'s {cc[0]['error']:.2%} at {n:,.0f} photons ({t:.2f} s in "
                           "this run).")
            elif cc:
                out.append(f"detp GPU does not reach Cycles-{spp}'s {cc[0]['error']:.2%} in the table.")
        return " ".join(out)
    out = [f"Goal (issue 5): Cycles at 64 spp reaches {c['error']:.2%} in {c['seconds']:.2f} s."]
    for method in ("detp GPU", "detp CPU", "photon map"):
        t = at_error([r for r in rows if r["method"] == method], c["error"])
        if t is not None:
            out.append(f"{method} reaches it in {t:.2f} s ({t / c['seconds']:.2f}x Cycles' time; goal <= 0.20x).")
    # Issue 13: Cycles-256's error in at most half its time, Cycles-1024's in less than its time.
    for spp, goal in ((256, 0.5), (1024, 1.0)):
        cc = [r for r in rows if r["method"] == "Cycles" and r["param"] == spp]
        if not cc:
            continue
        cc = cc[0]
        t = at_error([r for r in rows if r["method"] == "detp GPU"], cc["error"])
        got = "never gets there in the table" if t is None else \
            f"detp GPU reaches it in {t:.2f} s ({t / cc['seconds']:.2f}x Cycles' time; goal <= {goal:.2f}x)"
        out.append(f"Cycles at {spp} spp reaches {cc['error']:.2%} in {cc['seconds']:.2f} s; {got}.")
    return " ".join(out)


def write(results, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(os.path.join(out_dir, "speed_accuracy.json"), "w") as f:
        json.dump(results, f, indent=1)
    names = list(results["scenes"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names):
        rows = results["scenes"][name]["rows"]
        for method in dict.fromkeys(r["method"] for r in rows):
            rr = [r for r in rows if r["method"] == method]
            # Exact results (Cycles under a point light, direct only) are drawn at 1e-4 on the log scale.
            ax.loglog([r["seconds"] for r in rr], [max(r["error"], 1e-4) for r in rr], "o-", label=method)
        ax.set_title(f"{name} ({results['scenes'][name]['reference']})", fontsize=8)
        ax.set_xlabel("seconds")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("relative RMSE")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"speed against accuracy: {results['machine']}; GL: {results['renderer']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "speed_accuracy.png"), dpi=110)
    bv = {n: s["bias_variance"] for n, s in results["scenes"].items() if "bias_variance" in s}
    if bv:
        fig, axes = plt.subplots(1, len(bv), figsize=(4.5 * len(bv), 4), squeeze=False)
        for ax, (name, rows) in zip(axes[0], bv.items()):
            x = [r["radius_scale"] for r in rows]
            ax.semilogy(x, [r["bias2"] for r in rows], "o-", label="bias²")
            ax.semilogy(x, [r["variance"] for r in rows], "s-", label="variance")
            ax.semilogy(x, [r["rmse"] ** 2 for r in rows], "^-", label="MSE")
            ax.set_xlabel("radius / mesh spacing")
            ax.set_title(name)
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "bias_variance.png"), dpi=110)
    load = results.get("load")
    load = f" Load average (1 min) {load[0]:.1f} at the start, {load[1]:.1f} at the end." if load else ""
    lines = [f"# Speed against accuracy", "", f"Machine: {results['machine']}. GL renderer: {results['renderer']}.{load}",
             f"Metric: {results['metric']}. Made by `bench/speed_accuracy.py`.", ""]
    for name, sc in results["scenes"].items():
        other = "interior rel. RMSE" if name == "cornell" else (sc.get("region") or "")
        r64 = sc.get("reference64")
        lines += [f"## {name} ({sc['vertices']:,} vertices; reference: {sc['reference']})", ""]
        if r64:
            lines += [f"The last column is against a second reference, {r64}. The bounce limits are 4 (detp's "
                      "and Cycles' default) unless the method says 64.", ""]
        lines += [f"| method | photons / spp | seconds | rel. RMSE | {other} |" + (" vs 64-bounce ref |" if r64 else ""),
                  "| --- | --- | --- | --- | --- |" + (" --- |" if r64 else "")]
        for r in sc["rows"]:
            if "error_interior" in r:
                extra = f"{r['error_interior']:.4f}"
            else:
                extra = "" if r.get("region") is None else f"{r['region']:+.4f}"
            e64 = "" if not r64 else (f" {r['error_ref64']:.4f} |" if r.get("error_ref64") is not None else " |")
            lines.append(f"| {r['method'] + (' *' if r.get('committed') else '')} | {r['param']:,} | {r['seconds']:.2f} | {r['error']:.4f} | {extra} |{e64}")
        if "bias_variance" in sc:
            lines += ["", f"Bias and variance over the radius (a multiple of the mesh spacing; two seeds each, "
                      f"{sc.get('bias_variance_photons', 300_000):,} photons):", "",
                      "| radius / spacing | bias² | variance | RMSE |", "| --- | --- | --- | --- |"]
            for r in sc["bias_variance"]:
                lines.append(f"| {r['radius_scale']} | {r['bias2']:.2e} | {r['variance']:.2e} | {r['rmse']:.4f} |")
        src = sorted({r["committed"] for r in sc["rows"] if r.get("committed")})
        if src:
            made = "; ".join(sorted({r.get("committed_machine", "") for r in sc["rows"] if r.get("committed")}))
            lines += ["", f"\\* Cycles rows not baked again: taken from {', '.join(src)} (an earlier run, on: "
                      f"{made}). Their times are that run's; the side-by-side lines time Cycles in this run."]
        goal = goal_line(sc["rows"]) if name == "cornell" else None
        if goal:
            lines += ["", goal]
        sbs = sc.get("side_by_side_1024")
        if sbs:
            de = ", ".join(f"{x['seconds']:.2f} s ({x['error']:.2%})" for x in sbs["detp"])
            ce = ", ".join(f"{x['baked_seconds']:.2f} s" for x in sbs["cycles"])
            lines += ["", f"Side by side with Cycles-1024's error ({sbs['cycles'][0]['error']:.2%}; alternated, "
                      f"{len(sbs['detp'])} rounds, seeds 100+): detp GPU at {sbs['photons']:,} photons {de}; "
                      f"Cycles at {sbs['time_spp']} spp {ce}, times {sbs['time_scale']:.2f} (the table's "
                      f"1024-to-64 spp time ratio) for 1024 spp. Medians {sbs['detp_median_s']:.2f} s and "
                      f"{sbs['cycles_median_s']:.2f} s: **{sbs['ratio']:.2f}x** Cycles' time (goal < 1x)."]
        sbs = sc.get("side_by_side")
        if sbs:
            de = ", ".join(f"{x['seconds']:.2f} s ({x['error']:.2%})" for x in sbs["detp"])
            ce = ", ".join(f"{x['seconds']:.2f} s ({x['error']:.2%})" for x in sbs["cycles"])
            lines += ["", f"Side by side (alternated, {len(sbs['detp'])} rounds, seeds 100+): detp GPU at "
                      f"{sbs['photons']:,} photons {de}; Cycles 64 spp {ce}. Medians {sbs['detp_median_s']:.2f} s "
                      f"and {sbs['cycles_median_s']:.2f} s: **{sbs['ratio']:.2f}x** Cycles' time (goal <= 0.20x)."]
        lines.append("")
    with open(os.path.join(out_dir, "speed_accuracy.md"), "w") as f:
        f.write("\n".join(lines))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rewrite", action="store_true", help="only redraw the chart and tables from the JSON")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--scenes", default=",".join(S.SCENES))
    p.add_argument("--backends", default="GPU,CPU")
    p.add_argument("--cpu-max-photons", type=int, default=1_000_000)
    p.add_argument("--bias-variance", default="open_plane,cornell")
    p.add_argument("--no-ref64", dest="ref64", action="store_false",
                   help="skip the Cornell box's 64-bounce reference and its rows")
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    p.add_argument("--no-side-1024", dest="side_1024", action="store_false", default=True,
                   help="skip the side-by-side run at Cycles-1024's error")
    p.add_argument("--photons", default="", help="comma-separated photon counts (default: the table's)")
    p.add_argument("--photon-map", dest="photon_map", action="store_true", default=True)
    p.add_argument("--no-photon-map", dest="photon_map", action="store_false", help="skip the photon map rows")
    p.add_argument("--cycles-from", dest="cycles_from", default="",
                   help="take the Cycles rows from this earlier results JSON instead of baking them again")
    a = p.parse_args()
    a.scenes = a.scenes.split(",")
    a.backends = a.backends.split(",")
    a.bias_variance = a.bias_variance.split(",")
    a.photons = [int(float(x)) for x in a.photons.split(",") if x]
    if a.rewrite:
        write(json.load(open(os.path.join(a.out, "speed_accuracy.json"))), a.out)
        return
    load0 = os.getloadavg()[0]
    res = run(a)
    res["load"] = [load0, os.getloadavg()[0]]
    res["command"] = " ".join(["bench/speed_accuracy.py"] + sys.argv[1:])
    os.makedirs(a.out, exist_ok=True)
    res["git"] = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip()
    write(res, a.out)


if __name__ == "__main__":
    main()
