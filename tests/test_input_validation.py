"""Bad input and limits (issue 24): settings out of range refused before the bake on the command line, the
operator and the engine's API alike (one table, detp_addon.ranges); outputs checked before the bake and
written all or nothing; each refusal printed once; Ctrl-C one line; corrupt files exit 2; the lightmap
memory estimated up front.

Everything here is exact (exit codes, messages, files present or not): nothing is statistical. The command
line runs in process where the check returns before Blender reads a file (fast), and as ``python -m
detp_bake`` where the child process, Ctrl-C or a crash is the point.
"""
import math
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

import blender_util as U
from detp_bake.detp_addon import memory_budget, ranges
from detp_bake.detp_addon.bake import BakeSettings, bake
from detp_bake.detp_addon.errors import CorruptInputError, OutputError, SettingsError

pytestmark = pytest.mark.usefixtures("registered")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# -- the ranges: one table ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name, value", [
    ("photons", 0), ("photons", -5), ("photons", 2 ** 31), ("photons", 10 ** 12), ("photons", 1.5),
    ("photons", float("nan")), ("photons", True), ("photons", "5"), ("max_bounces", -1), ("max_bounces", 1025),
    ("radius", -1.0), ("radius", math.inf), ("radius", math.nan), ("seed", -1), ("seed", 2 ** 31),
    ("quality", 2.0), ("quality", math.nan), ("quality", -0.1), ("resolution", 0), ("resolution", 1),
    ("resolution", 65_537), ("margin", -1), ("time_budget", -1.0), ("time_budget", math.inf),
    ("texels_per_meter", math.nan), ("direct_samples", -1), ("cluster_workers", -1), ("radius_scale", -1.0)])
def test_a_value_out_of_range_is_refused_naming_the_range(name, value):
    with pytest.raises(SettingsError) as info:
        ranges.check(name, value, f"--{name}")
    assert str(info.value).startswith(f"--{name} must be ") and ranges.RANGES[name].describe() in str(info.value)


def test_the_range_ends_pass_unchanged():
    for name, r in ranges.RANGES.items():
        for v in (r.lo, r.hi):
            got = ranges.check(name, v)
            assert got == v and type(got) is r.kind, (name, v, got)
    assert ranges.check("photons", 1e6) == 1_000_000 and type(ranges.check("photons", 1e6)) is int


@pytest.mark.parametrize("field, value", [("radius", math.inf), ("radius", math.nan), ("photons", 2 ** 31),
                                          ("seed", -1), ("quality", 2.0), ("time_budget", math.nan),
                                          ("max_bounces", -1), ("direct_samples", -1)])
def test_the_engine_api_refuses_before_any_work(field, value):
    # bake() validates first: with no scene and no meshes at all, the refusal is the settings'.
    with pytest.raises(SettingsError, match=field):
        bake(None, None, BakeSettings(**{field: value}))


def test_the_properties_clamp_to_the_same_ranges():
    # A value the command line lets through reaches the bake unclamped: each property's hard limits are the
    # table's (the old photons property clamped 0 and -5 to 1,000 silently).
    props = bpy.types.Scene.bl_rna.properties["detp"].fixed_type.bl_rna.properties
    names = [n for n in ranges.RANGES if n in props]
    assert {"photons", "max_bounces", "radius", "seed", "quality", "resolution", "margin"} <= set(names)
    for n in names:
        p, r = props[n], ranges.RANGES[n]
        assert (p.hard_min, p.hard_max) == pytest.approx((r.lo, r.hi)), n


def test_the_operator_refuses_a_nan_the_properties_let_through():
    plane = _plane()
    bpy.context.scene.detp.radius = math.nan
    with pytest.raises(RuntimeError, match="radius must be a number from 0 to"):
        bpy.ops.detp.bake()
    assert "DETP_Lighting" not in plane.data.color_attributes


# -- the command line: options and outputs, before the file is read --------------------------------------
def _plane(photons=2_000):
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=4, color=(0.5, 0.5, 0.5))
    U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    s = bpy.context.scene.detp
    s.photons, s.backend, s.seed = photons, "CPU", 0
    U.select_only([plane])
    return plane


