"""A default 512² lightmap bake on a scene no test or tuning saw, against Cycles' own bake (issue: fresh check).

    nice -n 10 .venv/bin/python bench/lightmap_fresh.py [--stage all|cycles|detp|report] [--ref-spp 256]
        [--res 512] [--objects Floor,WallSouth]

The scene, built as an archviz user would (``build``): an L-shaped room, a 6 x 4 m main room and a 3 x 3 m wing,
2.7 m high, every wall a separate 15 cm box whose ends overlap its neighbours' at the corners and which runs
from 2 cm below the floor plane up 5 cm into the ceiling slab; the floor a plane of three quads (an L) that runs
10 cm under the walls; the ceiling an L-shaped 20 cm slab over the walls' outer faces; a 1.5 x 1.2 m window
cut into the south wall by a Boolean (applied); a ground plane under it all (not baked). A sun (4 W/m², angle
1 degree) through the window, a uniform blue sky (the world, strength 1), and a 150 W, 0.6 m square area light
under the wing's ceiling. A table (top and four legs, one object) that the sun patch partly falls on, and a
shelf box standing on the floor against the west wall. Principled BSDF materials of several albedos (roughness
1, Specular IOR Level 0: the specular layer is a documented limit, docs/materials.md, not measured here). UVs:
Blender's Lightmap Pack on the floor, the table and the shelf (its defaults), Smart UV Project (island margin
0.01) on the walls and the ceiling, into each mesh's "UVMap", active.

detp: the operator with its defaults except target = Image Textures (so 512², 1 M photons, shadow rays, OIDN,
margin 16, the active UV map, the Preferences' backend). Cycles: DIFFUSE (DIRECT + INDIRECT) image bake of each
object through the same UV map, 4 diffuse bounces (12 in all), Extend margin 16, CPU, no adaptive sampling, no
denoising: 64 spp (seed 7), and a reference of two seeds (101, 102) of REF_SPP each. The bakes are cached per
object in bench/cache/lightmap_fresh/.

Scored per object over the texels whose centre lies inside a UV triangle (the texels both renderers sample) and
whose world point is not hidden (inside or against another solid: a wall's end inside its neighbour, the floor
under a wall or the shelf, a leg's foot): the mean ratio to the reference, and the relative RMSE
RMS(x - ref) / mean(ref) with the reference's own noise (RMS((a - b) / 2) / mean) removed in quadrature. The
hidden texels must read 0 on both sides: their largest values are given. PNGs (<= 256 px) of detp, the reference
and their ratio for the floor, the south wall and the table go to bench/results/lightmap_fresh/.

The committed results: ``--stage detp`` at fe1cd0e and at 35d6774 (their caches renamed as EXTRA names them),
``--stage detp --variant OFF`` and ``--variant portal`` (at fe1cd0e and 35d6774: an undenoised bake does not
depend on the filter), ``--stage detp`` at this commit, ``--stage cycles`` (about 38 min here, cores shared),
``--stage report``.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import zlib
import struct

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402

from speed_accuracy import _import_package, machine  # noqa: E402

_import_package()
import bmesh  # noqa: E402
import bpy  # noqa: E402
from mathutils import Vector  # noqa: E402

import blender_util as U  # noqa: E402
from scenes import principled  # noqa: E402  (the demo's Principled material, one of each name)

CACHE = os.path.join(HERE, "cache", "lightmap_fresh")
OUT = os.path.join(HERE, "results")
BOUNCES = 4
T = 0.15  # wall thickness
H = 2.7

#: name -> list of solids (lo, hi) boxes, for the hidden-texel test; filled by build()
SOLIDS = []


def _link(name, me, mat):
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _add_box(bm, lo, hi):
    r = bmesh.ops.create_cube(bm, size=1.0)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    for v in r["verts"]:
        v.co = Vector(lo + (np.asarray(v.co) + 0.5) * (hi - lo))


def boxes(name, parts, mat, solid=True):
    """One object made of axis-aligned boxes (flat shaded), as a user joins a table's top and legs."""
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    for lo, hi in parts:
        _add_box(bm, lo, hi)
        if solid:
            SOLIDS.append((name, np.asarray(lo, float), np.asarray(hi, float)))
    bm.to_mesh(me)
    bm.free()
    return _link(name, me, mat)


