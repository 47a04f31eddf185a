# SPDX-License-Identifier: GPL-3.0-or-later
"""Surface colours that vary over a triangle: image textures at UVs, corner colours, as Cycles reads them.

No bpy here: the Blender side (operators/materials.py) turns a node graph into the expressions below and
hands over the image pixels and the triangles' UVs as arrays.

Expressions. A colour (albedo, emission, transparency) is a sum of terms, each a constant RGB coefficient
times a product of lookups: ``[(coef (3,), (k1, k2, ...)), ...]``. A lookup reads one channel set of one
source at a hit (triangle + barycentrics):

- an image (``Image``) through one of the scene's UV maps, optionally moved by an affine map (Mapping
  nodes): ``rgb`` (3 channels), ``alpha`` or ``gray`` (Rec. 709 luminance of rgb, Blender's colour-to-float
  conversion);
- per-corner colours of the triangles (``corner``): rgb interpolated with the barycentrics (what a Cycles
  vertex bake of the material's colour gives, see operators/materials.py).

That covers the node graphs the Blender side evaluates: Principled BSDF, Diffuse, Emission, Transparent,
Mix and Add shaders with linked factors, Mix colour nodes (Mix, Multiply), image textures. Products of
sums are expanded, so ``(1 - alpha) * base`` is two terms.

Image lookup, as Cycles does it (``sample``): pixel (x, y) covers u in [x, x+1)/W, v in [y, y+1)/H with
row 0 at v = 0; ``Closest`` reads the pixel holding the point, ``Linear`` interpolates bilinearly between
the four nearest pixel centres (x = u W - 1/2), ``Cubic`` weights the sixteen nearest with the uniform cubic
B-spline (Cycles' bicubic; Smart is read as Cubic, as Cycles does). Extension: ``REPEAT`` wraps, ``EXTEND`` clamps to the border pixel, ``CLIP`` reads 0 outside the image
(each of the four pixels of a bilinear read, so the border fades over half a pixel), ``MIRROR`` reflects.
UDIM tiles: ``Image.tiles`` maps tile numbers (1001 + floor(u) + 10 floor(v)) to pixels, each read at the
fractional part of the UV with the image's extension; a tile the image lacks reads magenta, as in Cycles. Pixels are linear RGBA (the Blender side converts the
colour space and applies the alpha mode first), except byte sRGB images: Cycles interpolates their sRGB
values and converts after (``Image.srgb``), which is what a red/white tile boundary shows.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import DetpError

INTERPOLATIONS = ("Closest", "Linear", "Cubic")
EXTENSIONS = ("REPEAT", "EXTEND", "CLIP", "MIRROR")
CHANNELS = ("rgb", "alpha", "gray")
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Blender's default (Rec. 709) colour-to-float weights
MISSING = (1.0, 0.0, 1.0, 1.0)  # Cycles' colour for an image (or a UDIM tile) it cannot read


class TextureError(DetpError):
    """Texture data that cannot be used; the message says why."""


@dataclass
class Image:
    """Linear RGBA pixels (H, W, 4), row 0 at the bottom (v = 0), and how to read them."""

    name: str
    pixels: np.ndarray | None  # (H, W, 4) float32, or uint8 (byte images: value / 255); None for UDIM (tiles)
    interpolation: str = "Linear"
    extension: str = "REPEAT"
    tiles: dict | None = None  # UDIM: tile number -> (H, W, 4) pixels
    # Byte images in sRGB, as Cycles reads them: the stored sRGB values (premultiplied there, when the
    # colour is associated) are interpolated, then made linear: a red/white boundary reads
    # srgb_to_linear(0.5 (a + b)), not the mean of the linear values.
    srgb: bool = False

    def __post_init__(self):
        if self.interpolation not in INTERPOLATIONS:
            raise TextureError(f"image '{self.name}': interpolation must be one of {', '.join(INTERPOLATIONS)}")
        if self.extension not in EXTENSIONS:
            raise TextureError(f"image '{self.name}': extension must be one of {', '.join(EXTENSIONS)}")
        for px in ([self.pixels] if self.pixels is not None else []) + list((self.tiles or {}).values()):
            if px.ndim != 3 or px.shape[2] != 4 or px.shape[0] < 1 or px.shape[1] < 1:
                raise TextureError(f"image '{self.name}': pixels must be (H, W, 4), not {px.shape}")
            if px.dtype != np.uint8 and not np.all(np.isfinite(px)):
                raise TextureError(f"image '{self.name}' has NaN or infinite pixels")
        if self.pixels is None and not self.tiles:
            raise TextureError(f"image '{self.name}' has no pixels")

    def decode(self, rgba):
        """Stored values (N, 4) -> linear RGBA (N, 4) (see ``srgb``)."""
        if not self.srgb:
            return rgba
        rgba = np.array(rgba, dtype=np.float64)
        rgba[:, :3] = srgb_to_linear(np.clip(rgba[:, :3], 0.0, 1.0))
        return rgba

    def mean(self) -> np.ndarray:
        """Mean linear RGBA over the pixels (all tiles)."""
        parts = [self.pixels] if self.pixels is not None else list(self.tiles.values())
        n = sum(p.shape[0] * p.shape[1] for p in parts)
        return sum(self.decode(p.reshape(-1, 4).astype(np.float64) * (1 / 255 if p.dtype == np.uint8 else 1.0))
                   .sum(axis=0) for p in parts) / n


def srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def _wrap(i, n, extension):
    """Integer pixel indices wrapped by the extension mode, and a mask of those inside (CLIP)."""
    if extension == "REPEAT":
        return np.mod(i, n), None
    if extension == "EXTEND":
        return np.clip(i, 0, n - 1), None
    if extension == "MIRROR":
        m = np.mod(i, 2 * n)
        return np.where(m >= n, 2 * n - 1 - m, m), None
    inside = (i >= 0) & (i < n)
    return np.clip(i, 0, n - 1), inside


def _sample_pixels(px, uv, interpolation, extension):
    if px.dtype == np.uint8:
        return _sample_pixels_f(px, uv, interpolation, extension) * (1.0 / 255.0)
    return _sample_pixels_f(px, uv, interpolation, extension)


def _sample_pixels_f(px, uv, interpolation, extension):
    H, W = px.shape[:2]
    flat = px.reshape(-1, 4)
    x, y = uv[:, 0] * W, uv[:, 1] * H
    if interpolation == "Closest":
        ix, mx = _wrap(np.floor(x).astype(np.int64), W, extension)
        iy, my = _wrap(np.floor(y).astype(np.int64), H, extension)
        out = flat.take(iy * W + ix, axis=0).astype(np.float64)
        if mx is not None:
            out *= (mx & my)[:, None]
        return out
    x, y = x - 0.5, y - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    if interpolation == "Cubic":
        return _cubic(flat, W, H, x - x0, y - y0, x0.astype(np.int64), y0.astype(np.int64), extension)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    ix = [_wrap(x0, W, extension), _wrap(x0 + 1, W, extension)]
    iy = [_wrap(y0, H, extension), _wrap(y0 + 1, H, extension)]
    wx, wy = (1 - fx, fx), (1 - fy, fy)
    out = np.zeros((len(uv), 4), dtype=np.float32)
    for a in (0, 1):
        for b in (0, 1):
            w = wx[a] * wy[b]
            if ix[a][1] is not None:
                w = w * (ix[a][1] & iy[b][1])
            out += w[:, None] * flat.take(iy[b][0] * W + ix[a][0], axis=0)
    return out.astype(np.float64)


def _bspline(t):
    """The four weights of the uniform cubic B-spline at fraction t (pixels -1, 0, 1, 2), Cycles' bicubic."""
    t2, t3 = t * t, t * t * t
    return ((1 - 3 * t + 3 * t2 - t3) / 6, (4 - 6 * t2 + 3 * t3) / 6, (1 + 3 * t + 3 * t2 - 3 * t3) / 6, t3 / 6)


