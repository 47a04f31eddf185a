# SPDX-License-Identifier: GPL-3.0-or-later
"""Open Image Denoise on lightmaps, through Blender's own build (issue 27; docs/denoise.md).

Blender bundles OIDN for Cycles and the compositor; Python reaches it through the compositor's Denoise node
(``CompositorNodeDenoise``: Image, Albedo, Normal inputs). ``denoise_lightmaps`` puts each lightmap and its
albedo and normal images in texel space into float images, runs a compositor node tree (Image nodes -> Denoise
-> the group output) by rendering a temporary scene of the same size in the background (the Workbench engine,
nothing in the scene: the compositor's output replaces the render), reads the EXR it writes back, and removes
everything it made. The user's scenes, images and node groups are not touched.

The discs: under OIDN the bake's texel discs are half the texel spacing (``RADIUS_SCALE``, no noise floor), so
they do not overlap and each texel's noise is its own, the noise OIDN is trained on.

UV islands and seams: each lightmap is dilated before (every empty texel within ``DILATE`` texels of an island
takes the line fitted to the island texels running inward from its nearest one, taken on to it: a ramp, not a
plateau, which OIDN would pull the border towards, a step at a seam; the albedo and normal the nearest value;
the mean beyond), so OIDN sees no black gaps around the islands that it would bleed in; after, only the covered texels are read back (masked), and the writer grows
the margin from them as for any bake. One render per lightmap: OIDN's reach is wide, and lightmaps stacked in
one image bled into each other (a closed dark room beside a lit one read non-zero); a lightmap that is 0
everywhere is left as it is.

What OIDN does not know: the bake's noise. Its error is measured against references (bench/denoise_chart.py),
not reported per bake (the report says ``measured: false``).
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from ..detp_addon import texels as tx
from ..detp_addon.errors import DetpError

DILATE = 16  # texels grown from the islands before denoising; beyond, the image's mean
AFTER_TEXEL_FILTER = False  # OIDN on the texel filter's output (True) or on the raw estimate (False): measured
# The discs' radius under OIDN: this times the automatic one (the texel spacing), with no noise floor. OIDN is
# made for noise that is independent from pixel to pixel; discs of the texel spacing overlap their neighbours,
# whose texels then share photons and the noise comes in blotches OIDN keeps as detail (measured on the 128²
# five-wall box at 1 M photons: OIDN on the default discs 5.2% -> 4.9%; on discs of half the spacing 16.7% ->
# 1.8%; on 0.77 of it, 11.1% -> 8.8%: docs/denoise.md).
RADIUS_SCALE = 0.5
# OIDN only where those discs are at least this fraction of the bake's noise-floor radius (texels.
# noise_floor_radius: TARGET_CROSSINGS crossings), i.e. get at least 1% of its crossings: below, the texel filter
# on the usual discs does about as well, at a third of OIDN's time, and then better (the 128² box, OIDN / texel
# filter: 1.92% / 2.83% at a ratio of 0.155, 3.11% / 3.41% at 0.076, 3.89% / 3.74% at 0.054: docs/denoise.md).
MIN_FLOOR_RATIO = 0.1


class OIDNError(DetpError):
    """Blender's OIDN is not reachable (no compositor Denoise node, a build without OIDN, a failed render)."""


def available() -> tuple[bool, str]:
    """Whether this Blender can run OIDN from Python, and why not."""
    try:
        import bpy
        import _cycles
    except ImportError as exc:
        return False, f"no Cycles module ({exc})"
    if not getattr(_cycles, "with_openimagedenoise", False):
        return False, "this Blender build has no Open Image Denoise (_cycles.with_openimagedenoise is False)"
    if not hasattr(bpy.types, "CompositorNodeDenoise"):
        return False, "this Blender has no compositor Denoise node"
    if "compositing_node_group" not in bpy.types.Scene.bl_rna.properties:
        return False, "this Blender's compositor has no node groups (Blender 5.0 or later is needed)"
    return True, ""