def l_prism(name, outline, z0, z1, mat):
    """An L-shaped slab: the polygon ``outline`` (counter-clockwise, xy) extruded from z0 to z1."""
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bot = [bm.verts.new((x, y, z0)) for x, y in outline]
    top = [bm.verts.new((x, y, z1)) for x, y in outline]
    bm.faces.new(bot[::-1])
    bm.faces.new(top)
    n = len(outline)
    for i in range(n):
        j = (i + 1) % n
        bm.faces.new((bot[i], bot[j], top[j], top[i]))
    bm.to_mesh(me)
    bm.free()
    return _link(name, me, mat)


def floor_plane(name, rects, z, mat):
    """A floor of quads (rects that share edges), normal up, vertices merged along the shared edges."""
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    for (x0, y0), (x1, y1) in rects:
        vs = [bm.verts.new(p) for p in ((x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z))]
        bm.faces.new(vs)
    bmesh.ops.remove_doubles(bm, verts=bm.verts[:], dist=1e-6)
    bm.to_mesh(me)
    bm.free()
    return _link(name, me, mat)


def _edit(ob, op):
    U.select_only([ob])
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    op()
    bpy.ops.object.mode_set(mode="OBJECT")


def unwrap(ob, how):
    me = ob.data
    if me.uv_layers.get("UVMap") is None:
        me.uv_layers.new(name="UVMap")
    me.uv_layers.active = me.uv_layers["UVMap"]
    if how == "lightmap":
        _edit(ob, lambda: bpy.ops.uv.lightmap_pack(PREF_CONTEXT="ALL_FACES"))
    else:
        _edit(ob, lambda: bpy.ops.uv.smart_project(island_margin=0.01))


