"""A bake's set-up that reads only the scene and the discs (the discs themselves, the Embree structure, the coincident
pairs, the coincident coverage, the clipping) is kept for the scene's next bake (memo.cached, issue 26: the small Cornell bake's fixed cost): a
second bake of the same scene computes none of it and gives the same bits as a bake that keeps nothing; a
scene changed in between (the cube moved) computes it again.

Mutants that fail here: the key leaving out the scene's triangles (the moved cube's bake reuses the old
clipping: its values differ from a fresh bake's), ``cached`` handing out the kept arrays themselves (the write
into the first copy shows in the second), and no cache at all (the second bake's counts are not 0)."""
import numpy as np

from detp_bake.detp_addon import bake as B
from detp_bake.detp_addon import coincident as C
from detp_bake.detp_addon import photons as P
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.discs import unique_rows
from detp_bake.detp_addon.memo import MEMO, Memo, cached
from detp_bake.detp_addon.scene import PointLight, Scene

from test_coincident import floor_and_cube


def _scene(z0=0.0, shift=0.0):
    floor, tris = floor_and_cube(z0)
    tris = tris.copy()
    tris[len(tris) - 12:, :, 0] += shift  # the cube's 12 triangles (the floor's come first)
    return floor, Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                        lights=[PointLight(np.array([0.1, 0.1, 0.9]), np.full(3, 500.0))])


def _counting(monkeypatch):
    calls = {"pairs": 0, "coverage": 0, "clip": 0, "discs": 0, "embree": 0}

    def wrap(mod, name, tag):
        real = getattr(mod, name)

        def f(*a, **k):
            calls[tag] += 1
            return real(*a, **k)
        monkeypatch.setattr(mod, name, f)

    wrap(C, "_coincident_pairs", "pairs")
    wrap(B, "coverage", "coverage")
    wrap(B, "clip_discs", "clip")
    wrap(B, "build_discs", "discs")
    wrap(P, "EmbreeTracer", "embree")
    return calls


def _values(rep):
    return np.concatenate([np.asarray(v).ravel() for v in rep.values])


def test_a_scene_baked_again_takes_its_set_up_from_the_cache_and_the_same_bits(monkeypatch):
    s = BakeSettings(photons=4_000, backend="CPU", seed=2, max_bounces=2)
    floor, scene = _scene()
    calls = _counting(monkeypatch)
    MEMO.clear()
    first = bake(scene, [floor], s)
    assert calls == {"pairs": 1, "coverage": 1, "clip": 1, "discs": 1, "embree": 1}
    again = bake(scene, [floor], s)
    assert calls == {"pairs": 1, "coverage": 1, "clip": 1, "discs": 1, "embree": 1}  # nothing computed again
    assert np.array_equal(_values(first), _values(again))
    MEMO.clear()
    fresh = bake(scene, [floor], s)
    assert np.array_equal(_values(first), _values(fresh))
    assert any("coincides with their surface" in w for w in again.warnings)  # the cover still read


def test_a_changed_scene_computes_its_set_up_again(monkeypatch):
    s = BakeSettings(photons=4_000, backend="CPU", seed=2, max_bounces=2)
    floor, scene = _scene()
    floor2, moved = _scene(shift=0.15)  # the same floor's discs, the cube moved along x
    MEMO.clear()
    bake(scene, [floor], s)
    calls = _counting(monkeypatch)
    after = bake(moved, [floor2], s)
    assert calls == {"pairs": 1, "coverage": 1, "clip": 1, "discs": 0, "embree": 1}  # (the same floor's discs)
    MEMO.clear()
    fresh = bake(moved, [floor2], s)
    assert np.array_equal(_values(after), _values(fresh))
    first = bake(scene, [floor], s)
    assert not np.array_equal(_values(first), _values(fresh))  # (the move matters to the values)


def test_cached_hands_out_copies():
    sp = Memo(1 << 20).space("t")
    made = cached(sp, "k", lambda: (np.arange(4.0), [np.ones(2)], 3))  # computed: kept as a copy
    for a in (made, cached(sp, "k", lambda: None)):  # what was made, then a copy of what was kept
        a[0][0] = 99.0
        a[1][0][:] = 7.0
    b = cached(sp, "k", lambda: None)
    assert b[0].tolist() == [0.0, 1.0, 2.0, 3.0] and b[1][0].tolist() == [1.0, 1.0] and b[2] == 3
    assert sp.memo.nbytes == 4 * 8 + 2 * 8


