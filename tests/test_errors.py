"""One error base (detp_addon/errors.py): a DetpError is the user's, with its reason; anything else is a bug,
whose traceback reaches the console and whose message is not handed to the user as a reason. Also: the
defaults of every setting written once (bake.EXTENSION_DEFAULTS), and the operators' import order.

The checks are exact (messages, exit codes, equal values); nothing here is statistical.
"""
import sys
import time
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

import blender_util as U
from detp_bake.detp_addon import bake as bake_mod
from detp_bake.detp_addon.bake import EXTENSION_DEFAULTS, BakeSettings
from detp_bake.detp_addon.errors import INTERNAL_ERROR, DetpError, OutputError, SettingsError

pytestmark = pytest.mark.usefixtures("registered")


def test_every_user_error_is_a_detp_error_and_none_is_a_value_error():
    from detp_bake.detp_addon.discs import DiscError
    from detp_bake.detp_addon.estimate import EstimatorError
    from detp_bake.detp_addon.scene import SceneError
    from detp_bake.detp_addon.textures import TextureError
    from detp_bake.gpu.limits import LimitError
    from detp_bake.operators.extract import ExtractError

    for cls in (SceneError, DiscError, EstimatorError, TextureError, ExtractError, LimitError, SettingsError,
                OutputError):
        assert issubclass(cls, DetpError) and not issubclass(cls, ValueError), cls
    assert not issubclass(DetpError, ValueError)


@pytest.mark.parametrize("field, value", [
    ("photons", 0), ("max_bounces", -1), ("radius", -1.0), ("backend", "TPU"), ("quantity", "RADIANCE"),
    ("radius_scale", -1.0), ("sampler", "sobol"), ("direct", "both"), ("quality", -0.1), ("batch_size", 0),
    ("max_photons", 0), ("pilot_photons", 0), ("end_tolerance", 1.0), ("max_growth", 0.5)])
def test_bad_settings_are_refused_with_a_settings_error(field, value):
    s = BakeSettings(**{field: value})
    with pytest.raises(SettingsError):
        s.validate()
    BakeSettings().validate()  # (the defaults pass)


def _plane(photons=4_000):
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=4, color=(0.5, 0.5, 0.5))
    U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    s = bpy.context.scene.detp
    s.photons, s.backend, s.seed, s.target = photons, "CPU", 0, "VERTEX_COLORS"
    U.select_only([plane])
    return plane


def _bug(*args, **kwargs):
    raise TypeError("a bug in a stage")


def test_a_user_error_is_reported_as_the_reason(capfd):
    from detp_bake.operators import bake_op

    plane = _plane()
    bpy.context.scene.detp.attribute = ""  # refused by prepare, with its reason
    with pytest.raises(RuntimeError, match="Bake failed: the attribute name is empty"):
        bpy.ops.detp.bake()
    assert bake_op.last_failure == "user"
    assert "Traceback" not in capfd.readouterr().err
    assert "DETP_Lighting" not in plane.data.color_attributes


def test_a_programming_error_in_a_stage_surfaces_with_its_traceback(capfd, monkeypatch):
    from detp_bake.operators import bake_op

    plane = _plane()
    monkeypatch.setattr(bake_mod, "stage_clip", _bug)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.detp.bake()
    msg = str(info.value)
    assert INTERNAL_ERROR in msg and "TypeError: a bug in a stage" in msg and "console" in msg
    assert "Bake failed" not in msg
    err = capfd.readouterr().err
    assert "Traceback" in err and "in _bug" in err  # the failing stage's own frame
    assert "TypeError: a bug in a stage" in err
    assert bake_op.last_failure == "internal"
    assert "DETP_Lighting" not in plane.data.color_attributes  # nothing written
    # The same bake without the bug bakes (so what failed was the bug).
    monkeypatch.undo()
    assert bpy.ops.detp.bake() == {"FINISHED"}


