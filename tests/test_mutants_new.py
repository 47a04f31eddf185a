"""Tests for the survivors of ``make mutate`` on the modules of issues 23, 24 and 27 (issue 28).

Each test names what it checks; each was watched failing on the cosmic-ray mutant named in its comment
(bench/results/mutation.md lists them with their diffs). Everything here is exact (messages, flags, counts,
closed forms of a few lines): nothing is statistical unless the test says how its tolerance is derived.
"""
import dataclasses
import math
import os
import signal
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest

from detp_bake.detp_addon import memory_budget, ranges
from detp_bake.detp_addon.errors import SettingsError

from test_failure_cases import grid, mesh_from


# -- ranges.py ---------------------------------------------------------------------------------------------
def test_each_range_is_said_with_its_ends_as_written():
    # Integers with thousands separators, whole floats as integers, the others as written (mutants of
    # Range.describe's format test: "0.05" said as "0", 1e6 said as "1e+06").
    said = {name: r.describe() for name, r in ranges.RANGES.items()}
    assert said["photons"] == "an integer from 1 to 2,147,483,647"
    assert said["radius"] == "a number from 0 to 1,000,000 (0 = automatic)"
    assert said["time_budget"] == "a number from 0 to 10,000,000 (seconds; 0 = off)"
    assert said["quality"] == "a number from 0 to 1 (0 = off)"
    assert said["denoise_strength"].startswith("a number from 0.05 to 4 (")
    with pytest.raises(SettingsError, match=r"^--denoise-strength must be a number from 0\.05 to 4 "):
        ranges.check("denoise_strength", 0.01, "--denoise-strength")


def test_the_range_table_cannot_be_changed_at_run_time():
    # The properties take their hard limits from the table at registration: a range changed later would let
    # the check and the property disagree again (mutant: Range not frozen).
    with pytest.raises(dataclasses.FrozenInstanceError):
        ranges.RANGES["photons"].hi = 10


# -- memory_budget.py --------------------------------------------------------------------------------------
def test_an_estimate_exactly_at_the_budget_passes():
    # The budget is what may be used: need == budget fits (mutant: need < budget).
    b = memory_budget.estimate([(100, 100)])
    memory_budget.check([(100, 100)], b, "w")
    with pytest.raises(SettingsError):
        memory_budget.check([(100, 100)], b - 1, "w")
    d = memory_budget.PROCESS_BYTES + memory_budget.BYTES_PER_DISC * 1000
    memory_budget.check_discs({"a": 1000}, d, "w")
    with pytest.raises(SettingsError):
        memory_budget.check_discs({"a": 1000}, d - 1, "w")


def test_sizes_from_one_gib_are_said_in_gb():
    # 1 GiB is "1.0 GB", not "1024 MB" (mutant: the unit switched past 1 GiB only).
    with pytest.raises(SettingsError, match=r"past the bake memory budget of 1\.0 GB, w: "):
        memory_budget.check([(4096, 4096)], 1 << 30, "w")
    with pytest.raises(SettingsError, match=r"past the bake memory budget of 1023 MB, w: "):
        memory_budget.check([(4096, 4096)], (1 << 30) - (1 << 20), "w")


def test_a_budget_of_exactly_eight_squared_texels_names_8_as_the_largest_resolution():
    # 8 is the smallest resolution there is, so it is named; below it "not even 8 x 8 fits" (mutant: > 8).
    b = memory_budget.estimate([(8, 8)])
    with pytest.raises(SettingsError, match=r"the largest resolution that fits is 8$"):
        memory_budget.check([(16, 16)], b, "w")
    with pytest.raises(SettingsError, match=r"not even 8 x 8 fits$"):
        memory_budget.check([(16, 16)], b - 1, "w")


def test_a_vertex_refusal_names_the_largest_mesh_and_counts_the_others():
    with pytest.raises(SettingsError) as info:
        memory_budget.check_discs({"a": 10, "big": 1000, "c": 5}, 100, "w")
    assert str(info.value).startswith("'big' and 2 other meshes: 1,015 discs (a disc per vertex")
    with pytest.raises(SettingsError) as info:  # one mesh: no "others" (mutant: len(counts) < 1)
        memory_budget.check_discs({"big": 1000}, 100, "w")
    assert str(info.value).startswith("'big': 1,000 discs")


def _named(info, what):
    return int(str(info.value).rsplit(f"the largest {what} that fits is ", 1)[1].split()[0].replace(",", ""))