def test_a_second_bake_at_another_radius_builds_its_discs_again(monkeypatch):
    """The discs' key holds the radius: a bake at another photon count (the automatic radius follows it) or an
    explicit radius builds them again (mutant: the key without the radius arguments fails here)."""
    floor, scene = _scene(z0=1e-3)
    MEMO.clear()
    bake(scene, [floor], BakeSettings(photons=4_000, backend="CPU", seed=2, max_bounces=1))
    calls = _counting(monkeypatch)
    rep = bake(scene, [floor], BakeSettings(photons=4_000, backend="CPU", seed=2, max_bounces=1, radius=0.05))
    assert calls["discs"] == 1 and np.allclose(rep.discs[0].radii[rep.discs[0].radii > 0], 0.05)


def test_unique_rows_is_numpys_bit_for_bit():
    """discs.unique_rows against np.unique(axis=0, return_index, return_inverse): the same first occurrences
    and inverse, on rows with negative entries, repeats, one row and none (mutant: an unstable sort's
    first occurrences differ on the repeats)."""
    rng = np.random.default_rng(4)
    for C in (0, 1, 7, 5_000):
        key = np.column_stack([rng.integers(0, 50, C), rng.integers(-3, 3, (C, 3))]).astype(np.int64)
        first, inv, n = unique_rows(key)
        if C == 0:
            assert n == 0 and len(first) == 0
            continue
        _, f0, i0 = np.unique(key, axis=0, return_index=True, return_inverse=True)
        assert np.array_equal(first, f0) and np.array_equal(inv, i0.reshape(-1)) and n == len(f0)


def test_a_value_over_an_eighth_of_the_budget_is_not_kept():
    """cached keeps nothing over memo.SHARE of the budget (a lightmap's set-up would push out what the
    estimators reuse between batches); mutant: the share's test dropped fails here."""
    sp = Memo(800).space("t")
    assert cached(sp, "small", lambda: np.zeros(12))[0] == 0 and len(sp) == 1  # 96 bytes of 800: kept
    big = cached(sp, "big", lambda: np.ones(13))  # 104 bytes: not kept
    assert big.sum() == 13 and len(sp) == 1 and sp.memo.nbytes == 96


def test_a_record_is_kept_and_handed_out_as_a_copy_of_its_arrays():
    """A dataclass record (the discs are a DiscSet) is counted by its arrays' bytes and handed out with copies
    of them. Mutants that fail here (bench/results/mutation.md, key setup_cache): the record test inverted
    (the kept record itself handed out: a write into one bake's discs shows in the next), and its fields not
    walked (the record counted as 0 bytes: kept past the budget's share)."""
    from detp_bake.detp_addon.discs import DiscSet

    def make():
        return DiscSet("m", np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1)), np.full(3, 0.1), np.full((3, 3), 0.5),
                       "POINT", np.arange(3))
    sp = Memo(1 << 20).space("t")
    first = cached(sp, "d", make)
    assert sp.memo.nbytes == 3 * 3 * 3 * 8 + 3 * 8 + 3 * 8  # centres, normals, albedo (3 x 3), radii, element_to_disc
    got = cached(sp, "d", lambda: None)
    assert isinstance(got, DiscSet) and got is not first
    got.radii[:] = 9.0
    assert cached(sp, "d", lambda: None).radii.tolist() == [0.1] * 3
    # Over the budget's share (96 bytes of 800): a record of 264 bytes is not kept.
    small = Memo(800).space("t")
    cached(small, "d", make)
    assert len(small) == 0


def test_a_mesh_changed_under_the_same_name_builds_its_discs_again(monkeypatch):
    """The discs' key holds the mesh's arrays, not only its name (a user moves the floor's vertices and bakes
    again; mutant: the key of the name alone reuses the old discs, at the old positions)."""
    floor, scene = _scene()
    s = BakeSettings(photons=4_000, backend="CPU", seed=2, max_bounces=1)
    MEMO.clear()
    bake(scene, [floor], s)
    import dataclasses
    moved = dataclasses.replace(floor, positions=floor.positions + [0.0, 0.0, 1e-3])
    calls = _counting(monkeypatch)
    rep = bake(scene, [moved], s)
    assert calls["discs"] == 1
    assert np.allclose(rep.discs[0].centers[:, 2], floor.positions[:, 2].mean() + 1e-3)


def test_setup_keys_tell_arrays_of_the_same_bytes_apart_by_shape_and_dtype():
    """bake.setup_key puts each array's dtype and shape in the key: the same bytes as (2, 6) and (3, 4), or as
    float64 and int64, are other inputs (mutant: the shapes' test inverted gives them one key)."""
    _, scene = _scene()
    a = np.arange(12.0)
    keys = {B.setup_key(b"x", scene, a.reshape(2, 6)), B.setup_key(b"x", scene, a.reshape(3, 4)),
            B.setup_key(b"x", scene, a.view(np.int64)), B.setup_key(b"x", scene, None)}
    assert len(keys) == 4
