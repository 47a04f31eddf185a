# SPDX-License-Identifier: GPL-3.0-or-later
"""Writing bake results into Blender data, all or nothing.

``ColorAttributeWriter`` stages every object's values first; ``commit`` then
writes them, and if anything fails on the way it restores what it changed
(removing attributes it created, putting back old values and the active
colour), so a failed bake leaves the file as it was.
"""
from __future__ import annotations

import numpy as np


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
                state = {"mesh": mesh, "active": ca.active_color_name, "render": ca.render_color_index,
                         "old": None}
                if old is not None:
                    n = len(old.data)
                    buf = np.empty(n * 4, dtype=np.float32)
                    old.data.foreach_get("color", buf)
                    state["old"] = (old.domain, old.data_type, buf)
                    ca.remove(old)
                undo.append(state)
                attr = ca.new(self.name, "FLOAT_COLOR", domain)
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
            new = ca.get(self.name)
            if new is not None:
                ca.remove(new)
            if st["old"] is not None:
                domain, dtype, buf = st["old"]
                a = ca.new(self.name, dtype, domain)
                a.data.foreach_set("color", buf)
            if st["active"] and ca.get(st["active"]) is not None:
                ca.active_color = ca[st["active"]]
            if 0 <= st["render"] < len(ca):
                ca.render_color_index = st["render"]
