# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender side of `make gui-test`: run as ``blender --python startup.py`` in the real window.

It builds the demo scene with the installed extension's own ``operators/demo_scene.py``, opens
Render Properties, and then only *reports*: every 0.2 s a timer writes ``state.json`` (window and
region layout, mode, selection, what each mesh holds, the running bake, a count of 3D viewport redraws
from a draw handler). The driver presses the Bake button and Esc with real X events (xdotool);
this script never calls the bake operator and never touches the window manager's event handling.

Set-up requests (select objects, change a bake setting, switch the viewport's colour mode) come as
JSON files in ``$GUITEST_DIR/cmd``; each one is answered in ``$GUITEST_DIR/done``.
"""
import importlib
import json
import os
import sys
import time
import traceback

import bpy

D = os.environ["GUITEST_DIR"]
PKG = os.environ.get("GUITEST_PKG", "bl_ext.user_default.detp_bake")
CMD, DONE = os.path.join(D, "cmd"), os.path.join(D, "done")
os.makedirs(CMD, exist_ok=True)
os.makedirs(DONE, exist_ok=True)

# The theme colour of operator buttons, from the driver: it finds the Bake button in a screenshot by it.
BUTTON_RGB = tuple(int(c) for c in os.environ.get("GUITEST_BUTTON_RGB", "84,84,84").split(","))

_redraws = [0]
_setup_done = [False]
_setup_error = [""]


def _count_redraw():
    _redraws[0] += 1


bpy.types.SpaceView3D.draw_handler_add(_count_redraw, (), "WINDOW", "POST_PIXEL")


def _areas(window):
    out = []
    for area in window.screen.areas:
        regions = [{"type": r.type, "x": r.x, "y": r.y, "w": r.width, "h": r.height} for r in area.regions]
        out.append({"type": area.type, "x": area.x, "y": area.y, "w": area.width, "h": area.height,
                    "regions": regions})
    return out


def _view3d():
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                return area, area.spaces.active
    return None, None


def _properties_view(window):
    """The Properties editor's scroll position: the view coordinates of its region's top left corner."""
    for area in window.screen.areas:
        if area.type == "PROPERTIES":
            for r in area.regions:
                if r.type == "WINDOW":
                    return list(r.view2d.region_to_view(0, r.height - 1))
    return None


def _bake_op():
    return importlib.import_module(PKG + ".operators.bake_op")


def _state():
    wm = bpy.context.window_manager
    win = wm.windows[0] if wm.windows else None
    scene = bpy.context.scene
    objs = {}
    for ob in scene.objects:
        d = {"type": ob.type, "selected": ob.select_get()}
        if ob.type == "MESH":
            d["attrs"] = [a.name for a in ob.data.color_attributes]
            d["active_color"] = ob.data.color_attributes.active_color_name
            d["uv"] = [u.name for u in ob.data.uv_layers]
        objs[ob.name] = d
    runner = None
    try:
        r = _bake_op().active_runner()
        if r is not None:
            runner = {"state": r.state, "fraction": r.fraction, "message": r.message}
    except Exception as exc:  # the add-on is missing: say so
        runner = {"error": repr(exc)}
    area, space = _view3d()
    props = getattr(scene, "detp", None)
    return {
        "t": time.time(),
        "setup": _setup_done[0],
        "setup_error": _setup_error[0],
        "blender": bpy.app.version_string,
        "python": sys.version.split()[0],
        "addon": PKG in bpy.context.preferences.addons,
        "mode": bpy.context.mode,
        "window": {"w": win.width, "h": win.height, "x": win.x, "y": win.y} if win else None,
        "areas": _areas(win) if win else [],
        "redraws": _redraws[0],
        "view_distance": space.region_3d.view_distance if space else None,
        "color_type": space.shading.color_type if space else None,
        "properties_view": _properties_view(win) if win else None,
        "runner": runner,
        "objects": objs,
        "images": [im.name for im in bpy.data.images],
        "last_bake": props.last_bake if props else None,
        "target": props.target if props else None,
    }


def _write_json(path, data):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f)
    os.replace(tmp, path)


def _setup():
    prefs = bpy.context.preferences
    prefs.view.show_splash = False
    prefs.use_preferences_save = False  # the fresh profile stays as the install left it
    tool = prefs.themes[0].user_interface.wcol_tool
    tool.inner = (*[c / 255 for c in BUTTON_RGB], 1.0)
    if PKG not in prefs.addons:
        raise RuntimeError(f"the extension {PKG} is not enabled")
    demo = importlib.import_module(PKG + ".operators.demo_scene")
    scene = bpy.context.scene
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    demo.build_cornell_box(scene)
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "PROPERTIES":
                area.spaces.active.context = "RENDER"
    area, space = _view3d()
    if space is not None:
        from mathutils import Euler, Vector

        r3d = space.region_3d
        r3d.view_perspective = "PERSP"
        r3d.view_rotation = Euler((1.5708, 0.0, 0.0)).to_quaternion()
        r3d.view_location = Vector((0.0, 0.0, 1.0))
        r3d.view_distance = 6.4
        space.shading.type = "SOLID"
        space.shading.color_type = "MATERIAL"
        space.overlay.show_floor = False
        area.tag_redraw()
    _select("meshes")


def _select(which):
    scene = bpy.context.scene
    meshes = [o for o in scene.objects if o.type == "MESH"]
    for ob in scene.objects:
        ob.select_set(False)
    pick = {"none": [], "meshes": meshes,
            "meshes+light": meshes + [o for o in scene.objects if o.type == "LIGHT"]}[which]
    for ob in pick:
        ob.select_set(True)
    vl = bpy.context.view_layer
    vl.objects.active = meshes[0] if which != "none" else None


def _command(c):
    op = c["op"]
    if op == "select":
        _select(c["which"])
    elif op == "set":
        for k, v in c["props"].items():
            setattr(bpy.context.scene.detp, k, v)
    elif op == "color_type":
        area, space = _view3d()
        space.shading.color_type = c["value"]
        area.tag_redraw()
    else:
        raise ValueError(f"unknown command {op!r}")
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            area.tag_redraw()


def _tick():
    try:
        if not _setup_done[0] and bpy.context.window_manager.windows:
            try:
                _setup()
            except Exception:
                _setup_error[0] = traceback.format_exc()
            _setup_done[0] = True
        for name in sorted(os.listdir(CMD)):
            path = os.path.join(CMD, name)
            with open(path) as f:
                c = json.load(f)
            os.remove(path)
            try:
                _command(c)
                res = {"ok": True}
            except Exception:
                res = {"ok": False, "error": traceback.format_exc()}
            _write_json(os.path.join(DONE, name), res)
        _write_json(os.path.join(D, "state.json"), _state())
    except Exception:
        traceback.print_exc()
    return 0.2


bpy.app.timers.register(_tick, first_interval=0.5, persistent=True)
