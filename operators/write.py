# SPDX-License-Identifier: GPL-3.0-or-later
"""Writing bake results into Blender data, all or nothing.

``ColorAttributeWriter`` stages every object's values first; ``commit`` then
writes them, and if anything fails on the way it restores what it changed
(removing attributes it created, putting back old values and the active
colour), so a failed bake leaves the file as it was.
"""
from __future__ import annotations

import numpy as np

from ..detp_addon.errors import OutputError


def openexr_module():
    """The OpenEXR module the lightmaps are written with, or an OutputError saying it cannot be loaded (asked
    before a lightmap bake, so a bake is never done only to fail at its writing)."""
    try:
        import OpenEXR
    except ImportError as exc:
        raise OutputError(f"OpenEXR, which writes the lightmaps' .exr files (the OpenEXR package this extension "
                          f"bundles), could not be loaded here ({type(exc).__name__}: {exc}). Reinstall the "
                          f"extension from its zip for this Blender, or bake colour attributes") from exc
    return OpenEXR


def _rgba(values):
    v = np.asarray(values, dtype=np.float32)
    out = np.ones((len(v), 4), dtype=np.float32)
    out[:, :3] = np.nan_to_num(v[:, :3], nan=0.0, posinf=0.0, neginf=0.0)
    return out


class ColorAttributeWriter:
    def __init__(self, name: str):
        if not name or not name.strip():
            raise ValueError("the attribute name is empty")
        if name.startswith(".") or name in ("position", "sharp_face", "material_index"):
            raise ValueError(f"'{name}' is reserved by Blender; choose another attribute name")
        self.name = name
        self.staged = []
        self.written = {}  # mesh name -> the attribute's name: Blender gives '<name>.001' where it is taken

    def stage(self, mesh, domain, element_values):
        n = len(mesh.vertices) if domain == "POINT" else len(mesh.loops)
        if len(element_values) != n:
            raise ValueError(f"{mesh.name}: {len(element_values)} values for {n} {domain.lower()} elements")
        self.staged.append((mesh, domain, _rgba(element_values)))

    def commit(self):
        self._undo = undo = []
        try:
            for mesh, domain, rgba in self.staged:
                ca = mesh.color_attributes
                old = ca.get(self.name)
                # The render colour by name: removing and re-adding an attribute moves it to the end of the
                # list, so its old index would name another attribute after a rollback.
                ri = ca.render_color_index
                state = {"mesh": mesh, "active": ca.active_color_name,
                         "render": ca[ri].name if 0 <= ri < len(ca) else None, "old": None}
                if old is not None:
                    n = len(old.data)
                    buf = np.empty(n * 4, dtype=np.float32)
                    old.data.foreach_get("color", buf)
                    state["old"] = (old.domain, old.data_type, buf)
                    ca.remove(old)
                undo.append(state)
                attr = ca.new(self.name, "FLOAT_COLOR", domain)
                state["name"] = attr.name  # (not self.name where a non-colour attribute has that name)
                self.written[mesh.name] = attr.name
                attr.data.foreach_set("color", rgba.ravel())
                ca.active_color = attr
                ca.render_color_index = list(ca).index(attr)
                mesh.update()
        except Exception:
            self._rollback(undo)
            raise

    def rollback(self):
        """Undo a commit that succeeded (when a later writer of the same bake fails)."""
        self._rollback(getattr(self, "_undo", []))

    def _rollback(self, undo):
        for st in reversed(undo):
            ca = st["mesh"].color_attributes
            new = ca.get(st.get("name", self.name))
            if new is not None:
                ca.remove(new)
            if st["old"] is not None:
                domain, dtype, buf = st["old"]
                a = ca.new(self.name, dtype, domain)
                a.data.foreach_set("color", buf)
            if st["active"] and ca.get(st["active"]) is not None:
                ca.active_color = ca[st["active"]]
            if st["render"] is not None and ca.get(st["render"]) is not None:
                ca.render_color_index = list(ca).index(ca[st["render"]])


def _resize(img, w, h):
    """Resize an image's pixels; a generated image also gets that generated size (it is regenerated at it)."""
    if img.source == "GENERATED" and (img.generated_width, img.generated_height) != (w, h):
        img.generated_width, img.generated_height = w, h
    if tuple(img.size) != (w, h):
        img.scale(w, h)