def dilate(img, island, fill_to=DILATE, ramp=False):
    """(H, W, C) image with every empty texel (island -1) filled: from the nearest island up to ``fill_to``
    texels out (fill_margin), the covered texels' mean beyond. ``ramp``: within those texels, the line fitted to
    the RAMP island texels running inward from the nearest one b (along p -> b), taken on to p: a gradient runs
    on across the border, with the noise of a fit, instead of stopping in a plateau (a plateau pulls OIDN's
    border texels towards it: a step at a seam, its two sides pulled opposite ways)."""
    img = np.asarray(img, dtype=np.float64)
    out, lab = tx.fill_margin(img, island, fill_to)
    if ramp:
        H, W = island.shape
        yy, xx = np.mgrid[0:H, 0:W]
        src, _ = tx.fill_margin(np.stack([xx, yy], axis=-1).astype(np.float64), island, fill_to)
        fy, fx = np.nonzero((island < 0) & (lab >= 0))
        bx = np.rint(src[fy, fx, 0]).astype(np.int64)
        by = np.rint(src[fy, fx, 1]).astype(np.int64)
        dx, dy = np.sign(bx - fx), np.sign(by - fy)  # one texel step inward
        dist = np.maximum(np.abs(bx - fx), np.abs(by - fy)).astype(np.float64)  # p is -dist steps from b
        L = lab[fy, fx]
        S = np.zeros((len(fy), 5))  # sums for the line v = a + c t over t = 0..RAMP-1 (t inward from b)
        for t in range(RAMP):
            x, y = bx + t * dx, by + t * dy
            ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            ok[ok] &= island[y[ok], x[ok]] == L[ok]
            if t == 0:
                ok[:] = True
            v = np.zeros((len(fy), img.shape[2]))
            v[ok] = img[y[ok], x[ok]]
            w = ok.astype(np.float64)
            S[:, 0] += w
            S[:, 1] += w * t
            S[:, 2] += w * t * t
            if t == 0:
                V0, V1 = np.zeros_like(v), np.zeros_like(v)
            V0 += w[:, None] * v
            V1 += (w * t)[:, None] * v
        det = S[:, 0] * S[:, 2] - S[:, 1] ** 2
        good = det > 1e-9
        c = np.zeros_like(V0)
        c[good] = (S[good, 0:1] * V1[good] - S[good, 1:2] * V0[good]) / det[good, None]
        a = (V0 - S[:, 1:2] * c) / S[:, 0:1]
        out[fy, fx] = np.maximum(a - c * dist[:, None], 0.0)
    empty = lab < 0
    if empty.any():
        cov = ~empty
        out[empty] = out[cov].mean(axis=0) if cov.any() else 0.0
    return out


RAMP = 6  # island texels the extension's line is fitted to


