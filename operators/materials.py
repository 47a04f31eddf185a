# SPDX-License-Identifier: GPL-3.0-or-later
"""Diffuse albedo, emitted radiance and transparency of Blender materials, as Cycles shades them.

A material's node graph (the active Material Output's Surface input) becomes three expressions of the engine
(``detp_addon/textures.py``): the weighted diffuse albedo, the emission and the Transparent closure's
weight, each a sum of constants times image lookups. Understood:

- shaders: Principled BSDF (diffuse albedo = Alpha x Base Color x (1 - Metallic) x (1 - Transmission
  Weight); emission = Alpha x Emission Color x Emission Strength; transparency = 1 - Alpha), Diffuse BSDF,
  Emission, Transparent BSDF, Holdout (black), Mix Shader (any Factor, linked or not) and Add Shader;
- colours and factors: constants, RGB and Value nodes, Image Texture (Color and Alpha, through the default
  or a named UV map: an unlinked Vector, a UV Map node, or Texture Coordinate's UV, through any chain of
  Mapping nodes of Point, Texture or Vector type with unlinked Location, Rotation and Scale), Mix (Mix
  and Multiply blends, colour or float) and the legacy MixRGB, Reroute.

An image is read as Cycles reads it (``image_rgba``): byte pixels in sRGB are interpolated as stored, then
made linear (Cycles' order: a red/white boundary reads darker than the mean of the linear colours), float
pixels are already linear; Straight and Premultiplied alpha are stored premultiplied (associated; a byte
image in its sRGB bytes, as Cycles' colour bake shows), and the Color output is that premultiplied colour
unless the node's Alpha output is linked too (then the straight colour); Channel Packed reads the channels as they are; None reads alpha 1. Closest, Linear and Cubic
are kept; Smart reads as Cubic, as in Cycles. A missing image reads Cycles' magenta (1, 0, 1) with a note; a
packed one is read from the .blend (noted). UDIM images are read tile by tile from their files.

Any other node in the albedo's path (a procedural texture, a Math node, an attribute, ...) is not
approximated silently: with ``unsupported='CYCLES'`` the material is marked for a Cycles bake of its
diffuse colour (``cycles_diffuse_colors``) and the result, per face corner, is its albedo; with
``'VALUE'`` the linked socket's own value is used; either way the log says so.

``flat`` (faster): every lookup is replaced by its image's mean, so each material is one
flat colour.

Module state: ``_CYCLES_CACHE`` keeps the last Cycles colour bakes, keyed by object, mesh and a fingerprint
of the material node trees (so an unchanged material is not baked twice); ``clear_cache()`` empties it.
"""
from __future__ import annotations

import hashlib
import os
import time

import numpy as np

from ..detp_addon import textures as tx

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
MISSING_RGBA = tx.MISSING  # Cycles' colour for an image it cannot load
LINEAR_SPACES = {"Linear Rec.709", "Linear", "Non-Color", "Raw", "Linear CIE-XYZ E", "scene_linear"}
SRGB_SPACES = {"sRGB", "sRGB EOTF"}
ALBEDO_SOCKETS = {"Base Color", "Color", "Metallic", "Transmission", "Alpha", "Mix Fac"}


class Unsupported(Exception):
    """A node this module does not evaluate."""


