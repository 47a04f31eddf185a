# SPDX-License-Identifier: GPL-3.0-or-later
"""Failures of the GPU backend's set-up are GPUUnavailable with a reason, never a raw exception.

- a context that is made but then cannot be queried (its info, extensions or limits) is released and
  reported as GPUUnavailable (it used to escape as the driver's own exception);
- fragment-mode limits too small to page (a page that cannot hold one disc's clip chords, or more pages
  than MAX_PAGES) are GPUUnavailable naming the limits (the first used to be a ValueError from range(),
  the second thousands of engine runs);
- 16 texture units (GL 3.3's minimum) raise the pyramid factor instead of refusing the fragment mode;
  the flux is still within the float32 band of brute force (``check``: tolerances from the float32
  error model of test_gpu_estimate.py).
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from detp_bake.gpu import context as gpu_context
from detp_bake.gpu import estimate as gpu_estimate
from detp_bake.gpu import fragment

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_gpu_estimate import check, random_volume, reach_clip_scene  # noqa: E402


class _BrokenContext:
    """A context whose queries fail, as a driver's might."""

    released = False

    @property
    def info(self):
        raise RuntimeError("glGetIntegerv: GL_INVALID_ENUM")

    def release(self):
        _BrokenContext.released = True


def test_a_context_that_cannot_be_queried_is_gpu_unavailable(monkeypatch):
    import moderngl

    monkeypatch.setattr(moderngl, "create_standalone_context", lambda **kw: _BrokenContext())
    with pytest.raises(gpu_context.GPUUnavailable, match="cannot be queried: RuntimeError: glGetIntegerv"):
        gpu_context.GPUContext(backend="egl", require=330)
    assert _BrokenContext.released


def test_both_asks_failing_alike_give_their_reason_once(monkeypatch):
    # get() asks for GL 4.3, then 3.3; where both fail for one reason (moderngl that does not import, no
    # display) the warning said it twice ("X (and X)"); two different reasons are both kept.
    reasons = {430: "moderngl cannot be imported: no module", 330: "moderngl cannot be imported: no module"}

    def fail(cls, backend, require):
        raise gpu_context.GPUUnavailable(reasons[require])

    monkeypatch.setattr(gpu_context.GPUContext, "_get", classmethod(fail))
    with pytest.raises(gpu_context.GPUUnavailable) as info:
        gpu_context.GPUContext.get("egl")
    assert str(info.value) == "moderngl cannot be imported: no module"
    reasons[430] = "no GL 4.3 context"
    with pytest.raises(gpu_context.GPUUnavailable) as info:
        gpu_context.GPUContext.get("egl")
    assert str(info.value) == "moderngl cannot be imported: no module (and no GL 4.3 context)"


def test_a_malformed_limits_environment_is_gpu_unavailable(gc, monkeypatch):
    monkeypatch.setenv("DETP_GPU_LIMITS", "max_texture_size=lots")
    with pytest.raises(gpu_context.GPUUnavailable, match="max_texture_size must be an integer"):
        gpu_context.GPUContext(backend="egl", require=330)


def test_fragment_limits_too_small_to_page_are_errors_with_a_reason(gc):
    args, reach, clip = reach_clip_scene(np.random.default_rng(3), 60, 300)
    clip3 = np.stack([clip, clip, clip], axis=1)
    with pytest.raises(gpu_context.GPUUnavailable, match="fewer than the 2 extra clip chords of one disc"):
        gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", reach=reach, clip=clip3,
                               limits={"max_texture_size": 1})
    with pytest.raises(gpu_context.GPUUnavailable, match=r"4 rays and 4 discs per page .* viewport 2.*pages, more "
                                                          f"than {fragment.MAX_PAGES}"):
        gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", limits={"max_viewport": 2})


@pytest.mark.parametrize("gl_version", [None, 330])
def test_sixteen_texture_units_raise_the_pyramid_factor(gc, gl_version):
    """GL 3.3's 16 texture units against the default 5 pyramid levels (20 samplers): the plan takes a larger
    factor; small leaves, so the octree splits and the prefix pass runs; still brute force's pairs."""
    args = random_volume(np.random.default_rng(31), 400, 3000)
    lim = {"max_texture_units": 16, **({"gl_version": gl_version} if gl_version else {})}
    T = {}
    g = gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", leaf_size=16, limits=lim, timings=T)
    assert T["nodes"] > 1 and T["readbacks"] > 0
    check(g, *args)
    with pytest.raises(gpu_context.GPUUnavailable, match="texture units .* factor of 64"):
        gpu_estimate.disc_flux(*args, end_tolerance=1e-4, mode="fragment", limits={"max_texture_units": 8})


@pytest.mark.parametrize("mode", ["compute", "fragment"])
def test_a_misspelt_gpu_option_is_an_error_on_every_path(gc, mode):
    """gather.run / run_planes once took ``**_`` and dropped what they did not know: a misspelt tuning
    option passed unnoticed wherever the flush discs' gathers ran. Now every path refuses it by name."""
    if mode == "compute" and gc.limits.why_no_compute():
        pytest.skip(gc.limits.why_no_compute())
    o, d, L, P, c, n, r = random_volume(np.random.default_rng(2), 50, 200)
    flush = np.ones(len(c), bool)  # every disc flush: the gather alone runs, no walk to trip over the option
    for f in (None, flush):
        with pytest.raises(TypeError, match="local_sze"):
            gpu_estimate.disc_flux(o, d, L, P, c, n, r, end_tolerance=0.0, mode=mode, context=gc, flush=f,
                                   local_sze=32)
    # ...and the right spelling runs.
    right = {"compute": {"local_size": 32}, "fragment": {"leaf_size": 256}}[mode]
    gpu_estimate.disc_flux(o, d, L, P, c, n, r, end_tolerance=0.0, mode=mode, context=gc, flush=flush, **right)