def test_several_lightmaps_are_named_and_share_the_budget():
    # Two maps of one size are named with it and share the budget: the resolution named fits both, one
    # texel more does not (the estimate's own arithmetic: tests/test_lightmap_pieces.py).
    E = memory_budget.estimate
    b = 4 << 30
    with pytest.raises(SettingsError) as info:
        memory_budget.check([(4096, 4096)] * 2, b, "w")
    assert str(info.value).startswith(f"2 lightmaps of 4,096 x 4,096 would need about "
                                      f"{E([(4096, 4096)] * 2) / 2 ** 30:.1f} GB")
    L = _named(info, "resolution")
    assert E([(L, L)] * 2) <= b < E([(L + 1, L + 1)] * 2)
    assert E([(L, L)]) <= b < E([(L + 1, L + 1)] * 2)  # (the two share it: one alone would fit larger)
    with pytest.raises(SettingsError) as info:  # of different sizes: counted
        memory_budget.check([(4096, 4096), (2048, 2048)], b // 2, "w")
    assert str(info.value).startswith("2 lightmaps would need about")
    with pytest.raises(SettingsError) as info:  # one: "a lightmap of"
        memory_budget.check([(4096, 4096)], b // 2, "w")
    assert str(info.value).startswith(f"a lightmap of 4,096 x 4,096 would need about {E([(4096, 4096)]) / 2 ** 30:.1f} GB")


def test_the_density_that_fits_is_the_largest_scale_of_the_map_that_fits():
    # A map made from a density is refused naming the density whose map fits: its map at that density fits
    # and one 1% denser does not (mutants: the scale's bisection bounds, the density not scaled).
    size = 3000
    b = memory_budget.estimate([(size // 2, size // 2)])
    with pytest.raises(SettingsError) as info:
        memory_budget.check([(size, size)], b, "w", texels_per_meter=2000.0)
    d = _named(info, "density")
    side = lambda dens: int(size * dens / 2000.0)  # noqa: E731
    assert memory_budget.estimate([(side(d), side(d))]) <= b < memory_budget.estimate([(side(d * 1.01),) * 2])
    assert 900 <= d <= 1010


def test_the_automatic_budget_is_three_quarters_of_the_memory_said_in_gb(monkeypatch):
    monkeypatch.setattr(memory_budget, "physical_memory", lambda: 16 << 30)
    assert memory_budget.budget(0) == (12 << 30, "3/4 of this machine's 16.0 GB (the preference Bake Memory at 0)")
    assert memory_budget.budget(100) == (100 << 20, "the preference Bake Memory (100 MB)")
    # Not a positive number of MB (the preference's minimum is 0): the automatic budget, never a negative one.
    assert memory_budget.budget(-5) == memory_budget.budget(0)


@pytest.mark.skipif(os.name == "nt", reason="the POSIX path")
@pytest.mark.parametrize("error", [ValueError, OSError, AttributeError])
def test_an_unreadable_memory_size_falls_back_to_8_gb(monkeypatch, error):
    # os.sysconf failing (a POSIX system without SC_PHYS_PAGES): the Windows call is tried and its absence
    # swallowed, so the budget is the fallback, not an AttributeError (mutants: either except narrowed).
    def no_sysconf(name):
        raise error(name)
    monkeypatch.setattr(memory_budget.os, "sysconf", no_sysconf)
    assert memory_budget.physical_memory() is None
    assert memory_budget.budget(0)[0] == memory_budget.FALLBACK_BYTES == 8 << 30


@pytest.mark.parametrize("answers", [True, False])
def test_the_windows_memory_call_is_read_where_sysconf_is_missing(monkeypatch, answers):
    # Windows has no os.sysconf; GlobalMemoryStatusEx fills in the total (a stand-in for kernel32 here):
    # its answer is read when it succeeds, and None when it fails (mutant: its return value negated).
    import ctypes

    def no_sysconf(name):
        raise ValueError(name)

    def status(ref):
        ref._obj.ullTotalPhys = 32 << 30
        return 1 if answers else 0
    monkeypatch.setattr(memory_budget.os, "sysconf", no_sysconf, raising=False)  # (Windows has none)
    monkeypatch.setattr(ctypes, "windll", SimpleNamespace(kernel32=SimpleNamespace(GlobalMemoryStatusEx=status)),
                        raising=False)
    assert memory_budget.physical_memory() == ((32 << 30) if answers else None)


# -- supervise.py: the parent's reading of the child's end -------------------------------------------------
_CHILD = """import os, signal, sys
open(os.environ["DETP_BAKE_PHASE_FILE"], "w").write(sys.argv[2].replace(",", "\\n"))
end = sys.argv[3]
if sys.argv[2] == "gone":  # (the phase file removed: nothing to read, nothing to remove)
    os.unlink(os.environ["DETP_BAKE_PHASE_FILE"])
if end.startswith("sig"):
    os.kill(os.getpid(), int(end[3:]))
sys.exit(int(end))
"""


def _supervised(tmp_path, monkeypatch, phase, end):
    from detp_bake.detp_addon import supervise

    pkg = tmp_path / "fakechild"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text(_CHILD)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    return supervise.supervise("fakechild", ["bake", phase, end])


@pytest.mark.skipif(os.name == "nt", reason="POSIX signals")
@pytest.mark.parametrize("phase, end, rc, says", [
    # A child that exits 0 has succeeded, whatever phase it last marked (mutant: rc <= 0 read as a crash).
    ("baking", "0", 0, ""),
    # A .blend named with digits only is a file name, not an exit code: only "exiting" carries one (mutant:
    # the phase test or'ed with the digits test).
    ("reading,2024", "sig11", 2, "error: 2024: unreadable or corrupt .blend (Blender crashed reading it: SIGSEGV)"),
    # The temporary files of a crash while writing may already be gone: still exit 3 (mutant: the unlink's
    # OSError not caught).
    ("writing,/nonexistent/o.blend.tmp", "sig11", 3, "its process crashed (SIGSEGV) while writing"),
    # A signal Python has no name for (a real-time one) is said by its number (mutant: ValueError not caught).
    ("baking", "sig35", 3, "its process crashed (signal 35) while baking"),
    # The phase file gone (mutants: the read's or the final unlink's OSError not caught).
    ("gone", "0", 0, ""), ("gone", "sig11", 3, "its process crashed (SIGSEGV) while starting")])
def test_the_parents_exit_code_for_more_child_ends(tmp_path, monkeypatch, capfd, phase, end, rc, says):
    assert _supervised(tmp_path, monkeypatch, phase, end) == rc
    err = capfd.readouterr().err
    assert (says in err) if says else err == "", err


def test_a_phase_file_that_cannot_be_read_is_the_start(tmp_path):
    from detp_bake.detp_addon import supervise

    assert supervise._read_phase(str(tmp_path / "gone")) == ("starting", [])


class _Child:
    """A stand-in for the child's Popen: the first wait is cut by a Ctrl-C, then the 2 s grace by another
    (``second``), then it ends by the SIGINT passed on."""

    def __init__(self, second, end=-signal.SIGINT):
        self.waits, self.second, self.signals, self.end = 0, second, [], end

    def wait(self, timeout=None):
        self.waits += 1
        if self.waits == 1:
            raise KeyboardInterrupt
        if self.waits == 2:
            if self.second:
                raise KeyboardInterrupt
            raise subprocess.TimeoutExpired("child", timeout)
        return self.end

    def send_signal(self, sig):
        self.signals.append(sig)
        raise ProcessLookupError("the child has just ended")  # (mutant: this OSError not caught)


@pytest.mark.parametrize("second, end", [(False, -signal.SIGINT), (True, -signal.SIGINT),
                                         (False, -signal.SIGTERM)])
def test_a_ctrl_c_during_the_grace_is_passed_on_and_is_exit_130(monkeypatch, capfd, second, end):
    # A SIGINT to this process alone (or a second Ctrl-C in the 2 s the child is given) is passed on to the
    # child, and the end is one line "cancelled", exit 130, whatever signal the child then ends by (mutants:
    # a second KeyboardInterrupt not caught; the interruption not remembered, so a child that ends by
    # SIGTERM after a Ctrl-C reads as a crash).
    from detp_bake.detp_addon import supervise

    child = _Child(second, end)
    monkeypatch.setattr(supervise.subprocess, "Popen", lambda *a, **k: child)
    assert supervise.supervise("fakechild", ["bake"]) == 130
    assert child.signals == [signal.SIGINT]
    assert capfd.readouterr().err == supervise.CANCELLED + "\n"


def test_a_windows_crash_code_is_a_crash_and_named(monkeypatch, capfd):
    # On Windows a crash is an NTSTATUS exit code (0xC0000005, an access violation), not a signal: exit 3,
    # naming the code; an ordinary exit code is the child's own (mutants: either half of the NT test).
    from detp_bake.detp_addon import supervise

    class Ended:
        def __init__(self, rc):
            self.rc = rc

        def wait(self, timeout=None):
            return self.rc

    class NtOs:  # the os module as supervise.py sees it on Windows (os.name itself stays, for pytest's sake)
        name = "nt"

        def __getattr__(self, attr):
            return getattr(os, attr)
    monkeypatch.setattr(supervise, "os", NtOs())
    for rc, want in [(0xC0000005, 3), (2, 2), (0, 0)]:
        monkeypatch.setattr(supervise.subprocess, "Popen", lambda *a, **k: Ended(rc))
        assert supervise.supervise("fakechild", ["bake"]) == want
        err = capfd.readouterr().err
        assert ("crashed (exit code 0xC0000005) while starting" in err) == (want == 3), err


# -- frame.py: the warning for Blender's own float32 rounding ----------------------------------------------
def test_the_far_warning_says_the_rounding_as_a_share_of_the_median_radius():
    from detp_bake.detp_addon.frame import far_warning

    from test_far_from_origin import open_box

    scene, _ = open_box((1e6, 1e6, 0.0))  # 1000 km: float32 rounds to 1e6 x 2^-24 = 0.0596 m
    w = far_warning(scene, [0.16])
    assert "rounded to about 0.06 (37.3% of the discs' median radius)" in w, w
    # The distance said is the farthest coordinate's: the centre's 1e6 plus the bounding radius, 1.75 (mutant:
    # minus it).
    assert w.startswith("the scene lies 1,000,002 scene units from the origin"), w
    # No disc with a usable radius: nothing to compare with, no warning (mutant: "or" as "and").
    assert far_warning(scene, [0.0, np.nan]) is None
    # Degenerate discs (radius 0, or not finite) are not counted in the median (mutant: r >= 0): at 10 km
    # the rounding, 6e-4 m, is under 1% of 0.16 m, with or without them.
    scene, _ = open_box((1e4, 1e4, 0.0))
    assert far_warning(scene, [0.16, 0.16]) is None
    assert far_warning(scene, [0.0, 0.0, 0.0, np.nan, 0.16, 0.16]) is None


# -- operators/meshdata.py: corrupt indices --------------------------------------------------------------
def _mesh(**data):
    """A stand-in for a bpy mesh: tests/test_input_validation.py's."""
    from test_input_validation import mesh_standin

    return mesh_standin(**data)


def test_an_index_one_past_the_end_is_the_one_named():
    # The first index out of range is n itself: that is the one said (mutant: max > n, naming the minimum).
    from detp_bake.detp_addon.errors import CorruptInputError
    from detp_bake.operators import meshdata

    with pytest.raises(CorruptInputError, match="corner vertex index 3 outside its 3 vertices"):
        meshdata.check_faces(_mesh(vertex_index=(0, 1, 3)))


def test_a_face_starting_before_the_first_corner_is_refused():
    # loop_start -1 with 3 corners: its end (2) lies inside, its start does not (mutant: ls.min() > 0).
    from detp_bake.detp_addon.errors import CorruptInputError
    from detp_bake.operators import meshdata

    meshdata.check_faces(_mesh(loop_start=(0, 3), loop_total=(3, 3), vertex_index=(0, 1, 2, 2, 1, 0)))
    with pytest.raises(CorruptInputError, match="faces whose corners run outside its 3 corners"):
        meshdata.check_faces(_mesh(loop_start=(-1,)))


# -- coincident.py: coverage, exact cases -------------------------------------------------------------------
def _rects_intersect(rects):
    """A closest-hit query straight down onto horizontal rectangles (xlo, xhi, ylo, yhi, z), as EmbreeTracer's
    ``intersect`` answers (t, prim; prim -1 and t inf for a miss)."""
    R = np.asarray(rects, float)

    def intersect(o, d):
        assert np.allclose(d, [0.0, 0.0, -1.0])
        x, y, z = o[:, 0:1], o[:, 1:2], o[:, 2:3]
        inside = (x >= R[:, 0]) & (x <= R[:, 1]) & (y >= R[:, 2]) & (y <= R[:, 3]) & (R[:, 4] <= z)
        t = np.where(inside, z - R[:, 4], np.inf)
        k = np.argmin(t, axis=1)
        tk = t[np.arange(len(o)), k]
        return tk, np.where(np.isfinite(tk), k, -1)
    return intersect


def _slab_tris(x0, x1, n):
    return mesh_from("s", *grid((x0, -0.5, 0.0), (x1 - x0, 0, 0), (0, 1, 0), n, 10))[1]


def _cover(centers, side, tris, rects, r=0.01):
    from detp_bake.detp_addon.coincident import coverage

    c = np.asarray(centers, float)
    n = np.tile([0.0, 0.0, 1.0], (len(c), 1))
    return coverage(c, n, np.full(len(c), r), tris, intersect=_rects_intersect(rects),
                    side=None if side is None else np.asarray(side, float))


def test_coverage_of_texels_about_two_overlapping_slabs():
    """Slabs A (x in [-1, 0.2]) and B (x in [-0.2, 1]), y in [-0.5, 0.5], z = 0, overlap in the strip
    |x| < 0.2; a floor 5 cm under them. Texel-sized discs (r = 0.01), facing up. Every value is exact: the
    six test points lie 1e-5 from the centre, 60 degrees apart, none on a mesh line, so each is inside or
    outside a face for certain."""

    tris = np.concatenate([_slab_tris(-1.0, 0.2, 12), _slab_tris(-0.2, 1.0, 12),
                           mesh_from("floor", *grid((-2, -2, -0.05), (4, 0, 0), (0, 4, 0), 4, 4))[1]])
    rects = [(-1.0, 0.2, -0.5, 0.5, 0.0), (-0.2, 1.0, -0.5, 0.5, 0.0), (-2, 2, -2, 2, -0.05)]
    centers = [(0.0, 0.0, 0.0),      # inside the strip: covered
               (-0.2, 0.0, 0.0),     # on B's edge, inside A: half covered, its free side -x
               (0.2, 0.0, 0.0),      # A's own open edge, lying on B: its own side (-x) all covered
               (0.0, 0.5, 0.0),      # the strip's outer edge: its points off both slabs are no surface's
               (-0.2, 0.495, 0.0)]   # B's edge 5 mm from the outer edge: every point on a surface
    side = [(0, 0, 0), (0, 0, 0), (-1, 0, 0), (0, 0, 0), (0, 0, 0)]
    unc, sd = _cover(centers, side, tris, rects)
    # (mutants: the probe lifted by 1e-3 / r, which reaches the floor 5 cm down from a texel; started at the
    # mirrored test point; its test point 1e-3 / r out, off the slab 5 mm away)
    np.testing.assert_array_equal(unc, [0.0, 0.5, 0.0, 0.0, 0.5])
    assert sd[1, 0] < -0.9 and abs(np.linalg.norm(sd[1]) - 1) < 1e-12 and sd[1, 2] == 0
    assert sd[4, 0] < -0.9
    assert not sd[[0, 2, 3]].any()
    # Without its own side, A's edge counts B's points beyond it too; without the probes, the outer edge's
    # points off both slabs count as uncovered.
    from detp_bake.detp_addon.coincident import coverage

    c = np.asarray(centers, float)
    n = np.tile([0.0, 0.0, 1.0], (len(c), 1))
    unc0, _ = coverage(c, n, np.full(len(c), 0.01), tris)
    np.testing.assert_array_equal(unc0, [0.0, 0.5, 0.5, 0.5, 0.5])


def test_a_disc_whose_covered_points_are_all_on_the_other_side_has_no_cover_side():
    # A ends at x = 0.2 where two coincident slabs B and C begin: the disc at A's edge (its own side -x) has
    # its covered points all beyond its own faces: uncovered 1, and no side to take (mutant: part with
    # uncovered <= 1, which gave it the side of its free points).
    tris = np.concatenate([_slab_tris(-1.0, 0.2, 12), _slab_tris(0.2, 1.0, 8), _slab_tris(0.2, 1.0, 8)])
    rects = [(-1.0, 0.2, -0.5, 0.5, 0.0), (0.2, 1.0, -0.5, 0.5, 0.0)]
    unc, sd = _cover([(0.2, 0.0, 0.0), (0.6, 0.0, 0.0)], [(-1, 0, 0), (0, 0, 0)], tris, rects)
    np.testing.assert_array_equal(unc, [1.0, 0.0])
    assert not sd.any()


def test_every_pair_of_three_stacked_copies_of_a_face_is_found():
    # Three copies of one triangle share every grid cell: all three pairs (mutant: a cell's later entries
    # gathered from one position early, which loses the pairs of its last entry).
    from detp_bake.detp_addon.coincident import coincident_pairs

    t = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for off in ([0.0, 0.0, 0.0], [-6.0, 5.0, 0.0], [6.0, -5.0, 0.0], [-6.0, 5.0, 3.0]):
        # (and wherever they lie in the plane: mutant: the grid's first cells counted from -base, which
        # loses the pairs whose plane coordinates are all positive)
        I, J = coincident_pairs(np.stack([t, t, t, t + [5.0, 0.0, 0.0]]) + off)
        assert sorted(zip(I.tolist(), J.tolist())) == [(0, 1), (0, 2), (1, 2)], off


def test_a_cube_flush_against_a_wall_is_found_as_on_a_floor():
    # test_coincident's cube standing on the floor, and turned on its side (z -> x): the vertices strictly
    # under the cube's face are wholly covered (every test point: uncovered 0), those beyond its outline not
    # at all (1). A vertical plane spans cells in y and z of the triangles' grid (mutant: a triangle's cells
    # keyed with k // (sy / sz), right only where sz is 1: a horizontal floor).
    from detp_bake.detp_addon.coincident import coverage

    from test_coincident import floor_and_cube

    floor, tris = floor_and_cube(0.0)
    d = np.abs(floor.positions[:, :2] - 0.1).max(axis=1)
    P, n = floor.positions, np.tile([0.0, 0.0, 1.0], (len(floor.positions), 1))
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # (x, y, z) -> (z, y, -x)
    for R in (np.eye(3), turn):
        unc, _ = coverage(P @ R.T, n @ R.T, np.full(len(P), 0.1), tris @ R.T)
        assert np.all(unc[d < 0.2 - 1e-9] == 0) and np.all(unc[d > 0.2 + 1e-9] == 1)


def _pairs(*tris2d):
    from detp_bake.detp_addon.coincident import coincident_pairs

    t = np.array([[[x, y, 0.0] for x, y in tri] for tri in tris2d], float)
    I, J = coincident_pairs(t)
    return sorted(zip(I.tolist(), J.tolist()))


def test_a_t_junction_is_no_overlap_and_crossing_slivers_are_one():
    # B's vertex on the middle of A's long edge, B outside A: they touch, they do not overlap (mutants: the
    # inside test's margin of the wrong sign on its third edge; a touching end read as a proper crossing).
    for A in ([(0, 0), (2, 0), (0, 2)], [(0, 0), (0, 2), (2, 0)]):  # (both windings)
        for B in ([(1, 1), (2, 2), (2.5, 0.5)], [(1, 1), (2.5, 0.5), (2, 2)], [(1, 1), (1.2, 3), (3, 1.2)]):
            assert _pairs(A, B) == [] and _pairs(B, A) == [], (A, B)
    # Two slivers crossing like an X, far from each other's vertices and centroids: only their edges cross
    # (mutant: a power for a product in the 2D cross product).
    X = ([(0, 0), (10, 0.1), (10, -0.1)], [(2, -5), (2.1, 5), (1.9, 5)])
    for dx, dy in ((0, 0), (7, 3), (-7, -3)):  # (anywhere in the plane: a sign in the cross product)
        assert _pairs(*[[(x + dx, y + dy) for x, y in t] for t in X]) == [(0, 1)], (dx, dy)


def test_crossing_slivers_a_km_from_the_origin_are_one():
    # The X of slivers above at a tenth of its size (10 cm long, 2 mm wide) and 1 km from the origin, as at
    # a large scene's far end: only their edges cross, by cross products of a few 1e-3 m^2, and the crossing
    # test's tolerance scales with the pair's own extent (INSIDE_EPS x 0.1^2), not with where it lies
    # (mutant: the extent's hi + lo for hi - lo along the plane's first axis, world y for a floor: a
    # tolerance of 4e-3 m^2 at 1 km, which took the crossing for a touch; INSIDE_EPS ** scale, 0.81 m^2 for
    # this pair).
    X = ([(0, 0), (10, 0.1), (10, -0.1)], [(2, -5), (2.1, 5), (1.9, 5)])
    for dx, dy in ((0, 1000), (1000, 0), (1000, 1000), (-1000, -1000)):
        assert _pairs(*[[(0.01 * x + dx, 0.01 * y + dy) for x, y in t] for t in X]) == [(0, 1)], (dx, dy)

def test_faces_of_no_area_are_left_out_of_the_pairs_before_any_arithmetic():
    # A decal on a face, with three faces of no area in the same plane (two collinear, one a point): the pair
    # is found, and the empty faces are left out before they make a normal, a frame or a grid cell, so numpy
    # raises nothing (mutant: the valid-normal flag fl >= 0, which grouped them under a zero normal: a nan
    # frame and nan cast to grid indices, invalid values whose integer casts numpy leaves undefined).
    from detp_bake.detp_addon.coincident import coincident_pairs

    tris = np.array([[[0, 0, 0], [2, 0, 0], [0, 2, 0]], [[0.5, 0.5, 0], [1.0, 0.5, 0], [0.5, 1.0, 0]],
                     [[0, 0, 0], [1, 1, 0], [2, 2, 0]], [[0, 0, 0], [1, 1, 0], [3, 3, 0]],
                     [[1, 1, 0], [1, 1, 0], [1, 1, 0]]], float)
    with np.errstate(all="raise"):
        I, J = coincident_pairs(tris)
    assert sorted(zip(I.tolist(), J.tolist())) == [(0, 1)]

def test_a_small_face_inside_a_large_one_is_a_pair():
    # A decal lying on a floor face: no edges cross, only the inside tests see it (mutant: a division for a
    # product in the inside test's determinant).
    for big in ([(0, 0), (4, 0.5), (0.5, 4)], [(0, 0), (4, 0), (0, 4)], [(1, -3), (5, 2), (-2, 4)]):
        assert _pairs(big, [(1, 1), (1.3, 1), (1, 1.3)]) == [(0, 1)]
        assert _pairs([(1, 1), (1.3, 1), (1, 1.3)], big) == [(0, 1)]


def test_a_disc_within_the_plane_tolerance_under_the_cube_is_covered():
    # A floor vertex under the cube but 5e-5 m off the floor's plane (under 1e-3 r, the plane tolerance, for
    # r = 0.1; float32 rounding 1 km out is 6e-5): still wholly covered (mutant: the near-overlap boxes grown
    # without the discs' reach, 8e-6 m for this 2 m scene).
    from detp_bake.detp_addon.coincident import coverage

    from test_coincident import floor_and_cube

    floor, tris = floor_and_cube(0.0)
    P = floor.positions
    under = np.flatnonzero(np.abs(P[:, :2] - 0.1).max(axis=1) < 0.2 - 1e-9)
    c = P[under] + [0.0, 0.0, 5e-5]
    unc, _ = coverage(c, np.tile([0.0, 0.0, 1.0], (len(c), 1)), np.full(len(c), 0.1), tris)
    assert np.all(unc == 0)


def test_a_texel_half_a_mm_under_overlapping_slabs_is_not_covered_by_them():
    # Discs of mixed sizes (a bake's vertices and texels together): a 1 m disc makes every disc within 8 mm
    # of an overlap a candidate and the faces' grid 1 mm thick, and a texel (r = 0.01) 0.5 mm under the
    # slabs' overlap is then tested against them: 0.5 mm is far past its own plane tolerance, 1e-3 r = 1e-5 m
    # (mutant: 1e-3 / r, 0.1 m).
    from detp_bake.detp_addon.coincident import coverage

    tris = np.concatenate([_slab_tris(-1.0, 0.2, 12), _slab_tris(-0.2, 1.0, 12)])
    c = np.array([[0.0, 0.0, -0.0005], [0.0, 0.0, 0.0], [0.1, 0.3, 0.0]])  # (the 1 m disc in the strip too)
    unc, _ = coverage(c, np.tile([0.0, 0.0, 1.0], (3, 1)), np.array([0.01, 0.01, 1.0]), tris)
    np.testing.assert_array_equal(unc, [1.0, 0.0, 0.0])


# -- emission.py: the point light as Cycles defines it -----------------------------------------------------
def test_a_soft_spots_photons_fill_the_cone_its_disc_can_light():
    # Soft falloff on a spot: its photons leave the centre, uniform over the cone of half-angle
    # spot_size / 2 + atan(R / d_min), d_min the nearest triangle's box (a floor 2 m under it here), that the
    # disc's points can light through the spot's cone (mutant: spot_size / 2 alone, the cone of the centre).
    # 4,000 uniform draws: the widest within 1e-3 rad of that half-angle (that rim is 0.31% of the cone's solid
    # angle: P(no draw in it) = 0.9969^4000 ~ 4e-6), none past it, each carrying I x the cone's solid angle / n.
    from detp_bake.detp_addon.emission import SpotEmitter
    from detp_bake.detp_addon.scene import SpotLight

    floor = mesh_from("floor", *grid((-2, -2, 0), (4, 0, 0), (0, 4, 0), 2, 2))[1]
    pos = np.array([0.5, -1.0, 2.0])
    e = SpotEmitter(SpotLight(pos, np.array([0.0, 0.0, -1.0]), np.full(3, 10.0), spot_size=1.0, blend=0.1,
                              radius=0.25, soft_falloff=True), floor)
    o, d, phi, extra = e.sample(np.random.default_rng(1), 4000, 4000)
    beta = 0.5 + math.atan(0.25 / 2.0)
    ang = np.arccos(np.clip(-d[:, 2], -1, 1))
    assert np.array_equal(o, np.broadcast_to(pos, o.shape)) and extra["disc_uv"].shape == (4000, 2)
    assert ang.max() <= beta + 1e-9 and ang.max() > beta - 1e-3
    np.testing.assert_allclose(phi.sum(axis=0), 10.0 / (4 * math.pi) * 2 * math.pi * (1 - math.cos(beta)),
                               rtol=1e-12)


def _sphere(R, z, triangles, power=10.0):
    from detp_bake.detp_addon.emission import PointEmitter
    from detp_bake.detp_addon.scene import PointLight

    return PointEmitter(PointLight(np.array([0.0, 0.0, z]), np.full(3, power), radius=R), triangles)


def test_a_sphere_light_the_floor_cuts_through_emits_its_power_each_way():
    # A sphere light emits P outward and P inward (the same radiance seen from outside and inside); a floor
    # through it receives both, so the emitter's power is 2P (mutant: P ** 2), and one above the floor P.
    floor = mesh_from("floor", *grid((-2, -2, 0), (4, 0, 0), (0, 4, 0), 2, 2))[1]
    through, above = _sphere(0.5, 0.3, floor), _sphere(0.5, 1.0, floor)
    assert (through.outward, through.inward) == (True, True)
    np.testing.assert_array_equal(through.power, [20.0, 20.0, 20.0])
    assert (above.outward, above.inward) == (True, False)
    np.testing.assert_array_equal(above.power, [10.0, 10.0, 10.0])


def test_an_inward_photon_ends_where_its_chord_meets_the_sphere_again():
    # tmax = 2 R cos, the chord from the photon's start on the sphere along its inward direction (mutant:
    # 2 ** R cos, right only for R = 1); outward photons run on (inf).
    floor = mesh_from("floor", *grid((-2, -2, 0), (4, 0, 0), (0, 4, 0), 2, 2))[1]
    for R in (0.5, 3.0):
        e = _sphere(R, 0.3, floor)
        o, d, phi, extra = e.sample(np.random.default_rng(2), 2000, 2000)
        t = extra["tmax"]
        inward = np.isfinite(t)
        assert 0.4 < inward.mean() < 0.6 if e.outward else inward.all()
        end = o[inward] + t[inward, None] * d[inward]
        np.testing.assert_allclose(np.linalg.norm(end - [0.0, 0.0, 0.3], axis=1), R, rtol=1e-9)


# -- planes.py: the plane index's construction -------------------------------------------------------------
def test_a_sparse_plane_groups_cell_table_is_bounded():
    # Three 1 cm discs 10 m apart in one plane group: cells of 0.35 median radii would be (10 / 0.0035)^2 =
    # 8 M (64 MB of counts; 100 m apart, 6 GB). They grow until the table is at most max(4 M (2 R / h + 1)^2,
    # 65,536) cells (mutant: the sparse group's loop never entered).
    from detp_bake.detp_addon import planes as PL

    c = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    idx = PL.PlaneIndex(c, n, np.full(3, 0.01), np.zeros(3, np.int64))
    assert int(idx.base[-1]) <= 1 << 16


# -- denoise.py --------------------------------------------------------------------------------------------
def _chain(M=9):
    x = np.arange(M) * 0.1
    P = np.column_stack([x, np.zeros(M), np.zeros(M)])
    return x, P, np.tile([0.0, 0.0, 1.0], (M, 1)), np.column_stack([np.arange(M - 1), np.arange(1, M)])


def test_a_row_of_vertices_one_wide_is_filtered():
    # A strip one vertex wide (a thin rail): every neighbour lies on one line, so the fit's sideways slope is
    # held only by the ridge; the row is filtered all the same and a linear field along it passes (to the
    # ridge's 7e-4 at the two ends) (mutant: the ridge RIDGE ** S00, which is 0 here: a singular fit, and the
    # whole row left unfiltered).
    from detp_bake.detp_addon.denoise import mesh_filter

    x, P, N, E = _chain()
    f = 1.0 + x
    F = mesh_filter(f, np.full(len(x), 0.05), E, P, N, np.full(len(x), 0.1), k=np.inf)
    assert F.stats["filtered"] == len(x) and F.stats["variance_ratio_median"] < 1
    assert np.abs(F.apply(f) - f).max() < 2e-3 * f.mean()


@pytest.mark.parametrize("strength", [0.0, -1.0, np.nan, "strong"])
def test_the_filter_refuses_a_strength_that_is_not_positive(strength):
    # strength 0 is no reach at all: refused, as the settings' range (0.05 to 4) does (mutant: >= 0).
    from detp_bake.detp_addon.denoise import DenoiseError, mesh_filter

    x, P, N, E = _chain()
    with pytest.raises(DenoiseError, match="the denoise strength must be > 0"):
        mesh_filter(1.0 + x, np.full(len(x), 0.05), E, P, N, np.full(len(x), 0.1), strength=strength)


def test_the_3x3_inverses_by_cofactors_are_inverses():
    # The filter's fits invert their 3 x 3 normal matrices by cofactors; the slopes (the second pass's plane)
    # read the whole inverse, not only its first column (mutant: one cofactor's product as a quotient).
    from detp_bake.detp_addon.denoise import _inv3

    A = np.random.default_rng(3).normal(size=(50, 3, 3))
    S = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    np.testing.assert_allclose(_inv3(S) @ S, np.broadcast_to(np.eye(3), S.shape), atol=1e-9)


def test_a_texel_plan_of_other_settings_is_not_reused():
    # texel_filter reuses a TexelPlan only if it was made with these settings: one made at strength 1 serves
    # strength 1, and one asked for at strength 2 gets a new plan (mutant: the match test negated, which
    # reused the strength-1 neighbourhoods at 2 and rebuilt a matching plan).
    from detp_bake.detp_addon.denoise import TexelPlan, texel_filter

    W = 8
    iy, ix = np.divmod(np.arange(W * W), W)
    P = np.column_stack([0.05 * ix, 0.05 * iy, np.zeros(W * W)])
    N = np.tile([0.0, 0.0, 1.0], (W * W, 1))
    r = np.full(W * W, 0.05)
    e2d, island = np.arange(W * W), np.zeros(W * W, np.int64)
    f = 1.0 + np.random.default_rng(4).normal(0.0, 0.05, W * W)
    sig = np.full(W * W, 0.05)
    plan = TexelPlan(e2d, island, W, P, N, r, strength=1.0)
    for s in (1.0, 2.0):
        fresh = texel_filter(f, sig, e2d, island, W, P, N, r, strength=s).apply(f)
        reused = texel_filter(f, sig, e2d, island, W, P, N, r, strength=s, plan=plan).apply(f)
        np.testing.assert_array_equal(reused, fresh)
    one = texel_filter(f, sig, e2d, island, W, P, N, r, strength=1.0).apply(f)
    assert not np.array_equal(one, fresh)  # (the two strengths do differ here)


def test_a_gradient_steeper_than_the_edge_test_is_not_taken_for_an_edge():
    # A noise-free plane rising 1.5 per metre on a 9 x 9 grid of 0.1 m (sigma 0.05, reach 0.24 m): the far
    # neighbours differ from the element by 0.3, past the statistical test's 3 sigma sqrt 2 = 0.21, but lie on
    # the plane the first pass fits from the near ones, so the second pass (residuals from that plane) keeps
    # every one (mutant: the first pass without neighbours, so the second tests plain differences: 28% of
    # the neighbours stopped).
    from detp_bake.detp_addon.denoise import mesh_filter

    W = 9
    iy, ix = np.divmod(np.arange(W * W), W)
    P = np.column_stack([0.1 * ix, 0.1 * iy, np.zeros(W * W)])
    idx = np.arange(W * W).reshape(W, W)
    E = np.concatenate([np.column_stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()]),
                        np.column_stack([idx[:-1].ravel(), idx[1:].ravel()])])
    f = 1.0 + 1.5 * P[:, 0]
    F = mesh_filter(f, np.full(W * W, 0.05), E, P, np.tile([0.0, 0.0, 1.0], (W * W, 1)), np.full(W * W, 0.12))
    assert F.stats["filtered"] == W * W and F.stats["stopped_fraction"] == 0.0
    assert np.abs(F.apply(f) - f).max() < 2e-3 * f.mean()


def test_a_texels_neighbours_on_a_coarser_step_lie_all_round_it():
    # Texels of 0.05 m with discs of 0.1 m: the reach (0.2 m) is 4 texels, so neighbours are taken on a grid of
    # steps of 2 texels; an interior texel's filter then reads 8 neighbours placed symmetrically about it
    # (mutant: dy ** step for dy * step, which folds the rows below onto those above).
    from detp_bake.detp_addon.denoise import texel_filter

    W = 16
    iy, ix = np.divmod(np.arange(W * W), W)
    P = np.column_stack([0.05 * ix, 0.05 * iy, np.zeros(W * W)])
    F = texel_filter(np.ones(W * W), np.full(W * W, 0.05), np.arange(W * W), np.zeros(W * W, np.int64), W, P,
                     np.tile([0.0, 0.0, 1.0], (W * W, 1)), np.full(W * W, 0.1), k=np.inf)
    e = 8 * W + 8  # an interior texel
    if getattr(F, "rows", None) is None:  # the dense grid form (denoise.GridFilter): column e is its row
        # (its float32 kernel leaves a weight of rounding, ~1e-8, on one side of the reach's rim at 4 texels:
        # only weights above 1e-4 of the largest are read as neighbours)
        cols, w = F.cols[:, e], F.weights[:, e]
        sel = (cols != e) & (np.abs(w) > 1e-4 * np.abs(w).max())
        nb = cols[sel]
    else:
        sel = (F.rows == e) & (F.cols != e) & (F.weights != 0)
        nb = F.cols[sel]
    off = {(int(ix[j] - ix[e]), int(iy[j] - iy[e])) for j in nb}
    assert off == {(-dx, -dy) for dx, dy in off} and len(off) == 8, sorted(off)


# -- discs.py: the strip discs of a column, the disc count (issue 23) --------------------------------------
def _patch(k_across, k_along=None, th=0.3):
    """Two discs at one vertex (the origin, facing +z) with two neighbours across (in the xz plane, at angle th
    on circles of curvature k_across[0] towards -x and k_across[1] towards +x) and, with ``k_along``, two along
    (the yz plane, a circle of that curvature): strip_chords' arguments. A neighbour at angle th on a circle of
    radius R is at h = R (1 - cos th), s = R sin th: k = 2 h / s^2 = 1 / R exactly as strip_chords measures it
    with R = 2 / (k (1 + cos th))."""
    R = lambda k: 2.0 / (k * (1 + np.cos(th)))  # noqa: E731
    P = [[0.0, 0.0, 0.0]] + [[s * R(k) * np.sin(th), 0.0, -R(k) * (1 - np.cos(th))]
                             for s, k in zip((-1, 1), k_across)]
    if k_along is not None:
        P += [[0.0, s * R(k_along) * np.sin(th), -R(k_along) * (1 - np.cos(th))] for s in (-1, 1)]
    P = np.array(P)
    edges = np.array([[0, k] for k in range(1, len(P))])
    up = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    return P, edges, up, np.array([0, 0]), up[:2], np.array([0.5, 0.5])


def test_a_strip_is_cut_at_the_curvature_caps_width_across_the_most_curved_direction():
    # Curvature across from the most curved neighbour (+x here: k1 = 10, the other 8), along k2 = k1 / 20 <=
    # k1 / 16: a strip. Its two chords: +-x (the most curved direction both ways), at w = sqrt(bias / 0.75) / k1
    # from the centre; its radius the along cap, sqrt(bias / 0.75) / k2 = 20 w (under the spacing's 0.5). Both
    # discs alike (the first one's entries end where the second's begin). Exact (mutants: each disc's most
    # curved neighbour taken as its second most curved, bias * 0.75, both chords on one side, k2 <= 0).
    from detp_bake.detp_addon.discs import strip_chords
    bias = 0.01
    w = np.sqrt(bias / 0.75) / 10.0
    radii, chords = strip_chords(*_patch((8.0, 10.0), k_along=0.5), bias)
    assert chords is not None
    np.testing.assert_allclose(radii, [20 * w, 20 * w], rtol=1e-9)
    for d in range(2):
        assert sorted(map(tuple, np.round(chords[d, :, :3], 12))) == [(-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)]
        np.testing.assert_allclose(chords[d, :, 3], [w, w], rtol=1e-9)


def test_a_surface_curved_a_quarter_as_much_along_or_unsupported_along_gets_no_strip():
    # Curvature along a quarter of that across (k 0.8 and 0.2: a barrel, no cylinder) is no strip, though the
    # strip would fit (r = 0.5 > 2 w = 0.29): the ratio test alone refuses it (mutants: k2 ** 16 and k2 / 16).
    # With no neighbour along at all (k2 = -1) nothing says the surface is flat along: no strip either.
    from detp_bake.detp_addon.discs import strip_chords
    radii, chords = strip_chords(*_patch((0.8, 0.8), k_along=0.2), 0.01)
    assert chords is None and list(radii) == [0.5, 0.5]
    radii, chords = strip_chords(*_patch((8.0, 10.0)), 0.01)
    assert chords is None and list(radii) == [0.5, 0.5]


def test_the_disc_count_is_the_number_of_discs_built():
    # One disc per vertex and normal of its faces (memory_budget.check_discs counts with it): a flat 3 x 3 grid
    # has 16 (mutant: 0 for every mesh that has corners).
    from detp_bake.detp_addon.discs import build_discs, disc_count
    from test_engine import _plane_mesh

    _tris, mesh = _plane_mesh(3, 1.0, name="grid")
    assert disc_count(mesh) == len(build_discs(mesh)) == 16


# -- clipping.py: the chords' side rule in the recentring (issue 23) ----------------------------------------
def test_a_neighbour_is_beyond_a_chord_only_past_its_tolerance():
    # Disc 0 (r = 0.1) is cut by one chord u = +x at D = 0.05; a neighbour is beyond it where u.(c_j - c_0) >
    # D + ACROSS_TOL r: at D + 0.5 tol r and D - 0.5 tol r it is not (a vertex on the wall's line is on its own
    # side), at D + 1.5 tol r it is; disc 1 has no chord: nothing is beyond it (mutant: D - tol r).
    from detp_bake.detp_addon.clipping import ACROSS_TOL, MAX_CHORDS, NO_CLIP, beyond_chords
    r, D = 0.1, 0.05
    x = [0.0, 0.0, D + 0.5 * ACROSS_TOL * r, D - 0.5 * ACROSS_TOL * r, D + 1.5 * ACROSS_TOL * r]
    centers = np.column_stack([x, [0.0, 0.3, 0.01, -0.02, 0.03], np.zeros(5)])
    clip = np.zeros((5, MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    clip[0, 0] = [1.0, 0.0, 0.0, D]
    radii = np.full(5, r)
    i, j = np.array([0, 0, 0, 0, 1, 1]), np.array([2, 3, 4, 1, 4, 0])
    assert beyond_chords(clip, radii, centers, i, j).tolist() == [False, False, True, False, False, False]
    # No chords at all (a bake without clipping): nothing is beyond anything (mutant: 'clip is None and no
    # pairs', which read the chords of None).
    assert beyond_chords(None, radii, centers, i, j).tolist() == [False] * 6
    # Disc 0 with every chord slot used (a corner of MAX_CHORDS walls): still cut (mutant: 'some' as the discs
    # with an unused slot, D > NO_CLIP / 2, which left it out).
    full = clip.copy()
    full[0, :] = [1.0, 0.0, 0.0, D]
    assert beyond_chords(full, radii, centers, i, j).tolist() == [False, False, True, False, False, False]


@pytest.mark.parametrize("h", [0.001, 10.0])
def test_recentring_a_linear_field_does_not_depend_on_the_meshs_scale(h):
    # The span test (det of the normal equations against min_det of their squared trace) is scale-free: a
    # grid of 1 mm or of 10 m spacing is recentred to E(c) exactly, as the 0.1 m grid of test_clipping
    # (mutant: the trace not squared, which refuses every disc of the 1 mm grid).
    xs = (np.arange(7) - 3) * h
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    c = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(49).reshape(7, 7)
    pairs = np.concatenate([np.column_stack([idx[:-1].ravel(), idx[1:].ravel()]),
                            np.column_stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()])])
    from detp_bake.detp_addon.clipping import recentre
    rng = np.random.default_rng(3)
    off = np.zeros_like(c)
    cut = rng.random(len(c)) < 0.4
    off[cut, :2] = rng.uniform(-0.2 * h, 0.2 * h, (cut.sum(), 2))
    field = lambda p: (2 + (3 * p[:, 0] - 1.5 * p[:, 1]) * 0.1 / h)[:, None] * np.ones(3)  # noqa: E731
    got = recentre(field(c + off), c, np.tile([0.0, 0.0, 1.0], (len(c), 1)), off, pairs)
    np.testing.assert_allclose(got, field(c), rtol=1e-9)


def test_recentring_fits_the_gradient_to_the_two_ring_by_least_squares():
    # A curved field (a linear one is recovered from any neighbours that span the plane, so it cannot tell
    # which were gathered): E = 1 + x^2 + 0.5 y^2 + xy on a 0.1 m grid, one cut disc at the centre reading E at
    # its centroid c + o. recentre's value is E(c + o) - g.o with g the least-squares gradient over its
    # neighbours up to two edges away (the 12 grid points within two steps), each read at its centre: that
    # fit done here with numpy's lstsq, to float precision (mutant: the second ring gathered at the wrong
    # offsets).
    from detp_bake.detp_addon.clipping import recentre
    xs = (np.arange(7) - 3) * 0.1
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    c = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    idx = np.arange(49).reshape(7, 7)
    pairs = np.concatenate([np.column_stack([idx[:-1].ravel(), idx[1:].ravel()]),
                            np.column_stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()])])
    off = np.zeros_like(c)
    k = idx[3, 3]
    off[k, :2] = [0.02, 0.01]
    E = lambda p: 1 + p[:, 0] ** 2 + 0.5 * p[:, 1] ** 2 + p[:, 0] * p[:, 1]  # noqa: E731
    vals = (E(c + off)[:, None] * [1.0, 2.0, 0.5])
    got = recentre(vals, c, np.tile([0.0, 0.0, 1.0], (49, 1)), off, pairs)
    ring = np.abs(X.ravel() - X.ravel()[k]) + np.abs(Y.ravel() - Y.ravel()[k]) < 0.2 + 1e-9
    ring[k] = False
    assert ring.sum() == 12
    x0 = c[k] + off[k]
    g, *_ = np.linalg.lstsq(c[ring, :2] - x0[:2], E(c[ring]) - E(x0[None]), rcond=None)
    want = E(x0[None])[0] - g @ off[k, :2]
    np.testing.assert_allclose(got[k], want * np.array([1.0, 2.0, 0.5]), rtol=1e-12)
    np.testing.assert_array_equal(np.delete(got, k, 0), np.delete(vals, k, 0))


# -- coincident.py: the sound triangles and the plane prefilter of coincident_pairs (issue 26) -------------
def test_sound_is_the_same_at_any_size():
    # _sound is a shape test (twice the area over the longest edge squared) and a conditioning test (reach over
    # the longest edge): scaling a triangle about the origin changes neither. A right triangle is sound and a
    # 1 : 1e-3 sliver is not at 0.01x and at 10x as at 1x (mutant: SOUND_SHAPE / l2, which makes the 10x sliver
    # sound and the 0.01x right triangle not).
    from detp_bake.detp_addon import coincident as C
    right = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]) + [0.2, 0.3, 0]
    sliver = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1e-3, 0]]) + [0.2, 0.3, 0]
    for s in (0.01, 1.0, 10.0):
        tri = np.stack([right, sliver]) * s
        fn, _ = C._unit_normals(tri)
        assert C._sound(tri, fn).tolist() == [True, False], s


