"""The crossing predicate pinned by cases worked out by hand (estimate.py's module doc), not by crossing_mask.

One disc: centre (0, 0, 0), normal +z, radius 0.5; a chord clip where asked. Each ray's expected verdict is
derived in its comment from the rule "counted iff it arrives from the front (d.n < 0), meets the plane at
0 < t <= L (1 + tol) (+ reach / max(-d.n, 0.1)), inside the disc and on the kept side of the chord". Every ray
carries its own power 2^k, so the flux (an exact sum of powers of two) names exactly which rays were counted.
The same cases run through crossing_mask, the all-pairs and the grid backends, and the GPU compute backend
where a GL context exists.
"""
import math

import numpy as np
import pytest

from detp_bake.detp_addon.backends import gpu_disc_flux
from detp_bake.detp_addon.estimate import crossing_mask, disc_flux

# The disc sits off the origin (all offsets exact in binary), so a sign slip in p = o + t d - c shows; the
# cases below are written relative to its centre.
C0 = np.array([0.25, -0.5, 2.0])
C = C0[None]
N = np.array([[0.0, 0.0, 1.0]])
R = np.array([0.5])
TOL = 1e-4

s2 = math.sqrt(0.5)
# (name, origin, direction, length, counted?)
CASES = [
    ("straight down from z=1 onto the centre: t = 1 <= L = 2", (0, 0, 1), (0, 0, -1), 2.0, True),
    ("from below going up (d.n = +1): behind, never counted", (0, 0, -1), (0, 0, 1), 2.0, False),
    ("from above going up: away from the plane (t = -1 < 0)", (0, 0, 1), (0, 0, 1), 2.0, False),
    ("down at 45 degrees from (-1, 0, 1): meets z=0 at x=0, t = sqrt 2", (-1, 0, 1), (s2, 0, -s2), 1.5, True),
    ("the same, too short: L = 1.4 < sqrt 2 = 1.41421", (-1, 0, 1), (s2, 0, -s2), 1.4, False),
    ("down at x = 0.49: inside the rim (0.49 < 0.5)", (0.49, 0, 1), (0, 0, -1), 2.0, True),
    ("down at x = 0.51: outside the rim", (0.51, 0, 1), (0, 0, -1), 2.0, False),
    ("down at (0.36, 0.36): |p| = 0.509 > 0.5, outside although |x|, |y| < 0.5", (0.36, 0.36, 1), (0, 0, -1),
     2.0, False),
    ("down at x = 0.5 exactly: |p|^2 = r^2 = 0.25 (exact in binary), the rim counts", (0.5, 0, 1), (0, 0, -1),
     2.0, True),
    ("ends exactly on the plane: L = t = 1, counted once", (0.1, 0.1, 1), (0, 0, -1), 1.0, True),
    ("ends 0.5 tol short of the plane: L (1 + tol) > t, counted", (0.1, 0.1, 1), (0, 0, -1), 1 - 0.5 * TOL, True),
    ("ends 2 tol short of the plane: not counted", (0.1, 0.1, 1), (0, 0, -1), 1 - 2 * TOL, False),
    ("the bounce from the plane going up (starts at t = 0): not counted again", (0.1, 0.1, 0), (0, 0, 1), 5.0,
     False),
    ("starts on the plane going down (t = 0, not > 0): not counted", (0.1, 0.1, 0), (0, 0, -1), 5.0, False),
    ("in the plane (d.n = 0): no division, not counted", (-1, 0, 0), (1, 0, 0), 5.0, False),
    ("grazing from above (d.n = -1e-9) from z = 1e-10: meets at t = 0.1, x = -0.9: outside", (-1, 0, 1e-10),
     (1, 0, -1e-9), 5.0, False),
    ("grazing from above from z = 1e-9 (d.n = -1e-9): meets at t = 1, x = 0: inside, counted", (-1, 0, 1e-9),
     (1, 0, -1e-9), 5.0, True),
    ("grazing from below (d.n = +1e-9): behind", (-1, 0, -1e-9), (1, 0, 1e-9), 5.0, False),
]


def test_no_division_by_zero_for_rays_in_the_plane_or_behind():
    """The module doc's promise: d.n == 0 is rejected before any division (and rays from behind never
    divide by their own d.n). numpy would only warn, so the test turns warnings into errors."""
    o = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]) + C0
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    with np.errstate(divide="raise", invalid="raise", over="raise"):
        assert crossing_mask(o, d, np.full(3, 5.0), C, N, R, TOL).tolist() == [False, False, False]
        assert crossing_mask(o, d, np.full(3, 5.0), C, N, R, TOL, reach=np.array([0.1])).tolist() == [False] * 3


def test_end_exactly_at_the_limit_counts():
    """t == L (1 + tol) exactly: with tol = 0, a segment of length 1 straight down from z = 1 ends on the
    plane at t = 1 = L and counts (t <= the limit, not <); with tol = 1/3 one of length 3/4 reaches
    0.75 x (1 + 1/3) = 1.0 exactly in float64 too, and with tol = 1/2 one of length 1/2 stops at 0.75."""
    o = np.array([[0.1, 0.0, 1.0]]) + C0
    d = np.array([[0.0, 0.0, -1.0]])
    assert crossing_mask(o, d, np.array([1.0]), C, N, R, 0.0).tolist() == [True]
    assert crossing_mask(o, d, np.array([1.0 - 2 ** -40]), C, N, R, 0.0).tolist() == [False]
    assert crossing_mask(o, d, np.array([0.75]), C, N, R, 1 / 3).tolist() == [True]
    assert crossing_mask(o, d, np.array([0.5]), C, N, R, 0.5).tolist() == [False]


