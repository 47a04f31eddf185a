# SPDX-License-Identifier: GPL-3.0-or-later
"""Everything that touches bpy: extraction, settings, operators, writers, UI."""

from . import bake_op, panel, preferences, properties

_modules = (preferences, properties, bake_op, panel)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
