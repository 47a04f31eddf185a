"""Whether sky photons light a thick wall's outside faces right: a 15 cm x 4 m x 2.7 m wall box (albedo 0.6,
cut at 0.1 m along its length) standing on a 30 m ground plane (0.3, not baked) under a uniform grey sky
(radiance 1), no other light. The wall's vertex bake (CPU backend, denoise OFF, the photons and seed given)
against Cycles' DIFFUSE vertex bake at --spp (cached in bench/cache/), both at --bounces. Prints each side's
mean by height band (the rows within 0.1 m of the wall's ends left out) and its ratio to Cycles'.

    .venv/bin/python bench/sky_wall.py [--photons 8000000] [--seed 0] [--spp 512]

(Made for bench/lightmap_fresh.py's sky-lit outside faces, 3-6.5% low at 1 M photons: docs/lightmaps.md.)
"""
import os, sys, json, argparse
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np
from speed_accuracy import _import_package
_import_package()
import bpy
import scenes as S

ap = argparse.ArgumentParser()
ap.add_argument("--ground", type=float, default=30.0)
ap.add_argument("--spp", type=int, default=512)
ap.add_argument("--photons", type=int, default=8_000_000)
ap.add_argument("--bounces", type=int, default=4)
ap.add_argument("--denoise", default="OFF")
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--sun", action="store_true")
a = ap.parse_args()
import detp_bake
detp_bake.register()
S.reset()
S.grey_world(1.0)
mat = S.principled("Grey", (0.6, 0.6, 0.6))
gmat = S.principled("Ground", (0.3, 0.3, 0.3))
wall = S.box("Wall", (-2, -0.075, 0.0), (2, 0.075, 2.7), mat, spacing=0.1)
g = a.ground
ground = S.grid("Ground", (-g / 2, -g / 2, 0), (g, 0, 0), (0, g, 0), 30, color=(0.3, 0.3, 0.3))
if a.sun:
    S.light("SUN", (0, 0, 5), rot=(0.9, 0, 0.5), energy=4.0, angle=0.0175)
bpy.context.view_layer.update()
sc = bpy.context.scene
sc.cycles.diffuse_bounces = a.bounces
sc.detp.max_bounces = a.bounces
sc.detp.denoise = a.denoise
tag = f"skywall_g{g}_b{a.bounces}{'_sun' if a.sun else ''}"
ref, dt = S.cached_cycles_reference(tag, [wall], a.spp, os.path.join(os.path.dirname(os.path.abspath(__file__)), "cache"), bounces=a.bounces)
vals, t, info = S.detp_run([wall], a.photons, "CPU", seed=a.seed)
V = S.world_vertices(wall); N = S.vertex_normals(wall)
d, r = vals[0], ref[0]
print({k: info.get(k) for k in ("photons", "segments", "discs", "median_relative_noise", "expected_relative_rmse")})
for name, m in [("+y", N[:, 1] > 0.9), ("-y", N[:, 1] < -0.9), ("+z top", N[:, 2] > 0.9), ("+x", N[:, 0] > 0.9)]:
    for zlo, zhi in [(0, 0.05), (0.05, 0.5), (0.5, 2.0), (2.0, 2.65), (2.65, 2.8)]:
        mm = m & (V[:, 2] >= zlo) & (V[:, 2] < zhi) & (np.abs(V[:, 0]) < 1.9)
        if mm.sum():
            print(f"{name:7s} z {zlo:.2f}-{zhi:.2f} n={mm.sum():4d} cycles {r[mm].mean():.4f} detp {d[mm].mean():.4f} ratio {d[mm].mean()/r[mm].mean():.4f}")
