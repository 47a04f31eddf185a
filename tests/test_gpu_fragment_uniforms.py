# SPDX-License-Identifier: GPL-3.0-or-later
"""The fragment mode's uniform checks (gpu/fragment/programs.py).

A uniform set on a program must be one its source declares for the variant
compiled: a misspelt name raises ``UniformError`` (naming the program and the
uniform), in a unit call and inside a whole ``disc_flux`` run (where it must
not become a ``GPUUnavailable`` and a silent CPU fallback); a declared
uniform the compiler dropped in a variant is skipped. The preprocessor
subset that tells the two apart is checked on small sources, and every
program of every variant the plans below make is built, which checks that
every uniform the compiler kept was found by the parser. These are exact
(set membership), so there is no noise to allow for.
"""
from __future__ import annotations

import numpy as np
import pytest

from detp_bake.gpu import context as gpu_context
from detp_bake.gpu import estimate as gpu_estimate
from detp_bake.gpu import fragment
from detp_bake.gpu.fragment import octree, programs
from detp_bake.gpu.fragment.plan import Plan
from detp_bake.gpu.fragment.programs import ShaderParseError, UniformError, declared_uniforms


class _Prep:
    """The fields Plan.make reads."""

    def __init__(self, C=3, reach=False, nclip=0, N=1000, M=1000):
        self.N, self.M, self.C = N, M, C
        self.reach = np.ones(M) if reach else None
        self.clip = None if nclip == 0 else (np.zeros((M, 4)) if nclip == 1 else np.zeros((M, nclip, 4)))


TUNING = dict(data_width=2048, list_width=1024, rays_per_slice=128, rows_per_pass=256, discs_per_fragment=4,
              leaf_size=512, max_depth=12, reduce_factor=8)


def _plan(gc, lower=None, **prep):
    return Plan.make(gc.limits.lowered(lower), _Prep(**prep), **TUNING)


# -- the parser -------------------------------------------------------------------------------------

SRC = """#version 400 core
#define A 1
// uniform float commented_out;
/* uniform float block_commented; */
uniform int always, also_a, also_b;
uniform vec3 arr[8];
layout(location = 0) uniform highp float with_layout;
#if A == 1 && !defined(B)
uniform int if_taken;
#elif A == 1
uniform int elif_not_taken;
#else
uniform int else_not_taken;
#endif
#ifdef B
uniform int ifdef_not_taken;
#else
uniform int else_taken;
#  ifndef C
uniform int nested_taken;
#  endif
#endif
#if __VERSION__ >= 400
uniform int version_taken;
#else
uniform int version_not_taken;
#endif
#if (CLIP > 1) || (A << 2) == 4
uniform int expr_taken;
#endif
#if UNDEFINED
uniform int undefined_is_zero;
#endif
#define F(x) x
#if defined F
uniform int function_macro_defined;
#endif
void main() {}
"""


def test_declared_uniforms_follow_the_preprocessor():
    got = declared_uniforms(SRC)
    assert got == {"always", "also_a", "also_b", "arr", "with_layout", "if_taken", "else_taken", "nested_taken",
                   "version_taken", "expr_taken", "function_macro_defined"}


def test_declared_uniforms_of_a_variant():
    src = "#version 330 core\n#define KIND 1\n#if KIND == 0\nuniform vec3 mid;\n#else\nuniform int mask;\n#endif\n"
    assert declared_uniforms(src) == {"mask"}
    assert declared_uniforms(src.replace("KIND 1", "KIND 0")) == {"mid"}


@pytest.mark.parametrize("src", ["#if 1\nuniform int a;\n", "#endif\n", "#else\n", "#if A +\n#endif\n",
                                 "#if foo(1)\n#endif\n"])
def test_unbalanced_or_unknown_conditionals_are_errors(src):
    with pytest.raises(ShaderParseError):
        declared_uniforms(src)


# -- programs ---------------------------------------------------------------------------------------

