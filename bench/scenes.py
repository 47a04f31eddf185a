"""Benchmark scenes (bpy) with their references: closed forms, or a cached high-sample Cycles bake."""
import json
import math
import os
import sys
import time

import bmesh
import bpy
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
from blender_util import corners_to_vertices, point_values  # noqa: E402,F401  (the tests' attribute readers)

P_LIGHT = 100.0


def reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    world = bpy.data.worlds.new("World")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0, 0, 0, 1)
    bpy.context.scene.world = world


def material(name, color):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*color, 1.0)
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def grid(name, origin, u, v, cuts, color=(0.8, 0.8, 0.8)):
    """A subdivided quad origin + [0,1]u + [0,1]v (normal u x v)."""
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    o, u, v = (np.asarray(x, float) for x in (origin, u, v))
    verts = [[bm.verts.new(o + i / cuts * u + j / cuts * v) for j in range(cuts + 1)] for i in range(cuts + 1)]
    for i in range(cuts):
        for j in range(cuts):
            bm.faces.new((verts[i][j], verts[i + 1][j], verts[i + 1][j + 1], verts[i][j + 1]))
    bm.to_mesh(me)
    bm.free()
    me.materials.append(material(name + "Mat", color))
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def point_light(loc, radius=0.0):
    data = bpy.data.lights.new("Point", "POINT")
    data.energy = P_LIGHT
    data.shadow_soft_size = radius
    ob = bpy.data.objects.new("Point", data)
    ob.location = loc
    bpy.context.scene.collection.objects.link(ob)
    return ob


def world_vertices(obj):
    M = np.array(obj.matrix_world)
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]


def vertex_normals(obj):
    n = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.vertices.foreach_get("normal", n)
    M = np.array(obj.matrix_world)[:3, :3]
    n = n.reshape(-1, 3) @ np.linalg.inv(M)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def point_E(pts, normal, light):
    d = np.asarray(light) - pts
    dist = np.linalg.norm(d, axis=1)
    return P_LIGHT / (4 * math.pi) * np.maximum(d @ np.asarray(normal, float), 0) / dist ** 3 / math.pi


# --- scenes: each returns (objects to bake, reference per object or None for a Cycles reference) ---
# The closed-form scenes are direct light only (no bounces in either renderer) on white surfaces: Cycles'
# DIFFUSE bake divides by the surface colour, so it reads 0 on black ones.


#: name -> (what the region measures, a mask per baked object), filled by the scene builders
REGIONS = {}


def direct_only():
    bpy.context.scene.detp.max_bounces = 0
    bpy.context.scene.cycles.diffuse_bounces = 0

def open_plane():
    reset()
    direct_only()
    pl = grid("Plane", (-2, -2, 0), (4, 0, 0), (0, 4, 0), 40)
    point_light((0, 0, 1.5))
    P = world_vertices(pl)
    REGIONS["open_plane"] = ("bias at the open edge", [np.abs(P[:, :2]).max(axis=1) > 1.999])
    return [pl], [point_E(P, (0, 0, 1), (0, 0, 1.5))]


def sphere_inside():
    reset()
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=4, radius=1.0)
    sp = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.flip_normals()
    bpy.ops.object.mode_set(mode="OBJECT")
    sp.data.shade_smooth()
    sp.data.materials.append(material("Grey", (0.5, 0.5, 0.5)))
    point_light((0, 0, 0))
    bpy.context.scene.detp.max_bounces = 40
    bpy.context.scene.cycles.diffuse_bounces = 40
    return [sp], [np.full(len(sp.data.vertices), P_LIGHT / (4 * math.pi) / 0.5 / math.pi)]


def concave_edge():
    reset()
    direct_only()
    fl = grid("Floor", (0, -1, 0), (2, 0, 0), (0, 2, 0), 40)
    wa = grid("Wall", (0, -1, 0), (0, 2, 0), (0, 0, 2), 40)
    light = (1.0, 0.0, 1.0)
    point_light(light)
    Pf, Pw = world_vertices(fl), world_vertices(wa)
    REGIONS["concave_edge"] = ("bias within 0.05 of the edge", [Pf[:, 0] < 0.05, Pw[:, 2] < 0.05])
    return [fl, wa], [point_E(Pf, (0, 0, 1), light), point_E(Pw, (1, 0, 0), light)]


