"""Peak memory of a lightmap bake through the command line (issue 24): a 1 m^2 floor (one quad, its UV square
filling the map) under a 10 W point light 1 m above it, baked to RES x RES by ``python -m detp_bake bake
--target IMAGE_TEXTURES`` (CPU backend), peak RSS read by /usr/bin/time -v.

    python bench/lightmap_memory.py --res 512 1024 [--photons 20000] [--memory-mb 4096] [--out file.json]

Prints one JSON line per resolution: peak RSS (MB), wall time, exit code, the last log lines.
Run with PYTHONPATH naming the checkout to measure (``import detp_bake``).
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


def floor_blend(path):
    code = ("import sys; sys.argv = ['x', %r]; exec(%r)" % (path, FLOOR))
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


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
    a = ap.parse_args()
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
