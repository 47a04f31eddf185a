# SPDX-License-Identifier: GPL-3.0-or-later
"""DETP Bake: irradiance bakes by density estimation on the tangent plane.

This file only registers and unregisters the Blender classes. The engine lives
in ``detp_addon`` (no bpy), the moderngl backend in ``gpu`` and everything that
touches Blender in ``operators``.
"""


def register():
    from . import operators

    operators.register()


def unregister():
    from . import operators

    operators.unregister()
