# SPDX-License-Identifier: GPL-3.0-or-later
"""The project's one error base: a ``DetpError`` is a user error, anything else is a bug.

A DetpError is raised for input the bake cannot take (a scene, a selection, settings, a file it cannot write)
and its message is the reason, written for the user: the operator, the modal bake, the worker process and
the command line report it as "Bake failed: <reason>". Any other exception is a programming error: its
traceback goes to the console (or the log) and the user is told that an internal error happened, not
handed its message as if it were a reason.

The classes live where they are raised (scene.SceneError, discs.DiscError, estimate.EstimatorError,
textures.TextureError, operators.extract.ExtractError, gpu.limits.LimitError); the two without a module of
their own are here. None of them is a ValueError: ``except ValueError`` catches numpy's and Python's own.
"""
from __future__ import annotations

__all__ = ["DetpError", "SettingsError", "OutputError", "CorruptInputError", "INTERNAL_ERROR", "internal_error_message"]


class DetpError(Exception):
    """A user error; its message is the reason."""


class SettingsError(DetpError):
    """Bake settings out of range (BakeSettings.validate)."""


class OutputError(DetpError):
    """The result cannot be written (a file or folder in the way, no permission, a reserved name)."""


class CorruptInputError(DetpError):
    """What was read from the .blend is inconsistent (indices out of range, non-finite coordinates): the file
    is unreadable or corrupt. The command line exits 2 for it, as for a file Blender cannot open."""


# What the user sees for a bug (the exception's type and message follow, then where the traceback is).
INTERNAL_ERROR = "Internal error in the bake"


def internal_error_message(exc: BaseException, where: str = "the console") -> str:
    """The one line a user gets for a programming error ``exc``; its traceback is in ``where``."""
    return f"{INTERNAL_ERROR} ({type(exc).__name__}: {exc}); the traceback is in {where}; nothing was written"
