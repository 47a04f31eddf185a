# SPDX-License-Identifier: GPL-3.0-or-later
"""Everything that touches bpy: extraction, settings, operators, writers, UI."""

from . import bake_op, properties

_modules = (properties, bake_op)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