def thin_wall():
    reset()
    direct_only()
    lit = grid("LitFloor", (0.01, -1, 0), (2, 0, 0), (0, 2, 0), 40)
    dark = grid("DarkFloor", (-2.01, -1, 0), (2, 0, 0), (0, 2, 0), 40)
    grid("WallA", (0.01, -1.5, 0), (0, 3, 0), (0, 0, 2), 6)
    grid("WallB", (-0.01, 1.5, 0), (0, -3, 0), (0, 0, 2), 6)
    grid("WallTop", (-0.01, -1.5, 2), (0.02, 0, 0), (0, 3, 0), 2)
    light = (1.0, 0.0, 1.0)
    point_light(light)
    Pd = world_vertices(dark)
    REGIONS["thin_wall"] = ("leak: dark floor within 0.1 of the wall, mean over the lit floor's mean",
                            [np.zeros(len(lit.data.vertices), dtype=bool), Pd[:, 0] > -0.11])
    return [lit, dark], [point_E(world_vertices(lit), (0, 0, 1), light), np.zeros(len(dark.data.vertices))]


def cornell():
    from detp_bake.operators.demo_scene import build_cornell_box

    objs = build_cornell_box()
    return objs, None


def _synced(builder):
    """Blender syncs a view layer's object list lazily: sync it before anyone selects."""
    def build():
        out = builder()
        bpy.context.view_layer.update()
        return out
    return build


SCENES = {k: _synced(f) for k, f in {"cornell": cornell, "sphere_inside": sphere_inside, "thin_wall": thin_wall,
                                      "open_plane": open_plane, "concave_edge": concave_edge}.items()}


def detp_run(objs, photons, backend, seed=0):
    """The extension's bake (its operator, automatic radius) of objs: (each object's DETP_Lighting red channel
    per vertex, seconds, the bake's last_bake_json)."""
    props = bpy.context.scene.detp
    props.photons, props.backend, props.seed, props.radius = photons, backend, seed, 0.0
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in objs)
    vl.objects.active = objs[0]
    t = time.perf_counter()
    bpy.ops.detp.bake()
    dt = time.perf_counter() - t
    info = json.loads(props.last_bake_json)
    return [point_values(o, "DETP_Lighting")[:, 0] for o in objs], dt, info

def cycles_bake(objs, samples, seed=0, bounces=None, adaptive=False, name="CyclesBake"):
    """Cycles' DIFFUSE (DIRECT+INDIRECT) vertex bake; returns per-vertex E/pi per object and seconds.
    ``bounces``: Cycles' diffuse bounce limit (and its total limit, if that is lower); None = the scene's."""
    import time

    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = adaptive
    scene.cycles.use_denoising = False
    scene.cycles.seed = seed
    if bounces is not None:
        scene.cycles.diffuse_bounces = bounces
        scene.cycles.max_bounces = max(scene.cycles.max_bounces, bounces)
    scene.render.bake.target = "VERTEX_COLORS"
    for ob in objs:
        ca = ob.data.color_attributes
        if ca.get(name) is None:
            ca.new(name, "FLOAT_COLOR", "POINT")
        ca.active_color = ca[name]
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(o in objs)
    vl.objects.active = objs[0]
    t = time.perf_counter()
    bpy.ops.object.bake(type="DIFFUSE", pass_filter={"DIRECT", "INDIRECT"}, target="VERTEX_COLORS")
    dt = time.perf_counter() - t
    return [point_values(o, name)[:, 0] for o in objs], dt


def cached_cycles_reference(name, objs, samples, cache_dir, bounces=None):
    """A high-sample Cycles reference, cached as .npz beside the command that made it. ``bounces`` (None: the
    scene's own limits) names the file too; the previous setting is restored afterwards."""
    tag = "" if bounces is None else f"_{bounces}bounces"
    path = os.path.join(cache_dir, f"{name}_cycles_{samples}spp{tag}.npz")
    if os.path.exists(path):
        z = np.load(path)
        return [z[f"o{i}"] for i in range(len(objs))], float(z["seconds"])
    cyc = bpy.context.scene.cycles
    old = cyc.diffuse_bounces, cyc.max_bounces
    try:
        vals, dt = cycles_bake(objs, samples, seed=12345, bounces=bounces)
    finally:
        cyc.diffuse_bounces, cyc.max_bounces = old
    os.makedirs(cache_dir, exist_ok=True)
    lim = "the scene's bounce limits" if bounces is None else f"diffuse and max bounces {bounces}"
    np.savez_compressed(path, seconds=dt, command=f"bench/speed_accuracy.py: Cycles DIFFUSE vertex bake, "
                        f"{samples} spp, no adaptive sampling, seed 12345, {lim}",
                        **{f"o{i}": v for i, v in enumerate(vals)})
    return vals, dt