@pytest.fixture
def blend(tmp_path):
    _plane()
    path = str(tmp_path / "in.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, compress=False)
    return path


def _errors(text):
    return [ln for ln in text.splitlines() if ln.startswith("error:")]


def _listing(tmp_path):
    return sorted(os.listdir(tmp_path))


@pytest.mark.parametrize("option, value, says", [
    ("--photons", "0", "from 1 to 2,147,483,647"), ("--photons", "-5", "from 1 to"),
    ("--photons", "2147483648", "from 1 to"), ("--photons", "1e12", "from 1 to"),
    ("--bounces", "-1", "from 0 to 1,024"), ("--radius", "-1", "(0 = automatic)"), ("--radius", "inf", "not inf"),
    ("--radius", "nan", "not nan"), ("--seed", "-1", "from 0 to"), ("--quality", "2", "from 0 to 1 (0 = off)"),
    ("--quality", "nan", "not nan"), ("--resolution", "0", "from 8 to 65,536"), ("--resolution", "1", "from 8"),
    ("--margin", "-1", "from 0 to"), ("--time-budget", "-1", "seconds"), ("--workers", "-1", "from 0 to"),
    ("--shadow-rays", "-1", "from 0 to")])
def test_an_option_out_of_range_is_exit_2_with_one_line_and_nothing_written(blend, tmp_path, capfd, option,
                                                                            value, says):
    from detp_bake.operators import cli

    before = _listing(tmp_path)
    t = time.perf_counter()
    assert cli.main(["bake", blend, "--out", str(tmp_path / "o.blend"), option, value]) == 2
    assert time.perf_counter() - t < 1.0  # (before the file is opened)
    err = capfd.readouterr().err
    assert _errors(err) == [ln for ln in err.splitlines() if ln.strip()], err  # one line, nothing else
    assert len(_errors(err)) == 1 and option in err and says in err, err
    assert _listing(tmp_path) == before


def test_options_in_range_reach_the_properties_unclamped():
    # (Every range end, through scene.detp; a FloatProperty is float32, so 1e-9 reads back 1e-9 to 1e-7.)
    from detp_bake.operators import cli

    _plane()
    props = bpy.context.scene.detp
    for arg, prop in cli._OPTIONS:
        if prop in ranges.RANGES:
            r = ranges.RANGES[prop]
            for v in (r.lo, r.hi, r.lo + 1e-9 if r.kind is float and r.hi >= 1 else r.lo):
                cli._apply_options(props, SimpleNamespace(**{arg: r.kind(v)}))
                assert getattr(props, prop) == pytest.approx(v, rel=1e-6), (prop, v)


def test_bad_outputs_and_inputs_are_exit_2_before_the_bake(blend, tmp_path, capfd):
    from detp_bake.operators import cli

    data = open(blend, "rb").read()
    link = str(tmp_path / "link.blend")
    os.symlink(blend, link)
    notblend = tmp_path / "notes.blend"
    notblend.write_text("hello")
    out = str(tmp_path / "o.blend")
    cases = [(["--out", "/dev/null/x.blend"], "/dev/null is not a folder"),
             (["--out", str(tmp_path)], "is a folder"),
             (["--out", blend], "is the input file, which is never modified"),
             (["--out", link], "is the input file"),
             (["--out", out, "--json", "/dev/null/x.json"], "/dev/null is not a folder"),
             (["--out", out, "--json", str(tmp_path)], "is a folder"),
             (["--out", out, "--json", out], "is the --out file too")]
    if os.path.isdir("/proc/self"):
        cases.append((["--out", "/proc/x.blend"], "cannot write --out /proc/x.blend"))
    before = _listing(tmp_path)
    for args, says in cases:
        assert cli.main(["bake", blend, *args]) == 2, args
        err = capfd.readouterr().err
        assert len(_errors(err)) == 1 and says in err, (args, err)
        assert _listing(tmp_path) == before and open(blend, "rb").read() == data, args
    for src, says in [(str(tmp_path), "is a folder, not a .blend file"), (str(notblend), "is not a .blend file"),
                      (str(tmp_path / "nope.blend"), "no such file")]:
        assert cli.main(["bake", src, "--out", out]) == 2
        err = capfd.readouterr().err
        assert len(_errors(err)) == 1 and says in err, (src, err)
    assert not os.path.exists(out)


def test_an_unwritable_lightmap_folder_is_exit_2_before_the_bake(blend, tmp_path, capfd):
    from detp_bake.operators import cli

    data = open(blend, "rb").read()
    r = cli.main(["bake", blend, "--out", str(tmp_path / "o.blend"), "--target", "IMAGE_TEXTURES",
                  "--resolution", "16", "--output-dir", "/dev/null/lm"])
    err = capfd.readouterr().err
    assert r == 2 and len(_errors(err)) == 1 and "--output-dir: /dev/null is not a folder" in err, err
    assert sorted(os.listdir(tmp_path)) == ["in.blend"] and open(blend, "rb").read() == data


def test_the_blend_and_the_json_are_written_together_or_not_at_all(blend, tmp_path, monkeypatch):
    from detp_bake.operators import cli

    out, js = str(tmp_path / "sub" / "o.blend"), str(tmp_path / "sub" / "o.json")
    before = _listing(tmp_path)
    with pytest.raises(TypeError):  # the JSON cannot be written (an object json does not take)
        cli._save(bpy, out, js, {"bad": object()})
    assert not os.path.exists(out) and not os.path.exists(js)
    assert not os.listdir(tmp_path / "sub") and _listing(tmp_path) == sorted(before + ["sub"])
    real = os.replace

    for fails in (js, out):  # a rename fails after both were written: the JSON's (first), the .blend's
        def full_disk(src, dst):
            if dst == fails:
                raise OSError(28, "No space left on device")
            real(src, dst)

        monkeypatch.setattr(os, "replace", full_disk)
        with pytest.raises(OutputError, match="No space left on device"):
            cli._save(bpy, out, js, {"photons": 1})
        assert not os.listdir(tmp_path / "sub"), fails
    monkeypatch.setattr(os, "replace", real)
    cli._save(bpy, out, js, {"photons": 1})
    assert os.path.getsize(out) > 1000 and open(js).read().strip().startswith("{")
    # The session's file stays the input: the .blend saved is a copy (mutant: copy=False, after which the
    # session names the temporary file, renamed away).
    assert bpy.data.filepath == blend
    assert sorted(os.listdir(tmp_path / "sub")) == ["o.blend", "o.json"]  # (no temporary left)


def _baked_in_process(monkeypatch):
    """cmd_bake with the bake itself replaced by a summary (the CLI's own steps run: the options, the
    file, the outputs' checks, the save); the extension is registered already (the fixture)."""
    from detp_bake.operators import cli

    monkeypatch.setattr(cli, "_register", lambda: None)
    monkeypatch.setattr(cli, "_bake_selected", lambda bpy, on_prepared=None, cluster=None: (0, {"photons": 1}))
    return cli


def test_the_command_line_saves_after_the_bake_and_says_what_it_saved(blend, tmp_path, monkeypatch, capfd):
    # Without --json the log says the .blend alone (mutant: the JSON's clause taken when there is none:
    # os.path.abspath(None), a crash after the save); with it, both.
    cli = _baked_in_process(monkeypatch)
    out, js = str(tmp_path / "o.blend"), str(tmp_path / "o.json")
    assert cli.main(["bake", blend, "--out", out]) == 0
    assert f"detp_bake: saved {out}\n" in capfd.readouterr().out and os.path.getsize(out) > 1000
    assert cli.main(["bake", blend, "--out", out, "--json", js]) == 0
    assert f"detp_bake: saved {out} and {js}\n" in capfd.readouterr().out and os.path.exists(js)


def test_a_save_that_fails_after_the_bake_is_exit_1_with_one_line_and_nothing_written(blend, tmp_path,
                                                                                    monkeypatch, capfd):
    # A full disk at the rename is the bake's failure, said once (exit 1), not an internal error (mutant:
    # cmd_bake not catching _save's OutputError: exit 3 and a traceback).
    cli = _baked_in_process(monkeypatch)
    out = str(tmp_path / "o.blend")

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    assert cli.main(["bake", blend, "--out", out]) == 1
    err = capfd.readouterr().err
    assert _errors(err) == [f"error: cannot write {out}: No space left on device; nothing was written"], err
    assert sorted(os.listdir(tmp_path)) == ["in.blend"]


def test_a_files_own_unwritable_lightmap_folder_is_exit_2_before_the_bake(tmp_path, monkeypatch, capfd):
    # The lightmaps' folder saved in the file (not given as --output-dir) is checked once the file is open:
    # exit 2, one line (mutant: that check's OutputError not caught: exit 3).
    cli = _baked_in_process(monkeypatch)
    _plane()
    s = bpy.context.scene.detp
    s.target, s.resolution, s.output_dir = "IMAGE_TEXTURES", 16, "/dev/null/lm/"
    src = str(tmp_path / "lm.blend")
    bpy.ops.wm.save_as_mainfile(filepath=src, compress=False)
    assert cli.main(["bake", src, "--out", str(tmp_path / "o.blend")]) == 2
    err = capfd.readouterr().err
    assert _errors(err) == ["error: cannot write the lightmaps' --output-dir: /dev/null is not a folder; "
                            "nothing was written"], err
    assert sorted(os.listdir(tmp_path)) == ["lm.blend"]


def test_the_output_dir_option_reaches_the_property_as_an_absolute_folder(tmp_path, monkeypatch):
    # --output-dir relative to the working directory, stored absolute with its separator (mutant:
    # `abspath(out_dir) - os.sep`, a TypeError for every bake given the option).
    from detp_bake.operators import cli

    _plane()
    monkeypatch.chdir(tmp_path)
    cli._apply_options(bpy.context.scene.detp, SimpleNamespace(output_dir="maps"))
    assert bpy.context.scene.detp.output_dir == str(tmp_path / "maps") + os.sep


def test_an_input_that_exists_but_cannot_be_read_is_exit_2_with_the_systems_reason(tmp_path, capfd):
    # A Unix socket at the input's path: it exists, is no folder, and open() fails (ENXIO): a corrupt input
    # (exit 2) said with the OS's reason (mutants: the OSError not caught, exit 3; `exc.strerror and exc`,
    # the exception's repr).
    import errno
    import socket

    from detp_bake.operators import cli

    if not hasattr(socket, "AF_UNIX"):
        pytest.skip("no Unix sockets here")
    path = str(tmp_path / "s.blend")
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(path)
        assert cli.main(["bake", path, "--out", str(tmp_path / "o.blend")]) == 2
    finally:
        sock.close()
    err = capfd.readouterr().err
    assert _errors(err) == [f"error: cannot read {path}: {os.strerror(errno.ENXIO)}; nothing was written"], err


def test_the_bakes_warnings_are_printed_on_stderr_one_a_line(monkeypatch, capfd):
    # What the bake warns about reaches the command line (mutant: the loop over report.warnings skipped).
    from detp_bake.operators import bake_job, bake_op, cli

    _plane()
    job = SimpleNamespace(objects=["Plane"])
    report = SimpleNamespace(warnings=["the first warning", "the second"])
    monkeypatch.setattr(bake_op, "bake_now", lambda ctx, **kw: (job, report, ["a line"], 1.0))
    monkeypatch.setattr(bake_job, "summary_json", lambda job, report, total: '{"photons": 1}')
    assert cli._bake_selected(bpy) == (0, {"photons": 1})
    out, err = capfd.readouterr()
    assert err.splitlines() == ["warning: the first warning", "warning: the second"], err
    assert "detp_bake: a line\n" in out and "detp_bake: baked 1 object(s): " in out


def test_with_nothing_selected_the_command_line_bakes_every_renderable_mesh_and_nothing_else(tmp_path,
                                                                                           monkeypatch, capfd):
    # A file saved with nothing selected: the meshes that render are baked, not one hidden from renders,
    # not the light (mutant: `o.type == "MESH" or not o.hide_render`, which takes the light too).
    cli = _baked_in_process(monkeypatch)
    chosen = []
    monkeypatch.setattr(cli, "_bake_selected", lambda bpy, on_prepared=None, cluster=None: (
        chosen.extend(sorted(o.name for o in bpy.context.view_layer.objects if o.select_get())), (0, {}))[1])
    _plane()
    U.grid_plane(name="Hidden", cuts=1, location=(0, 0, 1)).hide_render = True
    U.grid_plane(name="Second", cuts=1, location=(3, 0, 0))
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    src = str(tmp_path / "none.blend")
    bpy.ops.wm.save_as_mainfile(filepath=src, compress=False)
    assert cli.main(["bake", src, "--out", str(tmp_path / "o.blend")]) == 0
    assert chosen == ["Plane", "Second"]
    assert "detp_bake: nothing selected in the file: baking every renderable mesh (2)" in capfd.readouterr().out


def test_the_objects_option_bakes_the_objects_it_names_and_refuses_a_name_the_file_lacks(blend, tmp_path,
                                                                                         monkeypatch, capfd):
    # --objects Plane selects the plane (whatever the file selected); a name not in the file is exit 1,
    # said once, before any bake (mutant: `if not missing`, every named object refused).
    cli = _baked_in_process(monkeypatch)
    chosen = []
    monkeypatch.setattr(cli, "_bake_selected", lambda bpy, on_prepared=None, cluster=None: (
        chosen.extend(sorted(o.name for o in bpy.context.view_layer.objects if o.select_get())), (0, {}))[1])
    out = str(tmp_path / "o.blend")
    assert cli.main(["bake", blend, "--out", out, "--objects", " Plane ,"]) == 0 and chosen == ["Plane"]
    capfd.readouterr()
    assert cli.main(["bake", blend, "--out", out, "--objects", "Plane,Nope"]) == 1
    assert _errors(capfd.readouterr().err) == [f"error: no object named Nope in {blend}; nothing was written"]
    assert chosen == ["Plane"]


def test_the_lightmap_folder_is_checked_only_for_a_lightmap_bake_and_only_where_given(blend, tmp_path,
                                                                                   monkeypatch, capfd):
    # --target IMAGE_TEXTURES without --output-dir (the file's own folder, next to it) goes on to the bake;
    # an --output-dir that cannot be written does not stop a colour-attribute bake, which writes no EXR
    # (mutant: `args.output_dir or args.target == ...`: the first an internal error, the second refused).
    cli = _baked_in_process(monkeypatch)
    out = str(tmp_path / "o.blend")
    assert cli.main(["bake", blend, "--out", out, "--target", "IMAGE_TEXTURES", "--resolution", "16"]) == 0
    assert cli.main(["bake", blend, "--out", out, "--output-dir", "/dev/null/lm"]) == 0
    assert _errors(capfd.readouterr().err) == []


def _run(pkg_path, *args, **kw):
    env = dict(os.environ, PYTHONPATH=pkg_path)
    return subprocess.run([sys.executable, "-m", "detp_bake", *args], capture_output=True, text=True, env=env,
                          timeout=300, **kw)


def test_a_file_that_starts_as_a_blend_but_blender_cannot_read_is_exit_2_with_its_reason(pkg_path, tmp_path):
    # check_input passes a file that starts as a .blend (b"BLENDER"); Blender's own reader then refuses the
    # rest ("Missing DNA block"), a RuntimeError of open_mainfile, which must be the input's exit 2 with
    # Blender's reason, not an internal error (mutant: that except clause taking another exception), and
    # nothing written.
    bad = tmp_path / "truncated.blend"
    bad.write_bytes(b"BLENDER-v500REND" + b"\0" * 4 + b"garbage " * 8)
    out = tmp_path / "o.blend"
    p = _run(pkg_path, "bake", str(bad), "--out", str(out))
    assert p.returncode == 2, p.stderr
    err = [x for x in p.stderr.splitlines() if x.startswith("error:")]
    assert len(err) == 1 and err[0].startswith(f"error: cannot open {bad}: unreadable or corrupt .blend ("), err
    assert "Missing DNA block" in err[0]
    assert not out.exists() and not list(tmp_path.glob("o.blend*"))


def test_a_refusal_by_the_bake_is_printed_once(pkg_path, tmp_path):
    U.reset()
    U.grid_plane(cuts=2)
    dark = str(tmp_path / "dark.blend")
    bpy.ops.wm.save_as_mainfile(filepath=dark)
    r = _run(pkg_path, "bake", dark, "--out", str(tmp_path / "o.blend"), "--backend", "CPU")
    assert r.returncode == 1
    assert len(_errors(r.stderr)) == 1 and "no light" in r.stderr, r.stderr
    assert "no light" not in r.stdout and "Traceback" not in r.stderr  # (the old code printed it twice)
    assert not os.path.exists(tmp_path / "o.blend")


def test_ctrl_c_is_one_line_cancelled_exit_130_and_nothing_written(pkg_path, blend, tmp_path):
    out = str(tmp_path / "o.blend")
    env = dict(os.environ, PYTHONPATH=pkg_path, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "detp_bake", "bake", blend, "--out", out, "--json",
                          str(tmp_path / "o.json"), "--backend", "CPU", "--photons", "2000000000",
                          "--direct", "PHOTONS"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env, start_new_session=True)
    try:
        for line in p.stdout:  # the bake is under way: its first progress line
            if "photons traced" in line:
                break
        os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
        _out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert [ln for ln in err.splitlines() if ln.strip()] == ["cancelled: nothing was written"], err
    assert sorted(os.listdir(tmp_path)) == ["in.blend"]


# -- the child process: a crash reading the file is exit 2 ------------------------------------------------
_FAKE = """import os, signal, sys
path = os.environ["DETP_BAKE_PHASE_FILE"]
phase, end = sys.argv[2], sys.argv[3]
open(path, "w").write(phase.replace(",", "\\n"))
if end == "segv":
    os.kill(os.getpid(), signal.SIGSEGV)
if end == "int":
    os.kill(os.getpid(), signal.SIGINT)
sys.exit(int(end))
"""


@pytest.mark.parametrize("phase, end, rc, says", [
    ("reading,in.blend", "segv", 2, "in.blend: unreadable or corrupt .blend (Blender crashed reading it: SIGSEGV)"),
    ("extracting,in.blend", "segv", 2, "in.blend: unreadable or corrupt .blend (Blender crashed reading its meshes"),
    ("baking", "segv", 3, "crashed (SIGSEGV) while baking"),
    ("writing,TEMP", "segv", 3, "while writing"),
    ("baking", "int", 130, "cancelled: nothing was written"),
    ("cancelled", "int", 130, None),  # (the child said so itself: not twice)
    ("exiting,2", "segv", 2, None),  # (it had refused, and printed why, before a crash in Blender's teardown)
    ("baking", "1", 1, None)])
def test_the_parent_turns_the_childs_end_into_an_exit_code(tmp_path, monkeypatch, capfd, phase, end, rc, says):
    from detp_bake.detp_addon import supervise

    pkg = tmp_path / "fakebake"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text(_FAKE)
    temp = tmp_path / "o.blend.tmp"
    temp.write_text("half a file")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    assert supervise.supervise("fakebake", ["bake", phase.replace("TEMP", str(temp)), end]) == rc
    err = capfd.readouterr().err
    assert (says in err) if says else not _errors(err) and "cancelled" not in err, err
    assert temp.exists() == ("writing" not in phase)  # its temporary files go; nothing else is touched


def mesh_standin(loop_start=(0,), loop_total=(3,), vertex_index=(0, 1, 2), co=np.zeros(9)):
    """A stand-in for a bpy mesh (foreach_get on its columns), its data as given (sound or corrupt)."""
    def coll(**cols):
        n = len(next(iter(cols.values())))

        class C:
            def __len__(self):
                return n

            def foreach_get(self, attr, buf):
                buf[:] = np.asarray(cols[attr]).ravel()
        return C()

    return SimpleNamespace(name="M", vertices=coll(co=np.asarray(co).reshape(-1, 3)),
                           loops=coll(vertex_index=vertex_index),
                           polygons=coll(loop_start=loop_start, loop_total=loop_total))


def test_corrupt_mesh_data_is_refused_not_indexed():
    from detp_bake.operators import meshdata

    mesh = mesh_standin
    meshdata.check_faces(mesh())  # (a sound triangle passes)
    for bad, says in [(dict(loop_start=(1,)), "corners run outside its 3 corners"),
                      (dict(loop_total=(2,)), "corners run outside"),
                      (dict(vertex_index=(0, 1, 10_506)), "corner vertex index 10,506 outside its 3 vertices"),
                      (dict(vertex_index=(0, -1, 2)), "index -1")]:
        with pytest.raises(CorruptInputError, match=says):
            meshdata.check_faces(mesh(**bad))
    with pytest.raises(CorruptInputError, match="not finite"):
        meshdata.world_positions(mesh(co=[0, 0, 0, 1, 0, np.nan, 0, 1, 0]), np.eye(4))


def test_a_corrupt_file_is_exit_2_from_the_bake(monkeypatch, capfd):
    from detp_bake.operators import bake_job, cli

    _plane()

    def corrupt(*a, **k):
        raise CorruptInputError("mesh 'Plane': edge vertex index 10,506 outside its 441 vertices")

    monkeypatch.setattr(bake_job, "prepare", corrupt)
    assert cli._bake_selected(bpy)[0] == 2
    assert len(_errors(capfd.readouterr().err)) == 1


# Seeds of bench/fuzz_blend.py that broke the old code (bench/results/fuzz_blend.md): 3 gave exit 3
# (IndexError in the extraction), 6 and 11 segfaulted (exit 139).
@pytest.mark.parametrize("seed", [3, 6, 11])
def test_fuzzed_blend_files_end_with_a_readme_exit_code(pkg_path, tmp_path, seed):
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    try:
        import fuzz_blend
    finally:
        sys.path.pop(0)
    base = str(tmp_path / "base.blend")
    fuzz_blend.base_file(base)
    r = fuzz_blend.run_seed(pkg_path, open(base, "rb").read(), seed, str(tmp_path), timeout=300)
    assert r["rc"] in (0, 1, 2), r
    assert not r["traceback"] and r["input_same"] and r["error_lines"] <= 1, r
    if r["rc"] != 0:
        assert not r["written"], r


# -- messages ---------------------------------------------------------------------------------------------
def test_a_non_mesh_is_named_with_its_article():
    from detp_bake.operators.extract import ExtractError, check_bake_objects

    U.reset()
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(ExtractError, match="'Empty' is an empty, not a mesh"):
        check_bake_objects([empty])


def test_a_taken_attribute_name_says_where_the_result_went(capfd):
    plane = _plane()
    plane.data.attributes.new("DETP_Lighting", "FLOAT", "POINT")
    assert bpy.ops.detp.bake() == {"FINISHED"}
    ca = plane.data.color_attributes
    assert "DETP_Lighting.001" in ca and plane.data.attributes["DETP_Lighting"].data_type == "FLOAT"
    import json

    warn = json.loads(bpy.context.scene.detp.last_bake_json)["warnings"]
    assert any("went to 'DETP_Lighting.001'" in w for w in warn), warn
    assert "point attribute 'DETP_Lighting.001'" in capfd.readouterr().out


# -- lightmap memory ---------------------------------------------------------------------------------------
# (The budget's arithmetic, pieces included: tests/test_lightmap_pieces.py.)


def test_a_vertex_bake_past_the_budget_is_refused_before_the_bake(monkeypatch):
    from detp_bake.operators import preferences

    plane = _plane()  # 25 vertices, 25 discs: 75,000 bytes by the estimate
    monkeypatch.setattr(memory_budget, "BYTES_PER_DISC", 100_000)  # (so that 25 discs pass 1 MB)
    monkeypatch.setattr(memory_budget, "PROCESS_BYTES", 0)
    monkeypatch.setitem(preferences.DEFAULTS, "bake_memory_mb", 1)
    with pytest.raises(RuntimeError, match="'Plane': 25 discs .* would need about 2 MB .* at most 10 discs fit"):
        bpy.ops.detp.bake()
    assert "DETP_Lighting" not in plane.data.color_attributes
    monkeypatch.setitem(preferences.DEFAULTS, "bake_memory_mb", 3)
    assert bpy.ops.detp.bake() == {"FINISHED"}


def test_a_lightmap_past_the_budget_is_refused_before_any_work(monkeypatch, tmp_path):
    # (A small map and budget: were the check broken, this bakes 64^2 in a second instead of exhausting the
    # machine; the 16384^2 case runs under a memory limit below.)
    from detp_bake.operators import preferences

    plane = _plane()
    s = bpy.context.scene.detp
    s.target, s.resolution, s.output_dir = "IMAGE_TEXTURES", 64, str(tmp_path) + os.sep
    monkeypatch.setitem(preferences.DEFAULTS, "bake_memory_mb", 1)
    monkeypatch.setattr(memory_budget, "PROCESS_BYTES", 0)  # (else not even 8 x 8 fits 1 MB)
    n_uv = len(plane.data.uv_layers)
    largest = math.isqrt((1 << 20) // memory_budget.BYTES_PER_TEXEL)  # (at 64^2 and under, one piece is least)
    with pytest.raises(RuntimeError, match=f"the largest resolution that fits is {largest}\n"):
        bpy.ops.detp.bake()
    assert len(plane.data.uv_layers) == n_uv and not os.listdir(tmp_path)  # (no UV map made, no EXR)


def test_a_lightmap_sized_by_texels_per_metre_is_checked_at_its_own_size_not_the_resolution_field(monkeypatch,
                                                                                                    tmp_path):
    # With Texels per Metre set, the Resolution field is not the map's size: the early check (before any UV map)
    # is for a fixed resolution only, and the map made from the texel density is checked at its own size. The
    # 2 m plane at 4 texels/m fits the 1 MB budget that a 64^2 map does not (mutant: the early check for
    # texels_per_meter >= 0, which refused this bake by the field's 64).
    from detp_bake.operators import preferences

    plane = _plane()
    s = bpy.context.scene.detp
    s.target, s.resolution, s.output_dir = "IMAGE_TEXTURES", 64, str(tmp_path) + os.sep
    s.texels_per_meter = 4.0
    monkeypatch.setitem(preferences.DEFAULTS, "bake_memory_mb", 1)
    monkeypatch.setattr(memory_budget, "PROCESS_BYTES", 0)
    try:
        assert bpy.ops.detp.bake() == {"FINISHED"}
    finally:
        s.texels_per_meter = 0.0
    img = bpy.data.images.get(f"{plane.name}_DETP")
    assert img is not None and tuple(img.size)[0] < 64 and os.listdir(tmp_path)


def test_a_16k_lightmap_of_a_floor_is_refused_on_the_command_line(pkg_path, tmp_path):
    # Under an 8 GB address-space limit, so a broken estimate fails here with a MemoryError instead of taking
    # the machine's memory (the 16384^2 bake needs ~450 GB).
    import resource

    U.reset()
    floor = U.grid_plane(size=1.0, cuts=1)
    U.add_light("POINT", location=(0, 0, 1.0), energy=100.0, shadow_soft_size=0.0)
    U.select_only([floor])
    src = str(tmp_path / "floor.blend")
    bpy.ops.wm.save_as_mainfile(filepath=src)
    lim = 8 << 30
    r = _run(pkg_path, "bake", src, "--out", str(tmp_path / "o.blend"), "--target", "IMAGE_TEXTURES",
             "--resolution", "16384", "--output-dir", str(tmp_path / "lm"), "--backend", "CPU",
             preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (lim, lim)))
    assert r.returncode == 1, r.stderr
    need = memory_budget.estimate([(16384, 16384)]) / 2 ** 30  # (in pieces: 40.5 GB)
    assert len(_errors(r.stderr)) == 1 and f"a lightmap of 16,384 x 16,384 would need about {need:.1f} GB" in r.stderr
    assert "the largest resolution that fits is" in r.stderr
    assert sorted(os.listdir(tmp_path)) == ["floor.blend"]