def _rays():
    o = np.array([c[1] for c in CASES], dtype=np.float64) + C0
    d = np.array([c[2] for c in CASES], dtype=np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    L = np.array([c[3] for c in CASES], dtype=np.float64)
    want = np.array([c[4] for c in CASES])
    return o, d, L, want


def test_hand_cases_through_crossing_mask():
    o, d, L, want = _rays()
    got = crossing_mask(o, d, L, C, N, R, TOL)
    bad = [CASES[i][0] for i in np.nonzero(got != want)[0]]
    assert not bad, bad


_OWN_CONTEXT = []


def _backends():
    out = ["brute", "cpu"]
    try:
        from detp_bake.gpu.context import GPUContext  # noqa: F401

        out.append("gpu")
    except Exception:  # pragma: no cover - no moderngl
        pass
    return out


@pytest.mark.parametrize("backend", _backends())
def test_hand_cases_through_each_backend(backend):
    o, d, L, want = _rays()
    power = 2.0 ** np.arange(len(CASES))
    opts = {}
    if backend == "gpu":
        from detp_bake.gpu.context import GPUContext, GPUUnavailable

        try:
            # A context of its own: the process-wide one may have been broken by another test (a copy of the
            # package under another name made a second context; when it went, the first one's runs read 0).
            if not _OWN_CONTEXT:
                _OWN_CONTEXT.append(GPUContext())  # kept for the session: its release could end the display
            opts = {"mode": "compute", "context": _OWN_CONTEXT[0]}
        except GPUUnavailable as e:  # pragma: no cover - no GL here
            pytest.skip(f"no GL 4.3 EGL context: {e}")
    flux = gpu_disc_flux if backend == "gpu" else (lambda *a, **k: disc_flux(*a, backend=backend, **k))
    f = flux(o, d, L, power, C, N, R, end_tolerance=TOL, **opts)
    expect = float(power[want].sum())
    if backend == "gpu":  # float32 geometry: the grazing pair sits below its resolution
        keep = np.array(["grazing" not in c[0] for c in CASES])
        f = flux(o[keep], d[keep], L[keep], power[keep], C, N, R, end_tolerance=TOL, **opts)
        expect = float(power[keep & want].sum())
    got = f[0, 0]
    counted = [CASES[i][0] for i in range(len(CASES)) if int(got) >> i & 1]
    missed = [CASES[i][0] for i in np.nonzero(want)[0] if CASES[i][0] not in counted]
    extra = [c for c in counted if c not in [CASES[i][0] for i in np.nonzero(want)[0]]]
    assert got == expect, {"missed": missed, "counted by mistake": extra}


def test_chord_clip_and_reach_by_hand():
    """Clip u = +x, D = 0.25: a ray down at x = 0.24 counts, at x = 0.26 does not, at x = 0.25 exactly
    (on the chord, p.u = D) does, at x = -0.4 does.

    Reach 0.05 on a disc whose plane lies below where the segment ends: a segment straight down from z = 1
    ending at z = 0.03 (L = 0.97) is carried on to the plane by 0.05 / max(1, 0.1) = 0.05 and counts; one
    ending at z = 0.06 (L = 0.94) falls short by 0.01 and does not. At 45 degrees the carry-on is
    0.05 / cos 45 = 0.0707 along the ray: a ray from (-1, 0, 1) ending 0.06 short of the plane along it
    counts, 0.08 short does not. For a ray at d.n = -0.05 the clamp at 0.1 limits the carry-on to 0.5.
    """
    c = np.zeros((1, 3))
    n = np.array([[0.0, 0.0, 1.0]])
    r = np.array([0.5])
    clip = np.array([[1.0, 0.0, 0.0, 0.25]])
    o = np.array([[0.24, 0, 1], [0.26, 0, 1], [-0.4, 0, 1], [0.25, 0, 1]], dtype=np.float64)
    d = np.tile([0.0, 0.0, -1.0], (4, 1))
    L = np.full(4, 2.0)
    assert crossing_mask(o, d, L, c, n, r, TOL, clip=clip).tolist() == [True, False, True, True]
    for backend in ("brute", "cpu"):
        f = disc_flux(o, d, L, np.array([1.0, 2.0, 4.0, 8.0]), c, n, r, backend=backend, clip=clip)
        assert f[0, 0] == 13.0
    reach = np.array([0.05])
    dz = (1, 0, -1)
    s = math.sqrt(2)
    grazing = np.array([math.sqrt(1 - 0.05 ** 2), 0, -0.05])
    o = np.array([[0, 0, 1], [0, 0, 1], [-1, 0, 1], [-1, 0, 1], [-0.9, 0, 0.045], [-0.9, 0, 0.045]],
                 dtype=np.float64)
    d = np.array([[0, 0, -1], [0, 0, -1], np.array(dz) / s, np.array(dz) / s, grazing, grazing])
    # The grazing rays meet the plane after t = 0.045 / 0.05 = 0.9; ending 0.45 short they are carried on
    # (by 0.05 / 0.1 = 0.5), ending 0.55 short they are not.
    L = np.array([0.97, 0.94, s - 0.06, s - 0.08, 0.9 - 0.45, 0.9 - 0.55])
    want = [True, False, True, False, True, False]
    assert crossing_mask(o, d, L, c, n, r, TOL, reach=reach).tolist() == want
    for backend in ("brute", "cpu"):
        f = disc_flux(o, d, L, 2.0 ** np.arange(6), c, n, r, backend=backend, reach=reach)
        assert f[0, 0] == 1 + 4 + 16
