"""Scene builders and a Cycles vertex-bake reference for the tests (bpy)."""
from __future__ import annotations

import os

import bmesh
import bpy
import numpy as np


def reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("World")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0, 0, 0, 1)
    scene.world = world
    return scene


def diffuse_material(name, color):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*color, 1.0)
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def grid_plane(name="Plane", size=4.0, cuts=40, location=(0, 0, 0), rotation=(0, 0, 0), color=(0.0, 0.0, 0.0)):
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=cuts, y_segments=cuts, size=size / 2)
    bm.to_mesh(me)
    bm.free()
    me.materials.append(diffuse_material(name + "Mat", color))
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    ob.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(ob)
    return ob


def add_light(kind, location=(0, 0, 1.5), rotation=(0, 0, 0), **props):
    data = bpy.data.lights.new(kind.title(), kind)
    for k, v in props.items():
        setattr(data, k, v)
    ob = bpy.data.objects.new(kind.title(), data)
    ob.location = location
    ob.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(ob)
    return ob


HALF_PI = 1.5707963  # as a user types it: the walls are tilted by float32 rounding, as in Blender files


def open_box_walls(off=0.0, cuts=20):
    """A 2 m open box built as users build one: a floor and four walls, each its own grid plane (grey 0.8)
    rotated into place by a typed HALF_PI, all moved by (off, off, 0). Returns the five objects."""
    objs = []
    for name, loc, rot in [("floor", (0, 0, 0), (0, 0, 0)), ("wy0", (0, -1, 1), (-HALF_PI, 0, 0)),
                           ("wy1", (0, 1, 1), (HALF_PI, 0, 0)), ("wx0", (-1, 0, 1), (0, HALF_PI, 0)),
                           ("wx1", (1, 0, 1), (0, -HALF_PI, 0))]:
        objs.append(grid_plane(name, size=2.0, cuts=cuts, location=(loc[0] + off, loc[1] + off, loc[2]),
                               rotation=rot, color=(0.8, 0.8, 0.8)))
    return objs


def select_only(objs):
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(False)
    for o in objs:
        o.select_set(True)
    vl.objects.active = objs[0]


def lit_lightmap_plane(output_dir, cuts=4, resolution=16, photons=10_000, **settings):
    """The lightmap tests' scene: a fresh file, a 2 m plane of cuts x cuts faces, a 10 W point light 1 m above
    its centre, the plane selected and the bake settings a CPU lightmap of resolution x resolution written to
    the folder output_dir; further settings by name. Returns (plane, scene.detp)."""
    reset()
    plane = grid_plane(size=2.0, cuts=cuts)
    add_light("POINT", location=(0, 0, 1), energy=10.0)
    select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.backend = "IMAGE_TEXTURES", resolution, photons, "CPU"
    for key, value in settings.items():
        setattr(s, key, value)
    s.output_dir = str(output_dir) + os.sep
    return plane, s


def world_vertices(obj):
    M = np.array(obj.matrix_world)
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    return co @ M[:3, :3].T + M[:3, 3]


def read_attribute(obj, name):
    attr = obj.data.color_attributes[name]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return attr.domain, buf.reshape(-1, 4)[:, :3].astype(np.float64)


def point_values(obj, name):
    """Attribute values per vertex (corner values averaged onto their vertex)."""
    domain, vals = read_attribute(obj, name)
    return vals if domain == "POINT" else corners_to_vertices(obj, vals)


def corners_to_vertices(obj, vals):
    """(corners, 3) values of ``obj``'s face corners -> (vertices, 3): each vertex the mean of its corners."""
    cv = np.empty(len(obj.data.loops), dtype=np.int32)
    obj.data.loops.foreach_get("vertex_index", cv)
    V = len(obj.data.vertices)
    cnt = np.maximum(np.bincount(cv, minlength=V), 1)[:, None]
    return np.stack([np.bincount(cv, vals[:, k], V) for k in range(3)], 1) / cnt