# --- interiors (bench/interiors.py, tests/test_interiors.py) ---
# Rooms of single-sided panels facing inwards (u x v is the panel's normal), each with a planar UV map
# "UVMap" over the whole unit square (so a lightmap's texels are the same ones in both renderers), Principled
# materials (roughness 1, Specular IOR Level 0: neither renderer then has a specular lobe, so the diffuse
# albedo is Base Color in both), occluders that are not baked (slabs, a block with a Subdivision modifier, a
# collection instance), and furniture that is.


def principled(name, color):
    """The material of that name, or a new one as the demo's Cornell box makes them (Principled, roughness 1,
    no specular: its diffuse albedo is Base Color in both renderers)."""
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    from detp_bake.operators.demo_scene import _material  # (late, as build_cornell_box above: the checkout)

    return _material(name, color)


def panel(name, origin, u, v, spacing, mat, hole=None, collection=None):
    """A quad origin + [0,1]u + [0,1]v cut into cells of about ``spacing``; ``hole`` = (u0, u1, v0, v1) in
    fractions leaves out the cells inside it (a window). UV = the (u, v) fractions."""
    o, u, v = (np.asarray(x, float) for x in (origin, u, v))
    nu = max(1, int(round(np.linalg.norm(u) / spacing)))
    nv = max(1, int(round(np.linalg.norm(v) / spacing)))
    fu, fv = np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1)
    if hole is not None:  # the hole's border snapped to the nearest grid lines (no sliver faces)
        hole = (fu[np.abs(fu - hole[0]).argmin()], fu[np.abs(fu - hole[1]).argmin()],
                fv[np.abs(fv - hole[2]).argmin()], fv[np.abs(fv - hole[3]).argmin()])
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    uvl = bm.loops.layers.uv.new("UVMap")
    verts = [[bm.verts.new(o + a * u + b * v) for b in fv] for a in fu]
    for i in range(len(fu) - 1):
        for j in range(len(fv) - 1):
            if hole is not None and hole[0] - 1e-9 <= fu[i] and fu[i + 1] <= hole[1] + 1e-9 \
                    and hole[2] - 1e-9 <= fv[j] and fv[j + 1] <= hole[3] + 1e-9:
                continue
            f = bm.faces.new((verts[i][j], verts[i + 1][j], verts[i + 1][j + 1], verts[i][j + 1]))
            for loop, (a, b) in zip(f.loops, ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1))):
                loop[uvl].uv = (fu[a], fv[b])
    bmesh.ops.delete(bm, geom=[x for x in bm.verts if not x.link_faces], context="VERTS")
    bm.to_mesh(me)
    bm.free()
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    ob["uv_hole"] = [float(x) for x in hole] if hole is not None else []
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def box(name, lo, hi, mat, spacing=None, collection=None, modifier=None):
    """An axis-aligned closed box (outward normals, flat shaded); cut into cells of about ``spacing``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    if spacing:
        cuts = int(max(0, round((hi - lo).max() / spacing) - 1))
        if cuts:
            bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=cuts, use_grid_fill=True)
    for vert in bm.verts:
        vert.co = lo + (np.asarray(vert.co) + 0.5) * (hi - lo)
    bm.to_mesh(me)
    bm.free()
    for p in me.polygons:
        p.use_smooth = False
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    if modifier:
        m = ob.modifiers.new("Subdivision", "SUBSURF")
        m.subdivision_type, m.levels, m.render_levels = "SIMPLE", modifier, modifier
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def room(prefix, lo, hi, spacing, mat, skip=(), holes=None, mats=None):
    """Floor, Ceiling, West (x lo), East (x hi), South (y lo), North (y hi) panels facing into the box lo..hi."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    spec = {"Floor": ((x0, y0, z0), (dx, 0, 0), (0, dy, 0)), "Ceiling": ((x0, y0, z1), (0, dy, 0), (dx, 0, 0)),
            "West": ((x0, y0, z0), (0, dy, 0), (0, 0, dz)), "East": ((x1, y1, z0), (0, -dy, 0), (0, 0, dz)),
            "South": ((x1, y0, z0), (-dx, 0, 0), (0, 0, dz)), "North": ((x0, y1, z0), (dx, 0, 0), (0, 0, dz))}
    holes, mats = holes or {}, mats or {}
    return {k: panel(prefix + k, *s, spacing, mats.get(k, mat), hole=holes.get(k))
            for k, s in spec.items() if k not in skip}