def test_faces_tilted_within_the_normal_key_over_each_other_are_a_pair():
    # Two 0.1 m triangles, one over the other, the second tilted 3e-5 rad about its centroid (within the 1e-4
    # normal key, so one group): its vertices lie up to ~2e-6 off the first's plane, over the scene's tolerance
    # (1e-6 x its 0.1 m: 1e-7) but within the allowance the key's spread in normals makes over a face, 4e-4 x
    # the median face size (4e-5 here): a pair, as the every-pair reference (offsets within the tolerance,
    # _overlap_2d) finds it (mutant: 1e-4 x h ** 4, 4e-8 here).
    from detp_bake.detp_addon import coincident as C
    from test_coincident_pairs import reference_pairs
    a = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    cen = a.mean(axis=0)
    t = 3e-5
    rot = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    b = (a - cen) @ rot.T + cen
    tri = np.stack([a, b])
    assert np.abs(b[:, 2]).max() > 10 * C.SCENE_TOL * 0.1
    I, J = C.coincident_pairs(tri)
    assert list(zip(I.tolist(), J.tolist())) == [(0, 1)] == reference_pairs(tri)


# -- scene.py: the Portal record (issue 26) ----------------------------------------------------------------
def test_a_portals_corners_are_its_centre_plus_and_minus_its_half_extents_and_bound_the_scene():
    # corners() = c +- u +- v (u, v the half-extent vectors; their order is no part of it: the bounds read
    # them), and the scene's bounds hold them: a portal outside the geometry's box widens it, so the sun's and
    # the world's disc covers the portal (mutants: a ** u, b ** v, whose (-1) ** 0.5 are NaN corners the
    # bounds then skip; the -u side's corners made +u).
    from detp_bake.detp_addon.scene import Portal, Scene
    p = Portal(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.0, 0.0]), np.array([0.0, 0.25, 0.25]), np.array([0.0, 0, -1]),
               name="Window")
    want = [[x, y, z] for x, y, z in ((0.5, 1.75, 2.75), (0.5, 2.25, 3.25), (1.5, 1.75, 2.75), (1.5, 2.25, 3.25))]
    np.testing.assert_array_equal(sorted(map(tuple, p.corners())), want)
    assert p.area == 4 * 0.5 * np.hypot(0.25, 0.25)
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    sc = Scene(tri, np.full((1, 3), 0.5), np.zeros((1, 3)), portals=[p])
    lo, hi = sc.bounds()
    np.testing.assert_array_equal(lo, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(hi, [1.5, 2.25, 3.25])


# -- pieces.py: lightmaps in pieces (issue 24) -------------------------------------------------------------
def test_only_a_denoised_fixed_count_qmc_bake_in_this_process_calibrates_the_noise_over_all_pieces():
    # _calibrate's rule (pieces.py's doc): the pieces share one QMC noise factor, measured first over every
    # texel, where the denoiser reads the noise and the photon count is fixed; an open-ended bake (quality or
    # time budget) and a cluster's measure it per piece; random sampling has no QMC factor (mutant: quality < 0
    # taken for adaptive).
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.detp_addon.pieces import _calibrate
    base = dict(backend="CPU", denoise=True)
    assert _calibrate(BakeSettings(**base))
    assert not _calibrate(BakeSettings(**dict(base, denoise=False)))
    assert not _calibrate(BakeSettings(**base, quality=0.05))
    assert not _calibrate(BakeSettings(**base, time_budget=30.0))
    assert not _calibrate(BakeSettings(**base, sampler="random"))
    assert not _calibrate(BakeSettings(**base, cluster_workers=2))


def test_a_denoised_map_in_pieces_numbers_its_pieces_and_reports_its_expected_error():
    # Two 128 x 128 maps in bands of 48 rows: 6 pieces, logged 1 to 6 in order in the noise's calibration and
    # in the bake; the report's denoise record carries the expected error measured (the report's own, over
    # the texels the pieces keep), within the 10% that test_lightmap_pieces allows between one bake and the
    # pieces (the QMC factor of the stop rule's per piece) (mutants: piece {done - 1}; the expected error given
    # only where it was not measured).
    import re
    from test_lightmap_pieces import _both
    one, many, lines = _both(denoise=True, rows=48)
    for what in ("the noise's calibration", "rows of halo"):
        nums = [int(m.group(1)) for ln in lines if what in ln for m in [re.search(r"\(piece (\d+) of 6, ", ln)]]
        assert nums == [1, 2, 3, 4, 5, 6], (what, lines)
    d = many[0].denoise
    assert d["measured"] and d["pieces"] == 6
    assert d["expected_relative_rmse"] == many[0].expected_error
    assert d["expected_relative_rmse"] == pytest.approx(one[0].denoise["expected_relative_rmse"], rel=0.1)
    # The whole map's texel tables are int32 below 2^31 texels, as memory_budget's estimate counts them
    # (mutant: W ** H for W * H, which made them int64).
    for td in many[1]:
        assert td.discs.element_to_disc.dtype == np.int32 and td.island.dtype == np.int32


def test_a_source_without_vertex_indices_takes_each_triangles_corners_as_its_own():
    # tri_verts None: the islands are those of unshared corners, 0..3T-1 (mutant: 3 ** T of them, which
    # cannot be reshaped), and a band of rows is made from them.
    from detp_bake.detp_addon import texels as tx
    from test_lightmap_pieces import RES, UV, _scene, _sources
    src = _sources(_scene())[0]
    src.tri_verts = None
    lab, n = src.islands()
    want = tx.uv_islands(np.arange(6).reshape(2, 3), UV)
    assert n == want[1] and np.array_equal(lab, want[0])
    band = src.discs(rows=(10, 20))
    assert (band.discs.element_to_disc >= 0).sum() == 10 * RES


def test_the_halo_is_the_denoisers_reach_in_texel_steps_of_a_rotated_uv_map():
    # A UV map turned 30 degrees and scaled by s: one texel step is 1 / (s W) of world length along either
    # texel axis, so the reach rho = strength x RADIUS_FACTOR x r is rho s W steps; the halo is that rounded up
    # (at least STENCIL) plus 2 (pieces.halo_rows' doc). A turned map makes both off-diagonal terms of the
    # texel-space edges non-zero (mutants: the determinant's second product e01 / e10, the
    # inverse's -e10 as +e10).
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.detp_addon.denoise import RADIUS_FACTOR, STENCIL
    from detp_bake.detp_addon.pieces import TexelSource, halo_rows
    W = H = 256
    s = 0.5
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rng = np.random.default_rng(5)  # (triangles of every shape: the step is the map's, not the triangle's)
    P = rng.random((6, 3, 3)) * [1.0, 1.0, 0.0]
    uv = 0.5 + s * (P[..., :2] - 0.5) @ rot.T
    nrm = np.tile([0.0, 0.0, 1.0], (len(P), 3, 1))
    src = TexelSource("turned", P, nrm, uv, np.full((len(P), 3), 0.5), W, H, radius=0.05)
    st = BakeSettings(backend="CPU", denoise=True, denoise_strength=1.3)
    reach = 1.3 * RADIUS_FACTOR * 0.05 * s * W
    assert reach > STENCIL
    assert halo_rows(src, st) == min(H, max(STENCIL, math.ceil(reach)) + 2)


def _fake_report(**kw):
    base = dict(timings={}, warnings=[], photons=1000, segments=2000, backend="CPU", renderer="cpu",
                emitted_power=np.ones(3), stop_reason="photons", light_weights=None, radius_scale=1.0,
                distributed=None, denoise=None, noise_factor=1.0, expected_error=0.1)
    return SimpleNamespace(**dict(base, **kw))


def test_the_pieces_report_adds_their_timings_and_keeps_each_warning_once():
    # _report: timings summed over the pieces, every piece's warnings once in their order, the photon figures
    # the first piece's (each traces the same photons), the expected error sqrt(sum var / n) / (sum E / n)
    # over the texels kept, the noise factor the pieces' median (mutant: the warnings' loop never run).
    from detp_bake.detp_addon.pieces import _report
    reps = [_fake_report(timings={"trace": 1.0, "estimate": 2.0}, warnings=["a"], noise_factor=0.9),
            _fake_report(timings={"trace": 0.5}, warnings=["b", "a"], photons=7, noise_factor=0.7),
            _fake_report(warnings=["c"], noise_factor=0.8)]
    rep = _report(reps, [], [], [], (4, 2.0, 0.09))
    assert rep.timings == {"trace": 1.5, "estimate": 2.0}
    assert rep.warnings == ["a", "b", "c"]
    assert rep.photons == 1000
    assert rep.expected_error == pytest.approx(np.sqrt(0.09 / 4) / (2.0 / 4), rel=1e-12)
    assert rep.noise_factor == pytest.approx(0.8)


def test_the_noise_factor_over_the_pieces_is_the_ratio_of_their_summed_sums(monkeypatch):
    # _noise_factor adds each piece's (n, num, den) (noise.noise_scale's sums over its texels) and applies
    # noise_scale's rule once: k2 = num / den clamped to [0, 1] where n >= 64, else 1. Each piece's bake is
    # replaced by its sums here: 2 pieces of (40, 10, 40) give 0.25 (each alone, 40 < 64, would give 1)
    # (mutant: n <= 64).
    from detp_bake.detp_addon import pieces as PC
    from test_lightmap_pieces import _scene, _settings, _sources
    monkeypatch.setattr(PC, "bake", lambda *a, **k: (40, 10.0, 40.0))
    src = _sources(_scene())[0]
    plans = [(src, 0, [(0, 48), (48, 96)])]
    k2, n = PC._noise_factor(None, plans, _settings(True), {}, None, lambda m: None, 2, {})
    assert k2 == pytest.approx(0.25) and n == 2 * 48 * 128
    k2, _ = PC._noise_factor(None, [(src, 0, [(0, 48)])], _settings(True), {}, None, lambda m: None, 1, {})
    assert k2 == 1.0


def test_a_map_in_pieces_reports_its_progress_in_order():
    # The progress of a bake in pieces runs from 0 to 1 without going back: each piece's own progress is
    # mapped into its share (mutant: n_pass - 1 - (base + f) / n_all, negative and falling).
    from detp_bake.detp_addon.pieces import bake_lightmaps
    from test_lightmap_pieces import RES, _scene, _settings, _sources
    scene = _scene()
    seen = []
    bake_lightmaps(scene, _sources(scene), _settings(False), piece_texels=RES * 64,
                   progress=lambda f, text=None: seen.append(f))
    assert len(seen) > 8 and seen[-1] == 1.0
    assert all(0.0 <= a <= b <= 1.0 for a, b in zip(seen, seen[1:])), seen


@pytest.mark.parametrize("direct", ["shadow_rays", "photons"])
def test_the_pieces_shadow_rays_per_disc_are_set_from_every_texel_of_the_maps(monkeypatch, direct):
    # With automatic shadow rays (direct_samples 0) every piece gets samples_for(photons, 0, all the maps'
    # texels), as one bake of them all sets it, not a piece's count (which would get more); a photon-direct
    # bake's settings are left as they are. The first piece's bake is stopped here, its settings read
    # (mutants: direct != "shadow_rays"; ... or quality <= 0).
    from detp_bake.detp_addon import pieces as PC
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.detp_addon.direct import samples_for
    from test_lightmap_pieces import RES, _scene, _sources

    class Stop(Exception):
        pass

    def fake(scene, discs, settings, **kw):
        raise Stop(settings)
    monkeypatch.setattr(PC, "bake", fake)
    s = BakeSettings(photons=10 ** 8, backend="CPU", direct=direct, denoise=False)
    scene = _scene()
    srcs = _sources(scene)
    texels = sum(len(src.discs().discs) for src in srcs)
    with pytest.raises(Stop) as got:
        PC.bake_lightmaps(scene, srcs, s, piece_texels=RES * 64)
    want = samples_for(10 ** 8, 0, texels) if direct == "shadow_rays" else 0
    assert want != samples_for(10 ** 8, 0, texels // 4) or direct == "photons"
    assert int(got.value.args[0].direct_samples) == want


# -- emission.py: the portal emitters (issue 26) -----------------------------------------------------------
def _portal_bounds():
    from detp_bake.detp_addon.emission import scene_bounds
    from detp_bake.detp_addon.scene import Scene
    tri = np.array([[[0.0, 0, 0], [4, 0, 0], [0, 3, 0]]])
    return scene_bounds(Scene(tri, np.full((1, 3), 0.5), np.zeros((1, 3))))


def test_a_wide_suns_portals_are_picked_by_their_best_cosine_over_the_suns_cone():
    # A sun of angular diameter 0.2 rad (half-angle 0.1): a portal facing it (d . n = 1 at the axis) and one
    # turned 0.05 rad past grazing, which part of the cone still passes inward (its best d . n over the cone
    # is cos(pi/2 + 0.05 - 0.1) = sin 0.05). Each is picked in proportion to A_p x that best cosine; the
    # second is not left out (mutant: the cone's half-angle taken as 0, which gives it no photon).
    from detp_bake.detp_addon.emission import PortalSet, PortalSunEmitter
    from detp_bake.detp_addon.scene import Portal, SunLight
    axis = np.array([0.0, 0.0, -1.0])
    g = np.pi / 2 + 0.05
    n2 = np.array([np.sin(g), 0.0, -np.cos(g)])  # angle g from the axis
    portals = PortalSet([Portal(np.array([1.0, 1, 1]), np.array([0.5, 0, 0]), np.array([0, 0.5, 0]), axis),
                         Portal(np.array([2.0, 1, 1]), np.array([0, 1.0, 0]), np.cross(n2, [0, 1.0, 0]) * 0.5, n2)])
    sun = PortalSunEmitter(SunLight(axis, np.full(3, 2.0), 0.2), _portal_bounds(), portals)
    assert sun.usable
    pick = portals.area * np.array([1.0, np.sin(0.05)])
    np.testing.assert_allclose(sun.pick_prob, pick / pick.sum(), rtol=1e-9)
    # Its photons' directions fill the cone: all within the half-angle, about 19% of them (1 - 0.9^2 of a
    # uniform cone) beyond 0.09 rad; at least 10% of 5,000 asked, 16 standard errors under the 19% (mutant:
    # every photon along the axis, as for a sun of no angle).
    o, d, phi, extra = sun.sample(np.random.default_rng(2), 5_000, 5_000)
    c = d @ axis
    assert c.min() >= np.cos(0.1) - 1e-12 and (c < np.cos(0.09)).mean() > 0.1
    # Unit vectors, uniform about the axis: the mean of each component across it within 5 of its standard
    # errors of 0 (mutants of _cone_dirs: s / sin(ph), an azimuth 2 pi / u).
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    for k in (0, 1):
        assert abs(d[:, k].mean()) < 5 * d[:, k].std() / np.sqrt(len(d)), k


def test_the_worlds_portal_split_photons_leave_along_unit_directions():
    # PortalWorldEmitter: the portal part cosine-weighted about the portal's inward normal, the rest (a share
    # RESIDUAL_SHARE of 20,000) uniform on the sphere: every direction a unit vector (mutant: the rest's
    # s / sin(ph) for s sin(ph)).
    from detp_bake.detp_addon.emission import PortalSet, PortalWorldEmitter
    from detp_bake.detp_addon.scene import Portal
    portals = PortalSet([Portal(np.array([1.0, 1, 1]), np.array([0.5, 0, 0]), np.array([0, 0.5, 0]),
                                np.array([0.0, 0, -1]))])
    em = PortalWorldEmitter(np.full(3, 0.5), _portal_bounds(), portals)
    o, d, phi, extra = em.sample(np.random.default_rng(1), 20_000, 20_000)
    assert em.residual * 20_000 > 500
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)


@pytest.mark.parametrize("size", [0.8, 8.0])
def test_the_portal_photons_offset_is_the_tracers_epsilon_and_the_split_power_over_its_share(size):
    # A portal photon starts the tracer's epsilon inside the portal and the rest's first segments end that
    # far past it, so the two parts meet where the tracer's own epsilon (PhotonTracer.eps) puts them, in a
    # scene smaller than 1 m as in a larger one (mutant: 1e-5 ** R). The world's split power (what the photon
    # split over the lights reads) is the portal part's pi L A over its share of the photons, 1 -
    # RESIDUAL_SHARE (mutant: times it); the sun's likewise.
    from detp_bake.detp_addon.emission import (RESIDUAL_SHARE, PortalSet, PortalSunEmitter, PortalWorldEmitter,
                                               scene_bounds)
    from detp_bake.detp_addon.photons import PhotonTracer
    from detp_bake.detp_addon.scene import Portal, Scene, SunLight
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]]) * size
    p = Portal(np.array([0.3, 0.3, 0.5]) * size, np.array([0.1, 0, 0]) * size, np.array([0, 0.1, 0]) * size,
               np.array([0.0, 0, -1]))
    scene = Scene(tri, np.full((1, 3), 0.5), np.zeros((1, 3)), world=np.full(3, 0.5), portals=[p])
    em = PortalWorldEmitter(np.full(3, 0.5), scene_bounds(scene), PortalSet([p]))
    assert em.offset == pytest.approx(PhotonTracer(scene).eps, rel=1e-12)
    np.testing.assert_allclose(em.power, 0.5 * np.pi * p.area / (1.0 - RESIDUAL_SHARE), rtol=1e-12)
    # The sun's: strength x the portals' area projected on its axis, over the same share (mutant: 1 + it).
    sun = PortalSunEmitter(SunLight(np.array([0.0, 0, -1]), np.full(3, 2.0), 0.0), scene_bounds(scene),
                           PortalSet([p]))
    np.testing.assert_allclose(sun.power, 2.0 * p.area / (1.0 - RESIDUAL_SHARE), rtol=1e-12)


