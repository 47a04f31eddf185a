# SPDX-License-Identifier: GPL-3.0-or-later
"""``python -m detp_bake``: bake a .blend headless, or run the built-in demo.

Exit codes: 0 baked, 1 the bake failed or was refused (the message says why),
2 bad command line or unreadable input file, 3 an internal error (a bug: its
traceback is printed). Option defaults are the engine's table
(detp_addon.bake.EXTENSION_DEFAULTS), as scene.detp's are.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback

from ..detp_addon.bake import EXTENSION_DEFAULTS as D
from ..detp_addon.errors import internal_error_message


def _parser():
    p = argparse.ArgumentParser(prog="python -m detp_bake",
                                description="Lighting bakes by density estimation on the tangent plane (DETP).")
    sub = p.add_subparsers(dest="cmd", required=True)

    def bake_options(sp):
        sp.add_argument("--photons", type=int, help=f"photons to trace (default {D['photons']:,})")
        sp.add_argument("--bounces", type=int, help=f"maximum diffuse bounces (default {D['max_bounces']})")
        sp.add_argument("--radius", type=float, help=f"disc radius in scene units, 0 = automatic (default {D['radius']:g})")
        sp.add_argument("--radius-scale", type=float, dest="radius_scale",
                        help="automatic radius over the mesh spacing, 0 = from the photon count "
                             f"(default {D['radius_scale']:g})")
        sp.add_argument("--sampler", choices=["QMC", "RANDOM"],
                        help=f"photon paths: quasi-random (QMC) or random (default {D['sampler']})")
        sp.add_argument("--direct", choices=["SHADOW_RAYS", "PHOTONS"],
                        help=f"direct light of lamps by shadow rays or from the photons (default {D['direct']})")
        sp.add_argument("--shadow-rays", type=int, dest="direct_samples",
                        help="shadow rays per vertex or texel and area light (default "
                             f"{D['direct_samples']}: automatic, from the photon count, at least 16)")
        sp.add_argument("--denoise", choices=["ON", "OFF"],
                        help="denoise the bake: a filter on the mesh or on the lightmap's texels "
                             f"(default {D['denoise']})")
        sp.add_argument("--denoise-strength", type=float, dest="denoise_strength",
                        help=f"the filter's reach, 1 = twice the disc radius (default {D['denoise_strength']:g})")
        sp.add_argument("--backend", choices=["GPU", "CPU"], help="estimator backend (default: the preference's, "
                                                                f"{D['backend']}; the GPU falls back to the CPU)")
        sp.add_argument("--quantity", choices=["LIGHTING", "COMBINED", "IRRADIANCE"], help=f"what to write (default {D['quantity']})")
        sp.add_argument("--seed", type=int, help=f"random seed (default {D['seed']})")
        sp.add_argument("--materials", choices=["FULL", "TEXTURES", "FLAT"],
                        help="material colours: textures at each point and Cycles for other node graphs (FULL), "
                             "textures only, or one flat colour per material (FLAT, the old behaviour); "
                             f"default {D['materials']}")
        sp.add_argument("--quality", type=float, help="target relative noise, e.g. 0.03: trace until met")
        sp.add_argument("--time-budget", type=float, help="trace for this many seconds")
        sp.add_argument("--write-noise", action="store_true", default=None,
                        help="also write the per-element relative noise into '<attribute>_noise'")
        sp.add_argument("--attribute", help=f"color attribute name (default {D['attribute']})")
        sp.add_argument("--target", choices=["VERTEX_COLORS", "IMAGE_TEXTURES"],
                        help=f"bake to a color attribute or to a lightmap image per object (default {D['target']})")
        sp.add_argument("--resolution", type=int, help=f"lightmap width and height in texels (default {D['resolution']})")
        sp.add_argument("--texels-per-meter", type=float, dest="texels_per_meter",
                        help="lightmap density instead of a fixed resolution (0 = use --resolution; "
                             f"default {D['texels_per_meter']:g})")
        sp.add_argument("--margin", type=int, help=f"texels to extend each UV island by (default {D['margin']})")
        sp.add_argument("--uv-map", dest="uv_map", help="UV map to bake through (default: the active one)")
        sp.add_argument("--output-dir", dest="output_dir",
                        help=f"folder for the OpenEXR lightmaps (default {D['output_dir']}, next to the .blend)")
        sp.add_argument("--json", dest="json_path", help="write the bake's timings and figures to this JSON file")
        cluster = sp.add_mutually_exclusive_group()
        cluster.add_argument("--workers", type=int, metavar="N",
                             help="trace the photon batches on a local Dask cluster of N worker processes "
                                  "(needs dask and distributed; default: in this process)")
        cluster.add_argument("--scheduler", metavar="ADDRESS",
                             help="trace the photon batches on the running Dask cluster whose scheduler is at "
                                  "ADDRESS (tcp://HOST:8786: `dask scheduler`, and `dask worker ADDRESS` on each "
                                  "machine)")

    b = sub.add_parser("bake", help="bake the mesh objects of a .blend and save the result")
    b.add_argument("input", help="the .blend to bake")
    b.add_argument("--out", required=True, help="where to save the baked .blend")
    b.add_argument("--objects", help="comma-separated object names to bake (default: the file's selected meshes, "
                                     "or every renderable mesh if none is selected)")
    bake_options(b)
    d = sub.add_parser("demo", help="build a Cornell box in code, bake it, write out/cornell.blend, "
                                         "out/demo.json and out/preview.png")
    d.add_argument("--out", default="out", help="output folder (default out/)")
    bake_options(d)
    return p


def _log(msg):
    print(f"detp_bake: {msg}", flush=True)


def _apply_options(props, args):
    for arg, prop in (("photons", "photons"), ("bounces", "max_bounces"), ("radius", "radius"),
                      ("radius_scale", "radius_scale"), ("sampler", "sampler"), ("direct", "direct"),
                      ("direct_samples", "direct_samples"), ("backend", "backend"), ("quantity", "quantity"), ("seed", "seed"),
                      ("materials", "materials"), ("denoise", "denoise"), ("denoise_strength", "denoise_strength"),
                      ("attribute", "attribute"), ("quality", "quality"), ("time_budget", "time_budget"),
                      ("write_noise", "write_noise"), ("target", "target"), ("resolution", "resolution"),
                      ("texels_per_meter", "texels_per_meter"), ("margin", "margin"), ("uv_map", "uv_map")):
        v = getattr(args, arg, None)
        if v is not None:
            setattr(props, prop, v)
    out_dir = getattr(args, "output_dir", None)
    if out_dir:
        props.output_dir = os.path.abspath(out_dir) + os.sep
    _apply_cluster(args)


def _apply_cluster(args):
    """--workers / --scheduler win over the preferences for the bakes of this process."""
    from .bake_job import CLUSTER_OVERRIDE

    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is not None or scheduler is not None:
        CLUSTER_OVERRIDE.clear()
        CLUSTER_OVERRIDE.update(cluster_workers=int(workers or 0), scheduler=(scheduler or "").strip())


def _select(bpy, objects):
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    if objects:
        view_layer.objects.active = objects[0]


def _bake_selected(bpy):
    """Run bpy.ops.detp.bake(); return (exit code: 0 baked, 1 refused or failed, 3 internal error; summary)."""
    from . import bake_op

    props = bpy.context.scene.detp
    props.last_bake_json = ""
    bake_op.last_failure = None
    try:
        result = bpy.ops.detp.bake()
    except RuntimeError as exc:  # the operator reported an error; its message is the reason
        print(f"error: {str(exc).strip()}", file=sys.stderr)
        return (3 if bake_op.last_failure == "internal" else 1), None
    if "FINISHED" not in result:
        return 1, None
    return 0, json.loads(props.last_bake_json)


def _register():
    from .. import register

    register()


def cmd_bake(args):
    import bpy

    if not os.path.isfile(args.input):
        print(f"error: no such file: {args.input}", file=sys.stderr)
        return 2
    try:
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.input))
    except RuntimeError as exc:
        print(f"error: cannot open {args.input}: {exc}", file=sys.stderr)
        return 2
    _register()
    scene = bpy.context.scene
    if args.objects:
        names = [n.strip() for n in args.objects.split(",") if n.strip()]
        missing = [n for n in names if n not in bpy.data.objects]
        if missing:
            print(f"error: no object named {', '.join(missing)} in {args.input}", file=sys.stderr)
            return 1
        objs = [bpy.data.objects[n] for n in names]
    else:
        objs = [o for o in bpy.context.view_layer.objects if o.select_get()]
        if not objs:
            objs = [o for o in bpy.context.view_layer.objects if o.type == "MESH" and not o.hide_render]
            _log(f"nothing selected in the file: baking every renderable mesh ({len(objs)})")
    _select(bpy, objs)
    _apply_options(scene.detp, args)
    rc, summary = _bake_selected(bpy)
    if rc:
        print("error: the bake failed (see the message above); nothing was written", file=sys.stderr)
        return rc
    out = os.path.abspath(args.out)
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=out, copy=True)
    _log(f"saved {out}")
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(summary, f, indent=2)
    return 0


def cmd_demo(args):
    import bpy

    from .demo_scene import build_cornell_box

    t0 = time.perf_counter()
    objs = build_cornell_box()
    _register()
    scene = bpy.context.scene
    _apply_options(scene.detp, args)
    if not args.output_dir:
        scene.detp.output_dir = os.path.abspath(os.path.join(args.out, "detp_bake")) + os.sep
    _select(bpy, objs)
    n_verts = sum(len(o.data.vertices) for o in objs)
    _log(f"Cornell box: {len(objs)} meshes, {n_verts:,} vertices")
    rc, summary = _bake_selected(bpy)
    if rc:
        print("error: the demo bake failed", file=sys.stderr)
        return rc
    os.makedirs(args.out, exist_ok=True)
    blend = os.path.abspath(os.path.join(args.out, "cornell.blend"))
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    _preview(bpy, objs, args.out)
    summary["vertices"] = n_verts
    summary["wall_s"] = round(time.perf_counter() - t0, 3)
    with open(os.path.join(args.out, "demo.json"), "w") as f:
        json.dump(summary, f, indent=2)
    _log(f"wrote {blend} and {os.path.join(args.out, 'demo.json')}")
    return 0


def _preview(bpy, objs, out):
    """out/preview.png: the vertex bake seen from the scene camera; a warning, not a failure, without GL."""
    from ..gpu.preview import PreviewUnavailable
    from .preview_scene import write_preview

    props = bpy.context.scene.detp
    if props.target != "VERTEX_COLORS":
        _log("no preview: it shows the color attribute bake (the default target)")
        return
    path = os.path.join(out, "preview.png")
    try:
        write_preview(bpy.context, objs, props.attribute, path, quantity=props.quantity)
    except PreviewUnavailable as exc:
        print(f"warning: no preview picture: {exc}", file=sys.stderr)
        return
    _log(f"wrote {path}")


def main(argv=None):
    args = _parser().parse_args(argv)
    try:
        return {"bake": cmd_bake, "demo": cmd_demo}[args.cmd](args)
    except Exception as exc:  # a bug in the command line itself: its traceback, and exit code 3
        traceback.print_exc()
        print(f"error: {internal_error_message(exc, 'the output above')}", file=sys.stderr)
        return 3
