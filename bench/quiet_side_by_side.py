"""Issue 26's speed goals side by side, for a quiet machine: every bake of one round, then the next round, so a
drift in the machine's speed falls on all of them; medians over the rounds.

    .venv/bin/python bench/quiet_side_by_side.py [--rounds 3] [--out bench/results/quiet_side_by_side]

- ``cornell64``: the demo's Cornell box at 64 bounces (both renderers), against Cycles at 2048 spp and 64
  bounces (bench/refs): this extension at a few photon counts (the time to Cycles-64's error is interpolated
  log-log between their medians) and Cycles at 64 spp.
- ``cornell_default``: the same box with every setting at its default (the bounces too), the Bake button as
  a user presses it, against Cycles at 64 spp at the same bounces and the 2048-spp reference at the scene's
  limits.
- ``window``: bench/portal_rooms.py's window room with its portal, against its cached Cycles-1024 reference:
  this extension at a few photon counts, Cycles at 64 and 256 spp (portals on).

Errors: relative RMSE of the red channel over the baked vertices; "clean" takes the reference's own noise out
in quadrature (bench/portal_rooms.py: from Cycles' error, e^2 = k / spp + k / ref_spp). Seconds: wall time of
the bake operator (this extension) and of Cycles' bake call. Each round uses its own seeds. The load average is
recorded before and after, and between the rounds.
"""
import argparse
import json
import math
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import portal_rooms as P  # noqa: E402  (links the package and imports bpy)
import bpy  # noqa: E402

import scenes as S  # noqa: E402
from speed_accuracy import machine, rel_rmse, save_results  # noqa: E402

CORNELL_PHOTONS = [10_000, 20_000, 40_000, 80_000]
WINDOW_PHOTONS = [2_000, 4_000, 8_000, 16_000, 32_000]


# --first-bakes: each photon count baked twice in a round, first with the in-process caches emptied (a scene's
# first bake: its discs, clipping and coincident faces computed) and then again (a re-bake of the same scene,
# which takes them from memo.cached). The GL context stays (made once per Blender session).
FIRST_BAKES = False
FIRST = " first bake"


def median(xs):
    return float(np.median(xs)) if len(xs) else float("nan")


def cornell(bounces):
    objs, _ = S.SCENES["cornell"]()
    if bounces:
        bpy.context.scene.detp.max_bounces = bounces
    name = "cornell_cycles_2048spp" + (f"_{bounces}bounces" if bounces else "")
    z = np.load(os.path.join(HERE, "refs", name + ".npz"))
    return objs, [z[f"o{i}"] for i in range(len(objs))], 2048


def window():
    sc = P.window_room()
    bpy.context.view_layer.update()
    P.set_portals(sc["portals"], True)
    ref, _ = P.reference("window", sc["baked"], 1024)
    return sc["baked"], ref, 1024


def one_round(scene, k, out):
    """One round of ``scene``: its bakes in turn, appended to out[scene][label]."""
    seed = 100 + k
    if scene == "window":
        objs, ref, ref_spp = window()
        for n in WINDOW_PHOTONS:
            vals, dt, _ = P.detp(objs, n, seed=seed)
            out.setdefault(f"detp {n}", []).append({"seconds": dt, "error": rel_rmse(vals, ref)})
        for spp in (64, 256):
            vals, dt = P.cycles(objs, spp, seed=seed)
            out.setdefault(f"Cycles {spp}", []).append({"seconds": dt, "error": rel_rmse(vals, ref)})
    else:
        bounces = 64 if scene == "cornell64" else 0
        objs, ref, ref_spp = cornell(bounces)
        props = bpy.context.scene.detp
        counts = CORNELL_PHOTONS if bounces else [props.photons]  # the default: what a user gets
        for n in counts:
            for first in ((True, False) if FIRST_BAKES else (False,)):
                if first:  # the scene's first bake: nothing of its set-up kept (memo.cached) from the last one
                    from detp_bake.detp_addon.memo import MEMO
                    MEMO.clear()
                vals, dt, info = S.detp_run(objs, n, props.backend, seed=seed)
                out.setdefault(f"detp {n}" + (FIRST if first else ""), []).append(
                    {"seconds": dt, "error": rel_rmse(vals, ref), "backend": info.get("backend"),
                     "photons_traced": info.get("photons")})
        vals, dt = S.cycles_bake(objs, 64, seed=seed, bounces=bounces or None)
        out.setdefault("Cycles 64", []).append({"seconds": dt, "error": rel_rmse(vals, ref)})
    return ref_spp


