# SPDX-License-Identifier: GPL-3.0-or-later
"""The moderngl backend of the DETP estimator (shaders in ``shaders/*.glsl``)."""
