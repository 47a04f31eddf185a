# SPDX-License-Identifier: GPL-3.0-or-later
"""The DETP engine: scene arrays in, estimates out. No bpy here."""
