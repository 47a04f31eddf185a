# SPDX-License-Identifier: GPL-3.0-or-later
"""The GL context's limits, read from the context, and what they allow.

Every buffer and texture the GPU backend makes is sized against a ``Limits``:
the compute mode pages its discs and rays so that no storage buffer passes
``max_ssbo_bytes`` and no dispatch passes ``max_work_groups``; the fragment
mode keeps its textures within ``max_texture_size`` and its outputs within the
draw buffers. A request that cannot be split to fit is a ``GPUUnavailable``
with the reason (the bake then finishes on the CPU backend, with a warning).

Overrides (for tests, and to try a smaller GPU's limits on a large one): a
dict of field names to values, given as the GPU option ``limits`` (through
``BakeSettings.gpu_options``) or in the environment variable
``DETP_GPU_LIMITS`` as ``name=value`` pairs separated by commas, e.g.
``DETP_GPU_LIMITS=max_ssbo_bytes=1048576,gl_version=330``. An override can
only lower a limit (a value above the context's is ignored), and
``gl_version`` below 430 takes compute shaders away: the backend then treats
the context as having only the GL version named.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace

from ..detp_addon.errors import DetpError

ENV = "DETP_GPU_LIMITS"


class LimitError(DetpError):
    """A malformed limits override."""


@dataclass(frozen=True)
class Limits:
    gl_version: int                # e.g. 450 for GL 4.5 (the context's version code)
    max_ssbo_bytes: int            # GL_MAX_SHADER_STORAGE_BLOCK_SIZE (0: no storage buffers)
    max_ssbo_bindings: int         # GL_MAX_SHADER_STORAGE_BUFFER_BINDINGS
    max_compute_ssbo_blocks: int   # GL_MAX_COMPUTE_SHADER_STORAGE_BLOCKS
    max_work_groups: int           # GL_MAX_COMPUTE_WORK_GROUP_COUNT along x
    max_local_size: int            # min(GL_MAX_COMPUTE_WORK_GROUP_SIZE x, ..._INVOCATIONS)
    max_texture_size: int          # GL_MAX_TEXTURE_SIZE
    max_viewport: int              # min of GL_MAX_VIEWPORT_DIMS and the framebuffer width / height
    max_draw_buffers: int          # min(GL_MAX_DRAW_BUFFERS, GL_MAX_COLOR_ATTACHMENTS)
    max_texture_units: int         # GL_MAX_TEXTURE_IMAGE_UNITS (fragment shader)
    max_vertex_texture_units: int  # GL_MAX_VERTEX_TEXTURE_IMAGE_UNITS

    @property
    def compute(self) -> bool:
        """Whether the compute mode can run: GL 4.3 compute shaders with storage buffers."""
        return not self.why_no_compute()

    def why_no_compute(self) -> str:
        """'' when the compute mode can run here, else the reason it cannot."""
        if self.gl_version < 430:
            return (f"the GL context is version {self.gl_version // 100}.{self.gl_version // 10 % 10}, "
                    "and compute shaders need GL 4.3")
        if self.max_ssbo_bytes <= 0 or self.max_compute_ssbo_blocks < 9 or self.max_ssbo_bindings < 11:
            return (f"the context's storage buffers are too few or too small (block size {self.max_ssbo_bytes} "
                    f"bytes, {self.max_compute_ssbo_blocks} compute blocks, {self.max_ssbo_bindings} bindings; "
                    "the compute mode needs 9 blocks on bindings 0-10)")
        if self.max_work_groups < 1 or self.max_local_size < 1:
            return "the context reports no compute work groups"
        return ""

    @property
    def glsl_version(self) -> str:
        """The GLSL version of the fragment mode's shaders on this context.

        GLSL 4.00 lets a loop index a sampler array; GLSL 3.30 takes the shaders' constant-index paths.
        """
        return "400 core" if self.gl_version >= 400 else "330 core"

    def lowered(self, overrides) -> "Limits":
        """These limits with ``overrides`` (a dict, or a 'name=value,...' string) applied; only lowers."""
        if not overrides:
            return self
        if isinstance(overrides, str):
            overrides = parse(overrides)
        names = {f.name for f in fields(self)}
        new = {}
        for k, v in dict(overrides).items():
            if k not in names:
                raise LimitError(f"unknown GPU limit {k!r}; known: {', '.join(sorted(names))}")
            try:
                v = int(v)
            except (TypeError, ValueError) as e:
                raise LimitError(f"GPU limit {k} must be an integer, not {v!r}") from e
            if v < 0:
                raise LimitError(f"GPU limit {k} must be >= 0, not {v}")
            new[k] = min(v, getattr(self, k))
        return replace(self, **new)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def parse(text: str) -> dict:
    """'name=value,name=value' -> dict (the DETP_GPU_LIMITS syntax)."""
    out = {}
    for part in text.replace(";", ",").split(","):
        part = part.strip()
        if not part:
            continue
        name, eq, value = part.partition("=")
        if not eq:
            raise LimitError(f"{ENV}: expected name=value, got {part!r}")
        out[name.strip()] = value.strip()
    return out


def _int(info, key, default=0, index=None):
    v = info.get(key, default)
    try:
        if isinstance(v, (tuple, list)):
            v = v[0 if index is None else index] if v else default
        return int(v)
    except (TypeError, ValueError):
        return int(default)


def read_limits(ctx, env=None) -> Limits:
    """The limits of the moderngl context ``ctx``, with the environment's overrides (``DETP_GPU_LIMITS``)."""
    info = ctx.info
    gl_version = int(getattr(ctx, "version_code", 0) or
                     (_int(info, "GL_MAJOR_VERSION") * 100 + _int(info, "GL_MINOR_VERSION") * 10))
    compute = gl_version >= 430
    wg = info.get("GL_MAX_COMPUTE_WORK_GROUP_SIZE", (0,)) if compute else (0,)
    vp = info.get("GL_MAX_VIEWPORT_DIMS", (0, 0)) or (0, 0)
    tex = _int(info, "GL_MAX_TEXTURE_SIZE", 2048)
    fb = [_int(info, k, tex) for k in ("GL_MAX_FRAMEBUFFER_WIDTH", "GL_MAX_FRAMEBUFFER_HEIGHT")]
    lim = Limits(
        gl_version=gl_version,
        max_ssbo_bytes=_int(info, "GL_MAX_SHADER_STORAGE_BLOCK_SIZE") if compute else 0,
        max_ssbo_bindings=_int(info, "GL_MAX_SHADER_STORAGE_BUFFER_BINDINGS") if compute else 0,
        max_compute_ssbo_blocks=_int(info, "GL_MAX_COMPUTE_SHADER_STORAGE_BLOCKS") if compute else 0,
        max_work_groups=_int(info, "GL_MAX_COMPUTE_WORK_GROUP_COUNT", 0, 0) if compute else 0,
        max_local_size=min(int(wg[0]) if wg else 0, _int(info, "GL_MAX_COMPUTE_WORK_GROUP_INVOCATIONS"))
        if compute else 0,
        max_texture_size=tex,
        max_viewport=min([int(x) for x in vp[:2]] + fb) if len(vp) >= 2 else tex,
        max_draw_buffers=min(_int(info, "GL_MAX_DRAW_BUFFERS", 8), _int(info, "GL_MAX_COLOR_ATTACHMENTS", 8)),
        max_texture_units=_int(info, "GL_MAX_TEXTURE_IMAGE_UNITS", 16),
        max_vertex_texture_units=_int(info, "GL_MAX_VERTEX_TEXTURE_IMAGE_UNITS", 16),
    )
    text = os.environ.get(ENV, "") if env is None else env
    return lim.lowered(text) if text else lim