def light(kind, loc, rot=(0, 0, 0), **props):
    data = bpy.data.lights.new(kind.title(), kind)
    for k, v in props.items():
        setattr(data, k, v)
    ob = bpy.data.objects.new(kind.title(), data)
    ob.location, ob.rotation_euler = loc, rot
    bpy.context.scene.collection.objects.link(ob)
    return ob


def grey_world(strength):
    bg = bpy.context.scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1)
    bg.inputs["Strength"].default_value = 2 * strength  # radiance = 0.5 x 2 x strength


def instance_of(coll, name, loc, rot_z=0.0):
    emp = bpy.data.objects.new(name, None)
    emp.instance_type, emp.instance_collection = "COLLECTION", coll
    emp.location, emp.rotation_euler = loc, (0, 0, rot_z)
    bpy.context.scene.collection.objects.link(emp)
    return emp


def hidden_collection(name):
    """A collection outside the scene (only its instances render)."""
    return bpy.data.collections.new(name)


WHITE, GREY, WARM = (0.8, 0.8, 0.8), (0.5, 0.5, 0.5), (0.75, 0.6, 0.45)
RED, GREEN, BLUE = (0.7, 0.15, 0.1), (0.2, 0.6, 0.2), (0.2, 0.3, 0.7)


def interior_sun_opening(spacing=0.2, sky=0.3):
    """Issue 11's room: 4 x 4 x 3 m, a sun and a grey sky through a 0.8 m opening in the ceiling slabs (not
    baked); a block with a Subdivision modifier and a collection instance (a shelf against the north wall)."""
    reset()
    w, g = principled("Plaster", WHITE), principled("Floor", WARM)
    r = room("", (-2, -2, 0), (2, 2, 3), spacing, w, skip=("Ceiling",), mats={"Floor": g})
    slab = principled("Slab", GREY)
    for k, (lo, hi) in enumerate([((-2, -2), (2, -0.4)), ((-2, 0.4), (2, 2)), ((-2, -0.4), (-0.4, 0.4)),
                                  ((0.4, -0.4), (2, 0.4))]):
        box(f"Slab{k}", (*lo, 3.0), (*hi, 3.15), slab)
    box("Block", (-1.3, -1.2, 0), (-0.7, -0.6, 0.6), principled("Block", BLUE), modifier=2)
    shelf = hidden_collection("Shelf")
    box("ShelfBody", (-0.5, -0.15, 0), (0.5, 0.15, 1.4), principled("Wood", (0.55, 0.35, 0.2)), collection=shelf)
    instance_of(shelf, "ShelfInstance", (1.1, 1.85, 0))
    light("SUN", (0, 0, 5), (0.6, 0, 0.5), energy=4.0)
    if sky:
        grey_world(sky)
    objs = [r[k] for k in ("Floor", "West", "East", "South", "North")]
    return dict(baked=objs, lightmap=objs, dark=[])


def interior_window(spacing=0.2):
    """A 4 x 4 x 2.5 m room with a 1.2 x 1 m window in its east wall and an area light outside it."""
    reset()
    w, g = principled("Plaster", WHITE), principled("Floor", GREY)
    r = room("", (-2, -2, 0), (2, 2, 2.5), spacing, w, mats={"Floor": g}, holes={"East": (0.35, 0.65, 0.32, 0.72)})
    light("AREA", (3.0, 0.0, 1.4), (0, math.pi / 2 - 0.25, 0), energy=400.0, size=1.0)
    objs = list(r.values())
    return dict(baked=objs, lightmap=objs, dark=[])


