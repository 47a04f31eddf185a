"""The demo Cornell box (the operator's scene: 7 objects, no UVs, so Smart UV Project makes them) baked to
lightmaps at the operator's defaults (512², 1 M photons, shadow rays, 4 bounces), on each backend named
(default: GPU, then CPU); prints the operator's own stage timings (``last_bake_json``). With ``cycles``
last, Cycles then bakes the same objects on the same UV maps at 64 spp and 4 diffuse bounces
(``blender_util.cycles_image_bake``), timed, with each object's mean against detp's (covered texels).
A scene the lightmap work was not tuned to (docs/lightmaps.md).

    .venv/bin/python bench/demo_lightmap.py [GPU] [CPU] [cycles]
"""
import sys, json, time, os, tempfile
ARGS = sys.argv[1:] or ["GPU", "CPU"]
sys.path.insert(0, 'bench')
sys.path.insert(0, 'tests')
sys.argv = ['x']  # bpy reads sys.argv
from speed_accuracy import _import_package
_import_package()
import bpy
import detp_bake
from detp_bake.operators.demo_scene import build_cornell_box
detp_bake.register()
for backend in [a for a in ARGS if a != "cycles"]:
    objs = build_cornell_box()
    for o in bpy.context.view_layer.objects:
        o.select_set(o in objs)
    bpy.context.view_layer.objects.active = objs[0]
    s = bpy.context.scene.detp
    s.target = "IMAGE_TEXTURES"; s.backend = backend
    s.output_dir = tempfile.mkdtemp() + os.sep
    print("resolution", s.resolution, "photons", s.photons, "direct", s.direct, flush=True)
    t = time.perf_counter(); r = bpy.ops.detp.bake(); dt = time.perf_counter() - t
    info = json.loads(s.last_bake_json)
    print(backend, r, round(dt, 1), info.get("backend"), info.get("timings_s"), info.get("expected_relative_rmse"), flush=True)

if "cycles" in ARGS:
    import numpy as np
    import blender_util as U

    t = time.perf_counter()
    for ob in objs:
        ob.data.uv_layers.active = ob.data.uv_layers["DETP_Lightmap"]
        cyc = U.cycles_image_bake(ob, s.resolution, samples=64, margin=16, bounces=s.max_bounces, seed=1)[..., 0]
        det = U.image_pixels(bpy.data.images[f"{ob.name}_DETP"])[..., 0]
        cov = det > 0
        print(f"  {ob.name}: detp mean {det[cov].mean():.4f}, Cycles-64 mean {cyc[cov].mean():.4f}, "
              f"ratio {det[cov].mean() / max(cyc[cov].mean(), 1e-30):.4f}", flush=True)
    print("Cycles 64 spp, all objects", round(time.perf_counter() - t, 1), "s", flush=True)
