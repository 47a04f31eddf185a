"""What Cycles' vertex bake reads at a vertex on a surface that passes through its mesh (issue 23, case 2;
docs/user_scenes.md): the reference the extension's "both sides" vertices are held to.

    .venv/bin/python bench/through_line.py [--spp 256]

A. A wall (0.6 m wide, 0.1 m columns, grey) through a black roof at z = 0, a sun 30 degrees up on the
   wall's side (the roof shades the wall below it): Cycles' DIRECT + INDIRECT at the vertices on the roof
   line over the lit side's value, for equal 0.1 m rows, for rows above the line 6x taller than below, and
   with the row above split into triangles (3 corners above each line vertex, 2 below).
B. The ``through`` room of bench/user_scenes.py: wall_x1's rows at and next to the roof (z = 2.5, 2.6,
   2.7 m), with the roof where it is and moved 1 mm up and down (the line's vertices 1 mm under or over
   it), Cycles at --spp.
Results: bench/results/through_line.md.
"""
import argparse
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

import numpy as np  # noqa: E402
import bpy  # noqa: E402

import blender_util as U  # noqa: E402


def _mesh(name, V, F, color):
    me = bpy.data.meshes.new(name)
    me.from_pydata(V, [], F)
    me.update()
    me.materials.append(U.diffuse_material(name + "M", color))
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def wall_through_roof(zs, tri_above=False, spp=64):
    """Cycles at the roof line's vertices over the lit value (part A)."""
    U.reset()
    nu = 6
    V = [(0.0, -0.3 + 0.1 * i, z) for z in zs for i in range(nu + 1)]
    F = []
    jl = zs.index(0.0)
    for j in range(len(zs) - 1):
        for i in range(nu):
            a = j * (nu + 1) + i
            q = (a, a + nu + 1, a + nu + 2, a + 1)
            F += [(q[0], q[1], q[3]), (q[1], q[2], q[3])] if (tri_above and j == jl) else [q]
    w = _mesh("wall", V, F, (0.8, 0.8, 0.8))
    _mesh("roof", [(-0.3, -1, 0), (1.5, -1, 0), (1.5, 1, 0), (-0.3, 1, 0)], [(0, 1, 2, 3)], (0, 0, 0))
    e = math.radians(30)
    U.add_light("SUN", rotation=(0, -(math.pi / 2 - e), 0), energy=3.0, angle=0.0)
    vals = U.cycles_vertex_bake([w], samples=spp, bounces=4)[0].mean(axis=1)
    P = U.world_vertices(w)
    m = np.abs(P[:, 2]) < 1e-6
    return vals[m] / (3 * math.cos(e) / math.pi)


def room_rows(dz, spp):
    """wall_x1's rows (z = 2.5, 2.6, 2.7) of the through room with its roof moved by dz (part B)."""
    import user_scenes as S
    U.reset()
    o = S.through_room()
    o["roof"].location.z += dz
    w = o["wall_x1"]
    vals = U.cycles_vertex_bake([w], samples=spp, bounces=4)[0].mean(axis=1)
    P = U.world_vertices(w)
    inr = np.abs(P[:, 1]) < 2 - 1e-6
    return [float(vals[inr & (np.abs(P[:, 2] - z) < 1e-3)].mean()) for z in (2.5, 2.6, 2.7)]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--spp", type=int, default=256)
    a = p.parse_args()
    eq = [-0.5 + 0.1 * j for j in range(11)]
    eq[5] = 0.0
    lines = ["# Cycles' vertex bake on a surface through the mesh (bench/through_line.py)", "",
             "A. A wall through a black roof, a sun on the wall's side: Cycles (64 spp) at the roof line's "
             "vertices over the lit value (every line vertex, the two ends included).", "",
             "| wall's rows | line vertices / lit |", "| --- | --- |"]
    for label, zs, tri in (("0.1 m rows on both sides", eq, False),
                           ("rows above 0.3 m, below 0.05 m", [-0.2, -0.15, -0.1, -0.05, 0.0, 0.3, 0.6], False),
                           ("the row above as triangles (3 corners above, 2 below)", eq, True)):
        r = wall_through_roof(zs, tri)
        lines.append(f"| {label} | {r.min():.4f}-{r.max():.4f} |")
    lines += ["", f"B. The through room's wall_x1 (its side away from the sun), Cycles {a.spp} spp, row means:", "",
              "| roof | z = 2.5 m | z = 2.6 m (the line) | z = 2.7 m |", "| --- | --- | --- | --- |"]
    for label, dz in (("at 2.6 m", 0.0), ("1 mm up (the line 1 mm under it)", 0.001),
                      ("1 mm down (the line 1 mm over it)", -0.001)):
        r = room_rows(dz, a.spp)
        lines.append(f"| {label} | {r[0]:.4f} | {r[1]:.4f} | {r[2]:.4f} |")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "through_line.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