def _cycles_settings(samples, bounces, seed):
    """Cycles on the CPU at a fixed sample count (no adaptive sampling, no denoising)."""
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.seed = seed
    scene.cycles.diffuse_bounces = bounces
    scene.cycles.max_bounces = max(bounces, 12)
    return scene


def cycles_vertex_bake(objs, samples=64, name="CyclesRef", with_color=False, bounces=4, seed=0):
    """Cycles' DIFFUSE vertex bake (E/pi, or rho*E/pi with colour) of objs; returns per-vertex arrays."""
    scene = _cycles_settings(samples, bounces, seed)
    scene.render.bake.target = "VERTEX_COLORS"
    out = []
    for ob in objs:
        ca = ob.data.color_attributes
        if ca.get(name) is None:
            ca.new(name, "FLOAT_COLOR", "POINT")
        ca.active_color = ca[name]
    select_only(objs)
    passes = {"DIRECT", "INDIRECT"} | ({"COLOR"} if with_color else set())
    bpy.ops.object.bake(type="DIFFUSE", pass_filter=passes, target="VERTEX_COLORS")
    for ob in objs:
        out.append(point_values(ob, name))
    return out


def set_uvs(obj, fn, name="UVMap"):
    """Give obj a UV map whose corner UVs are fn(corner world-less positions (C,3), face centres (C,3)) -> (C,2)."""
    me = obj.data
    layer = me.uv_layers.get(name) or me.uv_layers.new(name=name)
    C = len(me.loops)
    cv = np.empty(C, dtype=np.int32)
    me.loops.foreach_get("vertex_index", cv)
    co = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    fc = np.empty(len(me.polygons) * 3, dtype=np.float32)
    me.polygons.foreach_get("center", fc)
    ls = np.empty(len(me.polygons), dtype=np.int32)
    me.polygons.foreach_get("loop_start", ls)
    lt = np.empty(len(me.polygons), dtype=np.int32)
    me.polygons.foreach_get("loop_total", lt)
    face_of = np.repeat(np.arange(len(me.polygons)), lt)
    uv = np.asarray(fn(co[cv], fc.reshape(-1, 3)[face_of]), dtype=np.float32)
    me.uv_layers[name].data.foreach_set("uv", uv.ravel())
    me.uv_layers.active = me.uv_layers[name]
    return name


def image_pixels(img):
    """(H, W, 3) float64 pixels of a Blender image, row 0 at the bottom."""
    W, H = img.size
    buf = np.empty(W * H * 4, dtype=np.float32)
    img.pixels.foreach_get(buf)
    return buf.reshape(H, W, 4)[..., :3].astype(np.float64)


def cycles_image_bake(obj, resolution, samples=32, margin=16, bounces=4, seed=0, with_color=False, name="CyclesLM"):
    """Cycles' DIFFUSE bake (E/pi) of obj into a float image through its active UV map; returns (H, W, 3)."""
    scene = _cycles_settings(samples, bounces, seed)
    bk = scene.render.bake
    bk.target = "IMAGE_TEXTURES"
    bk.margin = margin
    bk.margin_type = "EXTEND"
    img = bpy.data.images.get(name)
    if img is not None:
        bpy.data.images.remove(img)
    img = bpy.data.images.new(name, resolution, resolution, alpha=False, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    added = []
    for slot in obj.material_slots:
        nt = slot.material.node_tree
        node = nt.nodes.new("ShaderNodeTexImage")
        node.image = img
        for n in nt.nodes:
            n.select = False
        node.select = True
        nt.nodes.active = node
        added.append((nt, node))
    select_only([obj])
    passes = {"DIRECT", "INDIRECT"} | ({"COLOR"} if with_color else set())
    try:
        bpy.ops.object.bake(type="DIFFUSE", pass_filter=passes, target="IMAGE_TEXTURES", margin=margin,
                            margin_type="EXTEND", use_clear=True)
        return image_pixels(img)
    finally:
        for nt, node in added:
            nt.nodes.remove(node)
