# SPDX-License-Identifier: GPL-3.0-or-later
"""The one clock (detp_addon/clock.py) and the estimators' records (detp_addon/inputs.py). Exact checks:
sums of the numbers added, and elapsed times bounded below by a sleep (perf_counter is monotonic)."""
import time

import numpy as np
import pytest

from detp_bake.detp_addon.clock import Clock, add
from detp_bake.detp_addon.inputs import Targets


def test_add_sums_under_a_name_on_a_clock_and_on_a_plain_dict():
    c = Clock()
    assert c.add("a_s", 1.5) == 1.5
    c.add("a_s", 2.25)
    c.add("n", 3)
    assert c == {"a_s": 3.75, "n": 3} and isinstance(c["n"], int)
    d = {"a_s": 1.0}
    add(d, "a_s", 0.5)
    add(d, "b", 2)
    assert d == {"a_s": 1.5, "b": 2}


def test_timed_and_section_add_the_elapsed_time_also_when_the_block_raises():
    c = Clock()
    assert c.timed("t", lambda x, y=0: x + y, 2, y=3) == 5
    assert "t" in c and c["t"] >= 0.0
    c.timed("sleep", time.sleep, 0.01)
    c.timed("sleep", time.sleep, 0.01)
    assert c["sleep"] >= 0.02
    with pytest.raises(ValueError):
        with c.section("failed"):
            time.sleep(0.01)
            raise ValueError("x")
    assert c["failed"] >= 0.01


def test_merge_adds_every_entry():
    a = Clock(x=1.0, n=2)
    assert a.merge({"x": 0.5, "y": 4.0, "n": 1}) is a
    assert a == {"x": 1.5, "y": 4.0, "n": 3}


def test_targets_take_every_per_disc_field_and_keeps_none():
    M = 5
    rng = np.random.default_rng(0)
    t = Targets(rng.random((M, 3)), rng.random((M, 3)), rng.random(M), reach=rng.random(M),
                clip=rng.random((M, 2, 4)), flush=np.array([1, 0, 1, 0, 1], bool), plane=np.arange(M) - 1)
    idx = np.array([4, 1])
    s = t.take(idx)
    for f in ("centers", "normals", "radii", "reach", "clip", "flush", "plane"):
        assert np.array_equal(getattr(s, f), getattr(t, f)[idx]), f
    bare = Targets(t.centers, t.normals, t.radii).take(idx)
    assert bare.reach is None and bare.clip is None and bare.flush is None and bare.plane is None
    assert t.having(plane=None).plane is None and t.plane is not None
