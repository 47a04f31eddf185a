# SPDX-License-Identifier: GPL-3.0-or-later
"""``python -m detp_bake``: bake a .blend headless, or run the built-in demo.

Exit codes: 0 baked, 1 the bake failed or was refused (the message says why),
2 bad command line (an option out of its range, an output that cannot be
written or that is the input) or unreadable input file (missing, a folder,
not a .blend, corrupt), 3 an internal error (a bug: its traceback is printed),
130 cancelled (Ctrl-C). Each refusal is one line on stderr; whatever the end
but 0, nothing is written. The options are checked (detp_addon.ranges) and the
outputs probed before the file is opened; the .blend and the JSON are written
to temporary names and renamed into place together. ``bake`` runs in a child
process (detp_addon.supervise), so a crash reading a corrupt file is exit 2.
Option defaults are the engine's table (detp_addon.bake.EXTENSION_DEFAULTS),
as scene.detp's are.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import traceback

from ..detp_addon import ranges
from ..detp_addon.bake import EXTENSION_DEFAULTS as D
from ..detp_addon.errors import CorruptInputError, DetpError, OutputError, SettingsError, internal_error_message
from ..detp_addon.supervise import CANCELLED, mark


def integer(text):
    """An integer option: ``1000000`` or ``1e6``; a non-whole number is left to the range check to refuse."""
    try:
        return int(text)
    except ValueError:
        v = float(text)  # (not a number: argparse's "invalid integer value")
        return int(v) if v.is_integer() else v


def _parser():
    p = argparse.ArgumentParser(prog="python -m detp_bake",
                                description="Lighting bakes by density estimation on the tangent plane (DETP).")
    sub = p.add_subparsers(dest="cmd", required=True)

    def bake_options(sp):
        sp.add_argument("--photons", type=integer, help=f"photons to trace (default {D['photons']:,})")
        sp.add_argument("--bounces", type=integer, help=f"maximum diffuse bounces (default {D['max_bounces']})")
        sp.add_argument("--radius", type=float, help=f"disc radius in scene units, 0 = automatic (default {D['radius']:g})")
        sp.add_argument("--radius-scale", type=float, dest="radius_scale",
                        help="automatic radius over the mesh spacing, 0 = from the photon count "
                             f"(default {D['radius_scale']:g})")
        sp.add_argument("--sampler", choices=["QMC", "RANDOM"],
                        help=f"photon paths: quasi-random (QMC) or random (default {D['sampler']})")
        sp.add_argument("--direct", choices=["SHADOW_RAYS", "PHOTONS"],
                        help=f"direct light of lamps by shadow rays or from the photons (default {D['direct']})")
        sp.add_argument("--shadow-rays", type=integer, dest="direct_samples",
                        help="shadow rays per vertex or texel and area light (default "
                             f"{D['direct_samples']}: automatic, from the photon count, at least 16)")
        sp.add_argument("--denoise", choices=["ON", "OIDN", "OFF"],
                        help="denoise the bake: ON, a filter on the mesh or on the lightmap's texels; OIDN: "
                             "lightmaps through Blender's Open Image Denoise (the texel filter where it has none), "
                             f"colour attributes the mesh filter (default {D['denoise']})")
        sp.add_argument("--denoise-strength", type=float, dest="denoise_strength",
                        help=f"the filter's reach, 1 = twice the disc radius (default {D['denoise_strength']:g})")
        sp.add_argument("--backend", choices=["GPU", "CPU"], help="estimator backend (default: the preference's, "
                                                                f"{D['backend']}; the GPU falls back to the CPU)")
        sp.add_argument("--quantity", choices=["LIGHTING", "COMBINED", "IRRADIANCE"], help=f"what to write (default {D['quantity']})")
        sp.add_argument("--seed", type=integer, help=f"random seed (default {D['seed']})")
        sp.add_argument("--materials", choices=["FULL", "TEXTURES", "FLAT"],
                        help="material colours: textures at each point and Cycles for other node graphs (FULL), "
                             "textures only, or one flat colour per material (FLAT, the fastest); "
                             f"default {D['materials']}")
        sp.add_argument("--quality", type=float, help="target relative noise, e.g. 0.03: trace until met")
        sp.add_argument("--time-budget", type=float, help="trace for this many seconds")
        sp.add_argument("--write-noise", action="store_true", default=None,
                        help="also write the per-element relative noise into '<attribute>_noise'")
        sp.add_argument("--attribute", help=f"color attribute name (default {D['attribute']})")
        sp.add_argument("--target", choices=["VERTEX_COLORS", "IMAGE_TEXTURES"],
                        help=f"bake to a color attribute or to a lightmap image per object (default {D['target']})")
        sp.add_argument("--resolution", type=integer, help=f"lightmap width and height in texels (default {D['resolution']})")
        sp.add_argument("--texels-per-meter", type=float, dest="texels_per_meter",
                        help="lightmap density instead of a fixed resolution (0 = use --resolution; "
                             f"default {D['texels_per_meter']:g})")
        sp.add_argument("--margin", type=integer, help=f"texels to extend each UV island by (default {D['margin']})")
        sp.add_argument("--uv-map", dest="uv_map", help="UV map to bake through (default: the active one)")
        sp.add_argument("--output-dir", dest="output_dir",
                        help=f"folder for the OpenEXR lightmaps (default {D['output_dir']}, next to the .blend)")
        sp.add_argument("--json", dest="json_path", help="write the bake's timings and figures to this JSON file")
        cluster = sp.add_mutually_exclusive_group()
        cluster.add_argument("--workers", type=integer, metavar="N",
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


# (argparse dest, scene.detp property) of every option that sets a property.
_OPTIONS = (("photons", "photons"), ("bounces", "max_bounces"), ("radius", "radius"),
            ("radius_scale", "radius_scale"), ("sampler", "sampler"), ("direct", "direct"),
            ("direct_samples", "direct_samples"), ("backend", "backend"), ("quantity", "quantity"), ("seed", "seed"),
            ("materials", "materials"), ("denoise", "denoise"), ("denoise_strength", "denoise_strength"),
            ("attribute", "attribute"), ("quality", "quality"), ("time_budget", "time_budget"),
            ("write_noise", "write_noise"), ("target", "target"), ("resolution", "resolution"),
            ("texels_per_meter", "texels_per_meter"), ("margin", "margin"), ("uv_map", "uv_map"))
# The option's spelling, for the messages.
_FLAGS = {"bounces": "--bounces", "radius_scale": "--radius-scale", "denoise_strength": "--denoise-strength", "direct_samples": "--shadow-rays",
          "time_budget": "--time-budget", "texels_per_meter": "--texels-per-meter", "workers": "--workers"}


def check_options(args):
    """Every numeric option against its range (detp_addon.ranges, the check the engine and scene.detp
    share); a SettingsError naming the option and its range. Nothing is clamped."""
    for arg, prop in (*_OPTIONS, ("workers", "cluster_workers")):
        v = getattr(args, arg, None)
        if v is not None and prop in ranges.RANGES:
            ranges.check(prop, v, _FLAGS.get(arg, f"--{arg}"))


def _apply_options(props, args):
    for arg, prop in _OPTIONS:
        v = getattr(args, arg, None)
        if v is not None:
            setattr(props, prop, v)
            got = getattr(props, prop)
            # (The ranges and the properties agree, so nothing is clamped; a FloatProperty is float32.)
            if prop in ranges.RANGES and not math.isclose(got, v, rel_tol=1e-6):
                raise RuntimeError(f"scene.detp.{prop} clamped {v!r} to {got!r}")
    out_dir = getattr(args, "output_dir", None)
    if out_dir:
        props.output_dir = os.path.abspath(out_dir) + os.sep


def cluster_of(args) -> dict | None:
    """--workers / --scheduler, which win over the preferences for this bake (None: neither given)."""
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is None and scheduler is None:
        return None
    return {"cluster_workers": int(workers or 0), "scheduler": (scheduler or "").strip()}


def _select(bpy, objects):
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    if objects:
        view_layer.objects.active = objects[0]


def _error(msg):
    """One line on stderr; a refusal says that nothing was written, once."""
    msg = str(msg).strip()
    if "nothing was written" not in msg:
        msg += "; nothing was written"
    print(f"error: {msg}", file=sys.stderr, flush=True)


def _bake_selected(bpy, on_prepared=None, cluster=None):
    """Bake the selection in this process; (exit code: 0 baked, 1 refused or failed, 2 a corrupt file,
    3 internal error; the summary). Each refusal is printed once, here; KeyboardInterrupt passes."""
    from ..detp_addon.photons import Cancelled
    from . import bake_job, bake_op

    props = bpy.context.scene.detp
    try:
        job, report, lines, total = bake_op.bake_now(bpy.context, log=_log, on_prepared=on_prepared,
                                                     cluster=cluster)
    except CorruptInputError as exc:
        _error(exc)
        return 2, None
    except DetpError as exc:
        _error(exc)
        return 1, None
    except Cancelled:  # (nothing here asks the engine to stop; Ctrl-C is a KeyboardInterrupt)
        print(CANCELLED, file=sys.stderr, flush=True)
        return 130, None
    except Exception as exc:  # a bug: its traceback, then one line saying so
        traceback.print_exc()
        print(f"error: {internal_error_message(exc, 'the output above')}", file=sys.stderr, flush=True)
        return 3, None
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr, flush=True)
    for line in lines:
        _log(line)
    _log(f"baked {len(job.objects)} object(s): {props.last_bake}")
    return 0, json.loads(bake_job.summary_json(job, report, total))


def _register():
    from .. import register

    register()


# The first bytes of a .blend: plain, gzip (Blender < 3.0) or zstd (3.0 and later).
BLEND_MAGIC = (b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")


def check_input(path):
    """The input names a readable .blend: a CorruptInputError (exit 2) for a missing file, a folder, a file
    that cannot be read or does not start as a .blend does."""
    if os.path.isdir(path):
        raise CorruptInputError(f"{path} is a folder, not a .blend file")
    if not os.path.exists(path):
        raise CorruptInputError(f"no such file: {path}")
    try:
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError as exc:
        raise CorruptInputError(f"cannot read {path}: {exc.strerror or exc}") from exc
    if not head.startswith(BLEND_MAGIC):
        raise CorruptInputError(f"{path} is not a .blend file (it does not start as one)")


def _same_file(a, b):
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output(path, option, others=()):
    """``path`` can be written (probed with a temporary file in its nearest existing folder, removed at
    once) and is none of ``others``. An OutputError (exit 2)
    says why; nothing is left behind. ``others``: (path, what it is), e.g. (the input, "the input file, which is
    never modified")."""
    path = os.path.abspath(path)
    for other, why in others:
        if other and _same_file(path, other):
            raise OutputError(f"{option} {path} is {why}: choose another path")
    if os.path.isdir(path):
        raise OutputError(f"{option} {path} is a folder: give a file name")
    if os.path.lexists(path) and not os.path.isfile(path):
        raise OutputError(f"{option} {path} exists and is not a regular file")
    check_folder(os.path.dirname(path), f"{option} {path}")


def check_folder(folder, what):
    """Files can be made in ``folder`` (or in its nearest existing parent, where it does not exist yet):
    probed with a temporary file, removed at once; an OutputError says why not."""
    folder = os.path.abspath(folder)
    while not os.path.lexists(folder):
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise OutputError(f"cannot write {what}: {folder} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".detp_probe_", dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write {what}: {exc.strerror or exc} in {folder}") from exc
    os.close(fd)
    os.unlink(probe)


def _temp_beside(path):
    """A temporary name in ``path``'s folder (so os.replace is a rename), ending as ``path`` does."""
    d, base = os.path.split(path)
    return os.path.join(d, f".{base}.detp-{os.getpid()}.tmp{os.path.splitext(base)[1]}")


def _save(bpy, out, json_path, summary):
    """The .blend (and the JSON) to temporary names beside them, then renamed into place: all or nothing."""
    todo = [(out, _temp_beside(out))]
    if json_path:
        todo.append((os.path.abspath(json_path), _temp_beside(os.path.abspath(json_path))))
    mark("writing", *(t for _, t in todo))
    done = []
    try:
        for final, _tmp in todo:
            os.makedirs(os.path.dirname(final) or ".", exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=todo[0][1], copy=True)
        if json_path:
            with open(todo[1][1], "w") as f:
                json.dump(summary, f, indent=2)
        for final, tmp in reversed(todo):  # the .blend last
            os.replace(tmp, final)
            done.append(final)
    except BaseException as exc:
        for _, tmp in todo:
            if os.path.exists(tmp):
                os.unlink(tmp)
        if len(done) < len(todo):  # (a rename failed after another: a JSON without its .blend goes too)
            for final in done:
                os.unlink(final)
        if isinstance(exc, (OSError, RuntimeError)):  # a full disk, a permission lost since the probe
            raise OutputError(f"cannot write {out}" + (f" and {json_path}" if json_path else "") +
                              f": {str(getattr(exc, 'strerror', None) or exc).strip()}") from exc
        raise


def cmd_bake(args):
    try:
        check_options(args)
        out = os.path.abspath(args.out)
        inp = os.path.abspath(args.input)
        check_input(inp)
        never = "the input file, which is never modified"
        check_output(out, "--out", [(inp, never)])
        if args.json_path:
            check_output(args.json_path, "--json", [(inp, never), (out, "the --out file too")])
        if args.output_dir and args.target == "IMAGE_TEXTURES":
            check_folder(args.output_dir, "the lightmaps' --output-dir")
    except (SettingsError, OutputError, CorruptInputError) as exc:  # a bad command line or input: 2
        _error(exc)
        return 2
    import bpy

    mark("reading", args.input)
    try:
        bpy.ops.wm.open_mainfile(filepath=inp)
    except RuntimeError as exc:
        _error(f"cannot open {args.input}: unreadable or corrupt .blend ({str(exc).strip()})")
        return 2
    mark("extracting", args.input)  # (a crash from here to the end of prepare() is still the file's: exit 2)
    _register()
    scene = bpy.context.scene
    if args.objects:
        names = [n.strip() for n in args.objects.split(",") if n.strip()]
        missing = [n for n in names if n not in bpy.data.objects]
        if missing:
            _error(f"no object named {', '.join(missing)} in {args.input}")
            return 1
        objs = [bpy.data.objects[n] for n in names]
    else:
        objs = [o for o in bpy.context.view_layer.objects if o.select_get()]
        if not objs:
            objs = [o for o in bpy.context.view_layer.objects if o.type == "MESH" and not o.hide_render]
            _log(f"nothing selected in the file: baking every renderable mesh ({len(objs)})")
    _select(bpy, objs)
    _apply_options(scene.detp, args)
    if scene.detp.target == "IMAGE_TEXTURES":  # the EXRs' folder (the file's own setting, or --output-dir)
        from .lightmap import output_dir

        try:
            check_folder(output_dir(scene.detp.output_dir), "the lightmaps' --output-dir")
        except OutputError as exc:
            _error(exc)
            return 2
    rc, summary = _bake_selected(bpy, on_prepared=lambda: mark("baking"), cluster=cluster_of(args))
    if rc:
        return rc
    try:
        _save(bpy, out, args.json_path, summary)
    except OutputError as exc:
        _error(exc)
        return 1
    _log(f"saved {out}" + (f" and {os.path.abspath(args.json_path)}" if args.json_path else ""))
    return 0


def cmd_demo(args):
    try:
        check_options(args)
    except SettingsError as exc:
        _error(exc)
        return 2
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
    rc, summary = _bake_selected(bpy, cluster=cluster_of(args))
    if rc:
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
        rc = {"bake": cmd_bake, "demo": cmd_demo}[args.cmd](args)
        mark("exiting", str(rc))  # (its message is out: a crash in Blender's teardown after this changes nothing)
        return rc
    except KeyboardInterrupt:  # Ctrl-C: the bake put the file back, _save its temporary files
        mark("cancelled")
        print(CANCELLED, file=sys.stderr, flush=True)
        return 130
    except Exception as exc:  # a bug: its traceback, and exit code 3
        traceback.print_exc()
        print(f"error: {internal_error_message(exc, 'the output above')}", file=sys.stderr, flush=True)
        return 3