def _cubic(flat, W, H, fx, fy, x0, y0, extension):
    wx, wy = _bspline(fx), _bspline(fy)
    out = np.zeros((len(fx), 4))
    for a in range(4):
        ix, mx = _wrap(x0 + a - 1, W, extension)
        for b in range(4):
            iy, my = _wrap(y0 + b - 1, H, extension)
            w = wx[a] * wy[b]
            if mx is not None:
                w = w * (mx & my)
            out += w[:, None] * flat.take(iy * W + ix, axis=0)
    return out


def sample(image: Image, uv) -> np.ndarray:
    """(N, 4) RGBA of ``image`` at the UVs (N, 2); see the module doc."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if image.tiles is None:
        return image.decode(_sample_pixels(image.pixels, uv, image.interpolation, image.extension))
    fu, fv = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    tile = (1001 + fu + 10 * fv).astype(np.int64)
    local = uv - np.column_stack([fu, fv])
    out = np.tile(np.array(MISSING, dtype=np.float64), (len(uv), 1))  # a tile the image lacks: as Cycles
    ok_u = (fu >= 0) & (fu < 10) & (fv >= 0)
    for t in np.unique(tile[ok_u]):
        px = image.tiles.get(int(t))
        if px is None:
            continue
        m = ok_u & (tile == t)
        out[m] = image.decode(_sample_pixels(px, local[m], image.interpolation, image.extension))
    return out


@dataclass(frozen=True)
class Lookup:
    """One read at a hit: ``source`` an image index (kind 'image', through UV map ``uv``) or a corner-colour
    set index (kind 'corner'); ``channel`` one of CHANNELS."""

    kind: str
    source: int
    uv: int = 0
    channel: str = "rgb"
    # Image lookups: the texture coordinates are (a u + b v + c, d u + e v + f) for affine (a, b, c, d, e, f)
    # (Mapping nodes before the image); () reads the UV as it is.
    affine: tuple = ()


# -- expressions: lists of (coef (3,), lookups tuple) -------------------------
def const(c):
    c = np.broadcast_to(np.asarray(c, dtype=np.float64), (3,)).copy()
    return [(c, ())] if np.any(c != 0) else []


def lookup(k: int):
    return [(np.ones(3), (int(k),))]


def add(a, b):
    return list(a) + list(b)


def scale(a, s):
    s = np.broadcast_to(np.asarray(s, dtype=np.float64), (3,))
    return [(c * s, f) for c, f in a] if np.any(s != 0) else []


def mul(a, b):
    return [(ca * cb, tuple(sorted(fa + fb))) for ca, fa in a for cb, fb in b]


def one_minus(a):
    return add(const(1.0), scale(a, -1.0))


def simplify(a):
    """Terms with the same lookups merged, zero terms dropped."""
    acc: dict = {}
    for c, f in a:
        acc[f] = acc.get(f, np.zeros(3)) + c
    return [(c, f) for f, c in acc.items() if np.any(c != 0)]


def is_constant(a) -> bool:
    return all(not f for _, f in a)


def constant_value(a) -> np.ndarray:
    return sum((c for c, f in a if not f), np.zeros(3))


@dataclass
class SurfaceMaterial:
    """Weighted diffuse albedo, emitted radiance and transparency (the Transparent closure's weight) of
    one material, as expressions. The opaque part's albedo at a point is albedo / (1 - transparency)."""

    albedo: list = field(default_factory=list)
    emission: list = field(default_factory=list)
    transparency: list = field(default_factory=list)


def barycentric(tris, p):
    """(N, 3) barycentrics of points p (N, 3) on triangles tris (N, 3, 3), clipped to the triangle."""
    v0, v1, v2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0], p - tris[:, 0]
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    b = np.clip(np.column_stack([1 - b1 - b2, b1, b2]), 0.0, 1.0)
    return b / np.maximum(b.sum(axis=1, keepdims=True), 1e-300)