def build():
    """The scene; returns the objects a user would select and bake."""
    global SOLIDS
    U.reset()
    if not hasattr(bpy.types.Scene, "detp"):
        import detp_bake

        detp_bake.register()
    SOLIDS.clear()
    sc = bpy.context.scene
    world = sc.world
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.5, 0.65, 1.0, 1)
    bg.inputs["Strength"].default_value = 1.0
    plaster, accent = principled("Plaster", (0.8, 0.8, 0.78)), principled("Accent", (0.55, 0.4, 0.3))
    wood, dark = principled("FloorWood", (0.45, 0.3, 0.18)), principled("TableWood", (0.3, 0.2, 0.12))
    ceil, shelfm = principled("Ceiling", (0.85, 0.85, 0.85)), principled("Shelf", (0.6, 0.6, 0.55))
    ground = principled("Ground", (0.3, 0.3, 0.28))
    zb, zt = -0.02, H + 0.05
    walls = {  # (lo, hi): main room x 0..6, y 0..4; wing x 3..6, y 4..7 (interior faces on those lines)
        "WallSouth": ((-T, -T, zb), (6 + T, 0, zt)),
        "WallWest": ((-T, -T, zb), (0, 4 + T, zt)),
        "WallNorth": ((-T, 4, zb), (3, 4 + T, zt)),
        "WallWingWest": ((3 - T, 4, zb), (3, 7 + T, zt)),
        "WallWingNorth": ((3 - T, 7, zb), (6 + T, 7 + T, zt)),
        "WallEast": ((6, -T, zb), (6 + T, 7 + T, zt)),
    }
    objs = {}
    for name, (lo, hi) in walls.items():
        objs[name] = boxes(name, [(lo, hi)], accent if name == "WallWingNorth" else plaster)
    # The window: a Boolean (difference) with a cutter box, applied, as a user cuts it.
    cut = boxes("WindowCutter", [((1.5, -0.5, 0.9), (3.0, 0.5, 2.1))], plaster, solid=False)
    w = objs["WallSouth"]
    m = w.modifiers.new("Window", "BOOLEAN")
    m.operation, m.object, m.solver = "DIFFERENCE", cut, "EXACT"
    U.select_only([w])
    bpy.ops.object.modifier_apply(modifier=m.name)
    bpy.data.objects.remove(cut)
    SOLIDS[:] = [s for s in SOLIDS if s[0] != "WallSouth"]  # the window wall: two boxes less the opening
    SOLIDS += [("WallSouth", np.array([-T, -T, zb]), np.array([1.5, 0, zt])),
               ("WallSouth", np.array([3.0, -T, zb]), np.array([6 + T, 0, zt])),
               ("WallSouth", np.array([1.5, -T, zb]), np.array([3.0, 0, 0.9])),
               ("WallSouth", np.array([1.5, -T, 2.1]), np.array([3.0, 0, zt]))]
    outline = [(-T, -T), (6 + T, -T), (6 + T, 7 + T), (3 - T, 7 + T), (3 - T, 4 + T), (-T, 4 + T)]
    objs["Ceiling"] = l_prism("Ceiling", outline, H, H + 0.2, ceil)
    SOLIDS += [("Ceiling", np.array([-T, -T, H]), np.array([6 + T, 4 + T, H + 0.2])),
               ("Ceiling", np.array([3 - T, 4, H]), np.array([6 + T, 7 + T, H + 0.2]))]
    e = 0.1  # the floor runs 10 cm under the walls
    objs["Floor"] = floor_plane("Floor", [((-e, -e), (3 - e, 4 + e)), ((3 - e, -e), (6 + e, 4 + e)),
                                          ((3 - e, 4 + e), (6 + e, 7 + e))], 0.0, wood)
    SOLIDS += [("Floor", np.array([-e, -e, zb]), np.array([6 + e, 4 + e, 0.0])),
               ("Floor", np.array([3 - e, 4, zb]), np.array([6 + e, 7 + e, 0.0]))]
    gme = bpy.data.meshes.new("Ground")
    gme.from_pydata([(-15, -15, zb), (15, -15, zb), (15, 15, zb), (-15, 15, zb)], [], [(0, 1, 2, 3)])
    _link("Ground", gme, ground)
    SOLIDS.append(("Ground", np.array([-15, -15, zb - 0.1]), np.array([15, 15, zb])))
    tx, ty = (2.6, 3.8), (1.4, 2.2)
    legs = [((x, y, 0), (x + 0.05, y + 0.05, 0.72)) for x in (tx[0] + 0.03, tx[1] - 0.08)
            for y in (ty[0] + 0.03, ty[1] - 0.08)]
    objs["Table"] = boxes("Table", [((tx[0], ty[0], 0.72), (tx[1], ty[1], 0.76))] + legs, dark)
    objs["Shelf"] = boxes("Shelf", [((0.02, 2.5, 0.0), (0.37, 3.5, 1.8))], shelfm)
    # Lights: the sun through the window (from the south-south-west, 38 degrees up), the area in the wing.
    el, az = math.radians(38), math.radians(15)
    d = Vector((math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), -math.sin(el)))  # travel direction
    U.add_light("SUN", location=(2, -5, 6), rotation=tuple(d.to_track_quat("-Z", "Y").to_euler()), energy=4.0,
                angle=math.radians(1.0))
    U.add_light("AREA", location=(4.5, 5.5, H - 0.05), energy=150.0, size=0.6)
    for name in ("Floor", "Table", "Shelf"):
        unwrap(objs[name], "lightmap")
    for name in list(walls) + ["Ceiling"]:
        unwrap(objs[name], "smart")
    sc.detp.max_bounces = BOUNCES
    bpy.context.view_layer.update()
    order = ["Floor", "Ceiling"] + list(walls) + ["Table", "Shelf"]
    return [objs[k] for k in order]


# --- texels: which ones each renderer samples, where they are ---

