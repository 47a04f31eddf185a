"""Peak memory of a lightmap bake through the command line (issue 24): a 1 m^2 floor (one quad, its UV square
filling the map) under a 10 W point light 1 m above it, baked to RES x RES by ``python -m detp_bake bake
--target IMAGE_TEXTURES`` (CPU backend), peak RSS read by /usr/bin/time -v.

    python bench/lightmap_memory.py --res 512 1024 [--photons 20000] [--memory-mb 4096] [--out file.json]

Prints one JSON line per resolution: peak RSS (MB), wall time, exit code, the last log lines.
Run with PYTHONPATH naming the checkout to measure (``import detp_bake``).

    python bench/lightmap_memory.py --vertex 350 [--flat]

instead bakes a vertex bake of a 1 m^2 grid of 350 x 350 faces (smooth-shaded: a disc a vertex; ``--flat``:
flat-shaded, about four discs a vertex): the vertex estimate counts discs (memory_budget.check_discs).
"""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile

FLOOR = r'''
import bpy, sys
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.mesh.primitive_plane_add(size=1.0)
plane = bpy.context.active_object
plane.name = "Floor"
ld = bpy.data.lights.new("Lamp", "POINT"); ld.energy = 10.0; ld.shadow_soft_size = 0.0
lo = bpy.data.objects.new("Lamp", ld); lo.location = (0, 0, 1); bpy.context.scene.collection.objects.link(lo)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-1])
'''


GRID = r'''
import bpy, sys
cuts, flat, path = int(sys.argv[-3]), sys.argv[-2] == "1", sys.argv[-1]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.mesh.primitive_grid_add(x_subdivisions=cuts, y_subdivisions=cuts, size=1.0)
g = bpy.context.active_object
g.name = "Grid"
if flat:
    g.data.shade_flat()
    import numpy as np  # (a flat grid's faces share one normal: a small relief, so that they differ)
    co = np.empty(len(g.data.vertices) * 3); g.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3); co[:, 2] = 0.002 * np.sin(co[:, 0] * 997.0) * np.cos(co[:, 1] * 991.0)
    g.data.vertices.foreach_set("co", co.ravel()); g.data.update()
else:
    g.data.shade_smooth()
ld = bpy.data.lights.new("Lamp", "POINT"); ld.energy = 10.0; ld.shadow_soft_size = 0.0
lo = bpy.data.objects.new("Lamp", ld); lo.location = (0, 0, 1); bpy.context.scene.collection.objects.link(lo)
bpy.ops.wm.save_as_mainfile(filepath=path)
'''


def grid_blend(path, cuts, flat):
    code = ("import sys; sys.argv = ['x', %r, %r, %r]; exec(%r)" % (str(cuts), "1" if flat else "0", path, GRID))
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def floor_blend(path):
    code = ("import sys; sys.argv = ['x', %r]; exec(%r)" % (path, FLOOR))
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def vertex_bake(blend, photons, memory_mb, folder):
    env = dict(os.environ)
    if memory_mb:
        env["DETP_BAKE_MEMORY_MB"] = str(memory_mb)
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "detp_bake", "bake", blend, "--out",
           os.path.join(folder, "outv.blend"), "--photons", str(photons), "--backend", "CPU"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
    tail = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip() and "\t" not in ln][-4:]
    return {"rc": p.returncode, "peak_rss_mb": round(int(rss.group(1)) / 1024) if rss else None, "tail": tail}


def bake(blend, res, photons, memory_mb, folder, extra=()):
    env = dict(os.environ)
    if memory_mb:
        env["DETP_BAKE_MEMORY_MB"] = str(memory_mb)
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "detp_bake", "bake", blend, "--out",
           os.path.join(folder, f"out{res}.blend"), "--target", "IMAGE_TEXTURES", "--resolution", str(res),
           "--photons", str(photons), "--backend", "CPU", "--output-dir", os.path.join(folder, f"exr{res}") + "/",
           "--json", os.path.join(folder, f"rep{res}.json"), *extra]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    with open(os.path.join(folder, f"log{res}.txt"), "w") as f:
        f.write(p.stdout + p.stderr)
    err = p.stderr
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", err)
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", err)
    secs = None
    if wall:
        parts = [float(x) for x in wall.group(1).split(":")]
        secs = sum(v * 60 ** k for k, v in enumerate(reversed(parts)))
    tail = [ln for ln in (p.stdout + err).splitlines() if ln.strip() and "\t" not in ln][-6:]
    return {"res": res, "photons": photons, "memory_mb": memory_mb, "rc": p.returncode,
            "peak_rss_mb": round(int(rss.group(1)) / 1024) if rss else None, "wall_s": secs, "tail": tail}


class _Kept:
    def __init__(self, path):
        self.path = path

    def __enter__(self):
        return self.path

    def __exit__(self, *exc):
        return False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--photons", type=int, default=20_000)
    ap.add_argument("--memory-mb", type=int, default=0)
    ap.add_argument("--denoise", default="ON")
    ap.add_argument("--out", default="")
    ap.add_argument("--keep", default="", help="a folder to keep the outputs in (default: a temporary one)")
    ap.add_argument("--vertex", type=int, default=0, help="a vertex bake of a grid of this many faces a side")
    ap.add_argument("--flat", action="store_true")
    a = ap.parse_args()
    if a.vertex:
        with tempfile.TemporaryDirectory() as folder:
            blend = os.path.join(folder, "grid.blend")
            grid_blend(blend, a.vertex, a.flat)
            row = {"vertex_grid": a.vertex, "flat": a.flat, "memory_mb": a.memory_mb,
                   **vertex_bake(blend, a.photons, a.memory_mb, folder)}
            print(json.dumps(row), flush=True)
        return
    if a.keep:
        os.makedirs(a.keep, exist_ok=True)
    with (tempfile.TemporaryDirectory() if not a.keep else _Kept(a.keep)) as folder:
        blend = os.path.join(folder, "floor.blend")
        floor_blend(blend)
        for res in a.res:
            row = bake(blend, res, a.photons, a.memory_mb, folder, ("--denoise", a.denoise))
            print(json.dumps(row), flush=True)
            if a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
