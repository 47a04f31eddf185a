# SPDX-License-Identifier: GPL-3.0-or-later
"""The fragment mode's programs, and uniform setting that fails on a name the shader does not declare.

A GLSL compiler drops the uniforms a variant does not use (``box_lo`` of the
disc-child test, ``disc_clip`` without ``CLIP``, ``ray_list`` with
``LOCAL_ENERGY``): the program then has no such member, and setting it must be
a no-op. A misspelt name has no member either. The two are told apart by the
source: ``declared_uniforms`` runs the preprocessor's conditionals on the text
the program was compiled from (``context.shader_source``, defines and version
line included) and lists the uniforms declared in the branches taken.
``Program.set`` then

- sets a uniform the program has;
- skips one the source declares in this variant but the compiler dropped;
- raises ``UniformError`` (with the program's name and the uniform's) for any
  other name: a misspelling, or a uniform of another variant (``ray_o`` on the
  gather compiled without ``WITH_RAYS``).

Building a program also checks the other way round: every uniform the program
has must be one the parser found, so a declaration the parser misses fails
there, not as a silently skipped ``set``.
"""
from __future__ import annotations

import ast
import functools
import operator
import re

from ..context import shader_source


class UniformError(LookupError):
    """A uniform set on a program whose source does not declare it (in the variant compiled): a bug."""


class ShaderParseError(ValueError):
    """A preprocessor line ``declared_uniforms`` cannot follow."""


_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)
_DIRECTIVE = re.compile(r"^\s*#\s*(\w+)\s*(.*?)\s*$")
_UNIFORM = re.compile(r"^\s*(?:layout\s*\([^)]*\)\s*)?uniform\s+(?:(?:highp|mediump|lowp)\s+)?(\w+)\s+([^;{]+);")
_IDENT = re.compile(r"\b[A-Za-z_]\w*\b")
_DEFINED = re.compile(r"\bdefined\s*(?:\(\s*(\w+)\s*\)|(\w+))")

_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Mod: operator.mod,
           ast.FloorDiv: operator.floordiv, ast.LShift: operator.lshift, ast.RShift: operator.rshift,
           ast.BitAnd: operator.and_, ast.BitOr: operator.or_, ast.BitXor: operator.xor}
_CMPOPS = {ast.Eq: operator.eq, ast.NotEq: operator.ne, ast.Lt: operator.lt, ast.LtE: operator.le,
           ast.Gt: operator.gt, ast.GtE: operator.ge}


def _eval(node):
    if isinstance(node, ast.Expression):
        return _eval(node.body)
    if isinstance(node, ast.Constant) and isinstance(node.value, int):
        return int(node.value)
    if isinstance(node, ast.BoolOp):
        vals = [_eval(v) for v in node.values]
        return int(all(vals) if isinstance(node.op, ast.And) else any(vals))
    if isinstance(node, ast.UnaryOp):
        v = _eval(node.operand)
        if isinstance(node.op, ast.Not):
            return int(not v)
        if isinstance(node.op, ast.USub):
            return -v
        if isinstance(node.op, ast.UAdd):
            return v
        if isinstance(node.op, ast.Invert):
            return ~v
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return _BINOPS[type(node.op)](_eval(node.left), _eval(node.right))
    if isinstance(node, ast.Compare):
        left = _eval(node.left)
        for op, right in zip(node.ops, node.comparators):
            r = _eval(right)
            if type(op) not in _CMPOPS or not _CMPOPS[type(op)](left, r):
                return 0
            left = r
        return 1
    raise ShaderParseError(f"unsupported {type(node).__name__}")


def _condition(expr, defines):
    """Value of a ``#if`` / ``#elif`` expression: integers, defines (undefined ones are 0), ``defined``,
    ``! && || == != < <= > >= + - * / % << >> & | ^ ~``."""
    text = _DEFINED.sub(lambda m: "1" if (m.group(1) or m.group(2)) in defines else "0", expr)
    for _ in range(16):  # defines naming other defines
        new = _IDENT.sub(lambda m: str(defines.get(m.group(0)) or "0") if m.group(0) not in ("and", "or", "not")
                         else m.group(0), text)
        if new == text:
            break
        text = new
    text = (text.replace("&&", " and ").replace("||", " or ").replace("/", "//")
            .replace("!=", "\0").replace("!", " not ").replace("\0", "!="))
    text = re.sub(r"\b(\d+)[uU]\b", r"\1", text)
    try:
        return _eval(ast.parse(text.strip(), mode="eval"))
    except (SyntaxError, ShaderParseError, ZeroDivisionError) as e:
        raise ShaderParseError(f"cannot evaluate #if {expr!r} ({e})") from e