def texel_points(ob, res):
    """For each texel whose centre lies inside a UV triangle of ``ob``'s active UV map: (mask (res, res), world
    points (n, 3), normals (n, 3)) with the texels in the mask's row-major order (row 0 = v at the bottom)."""
    me = ob.data
    me.calc_loop_triangles()
    uvl = me.uv_layers.active.data
    M = np.array(ob.matrix_world)
    co = np.array([v.co for v in me.vertices]) @ M[:3, :3].T + M[:3, 3]
    mask = np.zeros((res, res), bool)
    P = np.zeros((res, res, 3))
    N = np.zeros((res, res, 3))
    for t in me.loop_triangles:
        uv = np.array([uvl[i].uv for i in t.loops]) * res - 0.5  # texel-centre coordinates
        p = co[list(t.vertices)]
        x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int), res - 1)
        if x1 < x0 or y1 < y0:
            continue
        X, Y = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        (ax, ay), (bx, by), (cx, cy) = uv
        den = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if abs(den) < 1e-12:
            continue
        l0 = ((by - cy) * (X - cx) + (cx - bx) * (Y - cy)) / den
        l1 = ((cy - ay) * (X - cx) + (ax - cx) * (Y - cy)) / den
        l2 = 1 - l0 - l1
        inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n = n / np.linalg.norm(n)
        ys, xs = Y[inside], X[inside]
        mask[ys, xs] = True
        P[ys, xs] = l0[inside, None] * p[0] + l1[inside, None] * p[1] + l2[inside, None] * p[2]
        N[ys, xs] = n
    return mask, P, N


def hidden(name, P, N, tol=1e-3, edge=0.02):
    """(deep, band) masks of texel points: ``deep`` lie inside another solid or against one (within ``tol`` of
    it on the side the normal faces) at least ``edge`` in from the solid's outline in the surface's own
    directions; ``band`` lie within ``edge`` of that, the texels on the line where two surfaces meet (a texel
    there is partly visible: each renderer reads it at its centre, so they are scored neither way)."""
    deep = np.zeros(len(P), bool)
    near = np.zeros(len(P), bool)
    Q = P + N * tol * 0.5  # a hair off the surface, on the side it faces
    k = np.abs(N).argmax(axis=1)  # the surfaces here are axis-aligned
    for sname, lo, hi in SOLIDS:
        own = sname == name  # its own solid: only a face inside another of its own boxes (a leg under the top)
        pad = np.where(own, -1e-6, tol)
        inside_n = (Q[np.arange(len(Q)), k] > lo[k] - pad) & (Q[np.arange(len(Q)), k] < hi[k] + pad)
        d_in = np.full(len(Q), np.inf)
        for ax in range(3):
            d = np.minimum(Q[:, ax] - lo[ax], hi[ax] - Q[:, ax])  # > 0 inside, along this axis
            d_in = np.where(k == ax, d_in, np.minimum(d_in, d))
        deep |= inside_n & (d_in >= edge)
        near |= inside_n & (d_in > -tol if not own else d_in > 1e-6)
    return deep, near & ~deep



# --- the bakes ---

def load():
    return round(os.getloadavg()[0], 2)


def detp_default(objs, out_dir):
    """The operator at its defaults but target = Image Textures; (images, seconds, last_bake_json, report)."""
    s = bpy.context.scene.detp
    s.target = "IMAGE_TEXTURES"
    s.output_dir = out_dir + os.sep  # (the default '//detp_bake/' is the working directory for an unsaved file)
    U.select_only(objs)
    t = time.perf_counter()
    r = bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    if r != {"FINISHED"}:
        raise RuntimeError(f"detp bake returned {r}: {s.last_bake}")
    info = json.loads(s.last_bake_json)
    return [U.image_pixels(bpy.data.images[f"{o.name}_DETP"]) for o in objs], dt, info, s.last_bake


def cycles_obj(ob, res, spp, seed):
    path = os.path.join(CACHE, f"{ob.name}_{res}_{spp}spp_seed{seed}.npz")
    if os.path.exists(path):
        z = np.load(path)
        return z["px"], float(z["seconds"]), True
    t = time.perf_counter()
    try:
        px = U.cycles_image_bake(ob, res, spp, 16, bounces=BOUNCES, seed=seed, name="CyclesLM")
    finally:
        img = bpy.data.images.get("CyclesLM")
        if img is not None:
            bpy.data.images.remove(img)
    dt = time.perf_counter() - t
    os.makedirs(CACHE, exist_ok=True)
    np.savez_compressed(path, px=px.astype(np.float32), seconds=dt, load=load())
    return px, dt, False


