# SPDX-License-Identifier: GPL-3.0-or-later
"""A guarded, cached standalone moderngl context and the shader loader.

``GPUContext.get()`` returns one context per process (and per backend/require
pair), opened by ``opener.open_context`` (EGL or GLX on Linux, WGL on Windows,
CGL on macOS); creation failures become ``GPUUnavailable`` with the reason,
never a raw moderngl/glcontext exception. Shaders are read from ``shaders/*.glsl`` next to
this file, so they are found whatever name the package is installed under.
"""
from __future__ import annotations

import os
import threading

from .limits import LimitError, read_limits
from .opener import NoContext, open_context

SHADER_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "shaders")


class GPUUnavailable(RuntimeError):
    """No usable GL context or GPU backend; the reason is the message."""


INCLUDE = "// @include "


def _read_shader(name: str) -> str:
    path = os.path.join(SHADER_DIR, name)
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except OSError as e:
        raise GPUUnavailable(f"shader {name} not found at {path}: {e}") from e


def shader_source(name: str, defines: dict | None = None, version: str | None = None) -> str:
    """Source of ``shaders/<name>``, with ``#define`` lines inserted after the version line.

    ``version`` ("400 core", say) replaces the file's own version where that is "330 core": the
    fragment mode's shaders are GLSL 3.30 and are compiled as 4.00 where the context has it (see
    ``Limits.glsl_version``). A line ``// @include other.glsl`` is replaced by that file (a header
    without a version line).
    """
    src = _read_shader(name)
    head, _, rest = src.partition("\n")
    if version and head.split()[1:] == ["330", "core"]:
        head = f"{head.split()[0]} {version}"
    lines = rest.split("\n")
    for i, line in enumerate(lines):
        if line.startswith(INCLUDE):
            lines[i] = _read_shader(line[len(INCLUDE):].strip()).rstrip("\n")
    rest = "\n".join(lines)
    defs = "".join(f"#define {k} {v}\n" for k, v in (defines or {}).items())
    return head + "\n" + defs + rest


class GPUContext:
    """Owns a standalone GL context, its limits (``limits.Limits``) and the programs compiled on it."""

    _cache: dict = {}
    _lock = threading.Lock()

    def __init__(self, backend: str | None = None, require: int = 430):
        """``backend`` None: the platform's routes in order (``opener.ROUTES``); a route name ('egl',
        'glx', 'wgl', 'cgl'): that one alone."""
        try:
            import moderngl
        except Exception as e:  # ImportError, or a broken binary wheel
            raise GPUUnavailable(f"moderngl cannot be imported: {e}") from e
        try:
            opened = open_context(require, routes=(backend,) if backend else None)
        except NoContext as e:
            raise GPUUnavailable(str(e)) from e
        self.ctx, self.route, self.context_why = opened.ctx, opened.route, opened.why
        self.context_label = opened.label
        self.moderngl = moderngl
        # Reading the new context's strings and limits can fail too (a driver that answers a query with an
        # error, a malformed DETP_GPU_LIMITS): the context is released and the reason kept.
        try:
            self.renderer = str(self.ctx.info.get("GL_RENDERER", "unknown"))
            self.gl_version = str(self.ctx.info.get("GL_VERSION", "unknown"))
            self.extensions = set(self.ctx.extensions)
            self.limits = read_limits(self.ctx)
        except Exception as e:
            try:
                self.ctx.release()
            except Exception:
                pass
            why = str(e) if isinstance(e, LimitError) else f"{type(e).__name__}: {e}"
            raise GPUUnavailable(f"the {opened.label} GL context was made but cannot be queried: {why}") from e
        self._programs: dict = {}

    @classmethod
    def get(cls, backend: str | None = None, require: int | None = None) -> "GPUContext":
        """The process-wide context for (backend, require), created on first use.

        ``require`` None: GL 4.3 (compute) if the platform gives it, else GL 3.3 core (macOS stops at 4.1;
        the fragment mode runs there). The first failure's reason is kept in the second's message, unless
        it is the same reason.
        """
        if require is not None:
            return cls._get(backend, int(require))
        try:
            return cls._get(backend, 430)
        except GPUUnavailable as e430:
            try:
                return cls._get(backend, 330)
            except GPUUnavailable as e330:
                # (one reason once where both asks failed alike: moderngl not importable, no display)
                raise GPUUnavailable(str(e330) if str(e330) == str(e430) else f"{e330} (and {e430})") from e330

    @classmethod
    def _get(cls, backend, require):
        key = (backend, require)
        with cls._lock:
            inst = cls._cache.get(key)
            if inst is None:
                inst = cls(backend, require)
                cls._cache[key] = inst
            return inst

    @classmethod
    def release_all(cls):
        with cls._lock:
            for inst in cls._cache.values():
                try:
                    inst.ctx.release()
                except Exception:
                    pass
            cls._cache.clear()

    def info(self) -> dict:
        return {"renderer": self.renderer, "gl_version": self.gl_version, "context": self.context_label,
                "context_why": self.context_why}

    def _compile(self, key, build):
        prog = self._programs.get(key)
        if prog is None:
            try:
                prog = build()
            except Exception as e:
                raise GPUUnavailable(f"shader {key[0]} failed to compile on {self.renderer}: {e}") from e
            self._programs[key] = prog
        return prog

    def compute(self, name: str, **defines):
        key = (name, tuple(sorted(defines.items())))
        return self._compile(key, lambda: self.ctx.compute_shader(shader_source(name, defines)))

    def program(self, vert: str, frag: str | None = None, version: str | None = None, **defines):
        """A vertex (+ fragment) program; ``version`` ("400 core") replaces the files' GLSL 3.30 version lines."""
        key = (vert, frag, version, tuple(sorted(defines.items())))

        def build():
            kw = {"vertex_shader": shader_source(vert, defines, version)}
            if frag:
                kw["fragment_shader"] = shader_source(frag, defines, version)
            return self.ctx.program(**kw)

        return self._compile(key, build)