# Plans covering every shader variant of the mode: power groups 1 and 2, reach, clip 1 and 3 chords, GLSL
# 3.30 (a GL 3.3 context's constant-index paths) and 4.00, with and without local energy.
VARIANTS = [dict(), dict(C=5), dict(C=1, reach=True, nclip=1), dict(C=3, reach=True, nclip=3),
            dict(C=3, nclip=2, lower={"gl_version": 330}), dict(C=1, lower={"gl_version": 330}),
            dict(C=9, lower={"max_draw_buffers": 4})]


@pytest.mark.parametrize("variant", VARIANTS, ids=[str(v) for v in VARIANTS])
def test_every_variant_builds_and_a_misspelt_uniform_fails(gc, variant):
    variant = dict(variant)
    plan = _plan(gc, variant.pop("lower", None), **variant)
    with gc.ctx:
        progs = programs.build(gc, plan)
        try:
            for name, p in progs.items():
                assert p.active, name
                assert set(p.active) <= p.declared  # also checked by Program itself
                for u in p.declared:
                    # Misspell each declared uniform (a letter doubled): it must fail, naming both.
                    wrong = u + u[-1]
                    if wrong in p.declared:
                        continue
                    with pytest.raises(UniformError) as e:
                        p.set(wrong, 0)
                    assert name in str(e.value) and repr(wrong) in str(e.value)
        finally:
            for p in progs.values():
                p.release()


def test_dropped_uniforms_are_skipped_and_other_variants_fail(gc):
    plan = _plan(gc)
    with gc.ctx:
        progs = programs.build(gc, plan)
        # The disc-child test declares the ray-child test's uniforms (one source), unused there: skipped.
        assert "box_lo" in progs["disc_split"].declared and "box_lo" not in progs["disc_split"].active
        progs["disc_split"].set("box_lo", [(0.0, 0.0, 0.0)] * 8)
        progs["disc_split"].set("child_mask", 3)
        # Without CLIP the ray-disc kernel's chord sampler is dropped: skipped.
        assert "disc_clip" not in progs["ray_disc"].active
        progs["ray_disc"].set("disc_clip", 7)
        # The gather without WITH_RAYS does not declare the rays' samplers: an error, not a skip.
        assert "ray_o" in progs["gather_rays"].active
        with pytest.raises(UniformError, match=r"gather .*'ray_o'"):
            progs["gather"].set("ray_o", 2)
        # A name no source has.
        with pytest.raises(UniformError, match="scatter"):
            progs["scatter"].set_all({"disc0": 0, "n_grops": 3})
        for p in progs.values():
            p.release()


def _scene(rng, M=400, N=3000):
    c = rng.random((M, 3))
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    o = rng.random((N, 3))
    d = rng.normal(size=(N, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d, rng.uniform(0.1, 1.0, N), rng.random((N, 3)), c, n, rng.uniform(0.02, 0.08, M)


def test_a_misspelt_uniform_in_a_run_fails_and_is_not_a_gpu_fallback(gc, monkeypatch):
    """A run whose traversal passes the disc-child test "mdi" for "mid" raises UniformError out of disc_flux
    (the seed's code swallowed the KeyError and split every node at the origin)."""
    args = _scene(np.random.default_rng(5))
    good = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", leaf_size=64, context=gc)
    assert good.sum() > 0
    real = octree.ChildTest.flags

    def misspelt(self, src, kind, uniforms, phase):
        uniforms = {("mdi" if k == "mid" else k): v for k, v in uniforms.items()}
        return real(self, src, kind, uniforms, phase)

    monkeypatch.setattr(octree.ChildTest, "flags", misspelt)
    with pytest.raises(UniformError, match=r"disc_split .*'mdi'"):
        gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", leaf_size=64, context=gc)
    assert issubclass(fragment.UniformError, LookupError)
    assert not issubclass(fragment.UniformError, gpu_context.GPUUnavailable)