# -- denoise.py, the texel filter's grid code (TexelPlan, GridFilter, _sym3_inverse; issue 28) --------------
def _texel_plane(W=12, h=0.05, rot=None):
    """A W x W texel grid on a plane of texels h metres apart, one island, each texel its own disc; ``rot`` a
    3 x 3 rotation applied to the positions and normals (the plane turned in space, the UV layout the same).
    Discs of 2.3 h: the reach rho = 4.6 h, a step of 2 texels, every candidate (at most 4 h away) off its rim."""
    iy, ix = np.divmod(np.arange(W * W), W)
    P = np.column_stack([h * ix, h * iy, np.zeros(W * W)]) + [0.3, -0.2, 0.1]
    N = np.tile([0.0, 0.0, 1.0], (W * W, 1))
    if rot is not None:
        P, N = P @ rot.T, N @ rot.T
    return np.arange(W * W), np.zeros(W * W, np.int64), W, P, N, np.full(W * W, 2.3 * h)


def _rotation(seed=5):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_a_texel_plan_is_the_same_for_its_plane_turned_in_space():
    # The plan's neighbour kernel 1 - |d|^2 / rho^2 and the offsets' tangent coordinates (u1, u2) = d.(t1, t2) /
    # rho are distances in the plane: the same grid turned in space (a rotation taking z off every axis) gets
    # the same neighbours, the same kernel and the same u1^2 + u2^2 (the basis itself turns), and in the plane
    # u1^2 + u2^2 = |d|^2 / rho^2 = 1 - kernel. float32 offsets of ~0.2 m over rho: 1e-5 is ~100 of their
    # roundings (mutants: the z term of |d|^2 subtracted; the y term of u2 subtracted).
    from detp_bake.detp_addon.denoise import TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    flat = TexelPlan(e2d, isl, W, P, N, r)
    e2d, isl, W, P, N, r = _texel_plane(rot=_rotation())
    turned = TexelPlan(e2d, isl, W, P, N, r)
    live = flat.kern > 0
    assert live.sum() > 6 * W * W  # the 8 x 8 interior texels have their 12 candidates
    np.testing.assert_array_equal(turned.J, flat.J)
    np.testing.assert_array_equal(turned.kern > 0, live)
    np.testing.assert_allclose(turned.kern, flat.kern, atol=1e-5)
    for plan in (flat, turned):
        uu = plan.u1.astype(np.float64) ** 2 + plan.u2.astype(np.float64) ** 2
        np.testing.assert_allclose(uu[live], 1.0 - plan.kern[live], atol=1e-5)


def _assert_no_neighbour_across(W, h, P, N, side):
    """The texel filter's plan on a W x W grid of texels at P, N (reach 2.3 h): no texel takes a neighbour on
    the other ``side`` of the crease, every texel has one, and candidates across exist (so the test bites)."""
    from detp_bake.detp_addon.denoise import TexelPlan

    plan = TexelPlan(np.arange(W * W), np.zeros(W * W, np.int64), W, P, N, np.full(W * W, 2.3 * h))
    live = plan.kern > 0
    same = side[plan.J] == side[None, :]
    assert not (live & ~same).any()
    assert live.any(axis=0).all() and (~same & (plan.J != np.arange(W * W))).sum() > 2 * W  # (there are some)