# -- images --------------------------------------------------------------------
def _raw_pixels(image):
    """(H, W, 4) float32 of an image's buffer as Blender holds it, or None when it has no pixels."""
    W, H = image.size[0], image.size[1]
    if W * H == 0:
        return None
    C = image.channels
    px = np.empty(W * H * C, dtype=np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(H, W, C)
    if C == 4:
        return px
    out = np.ones((H, W, 4), dtype=np.float32)
    if C >= 3:
        out[..., :3] = px[..., :3]
    else:
        out[..., :3] = px[..., :1]
        if C == 2:
            out[..., 3] = px[..., 1]
    return out


def to_linear_rgba(px, *, is_float, colorspace, alpha_mode, associated, notes, name):
    """Blender pixels (H, W, 4) -> (stored pixels, srgb) as Cycles' image node reads them: see the module
    doc and textures.Image (byte sRGB pixels stay encoded, the lookup decodes them)."""
    px = px.astype(np.float32, copy=True)
    srgb = False
    if not is_float and colorspace not in LINEAR_SPACES:
        if colorspace not in SRGB_SPACES:
            notes.add(f"image '{name}': colour space '{colorspace}' is read as sRGB")
        srgb = True
    if alpha_mode == "NONE":
        px[..., 3] = 1.0
    elif alpha_mode in ("STRAIGHT", "PREMUL"):
        a = px[..., 3:4]
        if alpha_mode == "STRAIGHT" and associated:
            # Premultiplied as stored (sRGB bytes stay bytes: Cycles' colour bake shows both).
            px[..., :3] *= a
        elif alpha_mode == "PREMUL" and not associated:
            px[..., :3] = np.where(a > 0, px[..., :3] / np.maximum(a, 1e-12), 0.0)
    if not is_float:
        # Byte images stay bytes (a quarter of the memory and of the worker's job file).
        px = np.round(np.clip(px, 0.0, 1.0) * 255.0).astype(np.uint8)
    return px, srgb


def image_rgba(image, notes, associated=True):
    """(pixels (H, W, 4) or a dict of UDIM tiles, srgb) of a Blender image as Cycles reads it; pixels None
    when the image has none."""
    name = image.name
    if image.packed_file is not None:
        notes.add(f"image '{name}' is packed in the .blend: read from the packed data")
    kw = dict(is_float=bool(image.is_float), colorspace=image.colorspace_settings.name,
              alpha_mode=image.alpha_mode, associated=associated, notes=notes, name=name)
    if image.source == "TILED":
        tiles, srgb = {}, False
        import bpy

        for tile in image.tiles:
            path = bpy.path.abspath(image.filepath_raw).replace("<UDIM>", str(tile.number))
            if not os.path.exists(path):
                notes.add(f"image '{name}': UDIM tile {tile.number} is missing ({path}); it reads magenta, "
                          "as in Cycles")
                continue
            tmp = bpy.data.images.load(path, check_existing=False)
            try:
                tmp.colorspace_settings.name = image.colorspace_settings.name
                tmp.alpha_mode = image.alpha_mode
                px = _raw_pixels(tmp)
                if px is not None:
                    tiles[int(tile.number)], srgb = to_linear_rgba(px, **{**kw, "is_float": bool(tmp.is_float)})
            finally:
                bpy.data.images.remove(tmp)
        return (tiles or None), srgb
    px = _raw_pixels(image)
    if px is None:
        return None, False
    return to_linear_rgba(px, **kw)


# -- the scene's registry of images, UV maps and lookups -------------------------
class Registry:
    """Images, UV map names and lookups of one extraction, shared by its materials."""

    def __init__(self, notes):
        self.notes = notes
        self.images: list[tx.Image] = []
        self.image_means: list[np.ndarray] = []
        self._image_keys: dict = {}
        self.uv_names: list[str] = []  # '' = each mesh's active render UV map
        self.lookups: list[tx.Lookup] = []
        self._lookup_keys: dict = {}
        self.corner_sets = 0

    def uv(self, name: str) -> int:
        if name not in self.uv_names:
            self.uv_names.append(name)
        return self.uv_names.index(name)

    def image(self, node, associated) -> int:
        image = node.image
        interp = "Cubic" if node.interpolation == "Smart" else node.interpolation  # Cycles' Smart is Cubic
        if interp not in tx.INTERPOLATIONS:
            self.notes.add(f"image '{image.name}': {interp} interpolation is read as Linear")
            interp = "Linear"
        key = (image.name_full, interp, node.extension, bool(associated))
        if key not in self._image_keys:
            px, srgb = image_rgba(image, self.notes, associated)
            if px is None:
                self.notes.add(f"image '{image.name}' has no pixels (missing file?): it reads magenta, "
                               "as in Cycles")
                img = tx.Image(image.name, np.array(MISSING_RGBA, np.float32).reshape(1, 1, 4), "Closest",
                               "EXTEND")
            elif isinstance(px, dict):
                img = tx.Image(image.name, None, interp, node.extension, px, srgb)
            else:
                img = tx.Image(image.name, px, interp, node.extension, None, srgb)
            self._image_keys[key] = len(self.images)
            self.images.append(img)
            self.image_means.append(img.mean())
        return self._image_keys[key]

    def lookup(self, kind, source, uv=0, channel="rgb", affine=()) -> int:
        affine = tuple(round(float(x), 12) for x in affine)
        key = (kind, int(source), int(uv), channel, affine)
        if key not in self._lookup_keys:
            self._lookup_keys[key] = len(self.lookups)
            self.lookups.append(tx.Lookup(kind, int(source), int(uv), channel, affine))
        return self._lookup_keys[key]

    def flat(self, expr) -> np.ndarray:
        """The expression with every image lookup replaced by its image's mean (corner sets: no mean, 0)."""
        out = np.zeros(3)
        for c, f in expr:
            v = np.array(c, dtype=np.float64)
            for k in f:
                lk = self.lookups[k]
                if lk.kind != "image":
                    return None
                m = self.image_means[lk.source]
                v = v * (m[:3] if lk.channel == "rgb" else m[3] if lk.channel == "alpha" else m[:3] @ tx.LUMA)
            out += v
        return out


# -- node graphs ---------------------------------------------------------------
class _Ctx:
    def __init__(self, registry, notes):
        self.reg = registry
        self.notes = notes
        self.unsupported: list[tuple[str, str]] = []  # (what, node)
        self.images: set[str] = set()


def _follow(sock):
    """(from_node, from_socket) of a linked input, through reroutes; None if unlinked."""
    seen = 0
    while sock.is_linked and seen < 64:
        link = sock.links[0]
        if not link.is_valid or link.is_muted:
            return None
        node = link.from_node
        if node.type == "REROUTE":
            sock = node.inputs[0]
            seen += 1
            continue
        return node, link.from_socket
    return None


def _input(node, *names, kind=None):
    for n in names:
        for s in node.inputs:
            if s.name == n and (kind is None or s.type == kind) and s.enabled:
                return s
    for n in names:
        s = node.inputs.get(n)
        if s is not None:
            return s
    return None


def _default(sock, as_color):
    v = sock.default_value
    if hasattr(v, "__len__"):
        c = np.array(v[:3], dtype=np.float64)
        return tx.const(c if as_color else c @ tx.LUMA)
    return tx.const(float(v))


def _euler_matrix(r):
    """Blender's XYZ Euler rotation: Rz Ry Rx."""
    cx, cy, cz = np.cos(r)
    sx, sy, sz = np.sin(r)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _mapping_matrix(node):
    """(3, 4) affine matrix of a Mapping node with unlinked Location, Rotation and Scale (Point, Texture or
    Vector type), as Blender applies it."""
    for name in ("Location", "Rotation", "Scale"):
        s = node.inputs.get(name)
        if s is not None and s.enabled and s.is_linked:
            raise Unsupported(f"Mapping node with a linked {name}")
    vt = node.vector_type
    loc = np.array(node.inputs["Location"].default_value[:3]) if vt in ("POINT", "TEXTURE") else np.zeros(3)
    R = _euler_matrix(np.array(node.inputs["Rotation"].default_value[:3]))
    S = np.array(node.inputs["Scale"].default_value[:3], dtype=np.float64)
    M = np.zeros((3, 4))
    if vt in ("POINT", "VECTOR"):
        M[:, :3] = R @ np.diag(S)
        M[:, 3] = loc
    elif vt == "TEXTURE":
        if np.any(np.abs(S) < 1e-12):
            raise Unsupported("Mapping node of Texture type with a zero scale")
        Ri = np.diag(1.0 / S) @ R.T
        M[:, :3] = Ri
        M[:, 3] = -Ri @ loc
    else:
        raise Unsupported(f"Mapping node of {vt.title()} type")
    return M


def _uv_of(node, ctx):
    """(UV map index, affine (6,) or ()) of an image node's texture coordinates."""
    vec = node.inputs.get("Vector")
    src = _follow(vec) if vec is not None else None
    M = np.eye(4)  # on (u, v, 0, 1); walking back from the image, each Mapping found is applied before
    while src is not None and src[0].type == "MAPPING":
        if src[0].mute:
            raise Unsupported("muted Mapping node")
        M = M @ np.vstack([_mapping_matrix(src[0]), [0, 0, 0, 1]])
        src = _follow(src[0].inputs["Vector"])
        if src is None:
            raise Unsupported("Mapping node of a constant vector")
    affine = () if np.allclose(M, np.eye(4)) else tuple(M[:2, [0, 1, 3]].ravel())
    if src is None:
        return ctx.reg.uv(""), affine
    n, s = src
    if n.type == "UVMAP":
        return ctx.reg.uv(n.uv_map), affine
    if n.type == "TEX_COORD" and s.name == "UV":
        return ctx.reg.uv(""), affine
    raise Unsupported(f"'{n.bl_idname}' node as texture coordinates")


def _value(sock, ctx, what, as_color):
    """Expression of an input socket (colour: 3 channels; float: the same value in each)."""
    if sock is None:
        return []
    src = _follow(sock)
    if src is None:
        return _default(sock, as_color)
    try:
        return _node_output(src[0], src[1], ctx, what, as_color)
    except Unsupported as exc:
        ctx.unsupported.append((what, str(exc)))
        return _default(sock, as_color)


def _node_output(node, out, ctx, what, as_color):
    if node.mute:
        raise Unsupported(f"muted '{node.bl_idname}' node")
    t = node.type
    if t == "TEX_IMAGE":
        if node.image is None:
            return tx.const(0.0)
        if node.projection != "FLAT":
            raise Unsupported(f"image '{node.image.name}' with {node.projection.lower()} projection")
        uv, affine = _uv_of(node, ctx)
        alpha_out = node.outputs.get("Alpha")
        associated = not (alpha_out is not None and alpha_out.is_linked)
        img = ctx.reg.image(node, associated)
        ctx.images.add(node.image.name)
        if out.name == "Alpha":
            return tx.lookup(ctx.reg.lookup("image", img, uv, "alpha", affine))
        return tx.lookup(ctx.reg.lookup("image", img, uv, "rgb" if as_color else "gray", affine))
    if t in ("RGB", "VALUE"):
        return _default(out, as_color)
    if t == "MIX" and node.data_type in ("RGBA", "FLOAT") and node.blend_type in ("MIX", "MULTIPLY") \
            and getattr(node, "factor_mode", "UNIFORM") == "UNIFORM":
        kind = "RGBA" if node.data_type == "RGBA" else "VALUE"
        fac = _value(_input(node, "Factor", kind="VALUE"), ctx, what, False)
        a = _value(_input(node, "A", kind=kind), ctx, what, as_color)
        b = _value(_input(node, "B", kind=kind), ctx, what, as_color)
        if node.clamp_factor:
            fac = _clamped(fac)
        return _mix(node.blend_type, fac, a, b, node.data_type == "RGBA" and not as_color)
    if t == "MIX_RGB" and node.blend_type in ("MIX", "MULTIPLY"):
        fac = _clamped(_value(node.inputs["Fac"], ctx, what, False))
        a = _value(node.inputs["Color1"], ctx, what, as_color)
        b = _value(node.inputs["Color2"], ctx, what, as_color)
        return _mix(node.blend_type, fac, a, b, not as_color)
    raise Unsupported(f"'{node.bl_idname}' node" + (f" ({node.blend_type.lower()} blend)"
                                                    if hasattr(node, "blend_type") else ""))


def _clamped(expr):
    """A factor clamped to [0, 1]: exactly for a constant; a lookup of a byte image already is, a float
    image's is left as it is."""
    if tx.is_constant(expr):
        return tx.const(np.clip(tx.constant_value(expr), 0.0, 1.0))
    return expr


def _mix(blend, fac, a, b, to_gray):
    if blend == "MIX":
        out = tx.add(tx.mul(tx.one_minus(fac), a), tx.mul(fac, b))
    else:
        out = tx.mul(a, tx.add(tx.one_minus(fac), tx.mul(fac, b)))
    if to_gray:
        if not tx.is_constant(out):
            raise Unsupported("colour-to-float conversion of a textured mix")
        out = tx.const(tx.constant_value(out) @ tx.LUMA)
    return tx.simplify(out)


def _shader(node, ctx, depth=0):
    """(albedo, emission, transparency) expressions of a shader node, weighted."""
    if node is None or depth > 32:
        return [], [], []
    t = node.type
    col = lambda name, what: _value(_input(node, name), ctx, what, True)  # noqa: E731
    flt = lambda name, what: _value(_input(node, name), ctx, what, False)  # noqa: E731
    if node.mute:
        ctx.notes.add(f"muted shader '{node.name}' reads black")
        return [], [], []
    if t == "BSDF_PRINCIPLED":
        alpha = flt("Alpha", "Alpha")
        base = col("Base Color", "Base Color")
        metal = flt("Metallic", "Metallic")
        trans_s = _input(node, "Transmission Weight", "Transmission")
        trans = _value(trans_s, ctx, "Transmission", False) if trans_s is not None else []
        albedo = tx.mul(tx.mul(tx.mul(alpha, base), tx.one_minus(metal)), tx.one_minus(trans))
        emission = []
        if _input(node, "Emission Color", "Emission") is not None:
            strength = flt("Emission Strength", "Emission Strength") if _input(node, "Emission Strength") \
                is not None else tx.const(1.0)
            emission = tx.mul(tx.mul(col("Emission Color", "Emission Color") if _input(node, "Emission Color")
                                     else col("Emission", "Emission Color"), strength), alpha)
        return tx.simplify(albedo), tx.simplify(emission), tx.simplify(tx.one_minus(alpha))
    if t == "BSDF_DIFFUSE":
        return tx.simplify(col("Color", "Color")), [], []
    if t == "EMISSION":
        return [], tx.simplify(tx.mul(col("Color", "Emission Color"), flt("Strength", "Emission Strength"))), []
    if t == "BSDF_TRANSPARENT":
        return [], [], tx.simplify(col("Color", "Transparent Color"))
    if t == "HOLDOUT":
        ctx.notes.add("a Holdout shader reads black")
        return [], [], []
    if t in ("MIX_SHADER", "ADD_SHADER"):
        ins = [s for s in node.inputs if s.type == "SHADER"][:2]
        parts = []
        for s in ins:
            src = _follow(s)
            parts.append(_shader(src[0], ctx, depth + 1) if src is not None else ([], [], []))
        while len(parts) < 2:
            parts.append(([], [], []))
        if t == "ADD_SHADER":
            return tuple(tx.simplify(tx.add(parts[0][i], parts[1][i])) for i in range(3))
        fac = _value(node.inputs[0], ctx, "Mix Fac", False)
        fac = _clamped(fac)
        return tuple(tx.simplify(tx.add(tx.mul(tx.one_minus(fac), parts[0][i]), tx.mul(fac, parts[1][i])))
                     for i in range(3))
    ctx.notes.add(f"shader '{node.bl_idname}' is not understood; treated as diffuse grey 0.8")
    return tx.const(DEFAULT_ALBEDO), [], []


def _output_node(tree):
    outs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"]
    for n in outs:
        if n.is_active_output and n.target in ("ALL", "CYCLES"):
            return n
    return outs[0] if outs else None


class MaterialInfo:
    """One material's expressions, flat colours and what the log should say."""

    def __init__(self, albedo, emission, transparency, notes, needs_cycles=False, registry=None):
        self.albedo, self.emission, self.transparency = albedo, emission, transparency
        self.notes = notes
        self.needs_cycles = needs_cycles  # the albedo comes from nodes not evaluated here: ask Cycles
        self.registry = registry

    def flat(self):
        """(albedo, emission, transparency) flat (3,) colours: lookups replaced by their images' means."""
        out = []
        for e in (self.albedo, self.emission, self.transparency):
            v = self.registry.flat(e) if self.registry is not None else tx.constant_value(e)
            out.append(np.zeros(3) if v is None else v)
        a, e, t = out
        return np.clip(a, 0.0, 1.0), np.maximum(e, 0.0), np.clip(t, 0.0, 1.0)


def material_info(mat, registry: Registry, unsupported="CYCLES") -> MaterialInfo:
    """Expressions of a material (None: Blender's default grey) over ``registry``'s lookups."""
    notes: set[str] = set()
    if mat is None:
        return MaterialInfo(tx.const(DEFAULT_ALBEDO), [], [], notes, registry=registry)
    tree = getattr(mat, "node_tree", None)
    if tree is None:
        return MaterialInfo(tx.const(np.array(mat.diffuse_color[:3])), [], [], notes, registry=registry)
    out = _output_node(tree)
    src = _follow(out.inputs["Surface"]) if out is not None else None
    if src is None:
        return MaterialInfo([], [], [], {"no surface shader: black"}, registry=registry)
    ctx = _Ctx(registry, notes)
    albedo, emission, transparency = _shader(src[0], ctx)
    needs = False
    for what, desc in ctx.unsupported:
        if what in ALBEDO_SOCKETS and unsupported == "CYCLES":
            needs = True
            notes.add(f"{what}: {desc} is not evaluated here: the diffuse colour is baked by Cycles")
        else:
            notes.add(f"{what}: {desc} is not evaluated here; the socket's own value is used")
    for name in sorted(ctx.images):
        notes.add(f"image '{name}' read at each point's UV")
    return MaterialInfo(albedo, emission, transparency, notes, needs, registry)


def material_colors(mat):
    """(albedo (3,), emission (3,), notes set) of a material or None, as flat colours (image means)."""
    reg = Registry(set())
    info = material_info(mat, reg, unsupported="VALUE")
    a, e, _ = info.flat()
    notes = set(info.notes) | reg.notes
    if any("read at each point" in n for n in notes):
        notes = {n.replace("read at each point's UV", "averaged to one colour") for n in notes}
    return a, e, notes


# -- Cycles' own diffuse colour, for node graphs not evaluated here ------------
_CYCLES_CACHE: dict = {}
_CACHE_SIZE = 32
TMP_ATTRIBUTE = "_detp_diffuse_color"


def clear_cache():
    _CYCLES_CACHE.clear()


def _fingerprint(obj):
    """A hash of what a Cycles colour bake of ``obj`` depends on: its mesh, transform and node trees."""
    h = hashlib.sha1()
    me = obj.data
    h.update(repr((obj.name_full, me.name_full, len(me.vertices), len(me.loops), len(me.polygons),
                   [list(r) for r in obj.matrix_world])).encode())
    co = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    h.update(co.tobytes())
    for slot in obj.material_slots:
        mat = slot.material
        h.update((mat.name_full if mat else "-").encode())
        if mat is None or mat.node_tree is None:
            continue
        for n in mat.node_tree.nodes:
            h.update(repr((n.bl_idname, n.name, n.mute)).encode())
            for p in n.bl_rna.properties:
                if p.identifier in ("rna_type", "location", "width", "height", "select", "dimensions",
                                    "location_absolute", "show_options", "show_preview", "show_texture",
                                    "hide", "color", "use_custom_color", "label", "parent"):
                    continue
                if p.type in ("POINTER", "COLLECTION"):
                    v = getattr(n, p.identifier, None)
                    if hasattr(v, "name_full"):
                        h.update(v.name_full.encode())
                        if hasattr(v, "is_dirty"):
                            h.update(repr((v.is_dirty, getattr(v, "filepath", ""))).encode())
                    continue
                try:
                    h.update(repr(getattr(n, p.identifier)).encode())
                except Exception:
                    pass
            for s in n.inputs:
                if hasattr(s, "default_value"):
                    v = s.default_value
                    h.update(repr(tuple(v) if hasattr(v, "__len__") else v).encode())
        for link in mat.node_tree.links:
            h.update(repr((link.from_node.name, link.from_socket.identifier, link.to_node.name,
                           link.to_socket.identifier, link.is_muted)).encode())
    return h.hexdigest()


def cycles_diffuse_colors(context, obj, notes):
    """(C, 3) diffuse colour per face corner of ``obj``, from Cycles' own DIFFUSE bake with the Color pass
    only (one sample at each corner), cached by the object's fingerprint; None if it cannot be baked.

    Nothing of the user's file changes: a temporary colour attribute is written and removed, and the
    render settings, selection and active objects are restored.
    """
    import bpy

    if obj.type != "MESH":
        notes.add(f"'{obj.name}': its material's colour needs a Cycles bake, which only meshes take: "
                  "the socket's own value is used")
        return None
    ev = obj.evaluated_get(context.evaluated_depsgraph_get())
    me = obj.data
    if (len(ev.data.vertices), len(ev.data.loops)) != (len(me.vertices), len(me.loops)):
        notes.add(f"'{obj.name}': modifiers change its topology, so Cycles' colour bake cannot be read "
                  "onto it: the socket's own value is used")
        return None
    key = _fingerprint(obj)
    if key in _CYCLES_CACHE:
        notes.add(f"'{obj.name}': diffuse colour from Cycles (cached)")
        return _CYCLES_CACHE[key]
    scene = context.scene
    vl = context.view_layer
    saved = {"engine": scene.render.engine, "target": scene.render.bake.target}
    cy = scene.cycles
    saved_cy = {k: getattr(cy, k) for k in ("samples", "use_adaptive_sampling", "use_denoising", "device")}
    prev_sel = [o for o in vl.objects if o.select_get()]
    prev_active = vl.objects.active
    ca = me.color_attributes
    prev_color = ca.active_color.name if ca.active_color is not None else None
    prev_render = None
    for i, a in enumerate(ca):
        if i == ca.render_color_index:
            prev_render = a.name
    hidden = obj.hide_get(), obj.hide_viewport, obj.hide_select
    attr = ca.new(TMP_ATTRIBUTE, "FLOAT_COLOR", "CORNER")
    try:
        scene.render.engine = "CYCLES"
        cy.samples, cy.use_adaptive_sampling, cy.use_denoising, cy.device = 1, False, False, "CPU"
        scene.render.bake.target = "VERTEX_COLORS"
        ca.active_color = ca[TMP_ATTRIBUTE]
        obj.hide_set(False)
        obj.hide_viewport = False
        obj.hide_select = False
        for o in prev_sel:
            o.select_set(False)
        obj.select_set(True)
        vl.objects.active = obj
        t = time.perf_counter()
        bpy.ops.object.bake(type="DIFFUSE", pass_filter={"COLOR"}, target="VERTEX_COLORS")
        attr = ca[TMP_ATTRIBUTE]
        buf = np.empty(len(attr.data) * 4, dtype=np.float32)
        attr.data.foreach_get("color", buf)
        colors = buf.reshape(-1, 4)[:, :3].astype(np.float64)
        notes.add(f"'{obj.name}': diffuse colour from Cycles' Color bake ({len(colors):,} corners, "
                  f"{time.perf_counter() - t:.2f} s)")
    except RuntimeError as exc:
        notes.add(f"'{obj.name}': Cycles' colour bake failed ({exc}): the socket's own value is used")
        colors = None
    finally:
        a = ca.get(TMP_ATTRIBUTE)
        if a is not None:
            ca.remove(a)
        if prev_color is not None and ca.get(prev_color) is not None:
            ca.active_color = ca[prev_color]
        if prev_render is not None:
            for i, a in enumerate(ca):
                if a.name == prev_render:
                    ca.render_color_index = i
        obj.select_set(False)
        obj.hide_set(hidden[0])
        obj.hide_viewport, obj.hide_select = hidden[1], hidden[2]
        for o in prev_sel:
            o.select_set(True)
        vl.objects.active = prev_active
        for k, v in saved_cy.items():
            setattr(cy, k, v)
        scene.render.bake.target = saved["target"]
        scene.render.engine = saved["engine"]
    if colors is not None:
        if len(_CYCLES_CACHE) >= _CACHE_SIZE:
            _CYCLES_CACHE.pop(next(iter(_CYCLES_CACHE)))
        _CYCLES_CACHE[key] = colors
    return colors


# -- world ---------------------------------------------------------------------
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
    src = _follow(out.inputs["Surface"]) if out is not None else None
    if src is None:
        return np.zeros(3), notes
    node = src[0]
    if node.type != "BACKGROUND":
        notes.add(f"world shader '{node.bl_idname}' is not understood; the world is black")
        return np.zeros(3), notes
    reg = Registry(notes)
    ctx = _Ctx(reg, notes)
    color = reg.flat(_value(node.inputs["Color"], ctx, "World Color", True))
    strength = reg.flat(_value(node.inputs["Strength"], ctx, "World Strength", False))
    for what, desc in ctx.unsupported:
        notes.add(f"{what}: {desc} is not evaluated here; the socket's own value is used")
    if reg.images:
        notes.add("world: an image is averaged to one colour (a uniform sky)")
    color = np.zeros(3) if color is None else color
    return color * (0.0 if strength is None else strength[0]), notes
