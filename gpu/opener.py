# SPDX-License-Identifier: GPL-3.0-or-later
"""The one place a GL context is opened: for the bake, the preview and "Check GPU".

glcontext, moderngl's context library, has one loader per window system, and its wheels carry
only their own platform's: the Linux wheel ``egl`` and ``x11`` (GLX), the Windows wheel ``wgl``,
the macOS wheel ``darwin`` (CGL). So the routes are tried per platform (``ROUTES``):

- Linux: EGL first (headless, no display needed; Mesa's llvmpipe without a GPU), then GLX where
  a display is set (``DISPLAY``): an X server's driver, or Xvfb's Mesa;
- Windows: WGL;
- macOS: CGL. macOS stops at GL 4.1 core, so a bake there gets GPUContext's 3.3 core context and
  the fragment mode (no compute shaders below 4.3).

``DETP_GL_CONTEXT`` (a comma-separated list of route names) replaces the platform's list, to force
one route or to test the chain. ``open_context`` returns an ``Opened`` record: the context, the route
that made it and why that one (the routes that failed before it, with their reasons). A failure of
every route raises ``NoContext`` naming each route and its reason.
"""
from __future__ import annotations

import os
import platform
import sys
from dataclasses import dataclass
from typing import Callable

__all__ = ["ROUTES", "GLCONTEXT_MODULE", "LABEL", "Opened", "NoContext", "system_name", "routes_for",
           "open_context"]

# What each platform tries, in order (the route names are this project's; GLCONTEXT_MODULE names the
# glcontext loader each one needs).
ROUTES = {"linux": ("egl", "glx"), "windows": ("wgl",), "darwin": ("cgl",)}
GLCONTEXT_MODULE = {"egl": "egl", "glx": "x11", "wgl": "wgl", "cgl": "darwin"}
LABEL = {"egl": "EGL", "glx": "GLX", "wgl": "WGL", "cgl": "CGL"}
ENV_ROUTES = "DETP_GL_CONTEXT"


class NoContext(RuntimeError):
    """No route gave a GL context of the version asked; the message names each route's reason."""


@dataclass(frozen=True)
class Opened:
    """A GL context and how it was made: ``route`` (a ROUTES name) and ``why`` (one line)."""

    ctx: object
    route: str
    require: int
    why: str

    @property
    def label(self) -> str:
        return LABEL.get(self.route, self.route)


def system_name(system: str | None = None) -> str:
    """'linux', 'windows' or 'darwin' for ``platform.system()`` (or ``system``); other Unixes count as Linux."""
    s = (system or platform.system()).lower()
    for known in ("windows", "darwin", "linux"):
        if s.startswith(known):
            return known
    return "linux"


def routes_for(system: str | None = None, env=None, names=None) -> tuple[tuple[str, str], ...]:
    """The routes to try, in order, each with '' or the reason it is passed over (an unknown name, GLX
    without a display): ``names``, else ``DETP_GL_CONTEXT``'s, else the platform's."""
    env = os.environ if env is None else env
    if not names:
        forced = [r.strip().lower() for r in env.get(ENV_ROUTES, "").split(",") if r.strip()]
        names = tuple(forced) if forced else ROUTES[system_name(system)]
    out = []
    for name in names:
        skip = ""
        if name not in GLCONTEXT_MODULE:
            skip = f"unknown route {name!r} (known: {', '.join(GLCONTEXT_MODULE)})"
        elif name == "glx" and not env.get("DISPLAY"):
            skip = "no DISPLAY set"
        out.append((name, skip))
    return tuple(out)


def _moderngl_create(route: str, require: int):
    """A standalone moderngl context through ``route``: EGL by name, the others as glcontext's platform
    default (x11 on Linux, wgl on Windows, darwin on macOS), each checked to be the one asked for."""
    import moderngl

    if route == "egl":
        return moderngl.create_standalone_context(backend="egl", require=require)
    want = {"glx": "linux", "wgl": "windows", "cgl": "darwin"}[route]
    if system_name() != want:
        raise RuntimeError(f"{LABEL[route]} is for {want}, this is {system_name()}")
    return moderngl.create_standalone_context(require=require)


def open_context(require: int = 330, *, routes=None, system: str | None = None, env=None,
                 create: Callable[[str, int], object] | None = None) -> Opened:
    """The first context of GL >= ``require`` (430: 4.3) that the platform's routes give.

    ``routes``: names to try instead of the platform's (a GPUContext asked for one backend); ``create``
    (route, require) -> context replaces moderngl's (the tests' stand-in for a missing loader).
    """
    create = create or _moderngl_create
    failed = []
    for route, skip in routes_for(system, env, routes):
        if skip:
            failed.append(f"{LABEL.get(route, route)}: {skip}")
            continue
        try:
            ctx = create(route, int(require))
        except Exception as exc:  # a missing loader (ImportError), no driver, no display, too old a GL
            failed.append(f"{LABEL[route]}: {type(exc).__name__}: {exc}".rstrip())
            continue
        why = f"{LABEL[route]} on {system_name(system)}"
        if route == "glx":
            why += f" (DISPLAY={(env if env is not None else os.environ).get('DISPLAY')})"
        if failed:
            why += " after " + "; ".join(failed)
        return Opened(ctx, route, int(require), why)
    raise NoContext(f"no GL >= {require / 100:.1f} context: " + ("; ".join(failed) or "no route to try")
                    + f" [{sys.platform}]")
