# SPDX-License-Identifier: GPL-3.0-or-later
"""Offscreen preview of a baked scene with a project-owned moderngl context (no bpy).

``render`` rasterises world-space triangles with per-vertex linear colours
(radiance: albedo x E/pi for a diffuse surface) through a 4x4 world-to-clip
matrix into an offscreen framebuffer with a depth test, tone-maps (exposure,
Reinhard, sRGB; see ``shaders/preview.frag.glsl``) and returns 8-bit RGB, top
row first. It renders at ``supersample`` x the size and box-filters down, for
smooth edges. ``write_png`` writes such an array with the standard library.
"""
from __future__ import annotations

import os
import struct
import zlib

import numpy as np

SHADER_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "shaders")


class PreviewUnavailable(RuntimeError):
    """No OpenGL context could be made; the message says why."""


def _shader(name):
    with open(os.path.join(SHADER_DIR, name), encoding="utf-8") as f:
        return f.read()


def create_context():
    """A GL 3.3 context from the bake's opener (``opener.open_context``): EGL or GLX, WGL, CGL."""
    from .opener import NoContext, open_context

    try:
        return open_context(330).ctx
    except NoContext as exc:  # no loader, no driver, no display
        raise PreviewUnavailable(str(exc)) from exc
    except Exception as exc:  # moderngl itself cannot be imported
        raise PreviewUnavailable(f"no OpenGL 3.3 context ({type(exc).__name__}: {exc})") from exc


def auto_exposure(colors, key=0.8):
    """Exposure that maps the mean luminance of ``colors`` to ``key`` before tone mapping."""
    c = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
    lum = c @ np.array([0.2126, 0.7152, 0.0722])
    lum = lum[np.isfinite(lum) & (lum > 0)]
    return key / float(lum.mean()) if lum.size else 1.0


def render(positions, colors, mvp, width=640, height=480, *, exposure=None, background=(0.0, 0.0, 0.0),
           supersample=2, ctx=None):
    """positions (N, 3) world corners of N/3 triangles, colors (N, 3) linear, mvp (4, 4) row-major math.

    Returns (height, width, 3) uint8, row 0 at the top.
    """
    pos = np.ascontiguousarray(np.asarray(positions, dtype=np.float32).reshape(-1, 3))
    col = np.ascontiguousarray(np.nan_to_num(np.asarray(colors, dtype=np.float32).reshape(-1, 3)))
    if len(pos) != len(col) or len(pos) % 3:
        raise ValueError("positions and colors need 3 rows per triangle each")
    M = np.asarray(mvp, dtype=np.float64).reshape(4, 4)
    exposure = auto_exposure(col) if exposure is None else float(exposure)
    own = ctx is None
    ctx = ctx or create_context()
    W, H = int(width) * supersample, int(height) * supersample
    # The framebuffer within the context's limits (read from it), else a reason, not a GL error.
    info = ctx.info
    most = min([int(info.get("GL_MAX_RENDERBUFFER_SIZE", 4096))]
               + [int(x) for x in (info.get("GL_MAX_VIEWPORT_DIMS") or (4096, 4096))[:2]])
    if W < 1 or H < 1 or max(W, H) > most:
        if own:
            ctx.release()
        raise PreviewUnavailable(f"a {W} x {H} preview framebuffer ({width} x {height} at {supersample}x "
                                 f"supersampling) is past this context's limit of {most} texels a side")
    objs = []
    try:
        prog = ctx.program(vertex_shader=_shader("preview.vert.glsl"), fragment_shader=_shader("preview.frag.glsl"))
        objs.append(prog)
        prog["u_mvp"].write(M.T.astype("f4").tobytes())  # GL wants column-major
        prog["u_exposure"].value = exposure
        vbo_p = ctx.buffer(pos.tobytes())
        vbo_c = ctx.buffer(col.tobytes())
        objs += [vbo_p, vbo_c]
        vao = ctx.vertex_array(prog, [(vbo_p, "3f", "in_position"), (vbo_c, "3f", "in_color")])
        objs.append(vao)
        color_rb = ctx.renderbuffer((W, H), components=4)
        depth_rb = ctx.depth_renderbuffer((W, H))
        fbo = ctx.framebuffer(color_attachments=[color_rb], depth_attachment=depth_rb)
        objs += [color_rb, depth_rb, fbo]
        fbo.use()
        ctx.viewport = (0, 0, W, H)
        import moderngl

        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        fbo.clear(*background, 1.0, depth=1.0)
        if len(pos):
            vao.render(moderngl.TRIANGLES)
        raw = np.frombuffer(fbo.read(components=3, alignment=1), dtype=np.uint8).reshape(H, W, 3)
    finally:
        for o in reversed(objs):
            o.release()
        if own:
            ctx.release()
    img = raw[::-1].astype(np.float64)  # GL's first row is the bottom
    if supersample > 1:
        img = img.reshape(int(height), supersample, int(width), supersample, 3).mean(axis=(1, 3))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def write_png(path, rgb):
    """Write (H, W, 3) uint8 as an 8-bit RGB PNG (zlib + struct, no third-party package)."""
    a = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))
    h, w = a.shape[:2]
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))  # filter type 0 per scanline

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(png)