def interior_ceiling_area(spacing=0.2):
    """A closed 4 x 3 x 2.5 m room, coloured walls, a 1 m area light just under the ceiling."""
    reset()
    w = principled("Plaster", WHITE)
    r = room("", (-2, -1.5, 0), (2, 1.5, 2.5), spacing, w,
             mats={"West": principled("Red", RED), "East": principled("Green", GREEN),
                   "Floor": principled("Floor", WARM)})
    light("AREA", (0.3, 0.2, 2.45), energy=150.0, size=1.0)
    objs = list(r.values())
    return dict(baked=objs, lightmap=objs, dark=[])


def interior_neighbour(spacing=0.2, lo=(-3.0, -1.5, 0.0), hi=(3.01, 1.5, 2.5), wall=0.01, power=100.0):
    """Two closed rooms sharing a 1 cm wall (x in 0..0.01), a point light (radius 0) in the west one."""
    reset()
    w = principled("Plaster", WHITE)
    a = room("A", lo, (0.0, hi[1], hi[2]), spacing, w)
    b = room("B", (wall, lo[1], lo[2]), hi, spacing, w)
    light("POINT", (lo[0] / 2, 0.3, 1.6), energy=power, shadow_soft_size=0.0)
    return dict(baked=list(a.values()) + list(b.values()), lightmap=list(a.values()) + list(b.values()),
                dark=list(b.values()))


def interior_furniture(spacing=0.2):
    """A 4 x 4 x 2.5 m room with a ceiling area light and furniture on the floor and against the walls: a
    wardrobe (north wall), a sofa (west wall) and a table; the wardrobe and sofa are baked too (vertices)."""
    reset()
    w, g = principled("Plaster", WHITE), principled("Floor", WARM)
    r = room("", (-2, -2, 0), (2, 2, 2.5), spacing, w, mats={"Floor": g})
    wood = principled("Wood", (0.55, 0.35, 0.2))
    ward = box("Wardrobe", (0.2, 1.4, 0), (1.4, 2.0, 2.0), wood, spacing=spacing)
    sofa = box("Sofa", (-2.0, -1.0, 0), (-1.2, 0.8, 0.5), principled("Fabric", BLUE), spacing=spacing)
    box("TableTop", (-0.2, -1.0, 0.72), (1.0, -0.2, 0.77), wood)
    for k, (x, y) in enumerate([(-0.15, -0.95), (0.9, -0.95), (-0.15, -0.3), (0.9, -0.3)]):
        box(f"Leg{k}", (x, y, 0), (x + 0.05, y + 0.05, 0.72), wood)
    light("AREA", (0.0, 0.0, 2.45), energy=200.0, size=0.8)
    objs = list(r.values())
    return dict(baked=objs + [ward, sofa], lightmap=objs, dark=[])


def interior_instances(spacing=0.2):
    """A 4 x 4 x 2.5 m room with three instances of a floor-to-ceiling column collection (one against a
    wall) and a spot light (radius 0) in a corner."""
    reset()
    w = principled("Plaster", WHITE)
    r = room("", (-2, -2, 0), (2, 2, 2.5), spacing, w, mats={"Floor": principled("Floor", GREY),
                                                              "North": principled("Blue", BLUE)})
    col = hidden_collection("Column")
    box("ColumnBody", (-0.15, -0.15, 0), (0.15, 0.15, 2.5), principled("Stone", (0.6, 0.6, 0.55)), collection=col)
    instance_of(col, "ColumnA", (0.5, 0.3, 0))
    instance_of(col, "ColumnB", (-0.8, -0.6, 0), 0.5)
    instance_of(col, "ColumnC", (1.0, 1.85, 0))
    light("SPOT", (-1.7, -1.7, 2.3), (0.9, 0, -0.75), energy=500.0, shadow_soft_size=0.0, spot_size=1.6,
          spot_blend=0.3)
    objs = list(r.values())
    return dict(baked=objs, lightmap=objs, dark=[])


INTERIORS = {k: _synced(f) for k, f in {
    "sun_opening": interior_sun_opening, "window": interior_window, "ceiling_area": interior_ceiling_area,
    "neighbour": interior_neighbour, "furniture": interior_furniture, "instances": interior_instances}.items()}
