# SPDX-License-Identifier: GPL-3.0-or-later
"""Diffuse albedo and emitted radiance of a Blender material, as flat colours.

Understood node set (on the active Material Output's Surface input):
- Principled BSDF: diffuse albedo = Base Color x (1 - Metallic) x (1 - Transmission
  Weight); emission = Emission Color x Emission Strength;
- Diffuse BSDF: Color;
- Emission: Color x Strength (albedo 0);
- Mix Shader (Fac-weighted, constant Fac) and Add Shader, recursively.
A colour socket linked to an Image Texture reads the image's mean linear
colour; to an RGB node, its value. Anything else falls back to the socket's
own value (or Blender's default grey 0.8 for an unknown shader) with a note.
"""
from __future__ import annotations

import numpy as np

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)


def _srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def image_mean_color(image):
    """Mean linear RGB of a Blender image (None if it has no pixels)."""
    n = image.size[0] * image.size[1]
    if n == 0:
        return None
    px = np.empty(n * image.channels, dtype=np.float32)
    image.pixels.foreach_get(px)
    rgb = px.reshape(n, image.channels)[:, :3].astype(np.float64)
    cs = image.colorspace_settings.name
    if not image.is_float and cs in ("sRGB", "sRGB EOTF"):
        rgb = _srgb_to_linear(rgb)
    return rgb.mean(axis=0)


def _socket_color(sock, notes, what):
    """Flat linear RGB of a colour socket."""
    if sock.is_linked:
        link = sock.links[0]
        node = link.from_node
        if node.type == "TEX_IMAGE" and node.image is not None:
            c = image_mean_color(node.image)
            if c is not None:
                notes.add(f"{what}: image '{node.image.name}' averaged to one colour")
                return c
        if node.type == "RGB":
            return np.array(node.outputs[0].default_value[:3], dtype=np.float64)
        notes.add(f"{what}: linked to a '{node.bl_idname}' node, its unlinked value is used")
    v = sock.default_value
    return np.array(v[:3], dtype=np.float64) if hasattr(v, "__len__") else np.full(3, float(v))


def _socket_float(sock, notes, what):
    if sock.is_linked:
        notes.add(f"{what}: linked input, its unlinked value is used")
    return float(sock.default_value)


def _input(node, *names):
    for n in names:
        s = node.inputs.get(n)
        if s is not None:
            return s
    return None


def _shader(node, notes, depth=0):
    """(albedo, emission) of a shader node."""
    zero = np.zeros(3)
    if node is None or depth > 16:
        return zero, zero
    t = node.type
    if t == "BSDF_PRINCIPLED":
        base = _socket_color(_input(node, "Base Color"), notes, "Base Color")
        metal = _socket_float(_input(node, "Metallic"), notes, "Metallic")
        trans_s = _input(node, "Transmission Weight", "Transmission")
        trans = _socket_float(trans_s, notes, "Transmission") if trans_s is not None else 0.0
        albedo = base * (1.0 - np.clip(metal, 0, 1)) * (1.0 - np.clip(trans, 0, 1))
        em_c = _input(node, "Emission Color", "Emission")
        em_s = _input(node, "Emission Strength")
        emission = zero
        if em_c is not None:
            strength = _socket_float(em_s, notes, "Emission Strength") if em_s is not None else 1.0
            emission = _socket_color(em_c, notes, "Emission Color") * strength
        return albedo, emission
    if t == "BSDF_DIFFUSE":
        return _socket_color(_input(node, "Color"), notes, "Color"), zero
    if t == "EMISSION":
        return zero, _socket_color(_input(node, "Color"), notes, "Emission") * _socket_float(
            _input(node, "Strength"), notes, "Strength")
    if t in ("MIX_SHADER", "ADD_SHADER"):
        ins = [s for s in node.inputs if s.type == "SHADER"]
        parts = [_shader(s.links[0].from_node, notes, depth + 1) if s.is_linked else (zero, zero) for s in ins[:2]]
        if t == "ADD_SHADER":
            return parts[0][0] + parts[1][0], parts[0][1] + parts[1][1]
        fac = float(np.clip(_socket_float(node.inputs[0], notes, "Mix Fac"), 0, 1))
        return ((1 - fac) * parts[0][0] + fac * parts[1][0], (1 - fac) * parts[0][1] + fac * parts[1][1])
    notes.add(f"shader '{node.bl_idname}' is not understood; treated as diffuse grey 0.8")
    return np.array(DEFAULT_ALBEDO), zero


def _output_node(tree):
    outs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"]
    for n in outs:
        if n.is_active_output and n.target in ("ALL", "CYCLES"):
            return n
    return outs[0] if outs else None


def material_colors(mat):
    """(albedo (3,), emission (3,), notes set) of a material or None."""
    notes: set[str] = set()
    if mat is None:
        return np.array(DEFAULT_ALBEDO), np.zeros(3), notes
    tree = getattr(mat, "node_tree", None)
    if tree is None:
        return np.array(mat.diffuse_color[:3], dtype=np.float64), np.zeros(3), notes
    out = _output_node(tree)
    if out is None or not out.inputs["Surface"].is_linked:
        return np.zeros(3), np.zeros(3), {"no surface shader: black"}
    albedo, emission = _shader(out.inputs["Surface"].links[0].from_node, notes)
    if albedo.max() > 1.0:
        notes.add("albedo above 1 clamped to 1")
    return np.clip(albedo, 0.0, 1.0), np.maximum(emission, 0.0), notes


def world_radiance(world):
    """Uniform background radiance of a World and notes."""
    notes: set[str] = set()
    if world is None:
        return np.zeros(3), notes
    tree = getattr(world, "node_tree", None)
    if tree is None:
        return np.array(world.color[:3], dtype=np.float64), notes
    outs = [n for n in tree.nodes if n.type == "OUTPUT_WORLD"]
    out = next((n for n in outs if n.is_active_output), outs[0] if outs else None)
    if out is None or not out.inputs["Surface"].is_linked:
        return np.zeros(3), notes
    node = out.inputs["Surface"].links[0].from_node
    if node.type != "BACKGROUND":
        notes.add(f"world shader '{node.bl_idname}' is not understood; the world is black")
        return np.zeros(3), notes
    color = _socket_color(node.inputs["Color"], notes, "World Color")
    return color * _socket_float(node.inputs["Strength"], notes, "World Strength"), notes