def test_embree_that_does_not_load_is_a_refusal_with_what_to_do(monkeypatch, capfd):
    # The zip's macOS embreex wheel is built for macOS 13 (macosx_13_0_arm64) and Blender installs it on any
    # macOS; a wheel that does not load was an internal error (a ModuleNotFoundError "bug") and the command
    # line's exit 3. It is the user's machine: a refusal naming Embree and what to do, exit 1, nothing written.
    from detp_bake.detp_addon import photons
    from detp_bake.detp_addon.memo import MEMO
    from detp_bake.operators import bake_op, cli

    plane = _plane()
    MEMO.clear()  # (no Embree scene kept from an earlier bake)
    monkeypatch.setitem(sys.modules, "embreex", None)  # import embreex -> ImportError
    with pytest.raises(RuntimeError, match="Bake failed: Embree, the ray tracer the bake needs") as info:
        bpy.ops.detp.bake()
    assert INTERNAL_ERROR not in str(info.value) and "Reinstall the extension" in str(info.value)
    assert bake_op.last_failure == "user"
    assert "DETP_Lighting" not in plane.data.color_attributes
    assert cli._bake_selected(bpy)[0] == 1
    assert "Traceback" not in capfd.readouterr().err
    exc = ImportError("dlopen: Symbol not found (built for macOS 13.0)")
    mac = photons.embree_missing(exc, "darwin")
    assert "macOS 13 or later" in mac and "Symbol not found" in mac and "Reinstall" not in mac
    assert issubclass(photons.TracerUnavailable, DetpError)
    monkeypatch.undo()
    MEMO.clear()
    assert bpy.ops.detp.bake() == {"FINISHED"}


def test_a_lightmap_bake_without_openexr_is_refused_before_the_bake(monkeypatch, tmp_path):
    # OpenEXR (bundled, imported only to write the EXRs) that does not load failed after the whole bake, as an
    # internal error. It is refused first: the reason, no bake run, no UV map made, no file, no image.
    from detp_bake.operators import bake_job, bake_op

    plane = _plane()
    s = bpy.context.scene.detp
    s.target, s.resolution, s.output_dir = "IMAGE_TEXTURES", 16, str(tmp_path) + "/"
    uvs, images = len(plane.data.uv_layers), len(bpy.data.images)

    def ran(*a, **k):
        raise AssertionError("the bake ran")

    monkeypatch.setattr(bake_job, "bake", ran)
    monkeypatch.setattr(bake_job, "bake_lightmaps", ran)
    monkeypatch.setitem(sys.modules, "OpenEXR", None)
    with pytest.raises(RuntimeError, match="Bake failed: OpenEXR, which writes the lightmaps' .exr files") as info:
        bpy.ops.detp.bake()
    assert INTERNAL_ERROR not in str(info.value)
    assert bake_op.last_failure == "user"
    assert len(plane.data.uv_layers) == uvs and len(bpy.data.images) == images and not list(tmp_path.iterdir())
    monkeypatch.undo()
    s.target = "VERTEX_COLORS"


def test_the_command_line_exit_code_tells_a_bug_from_a_refusal(monkeypatch, capfd):
    from detp_bake.operators import cli

    _plane()
    assert cli._bake_selected(bpy)[0] == 0
    bpy.context.scene.detp.attribute = ""
    assert cli._bake_selected(bpy)[0] == 1
    bpy.context.scene.detp.attribute = "DETP_Lighting"
    monkeypatch.setattr(bake_mod, "stage_quantities", _bug)
    assert cli._bake_selected(bpy)[0] == 3
    assert "Traceback" in capfd.readouterr().err