def stage_detp(objs, res, variant="default"):
    """The bake, cached as detp_RES.npz; ``variant`` 'OFF' (denoise off) or 'portal' (a Cycles light portal in the
    window, 1.5 x 1.2 m at the wall's outer face) as detp_RES_VARIANT.npz, shown beside it (EXTRA). A bake of an
    earlier commit: rename its detp_RES.npz to the name EXTRA gives it."""
    path = os.path.join(CACHE, f"detp_{res}.npz" if variant == "default" else f"detp_{res}_{variant}.npz")
    if variant == "OFF":
        bpy.context.scene.detp.denoise = "OFF"
    elif variant == "portal":
        p = U.add_light("AREA", location=(2.25, -T, 1.5), rotation=(math.pi / 2, 0, 0), shape="RECTANGLE", size=1.5,
                        size_y=1.2, energy=0.0)
        p.data.cycles.is_portal = True
    if os.path.exists(path):
        z = np.load(path, allow_pickle=True)
        return [z[f"o{i}"] for i in range(len(objs))], json.loads(str(z["meta"]))
    with tempfile.TemporaryDirectory(prefix="detp_fresh_") as tmp:
        l0 = load()
        px, dt, info, report = detp_default(objs, tmp)
    s = bpy.context.scene.detp
    settings = {k: getattr(s, k) for k in ("photons", "max_bounces", "radius", "radius_scale", "sampler", "direct",
                                           "direct_samples", "denoise", "denoise_strength", "materials", "backend",
                                           "quantity", "quality", "time_budget", "seed", "resolution", "uv_map",
                                           "texels_per_meter", "margin")}
    meta = {"seconds": dt, "load_start": l0, "load_end": load(), "info": info, "report": report, "settings": settings,
            "variant": variant}
    print(f"detp {res}^2: {dt:.1f} s; {report}", flush=True)
    os.makedirs(CACHE, exist_ok=True)
    np.savez_compressed(path, meta=json.dumps(meta, default=str), **{f"o{i}": p.astype(np.float32) for i, p in enumerate(px)})
    return px, meta


def stage_cycles(objs, res, ref_spp):
    out = {}
    for spp, seeds in ((64, (7,)), (ref_spp, (101, 102))):
        for seed in seeds:
            for o in objs:
                px, dt, hit = cycles_obj(o, res, spp, seed)
                out[(o.name, spp, seed)] = (px, dt)
                print(f"Cycles {o.name} {res}^2 {spp} spp seed {seed}: {dt:.1f} s{' (cached)' if hit else ''}",
                      flush=True)
    return out



# --- scoring and pictures ---