class Surfaces:
    """Per-triangle materials whose colours vary over the triangle.

    images : list of Image; corner_colors : (K, T, 3, 3) per-triangle corner RGB sets (or None);
    lookups : list of Lookup; materials : list of SurfaceMaterial; tri_material : (T,) index into
    materials (-1: the triangle is flat, the Scene's per-triangle arrays hold it); tri_uv : (U, T, 3, 2)
    corner UVs of each UV map the lookups name (zeros where a mesh lacks it, as Cycles reads it).
    """

    WHAT = ("albedo", "emission", "transparency")

    def __init__(self, images, lookups, materials, tri_material, tri_uv, corner_colors=None):
        self.images = list(images)
        self.lookups = list(lookups)
        self.materials = list(materials)
        self.tri_material = np.asarray(tri_material, dtype=np.int64).reshape(-1)
        T = len(self.tri_material)
        self.tri_uv = np.asarray(tri_uv, dtype=np.float32).reshape(-1, T, 3, 2)  # Blender's own precision
        self.corner_colors = (None if corner_colors is None else
                              np.asarray(corner_colors, dtype=np.float32).reshape(-1, T, 3, 3))
        for lk in self.lookups:
            if lk.channel not in CHANNELS:
                raise TextureError(f"unknown lookup channel {lk.channel!r}")
            if lk.kind == "image":
                if not 0 <= lk.source < len(self.images) or not 0 <= lk.uv < len(self.tri_uv):
                    raise TextureError("a lookup names an image or UV map that is not there")
            elif lk.kind == "corner":
                if self.corner_colors is None or not 0 <= lk.source < len(self.corner_colors):
                    raise TextureError("a lookup names a corner-colour set that is not there")
            else:
                raise TextureError(f"unknown lookup kind {lk.kind!r}")
        n = len(self.lookups)
        for m in self.materials:
            for what in self.WHAT:
                if any(k < 0 or k >= n for _, f in getattr(m, what) for k in f):
                    raise TextureError("a material names a lookup that is not there")
        if T and self.tri_material.max(initial=-1) >= len(self.materials):
            raise TextureError("a triangle names a material that is not there")
        # Per material: does each quantity vary over a triangle?
        self._varies = {w: np.array([not is_constant(getattr(m, w)) for m in self.materials] + [False])
                        for w in self.WHAT}
        self._has = {w: np.array([len(getattr(m, w)) > 0 for m in self.materials] + [False]) for w in self.WHAT}
        self._per_tri: dict = {}  # the (T,) masks above, built once (the arrays are not changed after)

    def __len__(self):
        return len(self.tri_material)

    def varying(self, what) -> np.ndarray:
        """(T,) bool: triangles whose ``what`` varies over the triangle."""
        key = ("varies", what)
        if key not in self._per_tri:
            self._per_tri[key] = self._varies[what][self.tri_material]
        return self._per_tri[key]

    def present(self, what) -> np.ndarray:
        """(T,) bool: triangles whose ``what`` is not identically zero."""
        key = ("has", what)
        if key not in self._per_tri:
            self._per_tri[key] = self._has[what][self.tri_material]
        return self._per_tri[key]

    def _read(self, k, prim, bary):
        lk = self.lookups[k]
        if lk.kind == "corner":
            return np.einsum("ij,ijk->ik", bary, self.corner_colors[lk.source][prim])
        uv = np.einsum("ij,ijk->ik", bary, self.tri_uv[lk.uv][prim])
        if lk.affine:
            A = np.asarray(lk.affine, dtype=np.float64).reshape(2, 3)
            uv = uv @ A[:, :2].T + A[:, 2]
        rgba = sample(self.images[lk.source], uv)
        if lk.channel == "rgb":
            return rgba[:, :3]
        if lk.channel == "alpha":
            return rgba[:, 3:4]
        return (rgba[:, :3] @ LUMA)[:, None]

    def evaluate(self, what, prim, bary) -> np.ndarray:
        """(N, 3) value of ``what`` ('albedo', 'emission', 'transparency') at triangles ``prim`` and
        barycentrics ``bary``; 0 on flat triangles (tri_material -1)."""
        prim = np.asarray(prim, dtype=np.int64)
        bary = np.asarray(bary, dtype=np.float64).reshape(-1, 3)
        out = np.zeros((len(prim), 3))
        mats = self.tri_material[prim]
        for mi in np.unique(mats):
            if mi < 0:
                continue
            sel = np.nonzero(mats == mi)[0]
            p, b = prim[sel], bary[sel]
            cache = {}
            acc = np.zeros((len(sel), 3))
            for coef, factors in getattr(self.materials[mi], what):
                v = coef
                for k in factors:
                    if k not in cache:
                        cache[k] = self._read(k, p, b)
                    v = v * cache[k]
                acc += v
            out[sel] = acc
        return out

    def triangle_means(self, what, triangles, n=4) -> np.ndarray:
        """(T, 3) mean of ``what`` over each triangle from an n x n stratified barycentric rule (for the
        importance of emissive triangles; any positive value where the triangle emits keeps it unbiased)."""
        T = len(self.tri_material)
        out = np.zeros((T, 3))
        tri = np.nonzero(self.present(what))[0]
        if not len(tri):
            return out
        # Midpoints of the n^2 sub-triangles of a regular subdivision (equal areas).
        pts = []
        for i in range(n):
            for j in range(n - i):
                pts.append(((i + 1 / 3) / n, (j + 1 / 3) / n))
                if i + j < n - 1:
                    pts.append(((i + 2 / 3) / n, (j + 2 / 3) / n))
        pts = np.array(pts)
        bary = np.column_stack([1 - pts.sum(axis=1), pts[:, 0], pts[:, 1]])
        K = len(bary)
        for s in range(0, len(tri), 1 << 16):
            t = tri[s:s + (1 << 16)]
            v = self.evaluate(what, np.repeat(t, K), np.tile(bary, (len(t), 1)))
            out[t] = v.reshape(len(t), K, 3).mean(axis=1)
        return out

    # -- as arrays (the worker's job file) ---------------------------------
    def to_arrays(self, prefix="surf"):
        """(meta dict, arrays dict) for jobio."""
        arrays = {f"{prefix}_tri_material": self.tri_material, f"{prefix}_tri_uv": self.tri_uv.astype(np.float32)}
        if self.corner_colors is not None:
            arrays[f"{prefix}_corner_colors"] = self.corner_colors.astype(np.float32)
        imgs = []
        for i, im in enumerate(self.images):
            if im.tiles is None:
                arrays[f"{prefix}_img{i}"] = im.pixels
                tiles = None
            else:
                tiles = sorted(int(t) for t in im.tiles)
                for t in tiles:
                    arrays[f"{prefix}_img{i}_t{t}"] = im.tiles[t]
            imgs.append({"name": im.name, "interpolation": im.interpolation, "extension": im.extension,
                         "tiles": tiles, "srgb": im.srgb})
        mats = [{w: [[c.tolist(), list(f)] for c, f in getattr(m, w)] for w in self.WHAT} for m in self.materials]
        meta = {"images": imgs, "lookups": [[lk.kind, lk.source, lk.uv, lk.channel, list(lk.affine)]
                                            for lk in self.lookups],
                "materials": mats}
        return meta, arrays

    @classmethod
    def from_arrays(cls, meta, arrays, prefix="surf"):
        images = []
        for i, d in enumerate(meta["images"]):
            tiles = None if d["tiles"] is None else {t: arrays[f"{prefix}_img{i}_t{t}"] for t in d["tiles"]}
            images.append(Image(d["name"], arrays[f"{prefix}_img{i}"] if tiles is None else None,
                                d["interpolation"], d["extension"], tiles, d["srgb"]))
        lookups = [Lookup(k, int(s), int(u), c, tuple(float(x) for x in a)) for k, s, u, c, a in meta["lookups"]]
        mats = [SurfaceMaterial(*([(np.asarray(c, dtype=np.float64), tuple(f)) for c, f in m[w]]
                                  for w in cls.WHAT)) for m in meta["materials"]]
        return cls(images, lookups, mats, arrays[f"{prefix}_tri_material"], arrays[f"{prefix}_tri_uv"],
                   arrays.get(f"{prefix}_corner_colors"))
