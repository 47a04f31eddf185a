"""Tests for the survivors of ``make mutate`` on the modules of issues 23, 24 and 27 (issue 28).

Each test names what it checks; each was watched failing on the cosmic-ray mutant named in its comment
(bench/results/mutation.md lists them with their diffs). Everything here is exact (messages, flags, counts,
closed forms of a few lines): nothing is statistical unless the test says how its tolerance is derived.
"""
import dataclasses
import math
import os
from types import SimpleNamespace

import pytest

from detp_bake.detp_addon import memory_budget, ranges
from detp_bake.detp_addon.errors import SettingsError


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
    memory_budget.check([(100, 100)], memory_budget.BYTES_PER_TEXEL * 100 * 100, "w")
    memory_budget.check_vertices({"a": 1000}, memory_budget.BYTES_PER_VERTEX * 1000, "w")
    with pytest.raises(SettingsError):
        memory_budget.check([(100, 100)], memory_budget.BYTES_PER_TEXEL * 100 * 100 - 1, "w")


def test_a_budget_of_exactly_eight_squared_texels_names_8_as_the_largest_resolution():
    # 8 is the smallest resolution there is, so it is named; below it "not even 8 x 8 fits" (mutant: > 8).
    b = memory_budget.BYTES_PER_TEXEL * 64
    with pytest.raises(SettingsError, match=r"the largest resolution that fits is 8$"):
        memory_budget.check([(16, 16)], b, "w")
    with pytest.raises(SettingsError, match=r"not even 8 x 8 fits$"):
        memory_budget.check([(16, 16)], b - 1, "w")


def test_a_vertex_refusal_names_the_largest_mesh_and_counts_the_others():
    with pytest.raises(SettingsError) as info:
        memory_budget.check_vertices({"a": 10, "big": 1000, "c": 5}, 100, "w")
    assert str(info.value).startswith("'big' and 2 other meshes: 1,015 vertices would need about")
    with pytest.raises(SettingsError) as info:  # one mesh: no "others" (mutant: len(counts) < 1)
        memory_budget.check_vertices({"big": 1000}, 100, "w")
    assert str(info.value).startswith("'big': 1,000 vertices would need about")


def test_several_lightmaps_are_named_and_share_the_budget():
    b = 4 << 30
    with pytest.raises(SettingsError) as info:  # two of one size: named with it, each gets half the budget
        memory_budget.check([(4096, 4096)] * 2, b, "w")
    largest = math.isqrt(b // (2 * memory_budget.BYTES_PER_TEXEL))
    assert str(info.value).startswith("2 lightmaps of 4,096 x 4,096 would need about 56.2 GB")
    assert str(info.value).endswith(f"the largest resolution that fits is {largest:,}") and largest == 1092
    with pytest.raises(SettingsError) as info:  # of different sizes: counted
        memory_budget.check([(4096, 4096), (2048, 2048)], b, "w")
    assert str(info.value).startswith("2 lightmaps would need about")
    with pytest.raises(SettingsError) as info:  # one: "a lightmap of"
        memory_budget.check([(4096, 4096)], b, "w")
    assert str(info.value).startswith("a lightmap of 4,096 x 4,096 would need about 28.1 GB")


def test_the_density_that_fits_scales_with_the_square_root_of_the_budget():
    # A quarter of the memory needed: half the density (texels grow with its square).
    need = memory_budget.estimate([(1000, 1000)])
    with pytest.raises(SettingsError, match=r"the largest density that fits is 1,000 texels per metre$"):
        memory_budget.check([(1000, 1000)], need // 4, "w", texels_per_meter=2000.0)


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
    monkeypatch.setattr(memory_budget.os, "sysconf", no_sysconf)
    monkeypatch.setattr(ctypes, "windll", SimpleNamespace(kernel32=SimpleNamespace(GlobalMemoryStatusEx=status)),
                        raising=False)
    assert memory_budget.physical_memory() == ((32 << 30) if answers else None)