def summarise(runs, ref_spp):
    """Medians per label; the clean errors; the photon count's time to each Cycles row's clean error."""
    rows = {lab: {"seconds": median([r["seconds"] for r in rs]), "error": median([r["error"] for r in rs]),
                  "n": len(rs), "seconds_all": [round(r["seconds"], 3) for r in rs]} for lab, rs in runs.items()}
    cyc = {lab: r for lab, r in rows.items() if lab.startswith("Cycles")}
    r2 = median([r["error"] ** 2 * (1 / ref_spp) / (1 / int(lab.split()[1]) + 1 / ref_spp)
                 for lab, r in cyc.items()])
    for r in rows.values():
        r["error_clean"] = math.sqrt(max(r["error"] ** 2 - r2, 0.0))
    goals = {}
    for family in (False, True):  # re-bakes (or every bake without --first-bakes), then first bakes
        pts = [(r["seconds"], r["error_clean"]) for lab, r in rows.items()
               if lab.startswith("detp") and lab.endswith(FIRST) == family]
        if not pts:
            continue
        for lab, c in cyc.items():
            t = P.time_at(pts, c["error_clean"])
            bound = t is None and all(e < c["error_clean"] for _, e in pts)
            if bound:
                t = min(s for s, _ in pts)
            goals[lab + (" against first bakes" if family else "")] = {
                "error_clean": c["error_clean"], "seconds": c["seconds"], "detp_seconds_at_that_error": t,
                "ratio": None if t is None else t / c["seconds"], "upper_bound": bound}
    return {"rows": rows, "reference_noise": math.sqrt(r2), "goals": goals}


def write(res, path):
    lines = ["# Issue 26's speed goals, side by side on the quiet machine", "",
             f"Made by `bench/quiet_side_by_side.py` ({res['rounds']} rounds; in each round every bake of a scene "
             "in turn, seeds 100 + round). Machine: " + res["machine"] + f"; GL renderer: {res.get('renderer')}. "
             "Load average (1 min) at the start, after each round, at the end: "
             + ", ".join(f"{x:.2f}" for x in res["load"]) + ". Wall seconds, medians over the rounds; errors "
             "are relative RMSE against the reference, medians; 'clean' has the reference's own noise taken "
             "out in quadrature.", ""]
    titles = {"cornell64": "Cornell box, 64 bounces (reference Cycles 2048 spp, 64 bounces)",
              "cornell_default": "Cornell box, every setting at its default (reference Cycles 2048 spp)",
              "window": "Window room with its portal (reference Cycles 1024 spp, portals)"}
    for scene, s in res["scenes"].items():
        lines += [f"## {titles[scene]}", "", "| bake | seconds (median) | each round | error | error, clean |",
                  "| --- | --- | --- | --- | --- |"]
        for lab, r in s["rows"].items():
            lines.append(f"| {lab} | {r['seconds']:.2f} | {', '.join(f'{x:.2f}' for x in r['seconds_all'])} | "
                         f"{r['error']:.2%} | {r['error_clean']:.2%} |")
        lines.append("")
        for key, g in s["goals"].items():
            first = key.endswith(" against first bakes")
            lab = key[:-len(" against first bakes")] if first else key
            lines.append("- first bakes (the caches emptied before each):" if first else "- re-bakes:" if
                         any(k.endswith(" against first bakes") for k in s["goals"]) else "")
            if g["ratio"] is None:
                lines.append(f"- {lab}'s clean error {g['error_clean']:.2%}: not reached by the photon counts run")
            else:
                lines.append(f"- {lab}'s clean error {g['error_clean']:.2%} ({g['seconds']:.2f} s): this bake "
                             f"{'at most ' if g['upper_bound'] else ''}{g['detp_seconds_at_that_error']:.2f} s, "
                             f"**{g['ratio']:.3f}x** Cycles' time")
        lines.append("")
    save_results(path, lines, res)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--scenes", default="cornell_default,cornell64,window")
    p.add_argument("--out", default=os.path.join(HERE, "results", "quiet_side_by_side"))
    p.add_argument("--first-bakes", action="store_true",
                   help="each Cornell bake also as the scene's first (see FIRST_BAKES)")
    a = p.parse_args()
    global FIRST_BAKES
    FIRST_BAKES = a.first_bakes
    scenes = a.scenes.split(",")
    import detp_bake

    detp_bake.register()
    res = {"machine": machine(), "rounds": a.rounds, "load": [os.getloadavg()[0]], "scenes": {},
           "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    runs, ref_spp = {s: {} for s in scenes}, {}
    for k in range(a.rounds):
        for s in scenes:
            ref_spp[s] = one_round(s, k, runs[s])
            print(s, k, {lab: round(v[-1]["seconds"], 2) for lab, v in runs[s].items()}, flush=True)
        res["load"].append(os.getloadavg()[0])
    for s in scenes:
        res["scenes"][s] = summarise(runs[s], ref_spp[s])
        res["scenes"][s]["runs"] = runs[s]
    res["renderer"] = json.loads(bpy.context.scene.detp.last_bake_json or "{}").get("renderer")
    write(res, a.out)


if __name__ == "__main__":
    main()