def declared_uniforms(source: str) -> frozenset:
    """The uniform names ``source`` declares in the branches its preprocessor takes.

    Follows ``#version`` (``__VERSION__``), object-like ``#define`` / ``#undef``, and ``#if``, ``#ifdef``,
    ``#ifndef``, ``#elif``, ``#else``, ``#endif``; other directives are ignored. Raises
    ``ShaderParseError`` for an unbalanced conditional or an expression it cannot evaluate.
    """
    defines: dict = {}
    # One frame per open conditional: [this branch taken, some branch of it taken, the enclosing is active].
    stack: list = []
    names = set()
    active = True
    for line in _COMMENT.sub("", source).split("\n"):
        m = _DIRECTIVE.match(line)
        if m:
            what, rest = m.group(1), m.group(2)
            if what in ("if", "ifdef", "ifndef"):
                if what == "if":
                    take = active and bool(_condition(rest, defines))
                else:
                    take = active and ((rest.split()[0] in defines) == (what == "ifdef"))
                stack.append([take, take, active])
            elif what in ("elif", "else", "endif"):
                if not stack:
                    raise ShaderParseError(f"#{what} without #if")
                frame = stack[-1]
                if what == "endif":
                    stack.pop()
                else:
                    take = frame[2] and not frame[1] and (what == "else" or bool(_condition(rest, defines)))
                    frame[0] = take
                    frame[1] = frame[1] or take
            elif active and what == "version":
                defines["__VERSION__"] = rest.split()[0]
            elif active and what == "define":
                dm = re.match(r"(\w+)(\(?)\s*(.*)", rest)
                if dm:  # a function-like macro is only ``defined`` (None: not substituted)
                    defines[dm.group(1)] = None if dm.group(2) else (dm.group(3) or "1")
            elif active and what == "undef":
                defines.pop(rest.split()[0], None)
            active = all(f[0] for f in stack)
            continue
        if active:
            u = _UNIFORM.match(line)
            if u:
                for decl in u.group(2).split(","):
                    names.add(re.match(r"\s*(\w+)", decl).group(1))
    if stack:
        raise ShaderParseError(f"{len(stack)} #if without #endif")
    return frozenset(names)


@functools.lru_cache(maxsize=256)
def _declared(vert, frag, version, defines):
    d = dict(defines)
    out = declared_uniforms(shader_source(vert, d, version))
    if frag:
        out |= declared_uniforms(shader_source(frag, d, version))
    return out


class Program:
    """A compiled program, its checked uniforms and its (buffer-less) vertex array."""

    def __init__(self, gc, name, vert, frag, version, **defines):
        self.name = name
        self.prog = gc.program(vert, frag, version=version, **defines)
        self.declared = _declared(vert, frag, version, tuple(sorted(defines.items())))
        uniform = gc.moderngl.Uniform
        self.active = {k: self.prog[k] for k in self.prog if isinstance(self.prog[k], uniform)}
        missed = sorted(set(self.active) - self.declared)
        if missed:
            raise ShaderParseError(f"program {name} ({vert}, {frag}) has uniforms {missed} that "
                                   "declared_uniforms did not find in its source")
        self._vao = None
        self._ctx = gc.ctx

    def set(self, name, value):
        u = self.active.get(name)
        if u is not None:
            u.value = value
        elif name not in self.declared:
            raise UniformError(f"program {self.name} has no uniform {name!r} (declared in its source for this "
                               f"variant: {', '.join(sorted(self.declared))})")

    def set_all(self, values):
        for k, v in values.items():
            self.set(k, v)

    def samplers(self, name, unit, texs):
        """Bind ``texs`` to the units from ``unit`` on, as the sampler (array, for several) ``name``."""
        for g, t in enumerate(texs):
            t.use(unit + g)
        self.set(name, list(range(unit, unit + len(texs))) if len(texs) > 1 else unit)

    def render(self, mode, vertices):
        if self._vao is None:
            self._vao = self._ctx.vertex_array(self.prog, [])
        self._vao.render(mode, vertices=vertices)

    def release(self):
        if self._vao is not None:
            self._vao.release()
            self._vao = None


def build(gc, plan):
    """Every program of a run with ``plan``, by name."""
    V = plan.glsl_version
    local = dict(GROUPS=plan.G, LOCAL_ENERGY=int(plan.local_energy))
    quad = "quad.vert.glsl"
    specs = {
        "disc_split": (quad, "split_test.frag.glsl", dict(KIND=0)),
        "ray_split": (quad, "split_test.frag.glsl", dict(KIND=1)),
        "reduce_x2": (quad, "reduce_mrt.frag.glsl", dict(AXIS=0, NT=2, NSUM=2)),
        "reduce_y2": (quad, "reduce_mrt.frag.glsl", dict(AXIS=1, NT=2, NSUM=2)),
        "reduce_x4": (quad, "reduce_mrt.frag.glsl", dict(AXIS=0, NT=4, NSUM=2)),
        "reduce_y4": (quad, "reduce_mrt.frag.glsl", dict(AXIS=1, NT=4, NSUM=2)),
        "prefix": (quad, "prefix_mrt.frag.glsl", dict(NL=plan.NL)),
        "gather": (quad, "gather.frag.glsl", {}),
        "gather_rays": (quad, "gather.frag.glsl", dict(WITH_RAYS=1, **local)),
        "ray_gather": (quad, "ray_gather.frag.glsl", local),
        "ray_disc": (quad, "ray_disc.frag.glsl", dict(DPF=plan.dpf, REACH=int(plan.reach), CLIP=plan.nclip,
                                                      **local)),
        "scatter": ("scatter.vert.glsl", "scatter.frag.glsl", dict(GROUPS=plan.G, DPF=plan.dpf)),
    }
    return {name: Program(gc, name, vert, frag, V, **defs) for name, (vert, frag, defs) in specs.items()}
