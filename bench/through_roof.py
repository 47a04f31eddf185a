"""The through room's lines (bench/user_scenes.py ``through``; issue 23, case 2) per vertex: the bake at the
defaults against Cycles, and against its own converged value, on the rows a surface passes through.

    .venv/bin/python bench/through_roof.py [--spp 256] [--photons 1000000,8000000] [--converged 32000000]

For each line (wall_x1's and wall_x0's rows at the roof, z = 2.6 m, and at the floor, z = 0; wall_y1's at the
floor; the floor's vertices under the walls) and the rows beside them: the mean over Cycles' (at --spp, its
per-vertex values kept in /tmp between runs), and per vertex the ratio to Cycles' (min, median, max) and to
the same bake at --converged photons (max). Results: bench/results/through_roof.md (--out).
"""
import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import user_scenes as S  # noqa: E402  (puts this checkout first on sys.path, imports bpy)
from user_scenes import U, bpy, machine  # noqa: E402

LINES = [("wall_x1", 2.6, "roof line"), ("wall_x1", 2.5, "0.1 m under the roof"),
         ("wall_x1", 2.7, "0.1 m over the roof"), ("wall_x0", 2.6, "roof line"), ("wall_x0", 0.0, "foot (floor line)"),
         ("wall_x0", 0.1, "0.1 m over the floor"),
         ("wall_x1", 0.0, "foot (floor line)"), ("wall_y1", 0.0, "foot (floor line)"),
         ("wall_y1", 2.6, "roof line")]


def masks(o):
    out = []
    for w, z, what in LINES:
        W = U.world_vertices(o[w])
        inr = np.minimum(np.abs(W[:, 0]), np.abs(W[:, 1])) < 2 - 1e-6
        out.append((f"{w} {what} (z = {z})", w, inr & (np.abs(W[:, 2] - z) < 1e-3)))
    P = U.world_vertices(o["floor"])
    d = 2 - np.max(np.abs(P[:, :2]), axis=1)
    out.append(("floor under the walls (d = 0)", "floor", np.abs(d) < 1e-6))
    out.append(("floor, band along the walls (0 < d <= 0.2 m)", "floor", (d > 1e-6) & (d < 0.2 + 1e-6)))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spp", type=int, default=256)
    p.add_argument("--photons", default="1000000,8000000")
    p.add_argument("--converged", type=int, default=32_000_000)
    p.add_argument("--out", default="through_roof")
    a = p.parse_args()
    import detp_bake

    detp_bake.register()
    U.reset()
    o = S.through_room()
    names = list(o)
    objs = [o[k] for k in names]
    cache = f"/tmp/detp_through_cycles_{a.spp}.npz"
    if os.path.exists(cache):
        z = np.load(cache)
        cyc = {k: z[k] for k in names}
    else:
        cyc = dict(zip(names, (c.mean(axis=1) for c in U.cycles_vertex_bake(objs, samples=a.spp, bounces=4))))
        np.savez(cache, **cyc)
    counts = [int(x) for x in a.photons.split(",")]
    bakes = {}
    for n in counts + ([a.converged] if a.converged else []):
        got, note, secs = S.detp(objs, n)
        bakes[n] = {k: g.mean(axis=1) for k, g in zip(names, got)}
    lines = [f"# The through room's lines per vertex (bench/through_roof.py): detp at the defaults against Cycles "
             f"{a.spp} spp and against itself at {a.converged:,} photons", "", f"Machine: {machine()}", "",
             "| line | photons | mean / Cycles | per vertex / Cycles: min, median, max | per vertex / converged: max |",
             "| --- | --- | --- | --- | --- |"]
    for label, k, m in masks(o):
        for n in counts:
            g, c = bakes[n][k][m], cyc[k][m]
            r = g / np.maximum(c, 1e-12)
            conv = (f"{(g / np.maximum(bakes[a.converged][k][m], 1e-12)).max():.2f}" if a.converged else "")
            lines.append(f"| {label} | {n:,} | {g.mean() / c.mean():.3f} | {r.min():.2f}, {np.median(r):.2f}, "
                         f"{r.max():.2f} | {conv} |")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", a.out + ".md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