def test_the_worker_says_error_for_a_user_error_and_internal_for_a_bug(tmp_path, monkeypatch, capsys):
    from detp_bake.detp_addon import jobio, worker
    from detp_bake.operators import bake_job

    _plane()
    job = bake_job.prepare(bpy.context)
    path = str(tmp_path / "job.npz")
    jobio.save_job(path, job.scene, job.meshes, job.settings)
    out = str(tmp_path / "result.npz")
    monkeypatch.setattr(bake_mod, "stage_direct", _bug)
    assert worker.run(path, out) == 3
    cap = capsys.readouterr()
    assert "INTERNAL TypeError: a bug in a stage" in cap.out and "ERROR" not in cap.out
    assert "Traceback" in cap.err
    monkeypatch.setattr(bake_mod, "stage_direct",
                        lambda *a, **k: (_ for _ in ()).throw(SettingsError("no such thing")))
    assert worker.run(path, out) == 1
    cap = capsys.readouterr()
    assert "ERROR no such thing" in cap.out and "Traceback" not in cap.err


_FAKE_WORKER = ("import sys; sys.stderr.write('Traceback (most recent call last):\\n  File x\\nTypeError: boom\\n');"
                "sys.stderr.flush(); print('INTERNAL TypeError: boom', flush=True); sys.exit(3)")


def test_the_modal_bake_reports_a_worker_bug_as_an_internal_error(monkeypatch):
    from test_ui import fake_event, fake_operator_and_context

    from detp_bake.operators import bake_op, bake_runner

    _plane()
    logged = []
    monkeypatch.setattr(bake_runner, "worker_command", lambda args: [sys.executable, "-c", _FAKE_WORKER])
    monkeypatch.setattr(bake_op, "log_line", logged.append)
    op, ctx, wm, texts = fake_operator_and_context(monkeypatch)
    assert op.invoke(ctx, fake_event(type="LEFTMOUSE", value="PRESS")) == {"RUNNING_MODAL"}
    timer = fake_event(type="TIMER", value="NOTHING")
    t_end = time.perf_counter() + 60
    while (r := op.modal(ctx, timer)) == {"PASS_THROUGH"} and time.perf_counter() < t_end:
        time.sleep(0.02)
    assert r == {"CANCELLED"}
    kind, msg = op.reports[-1]
    assert kind == "ERROR" and INTERNAL_ERROR in msg and "TypeError: boom" in msg and "Bake failed" not in msg
    assert any("Traceback" in line for line in logged)  # the worker's traceback, in the console
    assert bake_op.last_failure == "internal" and bake_op.active_runner() is None


def test_a_worker_refusal_stays_a_user_error():
    from detp_bake.operators.bake_runner import BakeRunner

    r = BakeRunner.__new__(BakeRunner)
    r.error, r.internal, r.other_output, r.log, r.message = "", False, [], (lambda s: None), ""
    r._handle("ERROR the scene has no light")
    assert r.error == "the scene has no light" and not r.internal
    r._handle("INTERNAL KeyError: 'x'")
    assert r.internal and INTERNAL_ERROR in r.error and "KeyError: 'x'" in r.error


def test_an_unwritable_lightmap_is_an_output_error(tmp_path):
    """An OSError while writing (here a folder where the EXR goes) is the user's to fix: OutputError."""
    from detp_bake.operators import bake_job

    U.lit_lightmap_plane(tmp_path)
    (tmp_path / "Plane.exr").mkdir()
    job = bake_job.prepare(bpy.context)
    report = bake_job.run(job)
    with pytest.raises(OutputError, match="cannot write the lightmaps"):
        bake_job.write(job, report)


# -- defaults, in one place ---------------------------------------------------------------------------------
def _property_defaults():
    from detp_bake.operators.properties import DETPSettings

    return {k: v.keywords["default"] for k, v in DETPSettings.__annotations__.items() if "default" in v.keywords}


