# SPDX-License-Identifier: GPL-3.0-or-later
"""A Cornell box built in code (about 8,000 vertices), for the demo and the benchmarks."""
from __future__ import annotations

import bmesh
import bpy

WHITE = (0.725, 0.71, 0.68)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.091)


def _material(name, color):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = 1.0
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    return mat


def _grid_object(name, cuts, size, location, rotation, mat, collection):
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=cuts, y_segments=cuts, size=size / 2)
    bm.to_mesh(me)
    bm.free()
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    ob.rotation_euler = rotation
    collection.objects.link(ob)
    return ob


def _block(name, size, cuts, location, rot_z, mat, collection):
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=cuts - 1, use_grid_fill=True)
    bmesh.ops.scale(bm, vec=size, verts=bm.verts)
    bmesh.ops.translate(bm, vec=(0, 0, size[2] / 2), verts=bm.verts)
    bm.to_mesh(me)
    bm.free()
    for p in me.polygons:
        p.use_smooth = False
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    ob.rotation_euler = (0, 0, rot_z)
    collection.objects.link(ob)
    return ob


def build_cornell_box(scene=None, wall_cuts=34, block_cuts=12, light_power=60.0):
    """Fill ``scene`` (a fresh one by default) with a 2 m Cornell box; return its mesh objects."""
    import math

    if scene is None:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
    col = scene.collection
    white, red, green = _material("White", WHITE), _material("Red", RED), _material("Green", GREEN)
    half = math.pi / 2
    objs = [
        _grid_object("Floor", wall_cuts, 2.0, (0, 0, 0), (0, 0, 0), white, col),
        _grid_object("Ceiling", wall_cuts, 2.0, (0, 0, 2), (math.pi, 0, 0), white, col),
        _grid_object("BackWall", wall_cuts, 2.0, (0, 1, 1), (half, 0, 0), white, col),
        _grid_object("LeftWall", wall_cuts, 2.0, (-1, 0, 1), (0, half, 0), red, col),
        _grid_object("RightWall", wall_cuts, 2.0, (1, 0, 1), (0, -half, 0), green, col),
        _block("TallBlock", (0.6, 0.6, 1.2), block_cuts, (-0.33, 0.3, 0), 0.3, white, col),
        _block("ShortBlock", (0.6, 0.6, 0.6), block_cuts, (0.35, -0.3, 0), -0.3, white, col),
    ]
    light_data = bpy.data.lights.new("CeilingLight", "AREA")
    light_data.energy = light_power
    light_data.size = 0.5
    light = bpy.data.objects.new("CeilingLight", light_data)
    light.location = (0, 0, 1.98)
    col.objects.link(light)
    world = bpy.data.worlds.new("Black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0, 0, 0, 1)
    scene.world = world
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = 35
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (0, -3.9, 1.0)
    cam.rotation_euler = (half, 0, 0)
    col.objects.link(cam)
    scene.camera = cam
    bpy.context.view_layer.update()
    return objs
