"""The one cache (detp_addon/memo.py): one byte budget over every user's space, least recently used out
first whichever space it is in, nothing kept past the budget; and a bake's cache_mb is that budget: a bake
that may keep nothing rebuilds its indexes every batch and gives the same bits (the cache is speed only)."""
import dataclasses

import numpy as np

from detp_bake.detp_addon import crossings, planes
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.memo import MEMO, Memo
from detp_bake.detp_addon.scene import PointLight, Scene

from test_engine import _plane_mesh


def test_one_budget_over_every_space_oldest_out_first():
    m = Memo(100)
    a, b = m.space("a"), m.space("b")
    a.put(1, "a1", 40)
    b.put(1, "b1", 40)
    assert a.get(1) == "a1"  # a1 is now the most recently used
    b.put(2, "b2", 40)  # 120 > 100: the oldest goes, b1 (not a1, and not by space)
    assert (a.get(1), b.get(1), b.get(2), m.nbytes, m.evictions) == ("a1", None, "b2", 80, 1)
    assert b.put(3, "huge", 101) == "huge" and b.get(3) is None and m.nbytes == 80  # never past the budget
    m.resize(50)
    assert m.nbytes <= 50 and len(a) + len(b) == 1
    a.clear()
    assert len(a) == 0


def test_a_bakes_cache_budget_is_the_memo_budget_and_changes_no_bits():
    tris, mesh = _plane_mesh(n=16)
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0.2, 0, 1.0]), np.array([30.0] * 3))])
    s = BakeSettings(photons=24_000, batch_size=4_000, backend="CPU", seed=5)  # 6 batches, the same discs
    MEMO.clear()
    builds = crossings.BUILDS + planes.BUILDS
    kept = bake(scene, [mesh], s)
    built_kept = crossings.BUILDS + planes.BUILDS - builds
    assert MEMO.budget == s.cache_mb << 20 and MEMO.nbytes > 0
    builds = crossings.BUILDS + planes.BUILDS
    none = bake(scene, [mesh], dataclasses.replace(s, cache_mb=0))
    built_none = crossings.BUILDS + planes.BUILDS - builds
    assert MEMO.budget == 0 and MEMO.nbytes == 0
    assert built_none >= 6 > built_kept >= 1, (built_none, built_kept)
    assert np.array_equal(kept.values[0], none.values[0])
    MEMO.resize(BakeSettings().cache_mb << 20)
