"""Benchmark scenes (bpy) with their references: closed forms, or a cached high-sample Cycles bake."""
import math
import os

import bmesh
import bpy
import numpy as np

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


def point_values(obj, name):
    attr = obj.data.color_attributes[name]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    vals = buf.reshape(-1, 4)[:, :3].astype(np.float64)
    if attr.domain == "POINT":
        return vals
    cv = np.empty(len(obj.data.loops), dtype=np.int32)
    obj.data.loops.foreach_get("vertex_index", cv)
    V = len(obj.data.vertices)
    cnt = np.maximum(np.bincount(cv, minlength=V), 1)[:, None]
    return np.stack([np.bincount(cv, vals[:, k], V) for k in range(3)], 1) / cnt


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


def cycles_bake(objs, samples, seed=0, bounces=None, adaptive=False, name="CyclesBake"):
    """Cycles' DIFFUSE (DIRECT+INDIRECT) vertex bake; returns per-vertex E/pi per object and seconds."""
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


def cached_cycles_reference(name, objs, samples, cache_dir):
    """A high-sample Cycles reference, cached as .npz beside the command that made it."""
    path = os.path.join(cache_dir, f"{name}_cycles_{samples}spp.npz")
    if os.path.exists(path):
        z = np.load(path)
        return [z[f"o{i}"] for i in range(len(objs))], float(z["seconds"])
    vals, dt = cycles_bake(objs, samples, seed=12345)
    os.makedirs(cache_dir, exist_ok=True)
    np.savez_compressed(path, seconds=dt, command=f"bench/speed_accuracy.py: Cycles DIFFUSE vertex bake, "
                        f"{samples} spp, no adaptive sampling, seed 12345",
                        **{f"o{i}": v for i, v in enumerate(vals)})
    return vals, dt
