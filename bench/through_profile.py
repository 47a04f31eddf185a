"""The light on a wall next to the roof it passes through, row by row at 1 cm (issue 23, case 2; the through
room's wall_x1 roof line, docs/user_scenes.md): Cycles' vertex bake against the extension's at the defaults.

    .venv/bin/python bench/through_profile.py [--spp 128] [--photons 8000000]

bench/user_scenes.py's ``through`` room with wall_x1 rebuilt with rows 1 cm apart from z = 2.5 to 2.7 m (0.1 m
elsewhere), only wall_x1 baked. Row means (the vertices with |y| < 2 m). Results: bench/results/through_profile.md.
"""
import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import user_scenes as S  # noqa: E402  (puts this checkout first on sys.path, imports bpy)
from user_scenes import U, bpy, machine  # noqa: E402

ROWS = (2.5, 2.55, 2.58, 2.59, 2.6, 2.61, 2.62, 2.63, 2.65, 2.68, 2.7)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spp", type=int, default=128)
    p.add_argument("--photons", type=int, default=8_000_000)
    a = p.parse_args()
    import detp_bake

    detp_bake.register()
    U.reset()
    o = S.through_room()
    bpy.data.objects.remove(o["wall_x1"])
    zs = sorted(set([round(-0.3 + 0.1 * k, 4) for k in range(34)] + [round(2.5 + 0.01 * k, 4) for k in range(21)]))
    ys = [2.3 - 4.6 * i / 46 for i in range(47)]
    n = len(ys)
    V = [(2.0, y, z) for z in zs for y in ys]
    F = [(j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
         for j in range(len(zs) - 1) for i in range(n - 1)]
    w = S._mesh_object("wall_x1", V, F)
    W = U.world_vertices(w)
    cyc = U.cycles_vertex_bake([w], samples=a.spp, bounces=4)[0].mean(axis=1)
    got, note, secs = S.detp([w], a.photons)
    g = got[0].mean(axis=1)
    inr = np.abs(W[:, 1]) < 2 - 1e-6
    lines = [f"# wall_x1 of the through room row by row at its roof line (bench/through_profile.py): Cycles "
             f"{a.spp} spp against detp at {a.photons:,} photons (defaults)", "", f"Machine: {machine()}", "",
             "| z (m) | Cycles | detp | detp / Cycles |", "| --- | --- | --- | --- |"]
    for z in ROWS:
        m = inr & (np.abs(W[:, 2] - z) < 1e-4)
        lines.append(f"| {z:.2f}{' (the roof)' if abs(z - 2.6) < 1e-9 else ''} | {cyc[m].mean():.4f} | "
                     f"{g[m].mean():.4f} | {g[m].mean() / cyc[m].mean():.3f} |")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "through_profile.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