class LightmapWriter:
    """Float images and OpenEXR files of baked lightmaps, all or nothing.

    ``stage`` keeps (object name, image name, pixels, EXR path, header). ``commit`` first writes every EXR to a
    temporary name in its folder, then fills the Blender images (creating them, or updating a float image of
    the same name in place), then moves the EXRs into place with ``os.replace``. If anything fails, the images
    it created are removed, updated ones get their old pixels back, temporary files are deleted and EXRs it
    had already replaced are put back, so a failed bake leaves the file and the folder as they were.
    Pixels are (H, W, 3) float with row 0 at the *bottom* (Blender's order); the EXR's first scanline is the
    top of the image.
    """

    def __init__(self):
        self.staged = []
        self.created_images = []

    def stage(self, image_name, pixels, path, header):
        px = np.array(pixels, dtype=np.float32)  # (a copy: cleaned in place, one float32 image, not two)
        if px.ndim != 3 or px.shape[2] != 3:
            raise ValueError(f"{image_name}: pixels must be (H, W, 3), got {px.shape}")
        np.nan_to_num(px, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        self.staged.append((image_name, px, path, dict(header)))

    @staticmethod
    def write_exr(path, pixels_bottom_up, header):
        OpenEXR = openexr_module()

        h = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **header}
        top_down = np.ascontiguousarray(pixels_bottom_up[::-1], dtype=np.float32)
        OpenEXR.File(h, {"RGB": top_down}).write(path)

    def commit(self):
        import os
        import tempfile

        import bpy

        temps, images, moved = [], [], []
        try:
            for name, px, path, header in self.staged:
                folder = os.path.dirname(path)
                os.makedirs(folder, exist_ok=True)
                fd, tmp = tempfile.mkstemp(prefix=".detp_", suffix=".exr.tmp", dir=folder)
                os.close(fd)
                temps.append(tmp)
                self.write_exr(tmp, px, header)
            for (name, px, path, header) in self.staged:
                H, W = px.shape[:2]
                rgba = np.ones((H, W, 4), dtype=np.float32)
                rgba[..., :3] = px
                img = bpy.data.images.get(name)
                # A float image of that name from an earlier bake (generated, or packed by this writer) is
                # updated in place, so materials using it see the new bake; anything else gets a new image.
                if (img is not None and img.is_float and img.channels == 4
                        and (img.source == "GENERATED" or img.packed_file is not None)):
                    old = np.empty(len(img.pixels), dtype=np.float32)
                    img.pixels.foreach_get(old)
                    images.append(("updated", img, (tuple(img.size), old, img.colorspace_settings.name,
                                                    img.packed_file is not None)))
                    # The colour space first: setting it reloads the buffer (a generated image at its
                    # generated size, a packed one from its packed file), which would undo a scale.
                    img.colorspace_settings.name = "Non-Color"
                    _resize(img, W, H)
                else:
                    img = bpy.data.images.new(name, W, H, alpha=False, float_buffer=True)
                    images.append(("created", img, None))
                    img.colorspace_settings.name = "Non-Color"
                img.pixels.foreach_set(rgba.ravel())
                img.update()
                self.created_images.append(img.name)
            for tmp, (name, px, path, header) in zip(temps, self.staged):
                backup = None
                if os.path.exists(path):
                    fd, backup = tempfile.mkstemp(prefix=".detp_", suffix=".exr.bak", dir=os.path.dirname(path))
                    os.close(fd)
                    try:
                        os.replace(path, backup)
                    except BaseException:  # (a folder in the way): the empty backup file goes too
                        os.remove(backup)
                        raise
                moved.append((path, backup))
                os.replace(tmp, path)
            for _path, backup in moved:
                if backup is not None:
                    os.remove(backup)
            # Pack the pixels into the .blend, so the images survive a save and reload (Blender packs float
            # images as OpenEXR); the EXR files beside it are the lightmaps for other tools.
            # A fake user keeps an image no material uses yet in the saved file.
            for _kind, img, _old in images:
                img.pack()
                img.use_fake_user = True
        except Exception:
            for path, backup in reversed(moved):
                if backup is not None:
                    os.replace(backup, path)
                elif os.path.exists(path):
                    os.remove(path)
            for kind, img, old in reversed(images):
                if kind == "created":
                    bpy.data.images.remove(img)
                else:
                    size, buf, cs, packed = old
                    img.colorspace_settings.name = cs  # first: it reloads the buffer (see above)
                    _resize(img, *size)
                    img.pixels.foreach_set(buf)
                    if packed:
                        img.pack()
            for tmp in temps:
                if os.path.exists(tmp):
                    os.remove(tmp)
            self.created_images = []
            raise