def run_compositor(color, albedo, normal, quality="HIGH"):
    """OIDN (Blender's compositor Denoise node, HDR) on one (H, W, 3) colour image guided by (H, W, 3) albedo
    and normal images (noise-free: no prefilter); returns the denoised (H, W, 3). Raises OIDNError."""
    import bpy

    ok, why = available()
    if not ok:
        raise OIDNError(why)
    H, W = color.shape[:2]
    made_images, sc, ng = [], None, None
    had_result = any(im.type == "RENDER_RESULT" for im in bpy.data.images)
    folder = tempfile.mkdtemp(prefix="detp_oidn_")
    path = os.path.join(folder, "denoised.exr")
    try:
        for name, a in (("color", color), ("albedo", albedo), ("normal", normal)):
            im = bpy.data.images.new(f"detp_oidn_{name}", W, H, alpha=True, float_buffer=True)
            im.colorspace_settings.name = "Non-Color"
            px = np.ones((H, W, 4), np.float32)
            px[..., :3] = a
            im.pixels.foreach_set(px.ravel())
            made_images.append(im)
        sc = bpy.data.scenes.new("detp_oidn")
        ng = bpy.data.node_groups.new("detp_oidn", "CompositorNodeTree")
        sc.compositing_node_group = ng
        dn = ng.nodes.new("CompositorNodeDenoise")
        for im, sock in zip(made_images, ("Image", "Albedo", "Normal")):
            n = ng.nodes.new("CompositorNodeImage")
            n.image = im
            ng.links.new(n.outputs["Image"], dn.inputs[sock])
        for sock, value in (("HDR", True), ("Prefilter", "None"), ("Quality", quality.title())):
            if sock in dn.inputs:
                try:
                    dn.inputs[sock].default_value = value
                except (TypeError, ValueError):
                    pass
        out = ng.nodes.new("NodeGroupOutput")
        ng.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        ng.links.new(dn.outputs["Image"], out.inputs[0])
        r = sc.render
        r.engine = "BLENDER_WORKBENCH"
        # The CPU compositor: the GPU one (a new scene's default in bpy 5.3.1; 5.0.1 made it CPU) needs
        # Blender's own GPU context, and where Blender has none (no EGL, no display) the render crashed the
        # process. OIDN runs on the CPU either way; the two gave the same pixels bit for bit (bpy 5.3.1, EGL).
        if "compositor_device" in r.bl_rna.properties:
            r.compositor_device = "CPU"
        r.resolution_x, r.resolution_y, r.resolution_percentage = W, H, 100
        r.image_settings.file_format = "OPEN_EXR"
        r.image_settings.color_depth = "32"
        r.image_settings.exr_codec = "ZIP"
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure, sc.view_settings.gamma = 0.0, 1.0
        r.filepath = path
        r.use_file_extension = False
        bpy.ops.render.render(write_still=True, scene=sc.name)
        if not os.path.exists(path):
            raise OIDNError("the compositor's render wrote no image")
        res = bpy.data.images.load(path, check_existing=False)
        made_images.append(res)
        if tuple(res.size) != (W, H):
            raise OIDNError(f"the compositor's image is {tuple(res.size)}, not {(W, H)}")
        px = np.empty(W * H * 4, np.float32)
        res.pixels.foreach_get(px)
        return px.reshape(H, W, 4)[..., :3].astype(np.float64)
    except OIDNError:
        raise
    except Exception as exc:  # the render refused (a build without the compositor, no writable temp folder)
        raise OIDNError(f"Blender's compositor could not denoise: {exc}") from exc
    finally:
        for im in made_images:
            bpy.data.images.remove(im)
        if sc is not None:
            bpy.data.scenes.remove(sc)
        if ng is not None:
            bpy.data.node_groups.remove(ng)
        if not had_result:  # the render's 'Render Result', where there was none before
            for im in [im for im in bpy.data.images if im.type == "RENDER_RESULT"]:
                bpy.data.images.remove(im)
        try:
            if os.path.exists(path):
                os.remove(path)
            os.rmdir(folder)
        except OSError:
            pass


def denoise_lightmaps(texel_discs, values, quality="HIGH"):
    """OIDN on each TexelDiscs' per-disc values (M, 3): the lightmap, its albedo and its normals in texel
    space, dilated across the islands' gaps before, read back at the covered texels only. One render per
    lightmap (OIDN's reach is wide: stacked in one image, a lit lightmap would bleed into a dark one beside it);
    a lightmap that is 0 everywhere (a closed dark room) stays 0 exactly. Returns the new per-disc values (M, 3),
    in the order given."""
    res = []
    for td, v in zip(texel_discs, values):
        v = np.maximum(np.asarray(v, dtype=np.float64), 0.0)
        if not (v > 0).any():
            res.append(v.copy())
            continue
        lab = td.island.reshape(td.height, td.width)
        ds = td.discs
        alb = ds.albedo if ds.albedo is not None else np.ones((len(ds), 3))
        out = run_compositor(dilate(td.image(v), lab, ramp=True), dilate(td.image(np.clip(alb, 0.0, 1.0)), lab),
                             dilate(td.image(ds.normals), lab), quality).reshape(-1, 3)
        idx = ds.element_to_disc
        got = np.zeros((len(ds), 3))
        got[idx[idx >= 0]] = out[idx >= 0]
        res.append(np.maximum(np.nan_to_num(got, nan=0.0, posinf=0.0, neginf=0.0), 0.0))
    return res
