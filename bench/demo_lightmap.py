"""The demo Cornell box (the operator's scene: 7 objects, no UVs, so Smart UV Project makes them) baked to
lightmaps at the operator's defaults (512², 1 M photons, shadow rays), on each backend named (default: GPU,
then CPU); prints the operator's own stage timings (``last_bake_json``). No Cycles side: a scene the
lightmap work was not tuned to, timed (docs/lightmaps.md).

    .venv/bin/python bench/demo_lightmap.py [GPU] [CPU]
"""
import sys, json, time, os, tempfile
sys.path.insert(0,'bench'); sys.path.insert(0,'tests'); sys.argv=['x']
from speed_accuracy import _import_package
_import_package()
import bpy
import detp_bake
from detp_bake.operators.demo_scene import build_cornell_box
detp_bake.register()
for backend in sys.argv[1:] or ["GPU", "CPU"]:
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