def write_png(path, rgb):
    """(H, W, 3) floats in 0..1, row 0 at the bottom (as Blender's buffer), to an 8-bit PNG (top row first)."""
    a = (np.clip(rgb[::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
    h, w, _ = a.shape
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)  # noqa: E731
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def block_mean(x, m, k):
    """Mean of x (H, W, C) over the texels m in k x k blocks; NaN where a block has none."""
    H, W = m.shape
    xs = (x * m[..., None]).reshape(H // k, k, W // k, k, -1).sum(axis=(1, 3))
    n = m.reshape(H // k, k, W // k, k).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return xs / n[..., None], n


def pictures(name, det, ref, vis, out_dir, res):
    k = max(1, res // 256)
    d, n = block_mean(det, vis, k)
    r, _ = block_mean(ref, vis, k)
    scale = 2.0 * np.nanmean(r)
    tone = lambda v: np.where(np.isnan(v), 0.15, np.clip(v / scale, 0, 1) ** (1 / 2.2))  # noqa: E731
    write_png(os.path.join(out_dir, f"{name}_detp.png"), tone(d))
    write_png(os.path.join(out_dir, f"{name}_cycles_ref.png"), tone(r))
    k2 = max(1, res // 64)  # the ratio over 8 x 8 texel blocks at 512^2 (the reference's noise averaged down)
    d2, n2 = block_mean(det, vis, k2)
    r2, _ = block_mean(ref, vis, k2)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = d2.mean(axis=2) / r2.mean(axis=2)
    t = np.clip((q - 1) / 0.5, -1, 1)  # +-50% saturates: red above, blue below, white at 1
    img = np.stack([1 - np.maximum(-t, 0), 1 - np.abs(t), 1 - np.maximum(t, 0)], axis=2)
    img[~(n2 > 0) | ~np.isfinite(q)] = 0.15
    rep = 256 // img.shape[0]
    write_png(os.path.join(out_dir, f"{name}_ratio.png"), np.repeat(np.repeat(img, rep, 0), rep, 1))


def rrmse(x, ref):
    return float(np.sqrt(np.mean((x - ref) ** 2)) / ref.mean())


#: other bakes of the same scene kept in the cache, shown beside the default one where present: (file, label)
EXTRA = [("detp_{res}_fe1cd0e.npz", "before the texel-filter fixes (fe1cd0e)"),
         ("detp_{res}_35d6774.npz", "the weights' fix only (35d6774)"),
         ("detp_{res}_OFF.npz", "undenoised (denoise OFF)"),
         ("detp_{res}_portal.npz", "a portal in the window (not the default; at 35d6774)")]
FACE_MIN = 5000  # per-face rows for the faces of at least this many visible texels


def report(objs, a):
    res = a.res
    det, meta = stage_detp(objs, res)
    extra = []
    for fn, label in EXTRA:
        path = os.path.join(CACHE, fn.format(res=res))
        if os.path.exists(path):
            z = np.load(path, allow_pickle=True)
            extra.append((label, [z[f"o{i}"].astype(np.float64) for i in range(len(objs))]))
    cyc = stage_cycles(objs, res, a.ref_spp)
    out_dir = os.path.join(OUT, "lightmap_fresh")
    os.makedirs(out_dir, exist_ok=True)
    rows, allv = {}, {"det": [], "c64": [], "ref": [], "a": [], "b": []}
    for i, o in enumerate(objs):
        m, P, N = texel_points(o, res)
        hid, band = np.zeros_like(m), np.zeros_like(m)
        hid[m], band[m] = hidden(o.name, P[m], N[m])
        vis = m & ~hid & ~band
        d = det[i].astype(np.float64)
        c = cyc[(o.name, 64, 7)][0].astype(np.float64)
        ra, rb = (cyc[(o.name, a.ref_spp, s)][0].astype(np.float64) for s in (101, 102))
        ref = (ra + rb) / 2
        D, C, R, A, B = d[vis], c[vis], ref[vis], ra[vis], rb[vis]
        noise = float(np.sqrt(np.mean(((A - B) / 2) ** 2)) / R.mean())
        corr = lambda e: float(np.sqrt(max(e ** 2 - noise ** 2, 0.0)))  # noqa: E731
        se = float(np.sqrt(np.mean(((A - B) / 2) ** 2) / R.size) / R.mean())  # (upper bound: texels correlate little)
        row = {"covered": int(m.sum()), "visible": int(vis.sum()), "hidden": int(hid.sum()), "band": int(band.sum()),
               "ref_mean": float(R.mean()), "detp_mean_ratio": float(D.mean() / R.mean()),
               "cycles64_mean_ratio": float(C.mean() / R.mean()), "ref_noise": noise,
               "detp_rrmse": rrmse(D, R), "cycles64_rrmse": rrmse(C, R),
               "detp_rrmse_corrected": corr(rrmse(D, R)), "cycles64_rrmse_corrected": corr(rrmse(C, R)),
               "cycles_seconds": {str(spp): sum(cyc[(o.name, spp, s)][1] for s in seeds)
                                  for spp, seeds in ((64, (7,)), (a.ref_spp, (101, 102)))}}
        if hid.any():
            row.update(hidden_detp_max=float(d[hid].max()), hidden_detp_mean=float(d[hid].mean()),
                       hidden_ref_max=float(ref[hid].max()), hidden_ref_mean=float(ref[hid].mean()),
                       hidden_detp_over_1pct=int((d[hid].max(axis=1) > 0.01 * R.mean()).sum()))
        row["extra_mean_ratio"] = {label: float(x[i][vis].mean() / R.mean()) for label, x in extra}
        row["extra_rrmse_corrected"] = {label: corr(rrmse(x[i][vis], R)) for label, x in extra}
        faces = {}
        for n in np.unique(np.round(N[vis], 2), axis=0):
            f = vis & np.all(np.round(N, 2) == n, axis=2)
            if f.sum() < FACE_MIN:
                continue
            key = "+-"[int(n[np.abs(n).argmax()] < 0)] + "xyz"[int(np.abs(n).argmax())]
            faces[key] = {"visible": int(f.sum()), "ref_mean": float(ref[f].mean()),
                          "detp": float(d[f].mean() / ref[f].mean()), "cycles64": float(c[f].mean() / ref[f].mean()),
                          **{label: float(x[i][f].mean() / ref[f].mean()) for label, x in extra}}
        row["faces"] = faces
        rows[o.name] = row
        for key, v in zip(("det", "c64", "ref", "a", "b"), (D, C, R, A, B)):
            allv[key].append(v.ravel())
        if o.name in ("Floor", "WallSouth", "Table"):
            pictures(o.name, d, ref, vis, out_dir, res)
        for label, x in extra:
            allv.setdefault(label, []).append(x[i][vis].ravel())
    D, C, R, A, B = (np.concatenate(allv[k]) for k in ("det", "c64", "ref", "a", "b"))
    noise = float(np.sqrt(np.mean(((A - B) / 2) ** 2)) / R.mean())
    tot = {"detp_rrmse": rrmse(D, R), "cycles64_rrmse": rrmse(C, R), "ref_noise": noise,
           "detp_rrmse_corrected": float(np.sqrt(max(rrmse(D, R) ** 2 - noise ** 2, 0))),
           "cycles64_rrmse_corrected": float(np.sqrt(max(rrmse(C, R) ** 2 - noise ** 2, 0))),
           "extra_rrmse_corrected": {label: float(np.sqrt(max(rrmse(np.concatenate(allv[label]), R) ** 2
                                                             - noise ** 2, 0))) for label, _ in extra}}
    res_json = {"machine": machine(), "git": subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"],
                                                            capture_output=True, text=True).stdout.strip(),
                "command": " ".join(["bench/lightmap_fresh.py"] + sys.argv[1:]), "res": res, "ref_spp": a.ref_spp,
                "detp": {k: meta[k] for k in ("seconds", "load_start", "load_end", "settings", "report")},
                "detp_info": meta["info"], "extra": [label for label, _ in extra], "objects": rows, "all": tot}
    with open(os.path.join(OUT, "lightmap_fresh.json"), "w") as f:
        json.dump(res_json, f, indent=1, default=str)
    write_md(res_json)


def write_md(r):
    L = ["# A default 512² lightmap bake on a fresh scene, against Cycles", "",
         f"`{r['command']}` at {r['git']}; machine: {r['machine']}, **shared with another session** (wall times "
         "are not a claim). The scene and the method: the docstring of `bench/lightmap_fresh.py`.", "",
         f"detp: the operator's defaults, target Image Textures ({r['detp']['settings']['resolution']}², "
         f"{r['detp']['settings']['photons']:,} photons, {r['detp']['settings']['max_bounces']} bounces, denoise "
         f"{r['detp']['settings']['denoise']}, margin {r['detp']['settings']['margin']}); one bake of all ten "
         f"objects, {r['detp']['seconds']:.0f} s (load {r['detp']['load_start']}–{r['detp']['load_end']}). "
         f"Cycles: DIFFUSE (DIRECT + INDIRECT) image bake per object, 4 diffuse bounces, 64 spp (seed 7); "
         f"reference 2 × {r['ref_spp']} spp (seeds 101, 102).", "",
         "Per object, over the visible covered texels (centre inside a UV triangle, not inside or against "
         "another solid, nor within 2 cm of being so: the lines where surfaces meet, `band`): mean / reference mean; relative RMSE = RMS(x − ref) / mean(ref), *corr.* with the "
         "reference's own noise (from its two seeds) removed in quadrature.", "",
         "| object | visible texels | ref mean E/π | detp mean ratio | Cycles-64 mean ratio | detp rRMSE (corr.) | "
         "Cycles-64 rRMSE (corr.) | ref noise | hidden texels: detp max / ref max |",
         "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n, s in r["objects"].items():
        hid = (f"{s['hidden']:,}: {s['hidden_detp_max']:.3g} / {s['hidden_ref_max']:.3g}" if s["hidden"] else "-")
        L.append(f"| {n} | {s['visible']:,} | {s['ref_mean']:.4g} | {s['detp_mean_ratio']:.3f} | "
                 f"{s['cycles64_mean_ratio']:.3f} | {s['detp_rrmse']:.3f} ({s['detp_rrmse_corrected']:.3f}) | "
                 f"{s['cycles64_rrmse']:.3f} ({s['cycles64_rrmse_corrected']:.3f}) | {s['ref_noise']:.3f} | {hid} |")
    t = r["all"]
    L.append(f"| all | | | | | {t['detp_rrmse']:.3f} ({t['detp_rrmse_corrected']:.3f}) | {t['cycles64_rrmse']:.3f} "
             f"({t['cycles64_rrmse_corrected']:.3f}) | {t['ref_noise']:.3f} | |")
    if r.get("extra"):
        L += ["", "The same texels, other bakes of the scene (same photons and seed): mean ratio, rRMSE corrected.", "",
              "| object | " + " | ".join(r["extra"]) + " | default (this commit) |",
              "| --- | " + " | ".join("---" for _ in r["extra"]) + " | --- |"]
        for n, s in r["objects"].items():
            L.append(f"| {n} | " + " | ".join(f"{s['extra_mean_ratio'][e]:.3f}, {s['extra_rrmse_corrected'][e]:.3f}"
                                               for e in r["extra"])
                     + f" | {s['detp_mean_ratio']:.3f}, {s['detp_rrmse_corrected']:.3f} |")
        L.append("| all | " + " | ".join(f"{t['extra_rrmse_corrected'][e]:.3f}" for e in r["extra"])
                 + f" | {t['detp_rrmse_corrected']:.3f} |")
    L += ["", f"Per face (faces of at least {FACE_MIN:,} visible texels; +x = the face whose normal is +x): mean "
          "over the reference's.", "",
          "| object | face | texels | ref mean | detp | Cycles-64 | " + " | ".join(r.get("extra", [])) + " |",
          "| --- | --- | --- | --- | --- | --- | " + " | ".join("---" for _ in r.get("extra", [])) + " |"]
    for n, s in r["objects"].items():
        for k, f in s["faces"].items():
            L.append(f"| {n} | {k} | {f['visible']:,} | {f['ref_mean']:.4g} | {f['detp']:.3f} | {f['cycles64']:.3f} | "
                     + " | ".join(f"{f[e]:.3f}" for e in r.get("extra", [])) + " |")
    c64 = sum(s["cycles_seconds"]["64"] for s in r["objects"].values())
    cref = sum(s["cycles_seconds"][str(r["ref_spp"])] for s in r["objects"].values())
    L += ["", f"Wall times (not a claim, machine shared): detp {r['detp']['seconds']:.0f} s for all ten; "
          f"Cycles 64 spp {c64:.0f} s, reference {cref:.0f} s.", "", "The bake's report:", "", "```",
          r["detp"]["report"], "```", ""]
    with open(os.path.join(OUT, "lightmap_fresh.md"), "w") as f:
        f.write("\n".join(L))
    print("\n".join(L))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--stage", default="all", choices=["all", "detp", "cycles", "report"])
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--ref-spp", type=int, default=128, help="spp of each of the reference's two seeds")
    p.add_argument("--variant", default="default", choices=["default", "OFF", "portal"],
                   help="stage detp: the defaults, denoise off, or a portal in the window")
    a = p.parse_args()
    objs = build()
    if a.stage == "detp" and a.variant != "default":
        stage_detp(objs, a.res, a.variant)
        return
    if a.stage in ("all", "detp"):
        stage_detp(objs, a.res)
    if a.stage in ("all", "cycles"):
        stage_cycles(objs, a.res, a.ref_spp)
    if a.stage in ("all", "report"):
        report(objs, a)


if __name__ == "__main__":
    main()