def test_property_defaults_are_the_engine_table():
    props = _property_defaults()
    for name, value in EXTENSION_DEFAULTS.items():
        if name in ("backend", "max_photons"):
            continue  # the preference's; the adaptive cap (no property)
        assert props[name] == value, name
    assert props["backend"] == "DEFAULT"
    # ... and the engine settings the extension hands over from its defaults are BakeSettings' own but for
    # the two documented differences (direct light by shadow rays; bakes denoised: 'OIDN', which is the mesh
    # filter on vertex colours and Blender's OIDN on lightmaps, docs/denoise.md).
    from detp_bake.operators.bake_job import settings_from
    from detp_bake.operators.preferences import DEFAULTS as PREFS

    got = settings_from(SimpleNamespace(**props), SimpleNamespace(**PREFS))
    assert got == BakeSettings(direct="shadow_rays", denoise=True)
    assert EXTENSION_DEFAULTS["direct"] == "SHADOW_RAYS" and BakeSettings().direct == "photons"
    assert EXTENSION_DEFAULTS["denoise"] == "OIDN" and BakeSettings().denoise is False
    assert PREFS["default_backend"] == BakeSettings().backend


def test_command_line_help_states_the_table():
    from detp_bake.operators import cli

    text = cli._parser()._subparsers._group_actions[0].choices["bake"].format_help()
    text = " ".join(text.split())
    for flag, name in [("photons", "photons"), ("bounces", "max_bounces"), ("shadow rays per", "direct_samples"),
                       ("lightmap width", "resolution"), ("each UV island", "margin")]:
        v = EXTENSION_DEFAULTS[name]
        assert f"(default {v:,})" in text or f"(default {v})" in text, (flag, name)
    assert f"(default {EXTENSION_DEFAULTS['attribute']})" in text


def test_the_operators_import_without_a_circle():
    """The operators' modules import each other one way: the graph of their relative imports, those inside
    functions included (a late import hides a circle, it does not break it), has no cycle. It had
    preferences -> bake_runner -> bake_job -> preferences; the worker's command line now has its own home
    (worker_process)."""
    import ast
    import os

    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "operators")
    graph = {}
    for f in os.listdir(folder):
        if f.endswith(".py"):
            deps = set()
            for n in ast.walk(ast.parse(open(os.path.join(folder, f)).read())):
                if isinstance(n, ast.ImportFrom) and n.level == 1:
                    deps |= {n.module.split(".")[0]} if n.module else {a.name for a in n.names}
            graph[f[:-3]] = deps
    assert "worker_process" in graph["preferences"] and "bake_runner" not in graph["preferences"]
    done, stack = set(), []

    def visit(v):
        assert v not in stack, " -> ".join(stack[stack.index(v):] + [v])
        if v in done or v not in graph:
            return
        stack.append(v)
        for w in sorted(graph[v]):
            visit(w)
        stack.pop()
        done.add(v)

    for v in sorted(graph):
        visit(v)


# -- the pipeline's contract with its callers -----------------------------------------------------------------
def test_bake_leaves_the_callers_discs_alone_and_takes_a_runner():
    from test_engine import _plane_mesh

    from detp_bake.detp_addon.discs import build_discs
    from detp_bake.detp_addon.scene import PointLight, Scene

    tris, mesh = _plane_mesh(n=10)
    scene = Scene(tris, np.zeros((len(tris), 3)), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0, 0, 1.0]), np.array([30.0] * 3))])
    ds = build_discs(mesh, 0.0, 1.0)
    radii = ds.radii.copy()
    s = BakeSettings(photons=20_000, batch_size=8_000, backend="CPU", min_crossings=400)
    calls = []

    class Counting(bake_mod.LocalBatches):
        def sum(self, targets, plan, indices=None, **kw):
            calls.append((plan.n_photons, plan.stream))
            return super().sum(targets, plan, indices, **kw)

    a = bake_mod.bake(scene, [ds, mesh], s)
    b = bake_mod.bake(scene, [ds, mesh], s, runner=Counting)
    assert np.array_equal(ds.radii, radii)  # the caller's DiscSet keeps its radii
    assert a.discs[0] is not ds
    for x, y in zip(a.values, b.values):
        assert np.array_equal(x, y)
    assert calls == [(5_000, 20_000), (20_000, 0)]  # the density pilot, then the photons