def test_a_texel_never_takes_a_neighbour_across_a_crease_of_its_island():
    # One UV island folded at a right angle (a floor and a wall in one chart, normals +z and -x): every
    # neighbour the plan keeps (kernel > 0) faces the way its texel does, and each texel keeps some (mutant:
    # the crease test's >= cos as <=, which keeps only the neighbours across the fold).
    W, h = 12, 0.05
    iy, ix = np.divmod(np.arange(W * W), W)
    wall = ix >= 6
    P = np.column_stack([np.where(wall, 5.5 * h, h * ix), h * iy, np.where(wall, h * (ix - 5.5), 0.0)])
    N = np.where(wall[:, None], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    _assert_no_neighbour_across(W, h, P, N, wall)


def test_a_texels_neighbours_take_it_as_theirs_the_first_texel_too():
    # On a uniform grid the plan's neighbourhoods are symmetric: j is a neighbour of i (kernel > 0) exactly
    # when i is one of j's, texel 0 (the grid's corner) included (mutant: has = J > 0, which drops disc 0 from
    # every neighbourhood).
    from detp_bake.detp_addon.denoise import TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    plan = TexelPlan(e2d, isl, W, P, N, r)
    M = W * W
    live = plan.kern > 0
    i = np.broadcast_to(np.arange(M), plan.J.shape)[live]
    pairs = set(zip(i.tolist(), plan.J[live].tolist()))
    assert pairs == {(j, i) for i, j in pairs}
    assert any(j == 0 for _, j in pairs)


def test_a_texel_never_takes_a_neighbour_of_another_albedo():
    # One island, its left half of albedo 0.2 and its right of 0.8 (past the 0.1 tolerance): every neighbour
    # the plan keeps has its texel's albedo, and each texel keeps some (mutant: the albedo test's <= tol as
    # >=, which keeps only the neighbours across the step).
    from detp_bake.detp_addon.denoise import TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    right = P[:, 0] > P[:, 0].mean()
    alb = np.where(right[:, None], 0.8, 0.2) * np.ones(3)
    plan = TexelPlan(e2d, isl, W, P, N, r, albedo=alb)
    live = plan.kern > 0
    same = right[plan.J] == right[None, :]
    assert not (live & ~same).any()
    assert live.any(axis=0).all() and (~same & (plan.J != np.arange(W * W))).sum() > 2 * W  # (there are some)


@pytest.mark.parametrize("n, width", [(10, 3), (9, 0)])
def test_a_texel_grid_that_does_not_fit_its_width_is_refused(n, width):
    # A grid of n texels is refused unless its width divides it (mutant: the width test's 'or' as 'and', which
    # let 10 texels by at width 3 and divided by a width of 0).
    from detp_bake.detp_addon.denoise import DenoiseError, TexelPlan

    with pytest.raises(DenoiseError, match="the texel grid does not fit its width"):
        TexelPlan(np.arange(n), np.zeros(n, np.int64), width, np.zeros((n, 3)), np.tile([0.0, 0, 1], (n, 1)),
                  np.full(n, 0.1))


def test_a_texel_without_4_neighbours_takes_its_step_from_the_median_spacing():
    # A texel whose four 4-neighbours are empty has no spacing of its own; it takes the grid's median (0.05 m),
    # so with a reach of 4.6 texels its neighbours lie on the same 2-texel grid of steps as everyone's: even
    # offsets, out to 4 texels (mutant: the fallback taken as 1 m where some spacing is known: a step of one
    # texel, odd offsets).
    from detp_bake.detp_addon.denoise import TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    e = 6 * W + 6
    gone = [e - 1, e + 1, e - W, e + W]
    keep = np.setdiff1d(np.arange(W * W), gone)
    grid = np.full(W * W, -1)
    grid[keep] = np.arange(len(keep))
    plan = TexelPlan(grid, np.where(grid >= 0, 0, -1), W, P[keep], N[keep], r[keep])
    me = grid[e]
    nb = keep[plan.J[:, me][plan.kern[:, me] > 0]]
    off = np.column_stack([nb % W - e % W, nb // W - e // W])
    assert len(off) >= 8 and (off % 2 == 0).all() and (np.abs(off).max(axis=1) == 4).any(), off.tolist()


def test_the_texel_filters_variance_ratio_is_its_filtered_texels_median():
    # stats["variance_ratio_median"] (the report's 'noise variance kept') is the median over the filtered texels
    # of the filter's variance over the texel's own, as GridFilter.variance gives it; float32 weights: to 1e-4
    # (mutant: the ratio v / s2 as v * s2).
    from detp_bake.detp_addon.denoise import texel_filter

    e2d, isl, W, P, N, r = _texel_plane()
    s2 = np.full(W * W, 0.05 ** 2)
    f = 1.0 + np.random.default_rng(6).normal(0.0, 0.05, W * W)
    F = texel_filter(f, np.sqrt(s2), e2d, isl, W, P, N, r)
    ratio = F.variance(s2) / s2
    filt = ratio < 1 - 1e-6
    assert F.stats["filtered"] == filt.sum() > W * W // 2
    assert F.stats["variance_ratio_median"] == pytest.approx(np.median(ratio[filt]), rel=1e-4)


# -- operators/oidn.py: Blender's OIDN through the compositor (issue 27) ------------------------------------
def test_oidn_is_available_where_this_blender_has_its_denoise_node_and_oidn():
    # oidn.available() says yes exactly where the build has OIDN, the compositor's Denoise node and node-group
    # compositing (Blender 5.0.1 here: all three); the OIDN tests skip themselves on its answer, so a wrong
    # 'no' would pass them all unseen (mutant: the last return True as False).
    bpy = pytest.importorskip("bpy")
    import _cycles

    from detp_bake.operators import oidn

    has = (bool(getattr(_cycles, "with_openimagedenoise", False)) and hasattr(bpy.types, "CompositorNodeDenoise")
           and "compositing_node_group" in bpy.types.Scene.bl_rna.properties)
    ok, why = oidn.available()
    assert ok == has and (why == "") == has, why


def test_the_dilation_ramp_runs_a_gradient_on_across_the_islands_border():
    # Three island bands across a 32 x 8 map, filled 3 texels out: band 0 (rows 2-7, noisy values) is kept
    # exactly; band 1 (rows 14-17, 4 rows, fewer than RAMP = 6, rising 0.1 per row) has the line fitted to its
    # own texels only and taken on outward, so its gap rows 11-13 and 18-20 get 1 + 0.1 y exactly (linear
    # data: exact to rounding), column 0 included; band 2 (row 27 alone: no line) extends as its value 0.7
    # (mutants: the ramp's gap test as lab <= 0 or island <= 0, its distance by + fy, the inward walk's y step
    # outward, x > 0 for x >= 0, the walk's own texel forced in at every step but the first, or left out).
    from detp_bake.operators import oidn

    H, W = 32, 8
    y = np.mgrid[0:H, 0:W][0].astype(float)
    island = np.full((H, W), -1)
    island[2:8], island[14:18], island[27] = 0, 1, 2
    noisy = np.random.default_rng(7).uniform(0.5, 1.5, (H, W))
    val = np.select([island == 0, island == 1, island == 2], [noisy, 1.0 + 0.1 * y, np.full((H, W), 0.7)], 0.0)
    out = oidn.dilate(val[..., None] * np.ones(3), island, fill_to=3, ramp=True)
    np.testing.assert_array_equal(out[island >= 0], (val[..., None] * np.ones(3))[island >= 0])
    rows1 = np.isin(y, [11, 12, 13, 18, 19, 20])
    np.testing.assert_allclose(out[rows1], (1.0 + 0.1 * y[rows1])[:, None] * np.ones(3), atol=1e-9)
    rows2 = np.isin(y, [24, 25, 26, 28, 29, 30])
    np.testing.assert_allclose(out[rows2], 0.7, atol=1e-12)


@pytest.mark.parametrize("missing", ["cycles", "oidn_flag", "denoise_node", "node_groups"])
def test_oidn_is_not_available_without_each_of_its_parts(monkeypatch, missing):
    # Each part OIDN needs, taken away in turn (no Cycles module, no with_openimagedenoise flag, no compositor
    # Denoise node, a Scene without compositing_node_group): available() says no, naming it (mutants: the
    # ImportError not caught, the missing flag read as True, the no-OIDN and no-node-group answers as True).
    import sys

    pytest.importorskip("bpy")
    from detp_bake.operators import oidn

    cyc = SimpleNamespace(with_openimagedenoise=True)
    bpy = SimpleNamespace(types=SimpleNamespace(CompositorNodeDenoise=object, Scene=SimpleNamespace(
        bl_rna=SimpleNamespace(properties={"compositing_node_group": 1}))))
    monkeypatch.setitem(sys.modules, "bpy", bpy)
    monkeypatch.setitem(sys.modules, "_cycles", cyc)
    assert oidn.available() == (True, "")
    if missing == "cycles":
        monkeypatch.setitem(sys.modules, "_cycles", None)
        why = "no Cycles module"
    elif missing == "oidn_flag":
        monkeypatch.setitem(sys.modules, "_cycles", SimpleNamespace())
        why = "no Open Image Denoise"
    elif missing == "denoise_node":
        del bpy.types.CompositorNodeDenoise
        why = "no compositor Denoise node"
    else:
        bpy.types.Scene.bl_rna.properties = {}
        why = "no node groups"
    ok, said = oidn.available()
    assert not ok and why in said


def test_the_lightmap_albedo_and_normals_are_what_oidn_is_guided_by(monkeypatch):
    # denoise_lightmaps gives the compositor the map's colour, its discs' albedo (0.5 here) and normals (+z),
    # dilated, and reads the result back at the covered texels (mutant: the albedo taken as 1 where the discs
    # have one).
    pytest.importorskip("bpy")
    from detp_bake.operators import oidn
    from test_oidn_blender import _two_islands

    td, v, truth, left = _two_islands()
    seen = {}

    def fake(color, albedo, normal, quality="HIGH"):
        seen.update(albedo=albedo, normal=normal)
        return color

    monkeypatch.setattr(oidn, "run_compositor", fake)
    out = oidn.denoise_lightmaps([td], [v])[0]
    np.testing.assert_allclose(out, v, rtol=1e-12)
    np.testing.assert_allclose(seen["albedo"], 0.5, atol=1e-12)
    np.testing.assert_allclose(seen["normal"], np.broadcast_to([0.0, 0.0, 1.0], seen["normal"].shape), atol=1e-12)


def _oidn_or_skip():
    pytest.importorskip("bpy")
    from detp_bake.operators import oidn

    if not oidn.available()[0]:
        pytest.skip(f"no OIDN here: {oidn.available()[1]}")
    return oidn


def test_a_compositor_render_that_writes_nothing_or_fails_is_said_as_such(monkeypatch):
    # The render writing no image raises OIDNError with that reason as it is, not wrapped as "could not
    # denoise: ..." by the catch-all; Blender's own failure (a RuntimeError of the render) is an OIDNError
    # that says so (mutants: the OIDNError pass-through removed; the catch-all removed).
    oidn = _oidn_or_skip()
    import bpy

    monkeypatch.setattr(bpy, "ops", SimpleNamespace(render=SimpleNamespace(render=lambda **kw: {"FINISHED"})))
    a = np.full((8, 8, 3), 0.5)
    with pytest.raises(oidn.OIDNError, match="^the compositor's render wrote no image$"):
        oidn.run_compositor(a, a, a)

    def refuse(**kw):
        raise RuntimeError("Error: no compositor here")

    monkeypatch.setattr(bpy, "ops", SimpleNamespace(render=SimpleNamespace(render=refuse)))
    with pytest.raises(oidn.OIDNError, match="^Blender's compositor could not denoise: Error: no compositor here"):
        oidn.run_compositor(a, a, a)


def test_the_compositors_temporary_folder_and_render_result_are_removed(monkeypatch):
    # run_compositor writes its render into a folder of its own and removes the file and the folder after, and
    # the 'Render Result' image its render made where there was none (mutants: the file's removal under 'if not
    # exists', which leaves both behind; the Render Result's removal loop skipped).
    oidn = _oidn_or_skip()
    import tempfile

    import bpy

    for im in [im for im in bpy.data.images if im.type == "RENDER_RESULT"]:
        bpy.data.images.remove(im)

    made = []
    mk = tempfile.mkdtemp
    monkeypatch.setattr(oidn.tempfile, "mkdtemp", lambda **kw: made.append(mk(**kw)) or made[-1])
    a = np.full((8, 8, 3), 0.5)
    out = oidn.run_compositor(a, a, a)
    assert out.shape == (8, 8, 3) and len(made) == 1
    assert not os.path.exists(made[0])
    assert not [im.name for im in bpy.data.images if im.type == "RENDER_RESULT"]


# -- operators/oidn.py: the rest of its mutants (issue 28, the complement of the 50% sample) -----------------
def test_without_the_ramp_the_dilation_extends_each_border_value_and_fills_beyond_with_the_mean():
    # dilate's default (no ramp, the albedo's and normals'): a band of rows 10-17 rising 0.1 a row, filled 3
    # rows out, takes its border rows' values on (2.0 above, 2.7 below), not the line (the ramp's); every
    # texel beyond the fill gets the mean of the filled map, (3 x 2.0 + 18.8 + 3 x 2.7) / 14 = 2.35; a map with
    # no island at all stays 0 (mutants: ramp=True as the default; the fill beyond under 'if not
    # empty.any()'; the mean only where nothing is covered, 0 otherwise).
    from detp_bake.operators import oidn

    H, W = 32, 4
    y = np.mgrid[0:H, 0:W][0].astype(float)
    island = np.where((y >= 10) & (y <= 17), 0, -1)
    val = np.where(island == 0, 1.0 + 0.1 * y, 0.0)[..., None] * np.ones(3)
    out = oidn.dilate(val, island, fill_to=3)
    want = np.select([y < 7, y < 10, y < 18, y < 21], [2.35, 2.0, 1.0 + 0.1 * y, 2.7], 2.35)
    np.testing.assert_allclose(out, want[..., None] * np.ones(3), rtol=1e-12)
    np.testing.assert_array_equal(oidn.dilate(np.ones((4, 4, 3)), np.full((4, 4), -1), fill_to=3), 0.0)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_the_dilation_ramp_of_an_island_at_the_maps_far_edge_stops_at_the_edge(axis):
    # An island 4 texels wide against the map's last column (or row), rising 0.1 a texel, with its gap on the
    # inner side: the ramp's walk inward runs past the map's edge (4 < RAMP = 6 steps), so the texels beyond
    # the edge are left out of the fit, which is then exact on the 4 texels: the gap gets 1 + 0.1 x (mutants:
    # x <= W and y <= H, which read past the edge).
    from detp_bake.operators import oidn

    H, W = 8, 16
    x = np.mgrid[0:H, 0:W][1].astype(float)
    island = np.where(x >= 12, 0, -1)
    val = np.where(island == 0, 1.0 + 0.1 * x, 0.0)
    if axis == "y":
        x, island, val = x.T, island.T, val.T
    out = oidn.dilate(val[..., None] * np.ones(3), island, fill_to=3, ramp=True)
    gap = (x >= 9) & (x < 12)
    np.testing.assert_allclose(out[gap], (1.0 + 0.1 * x[gap])[:, None] * np.ones(3), atol=1e-9)
    np.testing.assert_array_equal(out[island >= 0], (val[..., None] * np.ones(3))[island >= 0])


def test_a_temporary_folder_that_cannot_be_removed_does_not_hide_the_compositors_answer(monkeypatch):
    # The clean-up's failure to remove the temporary folder (an OSError of os.rmdir) is swallowed: the caller
    # gets the compositor's own answer, here its render writing no image (mutant: the OSError not caught,
    # which raised in the clean-up instead).
    oidn = _oidn_or_skip()
    import shutil
    import tempfile

    import bpy

    made = []
    mk = tempfile.mkdtemp
    monkeypatch.setattr(oidn.tempfile, "mkdtemp", lambda **kw: made.append(mk(**kw)) or made[-1])
    monkeypatch.setattr(bpy, "ops", SimpleNamespace(render=SimpleNamespace(render=lambda **kw: {"FINISHED"})))

    def refuse(path):
        raise OSError(39, "Directory not empty", path)

    monkeypatch.setattr(oidn.os, "rmdir", refuse)
    a = np.full((8, 8, 3), 0.5)
    try:
        with pytest.raises(oidn.OIDNError, match="^the compositor's render wrote no image$"):
            oidn.run_compositor(a, a, a)
    finally:
        monkeypatch.undo()
        for f in made:
            shutil.rmtree(f, ignore_errors=True)


# -- pieces.py: the rest of its mutants (issue 28, those the 15% sample left) --------------------------------
def test_the_rows_of_a_piece_with_no_texel_are_empty_in_the_whole_maps_grid():
    # The floor's UVs squeezed into the lower half of its map: the pieces of the upper rows cover no texel and
    # are skipped, and their rows stay empty in the whole map's grid (disc -1, island -1), as one bake of the
    # map has them, and so do the empty rows of a piece with texels (mutants: the island table started at +1,
    # which the skipped rows kept; a piece's empty texels written as disc 1).
    from detp_bake.detp_addon.pieces import bake_lightmaps
    from test_lightmap_pieces import RES, _scene, _settings, _sources

    scene = _scene()
    src = _sources(scene)[0]
    src.tri_uv = src.tri_uv * [1.0, 0.5]
    s = _settings(False)
    _rep, one = bake_lightmaps(scene, [src], s, piece_texels=10 ** 9)
    _rep, many = bake_lightmaps(scene, [src], s, piece_texels=RES * 40)
    assert many[0].stats["pieces"] == 4  # (rows 0-39, 40-79: its rows from 65 on empty, 80-119, 120-127)
    upper = slice(RES * RES // 2 + RES, None)  # (the rows past the squeezed UVs' top, and a row's margin)
    assert (one[0].island[upper] == -1).all() and (one[0].discs.element_to_disc[upper] == -1).all()
    assert np.array_equal(many[0].island, one[0].island)
    assert np.array_equal(many[0].discs.element_to_disc, one[0].discs.element_to_disc)


def test_the_noise_calibrations_progress_is_the_first_half_in_order_and_a_zero_denominator_is_no_factor(
        monkeypatch):
    # _noise_factor's pieces report their progress over the first half of the bake (piece k of n at k / 2n:
    # 0 and 0.25 for two), and sums with no variance (den = 0) give no factor (1), not a division by zero
    # and their log lines name their rows; 64 texels in all are enough for a factor (mutants: 0.5 / done /
    # n_all, a division by zero at the first piece; den >= 0; n > 64; the log's last row y1 + 1).
    from detp_bake.detp_addon import pieces as PC
    from test_lightmap_pieces import _scene, _settings, _sources

    src = _sources(_scene())[0]
    plans = [(src, 0, [(0, 48), (48, 96)])]
    seen, lines = [], []
    monkeypatch.setattr(PC, "bake", lambda *a, **k: (40, 10.0, 40.0))
    PC._noise_factor(None, plans, _settings(True), {}, lambda f, text=None: seen.append(f), lines.append, 2, {})
    assert seen == [0.0, 0.25]
    said = [ln.split(" (piece")[0] for ln in lines if "(piece" in ln]
    assert said == ["wall0: texels of rows 0-47", "wall0: texels of rows 48-95"], lines
    monkeypatch.setattr(PC, "bake", lambda *a, **k: (40, 0.0, 0.0))
    k2, _ = PC._noise_factor(None, plans, _settings(True), {}, None, lambda m: None, 2, {})
    assert k2 == 1.0
    # noise_scale's rule at its edge: 64 texels in all are enough (2 pieces of 32: 0.25).
    monkeypatch.setattr(PC, "bake", lambda *a, **k: (32, 10.0, 40.0))
    k2, _ = PC._noise_factor(None, plans, _settings(True), {}, None, lambda m: None, 2, {})
    assert k2 == pytest.approx(0.25)


def test_the_pieces_denoise_record_lists_every_pieces_objects():
    # _report's denoise record: the first piece's, with the objects of every piece in order and the pieces
    # counted (mutant: 'r.denoise and {}', which listed none).
    from detp_bake.detp_addon.pieces import _report

    reps = [_fake_report(denoise={"mode": "TEXEL", "measured": True, "objects": [{"name": "a"}]}),
            _fake_report(denoise={"mode": "TEXEL", "measured": True, "objects": [{"name": "b"}]})]
    rep = _report(reps, [], [], [], (4, 2.0, 0.09))
    assert rep.denoise["objects"] == [{"name": "a"}, {"name": "b"}]
    assert rep.denoise["pieces"] == 2 and rep.denoise["mode"] == "TEXEL"


def test_a_denoised_map_in_pieces_reports_its_progress_in_order_over_both_passes():
    # A denoised bake in pieces runs the pieces twice (the noise's calibration, then the bake): the progress
    # still runs from 0 to 1 without going back, the calibration in the first half and the bake's pieces in
    # the second (mutant: the pieces' share times n_pass instead of over it, past 1).
    from detp_bake.detp_addon.pieces import bake_lightmaps
    from test_lightmap_pieces import RES, _scene, _settings, _sources

    scene = _scene()
    seen = []
    bake_lightmaps(scene, _sources(scene)[:1], _settings(True), piece_texels=RES * 80,
                   progress=lambda f, text=None: seen.append((f, text or "")))
    fs = [f for f, _t in seen]
    assert len(fs) > 8 and fs[-1] == 1.0
    assert all(0.0 <= a <= b <= 1.0 for a, b in zip(fs, fs[1:])), fs
    assert all(f <= 0.5 for f, t in seen if "calibration" in t) and any("calibration" in t for _f, t in seen)


def test_a_map_in_pieces_reports_the_texel_spacing_of_one_bake():
    # The stats of a map in pieces carry the texels' median spacing (the pieces' medians' median): on a square
    # wall mapped uniformly every texel's spacing is the same, so it is one bake's, 2 m / 128 (mutant:
    # 'if not spacing', which said nan).
    from detp_bake.detp_addon.pieces import bake_lightmaps
    from test_lightmap_pieces import RES, _scene, _settings, _sources

    scene = _scene()
    src = _sources(scene)[0]
    s = _settings(False)
    _rep, one = bake_lightmaps(scene, [src], s, piece_texels=10 ** 9)
    _rep, many = bake_lightmaps(scene, [src], s, piece_texels=RES * 32)
    want = one[0].stats["texel_spacing_median"]
    assert want == pytest.approx(2.0 / RES, rel=1e-6)
    assert many[0].stats["texel_spacing_median"] == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("min_radius", [0.0, 0.1])
def test_the_halo_of_automatic_discs_is_their_reach_over_the_texel_spacing(min_radius):
    # With radius 0 (automatic) a texel's disc is radius_scale times the texel spacing, sqrt(world area /
    # texel area) of its triangle, at least min_radius: on a 2 m square mapped onto a 256^2 map the spacing is
    # 2 / 256 m, so the reach is strength x RADIUS_FACTOR x radius_scale texel steps (7.8 for 1.3 x 2 x 3), or
    # min_radius's over the step where that is larger (0.1 m: 33.3) (mutant: the triangles' world area
    # 0.5 ** |cross| for 0.5 |cross|).
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.detp_addon.denoise import RADIUS_FACTOR, STENCIL
    from detp_bake.detp_addon.pieces import TexelSource, halo_rows

    W = H = 256
    P = np.array([[[0, 0, 0], [2, 0, 0], [2, 2, 0]], [[0, 0, 0], [2, 2, 0], [0, 2, 0]]], float)
    uv = P[..., :2] / 2.0
    nrm = np.tile([0.0, 0.0, 1.0], (2, 3, 1))
    src = TexelSource("square", P, nrm, uv, np.full((2, 3), 0.5), W, H, radius=0.0, radius_scale=3.0,
                      min_radius=min_radius)
    st = BakeSettings(backend="CPU", denoise=True, denoise_strength=1.3)
    step = 2.0 / W
    reach = 1.3 * RADIUS_FACTOR * max(3.0 * step, min_radius) / step
    assert reach > STENCIL
    assert halo_rows(src, st) == min(H, max(STENCIL, math.ceil(reach)) + 2)


def test_a_map_in_pieces_says_each_texel_warning_once_as_one_bake_does():
    # A triangle of zero UV area added to the floor: texel_discs warns of it in every piece; the map in pieces
    # says it once, as one bake does (mutant: a piece's warning kept only where it was already there).
    from detp_bake.detp_addon.pieces import bake_lightmaps
    from test_lightmap_pieces import RES, _scene, _settings, _sources

    scene = _scene()
    src = _sources(scene)[0]
    src.tri_pos = np.concatenate([src.tri_pos, [[[0, 0, 0.5], [0.1, 0, 0.5], [0, 0.1, 0.5]]]])
    src.tri_nrm = np.concatenate([src.tri_nrm, np.tile([0.0, 0.0, 1.0], (1, 3, 1))])
    src.tri_uv = np.concatenate([src.tri_uv, np.full((1, 3, 2), 0.3)])
    src.tri_albedo = np.concatenate([src.tri_albedo, [[0.5, 0.5, 0.5]]])
    src.tri_verts = np.concatenate([src.tri_verts, [[4, 5, 6]]])
    s = _settings(False)
    rep1, _m = bake_lightmaps(scene, [src], s, piece_texels=10 ** 9)
    rep2, m2 = bake_lightmaps(scene, [src], s, piece_texels=RES * 32)
    w1 = [w for w in rep1.warnings if "zero UV area" in w]
    w2 = [w for w in rep2.warnings if "zero UV area" in w]
    assert m2[0].stats["pieces"] == 4 and len(w1) == 1 and w2 == w1, (w1, w2)


def test_the_maps_fit_at_once_exactly_up_to_one_pieces_texels():
    # at_once: every map's texels together at most piece_texels is one piece (the budget is what may be used)
    # (mutant: < for <=).
    from detp_bake.detp_addon.pieces import at_once
    from test_lightmap_pieces import RES, _scene, _sources

    srcs = _sources(_scene())
    assert at_once(srcs, 2 * RES * RES) and not at_once(srcs, 2 * RES * RES - 1)


def _square_halo(extra_P, extra_uv):
    """pieces.halo_rows of a 2 x 2 m square's 256^2 map, alone and with one more triangle (world corners
    ``extra_P``, UVs ``extra_uv``): (alone, with it, the map's rows)."""
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.detp_addon.pieces import TexelSource, halo_rows

    W = H = 256
    P = np.array([[[0, 0, 0], [2, 0, 0], [2, 2, 0]], [[0, 0, 0], [2, 2, 0], [0, 2, 0]]], float)
    uv = P[..., :2] / 2.0
    st = BakeSettings(backend="CPU", denoise=True, denoise_strength=1.3)

    def src(P, uv):
        return TexelSource("square", P, np.tile([0.0, 0.0, 1.0], (len(P), 3, 1)), uv, np.full((len(P), 3), 0.5),
                           W, H, radius=0.05)
    both = src(np.concatenate([P, np.asarray(extra_P, float)[None]]),
               np.concatenate([uv, np.asarray(extra_uv, float)[None]]))
    return halo_rows(src(P, uv), st), halo_rows(both, st), H


def test_a_triangle_of_no_world_size_does_not_set_the_halo():
    # A triangle collapsed to a point in the world but not in its UVs has no texel step (0 m a texel): it is
    # left out of the reach, which is the square's (mutant: step >= 0, which took its reach as infinite).
    want, got, H = _square_halo(np.full((3, 3), 1.0), [[0.1, 0.1], [0.2, 0.1], [0.1, 0.2]])
    assert 2 < want < H and got == want


def test_the_pieces_log_names_each_pieces_own_rows():
    # Each piece's log line names the rows it keeps, first to last: 0-47, 48-95, 96-127 of 128 in bands of 48
    # (mutant: the last row said as y1 + 1); without a time budget no share of one is said (mutant:
    # time_budget >= 0).
    from detp_bake.detp_addon.pieces import bake_lightmaps
    from test_lightmap_pieces import RES, _scene, _settings, _sources

    scene = _scene()
    lines = []
    bake_lightmaps(scene, _sources(scene)[:1], _settings(False), piece_texels=RES * 48, log=lines.append)
    said = [ln.split(" (piece")[0] for ln in lines if "(piece" in ln]
    assert said == [f"wall0: texels of rows {a}-{b} of 128" for a, b in ((0, 47), (48, 95), (96, 127))], lines
    assert not any("time budget" in ln for ln in lines)  # (no budget, none shared out)


def test_without_texel_terms_the_pieces_expected_error_is_their_largest():
    # A cluster's bake has no error terms: the expected error over the pieces is then the largest of theirs
    # (mutant: n >= 0, which took no terms as a zero sum: an infinite error).
    from detp_bake.detp_addon.pieces import _report

    reps = [_fake_report(expected_error=0.1), _fake_report(expected_error=0.2)]
    assert _report(reps, [], [], [], None).expected_error == pytest.approx(0.2)


def test_a_map_of_dark_texels_in_pieces_has_an_infinite_expected_error():
    # Texels kept but no light on them (sum E = 0): the relative error is infinite, as one bake says it
    # (mutant: sE >= 0, 0 / 0).
    from detp_bake.detp_addon.pieces import _report

    rep = _report([_fake_report()], [], [], [], np.array([4.0, 0.0, 0.0]))
    assert rep.expected_error == float("inf")


def test_an_adaptive_bake_in_pieces_keeps_its_shadow_rays_setting(monkeypatch):
    # A quality-target bake's shadow rays per disc are set by its own stop rule, not from the photon count:
    # the pieces leave direct_samples 0 (mutant: quality >= 0 for <= 0, which set them).
    from detp_bake.detp_addon import pieces as PC
    from detp_bake.detp_addon.bake import BakeSettings
    from test_lightmap_pieces import RES, _scene, _sources

    class Stop(Exception):
        pass

    def fake(scene, discs, settings, **kw):
        raise Stop(settings)
    monkeypatch.setattr(PC, "bake", fake)
    s = BakeSettings(photons=10 ** 8, backend="CPU", direct="shadow_rays", denoise=False, quality=0.05)
    scene = _scene()
    with pytest.raises(Stop) as got:
        PC.bake_lightmaps(scene, _sources(scene), s, piece_texels=RES * 64)
    assert int(got.value.args[0].direct_samples) == 0


def test_a_sliver_of_no_uv_area_does_not_set_the_halo():
    # A triangle whose UVs are collinear to rounding (texel-space area 2.6e-10, under the 1e-9 x 256 cut) is
    # left out of the halo, though its world x edge is 0.1 mm (a texel step of 1e-6 m: the whole map's rows
    # if it counted) (mutant: the cut 1e-9 ** 256, zero).
    want, got, H = _square_halo([[0, 0, 1], [1e-4, 0, 1], [0, 1, 1]],
                                [[0.1, 0.1], [0.5, 0.1], [0.1, 0.1 + 1e-14]])
    assert 2 < want < H and got == want


# -- denoise.py, the texel filter: the rest of its mutants (issue 28, those the 12% sample left) -------------
@pytest.mark.parametrize("slope_deg", [45.0, 20.0])
def test_a_texel_never_takes_a_neighbour_across_a_ridge_of_its_island(slope_deg):
    # One UV island over a roof: two slopes meeting at a ridge along x, normals (0, -sin a, cos a) and
    # (0, sin a, cos a), 2a apart: 90 or 40 degrees, past the 25-degree crease. Every neighbour the plan keeps
    # lies on its texel's slope, and each texel keeps some (mutants: the crease test's y term subtracted,
    # which made 45-degree slopes' normals 1 apart in cosine and each slope's own 0: the fold test's normals
    # had no y; the plane shortcut's half angle 0.5 ** acos for 0.5 acos, 42 degrees, which skipped the
    # crease test for the 20-degree roof).
    W, h = 12, 0.05
    c, s = np.cos(np.radians(slope_deg)), np.sin(np.radians(slope_deg))
    iy, ix = np.divmod(np.arange(W * W), W)
    b = iy >= 6
    P = np.column_stack([h * ix, h * iy * c, np.where(b, h * (11 - iy), h * iy) * s])
    N = np.where(b[:, None], [0.0, s, c], [0.0, -s, c])
    _assert_no_neighbour_across(W, h, P, N, b)


def _flat_plan(W, h, on):
    """The texel filter's plan of the texels ``on`` (W * W bool) of a flat W x W grid of spacing h, one island,
    reach 2.3 h: (plan, the grid's texel-to-disc map, the discs' texels)."""
    from detp_bake.detp_addon.denoise import TexelPlan

    iy, ix = np.divmod(np.arange(W * W), W)
    grid = np.full(W * W, -1)
    grid[on] = np.arange(on.sum())
    P = np.column_stack([h * ix, h * iy, np.zeros(W * W)])[on]
    N = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    return TexelPlan(grid, np.where(on, 0, -1), W, P, N, np.full(len(P), 2.3 * h)), grid, np.nonzero(on)[0]


def test_a_texel_grid_without_4_neighbours_steps_one_texel_to_its_diagonals():
    # A checkerboard of texels (every other one empty): no texel has a 4-neighbour, so no spacing is known and
    # the step falls back to 1 m, which over a reach of 4.6 x 0.05 m is one texel: each interior texel's
    # neighbours are exactly its 8 offsets of the same colour within 2 steps, (+-1, +-1), (+-2, 0), (0, +-2)
    # (mutant: the fallback's test (foot >= 0).any(), always true: the median of no spacing, nan).
    W, h = 12, 0.05
    iy, ix = np.divmod(np.arange(W * W), W)
    on = (ix + iy) % 2 == 0
    plan, grid, cells = _flat_plan(W, h, on)
    want = {(1, 1), (1, -1), (-1, 1), (-1, -1), (2, 0), (-2, 0), (0, 2), (0, -2)}
    for e in (5 * W + 5, 6 * W + 6, 4 * W + 6):
        me = grid[e]
        nb = cells[plan.J[:, me][plan.kern[:, me] > 0]]
        assert {(int(b % W - e % W), int(b // W - e // W)) for b in nb} == want


def test_a_texels_one_ring_is_its_four_grid_neighbours_both_ways():
    # The plan's 1-ring (the pairs the noise is smoothed over, and the 4-neighbours the spacing is measured
    # to) is each texel's four grid neighbours: symmetric, and an interior texel has the four distinct ones
    # (mutant: the west neighbour's -1 deleted, the east one taken twice).
    from detp_bake.detp_addon.denoise import TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    plan = TexelPlan(e2d, isl, W, P, N, r)
    i, j = (np.asarray(a).tolist() for a in plan.ring1)
    pairs = list(zip(i, j))
    assert len(set(pairs)) == len(pairs) == 4 * W * W - 4 * W  # (each interior edge both ways, once each)
    assert set(pairs) == {(b, a) for a, b in pairs}
    e = 5 * W + 5
    assert sorted(b for a, b in pairs if a == e) == sorted([e - 1, e + 1, e - W, e + W])


def test_the_texel_filter_applies_to_one_channel_as_to_each_of_several():
    # GridFilter.apply on a (M,) vector is its apply on the (M, 1) column: the same weighted sums (mutant:
    # weights ** x for weights * x in the one-channel branch, which only the variance and colour paths hid).
    from detp_bake.detp_addon.denoise import texel_filter

    e2d, isl, W, P, N, r = _texel_plane()
    f = 1.0 + np.random.default_rng(6).normal(0.0, 0.05, W * W)
    F = texel_filter(f, np.full(W * W, 0.05), e2d, isl, W, P, N, r)
    one = F.apply(f)
    assert one.shape == (W * W,) and not np.allclose(one, f)  # (it filters)
    np.testing.assert_allclose(one, F.apply(f[:, None])[:, 0], rtol=1e-12)


def test_a_texel_grid_naming_a_disc_twice_is_refused():
    # The grid must name each of the M discs once: the right count with a disc named twice (and one left out)
    # is refused (mutant: the count test 'and' the permutation test, which let it by).
    from detp_bake.detp_addon.denoise import DenoiseError, TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    bad = e2d.copy()
    bad[1] = 0
    with pytest.raises(DenoiseError, match=f"the texel grid names {W * W} discs for {W * W} elements"):
        TexelPlan(bad, isl, W, P, N, r)


def test_a_texel_plan_is_reused_for_its_own_chords_only():
    # A plan matches the settings it was made with, its clip chords by identity (the same array), and not
    # another chord table (mutant: 'is not clip', which reused a plan for other chords and never for its own).
    from detp_bake.detp_addon.denoise import ALBEDO_TOL, CREASE_DEG, TexelPlan

    e2d, isl, W, P, N, r = _texel_plane()
    clip = np.full((W * W, 1, 4), [0.0, 0.0, 1.0, 1e30])
    plan = TexelPlan(e2d, isl, W, P, N, r, clip=clip)
    assert plan.matches(clip, 1.0, CREASE_DEG, ALBEDO_TOL)
    assert not plan.matches(clip.copy(), 1.0, CREASE_DEG, ALBEDO_TOL)
    assert not plan.matches(None, 1.0, CREASE_DEG, ALBEDO_TOL)


def test_the_spacing_fallback_is_the_median_of_the_known_spacings_only():
    # A checkerboard of isolated texels (no 4-neighbour: spacing unknown) beside a solid 4 x 4 block (spacing
    # 0.05 m): the isolated texels take the block's median spacing, so with a reach of 4.6 texels they step 2
    # texels: their neighbours are the 12 offsets twice over, all of the checkerboard (mutant: the median over the
    # unknown spacings too, 0 with more isolated texels than known ones). A grid of width 1 is a grid
    # (mutant: W <= 1 refused).
    from detp_bake.detp_addon.denoise import OFFSETS, TexelPlan

    W, h = 16, 0.05
    iy, ix = np.divmod(np.arange(W * W), W)
    block = (ix >= 12) & (iy >= 12)
    on = block | (((ix + iy) % 2 == 0) & (ix < 11) & (iy < 11))
    plan, grid, cells = _flat_plan(W, h, on)
    e = 6 * W + 6
    nb = cells[plan.J[:, grid[e]][plan.kern[:, grid[e]] > 0]]
    got = {(int(b % W - e % W), int(b // W - e // W)) for b in nb}
    assert got == {(2 * dx, 2 * dy) for dx, dy in OFFSETS}
    col = TexelPlan(np.arange(5), np.zeros(5, np.int64), 1, np.column_stack([np.zeros(5), h * np.arange(5), np.zeros(5)]),
                    np.tile([0.0, 0.0, 1.0], (5, 1)), np.full(5, 2.3 * h))
    assert col.M == 5 and (col.kern > 0).any()


def test_each_texel_steps_by_its_own_spacing():
    # A grid stretched in x on its right: columns 0-4 are 0.05 m apart, the others 0.1 m, so a texel's spacing
    # (the mean distance to its 4-neighbours) is 0.05 m on the left and 0.075 m on the right. With a reach of
    # 0.23 m the left texels step 2 texels (even offsets only), the right ones 1 (mutant: every texel given the
    # median spacing, 0.075 m, which stepped the left ones by 1 too).
    from detp_bake.detp_addon.denoise import TexelPlan

    W, h = 16, 0.05
    iy, ix = np.divmod(np.arange(W * W), W)
    x = np.where(ix <= 4, h * ix, 4 * h + 2 * h * (ix - 4))
    P = np.column_stack([x, h * iy, np.zeros(W * W)])
    plan = TexelPlan(np.arange(W * W), np.zeros(W * W, np.int64), W, P, np.tile([0.0, 0.0, 1.0], (W * W, 1)),
                     np.full(W * W, 2.3 * h))

    def offsets(e):
        nb = plan.J[:, e][plan.kern[:, e] > 0]
        return np.column_stack([nb % W - e % W, nb // W - e // W])
    left, right = offsets(8 * W + 2), offsets(8 * W + 11)
    assert len(left) >= 4 and (left % 2 == 0).all(), left.tolist()
    assert (right % 2 == 1).any(), right.tolist()


def test_a_two_ring_neighbour_round_a_walls_end_is_not_fitted():
    # Disc 0 is cut by a chord at x = 0.1 (a wall); its one edge runs to disc 1 beside it, whose edge runs on
    # to disc 2 past the wall. The 2-ring reaches disc 2 round the wall's end: it is dropped, so disc 0's
    # neighbours (disc 1 alone) do not span the plane and its value stays 1 (mutant: the 2-ring's chord test
    # skipped: disc 2's 5 then moved disc 0 by the 0.3 cap).
    from detp_bake.detp_addon.clipping import MAX_CHORDS, NO_CLIP, recentre

    h = 0.1
    centers = np.array([[0.0, 0, 0], [0, h, 0], [2 * h, h, 0]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    offsets = np.array([[-0.01, 0, 0], [0, 0, 0], [0, 0, 0]])
    clip = np.zeros((3, MAX_CHORDS, 4))
    clip[..., 3] = NO_CLIP
    clip[0, 0] = [1.0, 0.0, 0.0, h]
    E = np.array([1.0, 1.0, 5.0])[:, None] * np.ones(3)
    pairs = np.array([[0, 1], [1, 2]])
    out = recentre(E, centers, normals, offsets, pairs, clip=clip, radii=np.full(3, h))
    assert (out[0] == 1.0).all()
    moved = recentre(E, centers, normals, offsets, pairs)  # (without the chords disc 2 is fitted: it moves)
    assert (moved[0] != 1.0).all()


def test_a_disc_whose_neighbours_lie_on_a_line_is_not_recentred_in_any_direction():
    # Disc 0's two neighbours lie (to 1e-3 of their distance) on one line through its centroid, at 45 degrees
    # to the tangent basis: the normal equations' det is 1e-7 of their scale (s11 + s22)^2, under min_det, so
    # the gradient is not fitted and disc 0 keeps its value (mutant: the scale (s11 - s22)^2, near 0 for a line
    # at 45 degrees, which took the line's gradient across it).
    from detp_bake.detp_addon.clipping import recentre
    from detp_bake.detp_addon.sampling import orthonormal_basis

    h, d = 0.1, 1e-4
    n = np.array([[0.0, 0.0, 1.0]])
    t1, t2 = (t[0] for t in orthonormal_basis(n))
    u, v = (t1 + t2) / np.sqrt(2), (t1 - t2) / np.sqrt(2)
    o = -0.01 * u
    centers = np.array([np.zeros(3), h * u, -h * u + d * v])
    offsets = np.array([o, np.zeros(3), np.zeros(3)])
    E = np.array([1.0, 1.2, 0.7])[:, None] * np.ones(3)
    out = recentre(E, centers, np.tile(n, (3, 1)), offsets, np.array([[0, 1], [0, 2]]))
    assert (out[0] == 1.0).all()


# -- discs.py corner_offsets (issue 23: which side of a surface through a vertex each of its faces lies) -----
def test_corner_offsets_are_each_corners_face_centroid_in_the_discs_plane_the_first_k():
    # A 3 x 3 grid of vertices with its middle raised 0.3 and every corner normal +z: each disc's offsets are
    # its corners' face centroids from its vertex, in corner order, less their normal (z) component, the
    # first K of them, zeros past its corners; the brute-force loop below is the reference (mutants: disc 0
    # left out (g > 0), the K-th corner written past the table (rank <= K), the normal part added).
    from detp_bake.detp_addon.discs import MeshArrays, build_discs, corner_offsets

    P = np.array([[x, y, 0.3 if (x, y) == (1, 1) else 0.0] for y in range(3) for x in range(3)], float)
    quads = [(0, 1, 4, 3), (1, 2, 5, 4), (3, 4, 7, 6), (4, 5, 8, 7)]
    cv = np.array([v for q in quads for v in q])
    cf = np.repeat(np.arange(4), 4)
    edges = np.array(sorted({tuple(sorted((q[k], q[(k + 1) % 4]))) for q in quads for k in range(4)}))
    mesh = MeshArrays("tent", P, edges, cv, cf, np.tile([0.0, 0.0, 1.0], (len(cv), 1)), np.full((4, 3), 0.5))
    ds = build_discs(mesh)
    K = 2
    got = corner_offsets(mesh, ds, K=K)
    want = np.zeros((len(ds), K, 3))
    fill = np.zeros(len(ds), int)
    fc = np.array([P[list(q)].mean(axis=0) for q in quads])
    for c, (v, f) in enumerate(zip(cv, cf)):
        d = ds.element_to_disc[v]
        if fill[d] < K:
            o = fc[f] - P[v]
            n = ds.normals[d]
            want[d, fill[d]] = o - (o @ n) * n
            fill[d] += 1
    assert len(ds) == 9 and ds.element_to_disc[0] == 0 and fill[ds.element_to_disc[4]] == K  # (4 corners, K kept)
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.abs(want[..., 2]).max() < 1e-12 < np.abs(want).max()


def test_a_through_discs_limit_reads_each_side_from_its_own_neighbours():
    # Disc 0 has a surface through it along y (through = +x); its neighbour on the + side reads 2.0, on the -
    # side 0.5, both h = 0.1 away, r = 0.1: k = 4 r / (3 pi h) = 0.424 each side, and the vertex's value is
    # (E - k (E+ + E-) / 2) / (1 - k) (through_limits' doc, equal k and w = 0.5), E+ the mean of the two on
    # the + side (mutants: the - side's neighbours taken as s > 0, the + side's again; a side's sum times its
    # count for its mean; km / E-; the default weight read from None).
    from detp_bake.detp_addon.clipping import through_limits

    h, r = 0.1, 0.1
    centers = np.array([[0.0, 0, 0], [h, 0, 0], [-h, 0, 0], [h, 0.05, 0]])
    through = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    E = np.array([1.0, 2.0, 0.5, 2.0])[:, None] * np.ones(3)
    L, g = through_limits(E, centers, np.full(4, r), through, np.array([[0, 1], [0, 2], [0, 3]]))
    k = 4 * r / (3 * np.pi * h)
    np.testing.assert_allclose(L[0], (1.0 - k * 1.25) / (1 - k), rtol=1e-12)
    np.testing.assert_array_equal(L[1:], E[1:])


def test_a_through_disc_with_neighbours_on_one_side_only_is_left_as_it_is():
    # through_limits needs both sides' neighbours to split the disc's mean between their limits: a disc at a
    # wall's end (its only neighbour on the + side) keeps its value and a noise factor of 1 (mutant: k taken
    # where n >= 0, which gave the empty side c / 1e-300 -> max_k and moved the disc).
    from detp_bake.detp_addon.clipping import through_limits

    h, r = 0.1, 0.1
    centers = np.array([[0.0, 0, 0], [h, 0, 0]])
    through = np.array([[1.0, 0, 0], [0, 0, 0]])
    E = np.array([1.0, 2.0])[:, None] * np.ones(3)
    L, g = through_limits(E, centers, np.full(2, r), through, np.array([[0, 1]]))
    np.testing.assert_array_equal(L, E)
    np.testing.assert_array_equal(g, [1.0, 1.0])


def test_the_denoisers_chords_are_the_clips_own_but_for_a_disc_with_a_surface_through_it():
    # clipping.through_chords as stage_denoise calls it: without the clip stage (Clip off: through None) or
    # with no disc on a line a surface passes through (through all 0), the clip's chords come back as they
    # are, the array itself (mutant: `through is None and ...`, which went on with None and raised).
    from detp_bake.detp_addon.clipping import MAX_CHORDS, through_chords

    clip = np.zeros((3, MAX_CHORDS, 4))
    clip[..., 3] = 1e30
    clip[0, 0] = [1.0, 0.0, 0.0, 0.02]
    assert through_chords(clip, None, 3) is clip
    assert through_chords(None, None, 3) is None
    assert through_chords(clip, np.zeros((3, 3)), 3) is clip
    # With one such disc, it alone gains the chord along its surface (u its in-plane normal, D = 1e28), in
    # its first free slot; the others' chords stay as they were (mutant: every disc taken, |through| >= 0,
    # which marked each as on a contact line and gave it the filter's longer contact reach).
    through = np.zeros((3, 3))
    through[1] = [0.0, 1.0, 0.0]
    out = through_chords(clip, through, 3)
    np.testing.assert_array_equal(out[[0, 2]], clip[[0, 2]])
    np.testing.assert_array_equal(out[1, 0], [0.0, 1.0, 0.0, 1e28])
    np.testing.assert_array_equal(out[1, 1:], clip[1, 1:])


def test_a_dark_through_disc_between_bright_sides_is_floored_at_zero_not_negative():
    # A through disc reading 0.1 between neighbours of 2.0 on both sides (h = r = 0.1, k = 0.424): the limit
    # (E - k (E+ + E-) / 2) / (1 - k) = -1.30 is negative, and the default floor 0 keeps it at 0; floor=None
    # leaves it as it is (mutant: `L if not floor is None`, which left the default's negative value and
    # raised on None).
    from detp_bake.detp_addon.clipping import through_limits

    h, r = 0.1, 0.1
    centers = np.array([[0.0, 0, 0], [h, 0, 0], [-h, 0, 0]])
    through = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0]])
    E = np.array([0.1, 2.0, 2.0])[:, None] * np.ones(3)
    pairs = np.array([[0, 1], [0, 2]])
    k = 4 * r / (3 * np.pi * h)
    L, _ = through_limits(E, centers, np.full(3, r), through, pairs)
    np.testing.assert_array_equal(L[0], 0.0)
    L, _ = through_limits(E, centers, np.full(3, r), through, pairs, floor=None)
    np.testing.assert_allclose(L[0], (0.1 - k * 2.0) / (1 - k), rtol=1e-12)
    assert L[0, 0] < 0



def test_a_through_discs_noise_factor_is_the_derivative_of_its_limit_by_its_own_mean():
    # g = dL/dE, the factor on the disc's own noise (the bake multiplies its variance by g^2): against a
    # central difference of L in E[0] (L is linear in E[0]: exact to rounding) on through_limits' own case
    # of 2.0 and 0.5 beside it, and with 3 : 1 corners on the + side (mutant: 2 wE * den for 2 wE / den).
    from detp_bake.detp_addon.clipping import through_limits

    h, r = 0.1, 0.1
    centers = np.array([[0.0, 0, 0], [h, 0, 0], [-h, 0, 0]])
    through = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0]])
    pairs = np.array([[0, 1], [0, 2]])
    for w in (None, np.array([0.75, 0.5, 0.5])):
        E = np.array([1.0, 2.0, 0.5])[:, None] * np.ones(3)
        _, g = through_limits(E, centers, np.full(3, r), through, pairs, weight=w)
        dE = 1e-3
        up, dn = E.copy(), E.copy()
        up[0] += dE
        dn[0] -= dE
        num = (through_limits(up, centers, np.full(3, r), through, pairs, weight=w)[0][0]
               - through_limits(dn, centers, np.full(3, r), through, pairs, weight=w)[0][0]) / (2 * dE)
        np.testing.assert_allclose(g[0], num.mean(), rtol=1e-9)
        assert g[0] > 1 and g[1] == g[2] == 1.0

# -- operators/cli.py (the cli key) ------------------------------------------------------------------------
def test_an_integer_option_takes_a_whole_number_written_as_a_float_and_leaves_the_rest_to_the_range_check():
    # `--photons 1e6` is 1,000,000 (an int, as the IntProperty takes it); `--photons 1.5` stays 1.5, so the
    # range check refuses it rather than baking 1 photon (mutant: `int(v) if not v.is_integer() else v`).
    from detp_bake.operators import cli

    for text, want in (("1e6", 1_000_000), ("2.0", 2), ("7", 7), ("-3", -3)):
        got = cli.integer(text)
        assert got == want and type(got) is int, (text, got)
    assert cli.integer("1.5") == 1.5 and type(cli.integer("1.5")) is float
    with pytest.raises(SettingsError, match="--photons must be an integer"):
        ranges.check("photons", cli.integer("1.5"), "--photons")


def test_a_refusal_says_that_nothing_was_written_exactly_once(capsys):
    # Mutant: `if not "nothing was written" not in msg` (the words dropped from the refusals without them,
    # said twice in those with them).
    from detp_bake.operators import cli

    cli._error("  --out x is a folder: give a file name \n")
    cli._error("the bake was refused; nothing was written")
    assert capsys.readouterr().err.splitlines() == [
        "error: --out x is a folder: give a file name; nothing was written",
        "error: the bake was refused; nothing was written"]


def test_an_existing_output_file_is_overwritten_but_an_output_that_is_not_a_file_is_refused(tmp_path):
    # Baking again to the --out of an earlier bake is allowed; a dangling link or a FIFO at that path is not
    # a regular file and is refused by name (mutant: `and os.path.isfile(path)`: the earlier output refused,
    # the link and the FIFO let through).
    from detp_bake.detp_addon.errors import OutputError
    from detp_bake.operators import cli

    old = tmp_path / "old.blend"
    old.write_bytes(b"BLENDER-v500")
    cli.check_output(str(old), "--out")
    assert sorted(os.listdir(tmp_path)) == ["old.blend"]  # (the probe removed)
    link = tmp_path / "gone.blend"
    os.symlink(tmp_path / "nowhere" / "x.blend", link)
    targets = [link]
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "fifo.json")
        targets.append(tmp_path / "fifo.json")
    for p in targets:
        with pytest.raises(OutputError, match=f"^--json {p} exists and is not a regular file$"):
            cli.check_output(str(p), "--json")


def test_a_folder_that_refuses_the_probe_is_named_with_the_systems_reason(tmp_path, monkeypatch):
    # The message carries the OS's reason, not the exception's repr (mutant: `exc.strerror and exc`, which
    # says "[Errno 13] Permission denied: '...'"). (mkstemp is made to fail: root may write anywhere.)
    import tempfile

    from detp_bake.detp_addon.errors import OutputError
    from detp_bake.operators import cli

    def denied(prefix, dir):
        raise PermissionError(13, "Permission denied", os.path.join(dir, prefix + "x"))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(OutputError) as info:
        cli.check_folder(str(tmp_path / "new" / "deeper"), "the lightmaps' --output-dir")
    assert str(info.value) == f"cannot write the lightmaps' --output-dir: Permission denied in {tmp_path}"


def test_a_bug_outside_the_bake_is_exit_3_with_its_traceback_and_one_line(monkeypatch, capfd):
    # A programming error in the command line's own steps (here in cmd_bake, before any bake) is exit 3:
    # its traceback, then one line saying it is a bug (mutant: main's `except Exception` dropped, so the
    # exception leaves main and Python's own traceback ends the process with 1).
    from detp_bake.detp_addon.errors import INTERNAL_ERROR
    from detp_bake.operators import cli

    def bug(args):
        raise ZeroDivisionError("a bug in the command line")

    monkeypatch.setattr(cli, "cmd_bake", bug)
    assert cli.main(["bake", "in.blend", "--out", "o.blend"]) == 3
    err = capfd.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and "ZeroDivisionError" in err
    assert err.splitlines()[-1] == (f"error: {INTERNAL_ERROR} (ZeroDivisionError: a bug in the command line); "
                                    "the traceback is in the output above; nothing was written")


# -- photons.py: the coincident faces' cover table (the photons_new key) --------------------------------------
def test_a_hit_is_covered_by_a_coincident_partner_only_strictly_inside_it():
    # photons._CoverTable: A = (0,0)-(6,0)-(0,6) and B = (0.5,0.5) + [0,1] e1 + [0,1] e2 lie in the plane
    # z = 0, B inside A (e1 = (1, 0); e2 = (0, 1), then skewed (0.5, 0.8), then 2 m long (1.2, 1.6)), C alone
    # elsewhere. A hit on A is
    # covered where it lies inside B by more than INSIDE_EPS (1e-9, barycentric) on each of B's three edges,
    # not within it (a shared edge is no overlap) nor outside; a hit on B is covered by A; C has no partner
    # (mutants: the hypotenuse's margin 1 + eps, u - v; the barycentrics' denominator d00 d11 + d01^2 and
    # d00 / d11, which only a skewed triangle shows, v times it, and its degenerate test d00 / d11 - d01^2 >
    # 0, which only the long one fails).
    from detp_bake.detp_addon.coincident import INSIDE_EPS
    from detp_bake.detp_addon.photons import _CoverTable

    e = INSIDE_EPS
    uv = np.array([[0.3, 0.3], [0.5 - 3 * e, 0.5], [0.5 - 0.5 * e, 0.5], [0.5, 0.5 + 0.5 * e],
                   [3 * e, 0.5], [0.5 * e, 0.5], [0.5, 0.5 * e], [0.5, 3 * e], [0.8, 0.8]])
    want = [True, True, False, False, True, False, False, True, False]
    for e2 in ((0.0, 1.0, 0.0), (0.5, 0.8, 0.0), (1.2, 1.6, 0.0)):
        v0, e1, e2 = np.array([0.5, 0.5, 0.0]), np.array([1.0, 0.0, 0.0]), np.array(e2)
        tris = np.array([[[0, 0, 0], [6, 0, 0], [0, 6, 0]], [v0, v0 + e1, v0 + e2],
                         [[5, 5, 1], [6, 5, 1], [5, 6, 1]]], dtype=np.float64)
        table = _CoverTable(tris)
        assert table.any
        p = v0 + uv[:, :1] * e1 + uv[:, 1:] * e2
        assert table.covered(np.zeros(len(p), dtype=np.int64), p).tolist() == want, e2
        assert table.covered(np.array([1, 2]), np.array([v0 + 0.3 * (e1 + e2), [5.2, 5.2, 1.0]])).tolist() == [True, False]



def test_a_hit_on_a_face_under_two_coincident_slabs_is_covered_under_either():
    # photons._CoverTable reads a triangle's partners from its slice of the partner table (start[prim] + k for
    # its k-th): floor triangle 0 under slabs 1 and 2 (each inside it, apart), and a coincident pair (3, 4)
    # elsewhere, last in the table. A hit on the floor inside either slab is covered, one between them is not.
    # Mutant: start[prim] - k, the second partner read from the slice before (here the table's last, 3).
    from detp_bake.detp_addon.photons import _CoverTable

    tris = np.array([[[0, 0, 0], [6, 0, 0], [0, 6, 0]],
                     [[0.5, 0.5, 0], [1.5, 0.5, 0], [0.5, 1.5, 0]],
                     [[3.0, 0.5, 0], [4.0, 0.5, 0], [3.0, 1.5, 0]],
                     [[10, 10, 2], [11, 10, 2], [10, 11, 2]],
                     [[10, 10, 2], [11, 10, 2], [10, 11, 2]]], dtype=np.float64)
    table = _CoverTable(tris)
    p = np.array([[0.7, 0.7, 0], [3.2, 0.7, 0], [2.2, 0.7, 0]])
    assert table.covered(np.zeros(3, dtype=np.int64), p).tolist() == [True, True, False]


# -- emission.py: the portal emitters' residual disc (the portals key, after the lost sessions) ----------------
def test_the_portal_emitters_disc_photons_start_uniformly_on_the_disc_facing_their_direction():
    # emission._disc_origins: the sun's and world's photons that go by no portal start on the disc of the
    # scene's bounding sphere (radius R) facing each direction d, 2 R back from the centre: every origin in
    # the plane through centre - 2 R d normal to d, within R of its centre, and uniform over that disc (on
    # a 64 x 64 grid of uv: the mean radius 2 R / 3, the mean position the disc's centre, each to 1%)
    # (mutant: (r sin ph) ** b for the disc's second axis: origins off the plane, nan for some).
    from detp_bake.detp_addon.emission import Bounds, _disc_origins

    b = Bounds(np.array([1.0, -2.0, 0.5]), 3.0)
    g = (np.arange(64) + 0.5) / 64
    uv = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    for d in (np.array([0.0, 0.0, -1.0]), np.array([0.6, 0.0, -0.8]), np.array([-0.48, 0.6, -0.64])):
        o = _disc_origins(b, np.tile(d, (len(uv), 1)), uv)
        assert np.isfinite(o).all()
        w = o - (b.center - 2.0 * b.radius * d)
        np.testing.assert_allclose(w @ d, 0.0, atol=1e-12)
        rad = np.linalg.norm(w, axis=1)
        assert rad.max() <= b.radius * (1 + 1e-12)
        assert abs(rad.mean() / (2 * b.radius / 3) - 1) < 0.01
        assert np.linalg.norm(w.mean(axis=0)) < 0.01 * b.radius


# -- photons.py: where a soft light's escaping photon leaves the scene's box (photons_new) -----------------------
def test_a_photon_leaving_the_box_exits_through_the_face_it_meets_first_with_that_faces_inward_normal():
    # PhotonTracer._box_exit weighs a soft-falloff light's photon that meets nothing where it leaves the scene's
    # box, as if that face were a surface facing back in (a spot's sample reads n . (y - x) on it). A 2 x 4 x 6
    # box of two triangles' corners; rays from (0.5, 1, 1) along axes (components exactly 0, as a sun or a
    # light straight down gives) and oblique: t by hand, |d . n| and n facing the origin. Exact in float64.
    # Mutants: the inward normal's sign flipped (n = +sign(d)), and d <= 0 taken for d < 0 (a zero component's
    # (lo - o) / 0 = -inf exit at t = 0).
    from detp_bake.detp_addon.photons import PhotonTracer
    from detp_bake.detp_addon.scene import PointLight, Scene

    tris = np.array([[[0, 0, 0], [2, 0, 0], [2, 4, 0]], [[0, 0, 6], [2, 4, 6], [0, 4, 6]]], dtype=np.float64)
    scene = Scene(tris, np.full((2, 3), 0.5), np.zeros((2, 3)),
                  lights=[PointLight(np.array([1.0, 2.0, 3.0]), np.array([10.0] * 3))])
    tr = PhotonTracer(scene)
    o = np.tile([0.5, 1.0, 1.0], (7, 1))
    s = 1 / math.sqrt(3)
    d = np.array([[0, 0, -1], [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [s, s, s]], float)
    t, cos_a, n = tr._box_exit(o, d, normals=True)
    # (s, s, s) from (0.5, 1, 1): x leaves at 2 after 1.5 / s, y at 4 after 3 / s, z at 6 after 5 / s
    np.testing.assert_allclose(t, [1.0, 5.0, 1.5, 0.5, 3.0, 1.0, 1.5 / s], rtol=1e-12)
    np.testing.assert_allclose(cos_a, [1, 1, 1, 1, 1, 1, s], rtol=1e-12)
    np.testing.assert_array_equal(n, [[0, 0, 1], [0, 0, -1], [-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0],
                                      [-1, 0, 0]])
    assert np.all(np.einsum("ij,ij->i", n, d) < 0)  # each facing back towards where its ray came from


def test_a_portal_photons_back_ray_blocked_by_the_scenes_first_triangle_carries_nothing():
    # PhotonTracer._clear_back (portal photons: a shadow ray from each start back towards its light): with a
    # transparent surface in the scene the opaque hit is told by SkipTransparent's prim, and transmittance
    # leaves opaque triangles to that test. Three photons at z = 0 going down (+ their back rays up): one under
    # an opaque sheet that is the scene's triangle 0, one under a red glass sheet (triangle 1), one under
    # nothing. Exact: 0, the glass's T, 1. Mutant: prim <= 0 for prim < 0 (triangle 0 taken for a miss).
    from detp_bake.detp_addon.photons import PhotonTracer
    from detp_bake.detp_addon.scene import PointLight, Scene

    def sheet(x, z):
        return [[x - 0.4, -0.4, z], [x + 0.4, -0.4, z], [x, 0.4, z]]

    tris = np.array([sheet(0.0, 1.0), sheet(1.0, 1.0), sheet(5.0, -3.0)], dtype=np.float64)
    T = np.array([[0, 0, 0], [0.8, 0.2, 0.2], [0, 0, 0]], float)
    scene = Scene(tris, np.full((3, 3), 0.3), np.zeros((3, 3)), transparency=T,
                  lights=[PointLight(np.array([0.0, 0.0, 2.0]), np.array([10.0] * 3))])
    tr = PhotonTracer(scene)
    o = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    d = np.tile([0.0, 0.0, -1.0], (3, 1))
    w = tr._clear_back(o, d, np.ones(3, bool))
    np.testing.assert_allclose(w, [[0, 0, 0], [0.8, 0.2, 0.2], [1, 1, 1]], atol=1e-12)


# -- direct.py: where a shadow ray's end and start tolerate a surface (the direct_new key) ---------------------
def _sheet(z, half=3.0):
    """A horizontal square of two triangles at height z, facing down."""
    a, b, c, d = ([-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z])
    return [[a, c, b], [a, d, c]]


def test_a_shadow_ray_to_a_light_flush_with_its_ceiling_is_not_blocked_by_the_ceiling():
    # A ceiling lamp as users place it: an area light lying in the ceiling's plane. Shadow rays from the floor
    # end on the ceiling itself (Embree's float32 hit at t = L to ~1e-7 L), which must not occlude: _visible
    # takes a hit at t >= L (1 - 1e-6) - eps as the end. The same light 1 cm above the ceiling is hidden.
    # Both tracers a bake uses: Embree's (whose occlusion query to L (1 - 1e-6) - eps decides most rays first)
    # and, in a scene with a glass pane somewhere, StochasticShadows (every ray by the closest-hit loop).
    # Exact booleans. Mutant: L (1 - 1e-6) + eps (every flush light's shadow rays blocked under glass).
    from detp_bake.detp_addon.direct import _visible
    from detp_bake.detp_addon.photons import PhotonTracer, StochasticShadows
    from detp_bake.detp_addon.scene import PointLight, Scene

    pane = [[[8.0, 0.0, 0.5], [9.0, 0.0, 0.5], [8.0, 0.0, 1.5]]]
    tris = np.array(_sheet(0.0) + _sheet(2.0) + pane, dtype=np.float64)
    for glass in (0.0, 0.9):
        T = np.zeros((5, 3))
        T[4] = glass
        scene = Scene(tris, np.full((5, 3), 0.5), np.zeros((5, 3)), transparency=T,
                      lights=[PointLight(np.array([0.0, 0.0, 1.0]), np.array([1.0] * 3))])
        pt = PhotonTracer(scene)
        tracer = pt.visibility(0)
        assert isinstance(tracer, StochasticShadows) == (glass > 0)
        rng = np.random.default_rng(4)
        x = np.column_stack([rng.uniform(-2, 2, (64, 2)), np.zeros(64)])
        n = np.tile([0.0, 0.0, 1.0], (64, 1))
        for lift, want in ((0.0, True), (0.01, False)):
            y = np.column_stack([rng.uniform(-0.5, 0.5, (64, 2)), np.full(64, 2.0 + lift)])
            dist = np.linalg.norm(y - x, axis=1)
            vis = _visible(tracer, x, n, y, dist, pt.eps)
            assert vis.tolist() == [want] * 64, (glass, lift)


def test_a_surface_within_the_near_hit_tolerance_of_a_shadow_rays_start_does_not_occlude():
    # _visible's near-hit rule: a hit within 10 eps of the ray's origin (the origin is pushed eps off the
    # surface) is traced past, from just beyond it, up to three times; a surface farther than that occludes. A
    # floor with a sheet 4 eps over the rays' origins (and a second 19 eps over them: within 10 eps of the
    # restart past the first, so near again), a light 3 m up: visible; a sheet 24 eps over them: hidden (the
    # tolerance is a distance: the rays' directions are unit). Both tracers (a glass pane far off makes the
    # bake's StochasticShadows, whose coloured rays take intersect_weighted: its colour stays white here).
    # Exact booleans. Mutants: `if len(idx): break` (a ray with a near hit never traced past it), the
    # restarts from o - start d (behind the origin, under the floor), the restart before the hit (t - tol), a
    # second near hit measured from the origin, not from the restart (t + start < tol), and L summing dx / dx,
    # dy / dy or dz / dz for a square (directions 3x too long along that axis: the tolerance 3x too wide, so
    # the sheet at 24 eps passed).
    from detp_bake.detp_addon.direct import _origins, _visible_from
    from detp_bake.detp_addon.photons import PhotonTracer, StochasticShadows
    from detp_bake.detp_addon.scene import PointLight, Scene

    pane = [[[8.0, 0.0, 0.5], [9.0, 0.0, 0.5], [8.0, 0.0, 1.5]]]

    def case(glass, perm, *heights):
        tris = np.array(_sheet(0.0, 4.0) + pane + sum((_sheet(h) for h in heights), []), dtype=np.float64)
        T = np.zeros((len(tris), 3))
        T[2] = glass
        scene = Scene(tris[..., perm], np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)), transparency=T,
                      lights=[PointLight(np.array([0.0, 0.0, 3.0])[perm], np.array([1.0] * 3))])
        return PhotonTracer(scene)

    # The scene along each axis in turn (its coordinates permuted), so each component of the rays' length
    # is the large one once.
    for perm in ([0, 1, 2], [1, 2, 0], [2, 0, 1]):
        eps = case(0.0, perm).eps
        # (the third point almost under the light: its rays' small components tell start * d from start / d)
        x = np.array([[0.1, 0.2, 0.0], [-0.5, 0.3, 0.0], [3e-4, 2e-4, 0.0]])[:, perm]
        n = np.tile([0.0, 0.0, 1.0], (3, 1))[:, perm]
        y = np.tile([0.0, 0.0, 3.0], (3, 1))[:, perm]
        dist = np.linalg.norm(y - x, axis=1)
        o = _origins(x, n, None, eps)
        for glass in (0.0, 0.9):
            for heights, want in (((5 * eps,), True), ((5 * eps, 20 * eps), True), ((25 * eps,), False),
                                  ((5 * eps, 40 * eps), False)):  # (past the restart, a sheet still hides)
                pt = case(glass, perm, *heights)
                assert pt.eps == eps
                tracer = pt.visibility(0)
                assert isinstance(tracer, StochasticShadows) == (glass > 0)
                if glass:
                    vis, colour = _visible_from(tracer, o, y, dist, eps, tint=True)
                    np.testing.assert_array_equal(colour, np.ones((3, 3)))
                else:
                    vis = _visible_from(tracer, o, y, dist, eps)
                assert vis.tolist() == [want] * 3, (perm, glass, heights)

# -- bake_job.py: the texels' progress lines (the bake_job_new key, the rest of its sample) ---------------------
def test_the_texels_progress_is_said_at_most_every_so_many_seconds():
    # bake_job.texel_progress logs "texels of 'Floor' (W x H): N% prepared" at most every every_s seconds, so a
    # big map's preparation says where it is without flooding the log: calls within the interval say nothing,
    # and with an interval of 0 each call says its share (mutant: now + last >= every_s, every call logged).
    from detp_bake.operators import bake_job

    src = SimpleNamespace(name="Floor", width=2048, height=1024)
    said = []
    progress = bake_job.texel_progress(src, said.append, every_s=3600.0)
    for done in (0.1, 0.5, 0.9):
        progress(done)
    assert said == []
    progress = bake_job.texel_progress(src, said.append, every_s=0.0)
    progress(0.25)
    progress(0.5)
    assert said == ["texels of 'Floor' (2048 x 1024): 25% prepared", "texels of 'Floor' (2048 x 1024): 50% prepared"]
    assert bake_job.texel_progress(src, None) is None
