"""The light on a wall next to the roof it passes through, row by row at 1 cm (issue 23, case 2; the through
room's wall_x1 roof line, docs/user_scenes.md): Cycles' vertex bake against the extension's at the defaults.

    .venv/bin/python bench/through_profile.py [--spp 128] [--photons 8000000] [--wall x1 --line 2.6]

bench/user_scenes.py's ``through`` room with wall_x1 (or wall_x0) rebuilt with rows 1 cm apart within 0.1 m of
the line (the roof, z = 2.6 m, or the floor, 0; 0.1 m elsewhere), only that wall baked. Row means (the
vertices with |y| < 2 m). Results: bench/results/through_profile.md (wall_x1 at the roof; others
through_profile_<wall>_<line>.md).
"""
import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import user_scenes as S  # noqa: E402  (puts this checkout first on sys.path, imports bpy)
from user_scenes import U, bpy, machine  # noqa: E402

OFFSETS = (-0.1, -0.05, -0.02, -0.01, 0.0, 0.01, 0.02, 0.03, 0.05, 0.08, 0.1)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spp", type=int, default=128)
    p.add_argument("--photons", type=int, default=8_000_000)
    p.add_argument("--wall", default="x1", choices=("x0", "x1"))
    p.add_argument("--line", type=float, default=2.6)
    a = p.parse_args()
    name = "wall_" + a.wall
    import detp_bake

    detp_bake.register()
    U.reset()
    o = S.through_room()
    bpy.data.objects.remove(o[name])
    bpy.context.view_layer.update()
    zs = sorted(set([round(-0.3 + 0.1 * k, 4) for k in range(34)]
                    + [round(a.line - 0.1 + 0.01 * k, 4) for k in range(21)]))
    sign = 1.0 if a.wall == "x1" else -1.0  # (wall_x1 faces -x, wall_x0 +x: the rows' order sets the normal)
    ys = [sign * (2.3 - 4.6 * i / 46) for i in range(47)]
    n = len(ys)
    V = [(2.0 * sign, y, z) for z in zs for y in ys]
    F = [(j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
         for j in range(len(zs) - 1) for i in range(n - 1)]
    w = S._mesh_object(name, V, F)
    W = U.world_vertices(w)
    cyc = U.cycles_vertex_bake([w], samples=a.spp, bounces=4)[0].mean(axis=1)
    got, note, secs = S.detp([w], a.photons)
    g = got[0].mean(axis=1)
    inr = np.abs(W[:, 1]) < 2 - 1e-6
    lines = [f"# {name} of the through room row by row at z = {a.line} m (bench/through_profile.py): Cycles "
             f"{a.spp} spp against detp at {a.photons:,} photons (defaults)", "", f"Machine: {machine()}", "",
             "| z (m) | Cycles | detp | detp / Cycles |", "| --- | --- | --- | --- |"]
    for dz in OFFSETS:
        z = a.line + dz
        m = inr & (np.abs(W[:, 2] - z) < 1e-4)
        lines.append(f"| {z:.2f}{' (the line)' if dz == 0 else ''} | {cyc[m].mean():.4f} | "
                     f"{g[m].mean():.4f} | {g[m].mean() / cyc[m].mean():.3f} |")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    out = "through_profile" + ("" if (a.wall, a.line) == ("x1", 2.6) else f"_{a.wall}_{a.line:g}")
    with open(os.path.join(HERE, "results", out + ".md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
