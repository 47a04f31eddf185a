"""The UI side: registration, properties, preferences, poll, the panel, and the worker-process bake.

The modal operator cannot be driven headless, so the tests drive its logic,
``BakeRunner`` (start / poll / cancel / finish), directly.
"""
import os
import time
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")


def lit_plane(cuts=12, photons=40_000, seed=0, backend="CPU", color=(0.5, 0.5, 0.5)):
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=cuts, color=color)
    U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    s = bpy.context.scene.detp
    s.photons, s.seed, s.backend = photons, seed, backend
    U.select_only([plane])
    return plane


def attr_buffer(obj, name):
    a = obj.data.color_attributes[name]
    buf = np.empty(len(a.data) * 4, dtype=np.float32)
    a.data.foreach_get("color", buf)
    return a.domain, a.data_type, buf


def mesh_state(obj):
    """Everything a bake could change on a mesh: its colour attributes, their data and the active one."""
    ca = obj.data.color_attributes
    return ({a.name: attr_buffer(obj, a.name)[:2] + (attr_buffer(obj, a.name)[2].tobytes(),) for a in ca},
            ca.active_color_name, ca.render_color_index, len(obj.data.vertices))


def images_state():
    out = {}
    for im in bpy.data.images:
        px = np.empty(len(im.pixels), dtype=np.float32)
        im.pixels.foreach_get(px)
        out[im.name] = (tuple(im.size), px.tobytes())
    return out


# -- registration, properties, preferences --------------------------------------
def test_register_unregister_twice():
    import detp_bake
    from detp_bake.operators.preferences import DETPPreferences

    U.reset()  # a fresh scene: earlier tests leave their settings in theirs
    for _ in range(2):
        detp_bake.unregister()
        assert not hasattr(bpy.types.Scene, "detp")
        assert not hasattr(bpy.types, "DETP_PT_bake")
        assert not hasattr(bpy.types, "DETP_OT_check_gpu") and not DETPPreferences.is_registered
        detp_bake.register()
        assert hasattr(bpy.types, "DETP_PT_bake") and hasattr(bpy.types, "DETP_PT_bake_output")
        assert DETPPreferences.is_registered and hasattr(bpy.types, "DETP_OT_check_gpu")
        assert bpy.context.scene.detp.photons == 1_000_000
        assert bpy.ops.detp.bake.get_rna_type().identifier == "DETP_OT_bake"


def test_property_defaults():
    rna = bpy.types.Scene.bl_rna.properties["detp"].fixed_type.bl_rna.properties
    expect = {"photons": 1_000_000, "max_bounces": 4, "radius": 0.0, "backend": "DEFAULT",
              "target": "VERTEX_COLORS", "quantity": "LIGHTING", "attribute": "DETP_Lighting", "seed": 0,
              "resolution": 512, "output_dir": "//detp_bake/", "last_bake": "", "last_bake_json": "",
              "quality": 0.0, "time_budget": 0.0, "write_noise": False, "uv_map": "", "margin": 16,
              "texels_per_meter": 0.0, "radius_scale": 0.0, "sampler": "QMC",
              "direct": "SHADOW_RAYS", "direct_samples": 0, "materials": "FULL", "denoise": "OIDN",
              "denoise_strength": 1.0}
    names = {p.identifier for p in rna if p.identifier not in ("rna_type", "name")}
    assert names == set(expect)
    for k, v in expect.items():
        assert rna[k].default == v, k
    U.reset()
    s = bpy.context.scene.detp
    for k, v in expect.items():
        assert getattr(s, k) == pytest.approx(v) if isinstance(v, float) else getattr(s, k) == v, k


def test_preference_defaults_and_fallback():
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.operators import bake_job, preferences as P

    rna = P.DETPPreferences.bl_rna.properties
    for k, v in P.DEFAULTS.items():
        assert rna[k].default == v, k
    assert P.DETPPreferences.bl_idname == "detp_bake"  # the root package, whatever it is called
    # Registered without the add-on system: no entry in preferences.addons, the defaults are used.
    assert bpy.context.preferences.addons.get("detp_bake") is None
    prefs = P.get_prefs()
    assert vars(prefs) == P.DEFAULTS
    # 200 MB of rays -> the engine's default batch, so the preferences' defaults change no bake.
    assert P.batch_size_for(P.DEFAULTS["memory_mb"]) == BakeSettings().batch_size == 524_288
    assert P.batch_size_for(50) == 131_072
    assert P.batch_size_for(0.1) == P.MIN_BATCH and P.batch_size_for(400) == 8 * 131_072
    U.reset()
    props = bpy.context.scene.detp
    assert bake_job.settings_from(props).backend == "GPU"  # 'Preferences' -> the preferences' default
    cpu = SimpleNamespace(default_backend="CPU", memory_mb=100, workers=0)
    st = bake_job.settings_from(props, cpu)
    assert st.backend == "CPU" and st.batch_size == 262_144
    props.backend = "GPU"
    assert bake_job.settings_from(props, cpu).backend == "GPU"  # the scene's choice wins


def test_check_gpu_reports_and_never_raises(capsys):
    from detp_bake.operators import preferences as P

    ok, lines = P.check_gpu()
    text = "\n".join(lines)
    assert "OpenGL" in text and "embreex 4." in text
    assert bpy.ops.detp.check_gpu() == {"FINISHED"}
    assert "detp_bake: OpenGL" in capsys.readouterr().out


# -- poll ----------------------------------------------------------------------
def test_poll_refuses_bad_contexts():
    from detp_bake.operators.bake_op import DETP_OT_bake

    lit_plane(cuts=2)
    assert bpy.ops.detp.bake.poll()
    # No scene (the class method, as Blender calls it, with a context that has none).
    assert not DETP_OT_bake.poll(SimpleNamespace(scene=None, mode="OBJECT"))
    # Edit mode: poll lets it run, so the click gets a report (test_endings.py); the bake refuses.
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        assert bpy.ops.detp.bake.poll()
        with pytest.raises(RuntimeError, match="Object Mode"):
            bpy.ops.detp.bake()
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert bpy.ops.detp.bake.poll()


# -- the panel -----------------------------------------------------------------
def _check_call(rna_struct, name, kwargs):
    """The fakes accept only what Blender's own type has: the function and its keyword arguments."""
    fn = rna_struct.bl_rna.functions.get(name)
    assert fn is not None, f"{rna_struct.__name__}.{name} does not exist"
    params = {p.identifier for p in fn.parameters}
    assert set(kwargs) <= params, (name, set(kwargs) - params)


class FakeLayout:
    """Records what a panel draws; every sub-layout records into the same lists. Only UILayout's API."""

    def __init__(self, rec=None):
        object.__setattr__(self, "rec", rec if rec is not None else
                           {"props": [], "ops": [], "labels": [], "progress": []})

    def __setattr__(self, name, value):
        assert name in bpy.types.UILayout.bl_rna.properties, f"UILayout.{name} does not exist"
        object.__setattr__(self, name, value)

    def _sub(self, *a, **k):
        return FakeLayout(self.rec)

    def __getattribute__(self, name):
        if name in ("row", "column", "box", "split", "column_flow", "grid_flow", "prop", "operator", "label",
                    "progress", "separator"):
            meth = object.__getattribute__(self, name)

            def checked(*a, **kw):
                _check_call(bpy.types.UILayout, name, kw)
                return meth(*a, **kw)

            return checked
        return object.__getattribute__(self, name)

    row = column = box = split = column_flow = grid_flow = _sub

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.rec["props"].append(name)

    def operator(self, idname, **kw):
        self.rec["ops"].append(idname)
        return SimpleNamespace()

    def label(self, text="", **kw):
        self.rec["labels"].append(text)

    def progress(self, **kw):
        self.rec["progress"].append(kw)

    def separator(self, **kw):
        pass


def draw_all(context):
    from detp_bake.operators import panel

    rec = None
    for cls in panel.classes:
        assert cls.bl_space_type == "PROPERTIES" and cls.bl_region_type == "WINDOW" and cls.bl_context == "render"
        assert not hasattr(cls, "COMPAT_ENGINES")  # any render engine
        assert cls.poll(context)
        lay = FakeLayout(rec)
        rec = lay.rec
        cls.draw(SimpleNamespace(layout=lay), context)
    return rec


def test_panel_draws_every_setting(monkeypatch):
    from detp_bake.operators import bake_op

    lit_plane(cuts=2)
    ctx = bpy.context
    for engine in ("BLENDER_EEVEE", "CYCLES", "BLENDER_WORKBENCH"):
        ctx.scene.render.engine = engine
        rec = draw_all(ctx)
        assert rec["ops"] == ["detp.bake"]
    assert set(rec["props"]) == {"quantity", "photons", "max_bounces", "seed", "radius", "target", "attribute",
                                 "backend", "quality", "time_budget", "write_noise", "radius_scale", "sampler",
                                 "direct", "direct_samples", "materials", "denoise", "denoise_strength"}
    ctx.scene.detp.target = "IMAGE_TEXTURES"
    rec = draw_all(ctx)
    assert {"resolution", "output_dir", "uv_map", "margin", "texels_per_meter"} <= set(rec["props"])
    assert "attribute" not in rec["props"]
    ctx.scene.detp.target = "VERTEX_COLORS"
    # After a bake, the last-bake line: time, photons, backend and renderer.
    ctx.scene.detp.photons = 5_000
    assert bpy.ops.detp.bake() == {"FINISHED"}
    labels = " | ".join(draw_all(ctx)["labels"])
    assert "Last bake:" in labels and "5,000 photons" in labels and "CPU: numpy (CPU)" in labels
    # ... and the denoise mode, with the expected error before and after it (measured on the held-out halves).
    assert "Denoise: mesh filter, strength 1, expected error" in labels and "(measured)" in labels, labels
    # While a bake runs: a progress bar instead of the button.
    fake = SimpleNamespace(state="RUNNING", RUNNING="RUNNING", DONE="DONE", fraction=0.4, message="tracing")
    monkeypatch.setattr(bake_op, "_active", fake)
    rec = draw_all(ctx)
    assert rec["ops"] == [] and rec["progress"][0]["factor"] == 0.4
    assert not bpy.ops.detp.bake.poll()  # one bake at a time


# -- the worker-process bake ------------------------------------------------------
def test_job_files_round_trip_every_light_and_disc_targets(tmp_path):
    from detp_bake.detp_addon import jobio
    from detp_bake.detp_addon.bake import BakeSettings
    from detp_bake.detp_addon.discs import build_discs
    from detp_bake.detp_addon.scene import AreaLight, PointLight, Scene, SpotLight, SunLight
    from detp_bake.operators import bake_job

    plane = lit_plane(cuts=3)
    job = bake_job.prepare(bpy.context)
    lights = [PointLight(np.array([0, 0, 1.0]), np.array([1.0, 2, 3]), 0.1, True),
              SpotLight(np.array([0, 1, 1.0]), np.array([0, 0, -1.0]), np.array([5.0, 5, 5]), 0.7, 0.2, 0.05),
              SunLight(np.array([0, 0, -1.0]), np.array([2.0, 2, 2]), 0.01),
              AreaLight(np.array([0, 0, 2.0]), np.array([0.5, 0, 0]), np.array([0, 0.25, 0]),
                        np.array([0, 0, -1.0]), np.array([9.0, 9, 9]), "ELLIPSE", False)]
    scene = Scene(job.scene.triangles, job.scene.albedo, job.scene.emission, lights, np.array([0.1, 0.2, 0.3]))
    ds = build_discs(job.meshes[0])
    settings = BakeSettings(photons=1234, seed=7, backend="CPU", gpu_options={"tile": 64})
    p = str(tmp_path / "job.npz")
    jobio.save_job(p, scene, [job.meshes[0], ds], settings)
    scene2, meshes2, settings2 = jobio.load_job(p)
    assert settings2 == settings
    for a, b in zip(scene.lights, scene2.lights):
        assert type(a) is type(b)
        for k, v in vars(a).items():
            assert np.array_equal(v, getattr(b, k)), k
    for k in ("triangles", "albedo", "emission", "world"):
        assert np.array_equal(getattr(scene, k), getattr(scene2, k))
    for k, v in vars(job.meshes[0]).items():
        assert np.array_equal(v, getattr(meshes2[0], k)), k
    for k, v in vars(ds).items():
        assert np.array_equal(v, getattr(meshes2[1], k)), k
    with np.load(p, allow_pickle=False) as z:  # no pickled objects inside
        assert all(z[k].dtype != object for k in z.files)
    assert plane.name == job.meshes[0].name


def test_worker_bake_matches_the_synchronous_bake():
    from detp_bake.operators import bake_job
    from detp_bake.operators.bake_runner import BakeRunner

    plane = lit_plane(cuts=16, photons=60_000, seed=5)
    bpy.context.scene.detp.max_bounces = 3
    t = time.perf_counter()
    assert bpy.ops.detp.bake() == {"FINISHED"}
    t_sync = time.perf_counter() - t
    sync = attr_buffer(plane, "DETP_Lighting")
    plane.data.color_attributes.remove(plane.data.color_attributes["DETP_Lighting"])
    progress, logs = [], []
    t = time.perf_counter()
    runner = BakeRunner(bake_job.prepare(bpy.context), log=logs.append).start()
    while runner.poll() == runner.RUNNING:
        progress.append(runner.fraction)
        time.sleep(0.01)
    assert runner.state == runner.DONE, runner.error
    lines = runner.finish()
    t_worker = time.perf_counter() - t
    print(f"\nsynchronous bake {t_sync:.3f} s, worker bake {t_worker:.3f} s")
    assert lines and "DETP_Lighting" in lines[0]
    worker = attr_buffer(plane, "DETP_Lighting")
    assert worker[:2] == sync[:2]
    assert np.array_equal(worker[2], sync[2])  # the same numbers, bit for bit
    assert runner.report.photons == 60_000 and runner.report.backend == "CPU"
    assert any("photons traced" in s for s in logs)
    assert progress == sorted(progress) and runner.fraction == 1.0
    assert runner.tmp is None  # temporary files removed


def test_invoke_in_background_runs_synchronously():
    plane = lit_plane(cuts=4, photons=5_000)
    assert bpy.ops.detp.bake("INVOKE_DEFAULT") == {"FINISHED"}
    assert "DETP_Lighting" in plane.data.color_attributes


def _prepare_with_old_data(photons):
    from detp_bake.operators import bake_job

    plane = lit_plane(cuts=10, photons=photons)
    old = plane.data.color_attributes.new("DETP_Lighting", "FLOAT_COLOR", "POINT")
    old.data.foreach_set("color", np.full(len(old.data) * 4, 0.25, dtype=np.float32))
    other = plane.data.color_attributes.new("Other", "BYTE_COLOR", "CORNER")
    plane.data.color_attributes.active_color = other
    im = bpy.data.images.new("Lightmap", 16, 16, float_buffer=True)
    im.pixels.foreach_set(np.full(16 * 16 * 4, 0.5, dtype=np.float32))
    job = bake_job.prepare(bpy.context)
    job.settings.batch_size = 20_000  # many batches, so the worker is killed mid-way
    return plane, job


def test_killing_the_worker_mid_bake_writes_nothing():
    from detp_bake.operators.bake_runner import BakeRunner, EXTRACT_SHARE

    plane, job = _prepare_with_old_data(photons=20_000_000)
    before, images = mesh_state(plane), images_state()
    runner = BakeRunner(job).start()
    t_end = time.perf_counter() + 60
    while runner.poll() == runner.RUNNING and runner.fraction <= EXTRACT_SHARE and time.perf_counter() < t_end:
        time.sleep(0.02)
    assert runner.state == runner.RUNNING and EXTRACT_SHARE < runner.fraction < 0.5  # it is tracing
    tmp = runner.tmp
    runner.cancel()
    assert runner.state == runner.CANCELLED and runner.proc.poll() is not None
    assert not os.path.exists(tmp)
    with pytest.raises(RuntimeError):
        runner.finish()
    assert mesh_state(plane) == before and images_state() == images


def test_should_cancel_and_failures_write_nothing(tmp_path):
    from detp_bake.detp_addon.photons import Cancelled
    from detp_bake.operators import bake_job
    from detp_bake.operators.bake_runner import BakeRunner
    from detp_bake.operators.extract import ExtractError

    plane, job = _prepare_with_old_data(photons=50_000)
    before, images = mesh_state(plane), images_state()
    # The engine's own cancel hook (the synchronous path).
    with pytest.raises(Cancelled):
        bake_job.run(job, should_cancel=lambda: True)
    # A worker that fails: an unreadable job file.
    runner = BakeRunner(job).start()
    runner.cancel()
    runner = BakeRunner(job)
    runner.start()
    runner.proc.kill()
    assert runner.wait(timeout=30) == runner.FAILED and "exit code" in runner.error
    # A bake whose objects change while it runs: refused at finish.
    runner = BakeRunner(job).start()
    assert runner.wait(timeout=120) == runner.DONE
    plane.name = "Renamed"
    with pytest.raises(ExtractError, match="removed or renamed"):
        runner.finish()
    assert runner.state == runner.FAILED and runner.tmp is None
    plane.name = "Plane"
    # Unchanged, all of it.
    assert mesh_state(plane) == before and images_state() == images
    # Edit mode at finish time is refused too.
    runner = BakeRunner(job).start()
    assert runner.wait(timeout=120) == runner.DONE
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        with pytest.raises(ExtractError, match="Edit Mode"):
            runner.finish()
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert mesh_state(plane) == before


def test_worker_refuses_a_bad_job_with_a_message(tmp_path):
    import subprocess

    from detp_bake.operators.bake_runner import worker_command, worker_env

    bad = tmp_path / "job.npz"
    bad.write_bytes(b"not a zip")
    r = subprocess.run(worker_command([str(bad), str(tmp_path / "r.npz")]), env=worker_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stdout.startswith("ERROR cannot read the job file")
    assert not (tmp_path / "r.npz").exists()
    r = subprocess.run(worker_command([]), env=worker_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "usage" in r.stderr


# -- the modal operator's shell, with a fake window manager -------------------------
def fake_event(**kw):
    assert set(kw) <= set(bpy.types.Event.bl_rna.properties.keys()), set(kw)
    return SimpleNamespace(**kw)


class FakeWM:
    def __getattribute__(self, name):
        if not name.startswith("_") and name not in ("calls", "timer"):
            assert name in bpy.types.WindowManager.bl_rna.functions, f"WindowManager.{name} does not exist"
        return object.__getattribute__(self, name)

    def __init__(self):
        self.calls = []
        self.timer = None

    def progress_begin(self, lo, hi):
        self.calls.append(("begin", lo, hi))

    def progress_update(self, v):
        self.calls.append(("update", v))

    def progress_end(self):
        self.calls.append(("end",))

    def event_timer_add(self, step, window=None):
        self.timer = SimpleNamespace(step=step)
        return self.timer

    def event_timer_remove(self, timer):
        self.calls.append(("timer_remove",))

    def modal_handler_add(self, op):
        self.calls.append(("modal",))


def fake_operator_and_context(monkeypatch):
    import types

    from detp_bake.operators import bake_op

    monkeypatch.setattr(bake_op, "run_synchronously", lambda context: False)
    wm = FakeWM()
    texts = []
    ctx = SimpleNamespace(scene=bpy.context.scene, selected_objects=list(bpy.context.selected_objects),
                          evaluated_depsgraph_get=bpy.context.evaluated_depsgraph_get, mode="OBJECT",
                          window=object(), window_manager=wm, screen=None, preferences=bpy.context.preferences,
                          workspace=SimpleNamespace(status_text_set=texts.append))
    op = SimpleNamespace(reports=[])
    op.report = lambda kind, msg: op.reports.append((sorted(kind)[0], msg))
    for name in ("invoke", "modal", "_modal", "_show", "_end", "cancel", "execute"):
        setattr(op, name, types.MethodType(getattr(bake_op.DETP_OT_bake, name), op))
    return op, ctx, wm, texts


def test_modal_shell_bakes_and_reports_progress(monkeypatch):
    from detp_bake.operators import bake_op

    plane = lit_plane(cuts=10, photons=200_000)
    op, ctx, wm, texts = fake_operator_and_context(monkeypatch)
    assert op.invoke(ctx, fake_event(type="LEFTMOUSE", value="PRESS")) == {"RUNNING_MODAL"}
    assert bake_op.active_runner() is op._runner and not bpy.ops.detp.bake.poll()
    timer = fake_event(type="TIMER", value="NOTHING")
    other = fake_event(type="MOUSEMOVE", value="NOTHING")
    t_end = time.perf_counter() + 120
    while True:
        assert op.modal(ctx, other) == {"PASS_THROUGH"}  # the UI keeps working
        r = op.modal(ctx, timer)
        if r != {"PASS_THROUGH"} or time.perf_counter() > t_end:
            break
        time.sleep(0.02)
    assert r == {"FINISHED"}, op.reports
    assert "DETP_Lighting" in plane.data.color_attributes and "200,000 photons" in ctx.scene.detp.last_bake
    assert wm.calls[0] == ("begin", 0.0, 1.0) and wm.calls[-2:] == [("timer_remove",), ("end",)]
    updates = [c[1] for c in wm.calls if c[0] == "update"]
    assert updates == sorted(updates) and len(updates) >= 2
    assert any("Esc to cancel" in (t or "") for t in texts) and texts[-1] is None
    assert bake_op.active_runner() is None and bpy.ops.detp.bake.poll()
    assert op.reports[-1][0] == "INFO"


def test_modal_shell_escape_cancels_and_writes_nothing(monkeypatch):
    from detp_bake.operators import bake_op

    plane = lit_plane(cuts=10, photons=20_000_000)
    before = mesh_state(plane)
    op, ctx, wm, texts = fake_operator_and_context(monkeypatch)
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    runner = op._runner
    timer = fake_event(type="TIMER", value="NOTHING")
    for _ in range(20):
        assert op.modal(ctx, timer) == {"PASS_THROUGH"}
        time.sleep(0.02)
    assert op.modal(ctx, fake_event(type="ESC", value="PRESS")) == {"CANCELLED"}
    assert runner.state == runner.CANCELLED and runner.proc.poll() is not None
    assert op.reports[-1] == ("WARNING", "Bake cancelled: nothing was written")
    assert mesh_state(plane) == before and bake_op.active_runner() is None and texts[-1] is None
    # Blender ending the modal itself (a file is loaded): the same.
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    runner = op._runner
    op.cancel(ctx)
    assert runner.state == runner.CANCELLED and runner.proc.poll() is not None
    assert mesh_state(plane) == before and bake_op.active_runner() is None
    # A refused bake never starts a worker.
    ctx.selected_objects = []
    assert op.invoke(ctx, None) == {"CANCELLED"} and "nothing selected" in op.reports[-1][1]


def test_preferences_draw():
    from detp_bake.operators import preferences as P

    lay = FakeLayout()
    prefs = SimpleNamespace(layout=lay, bl_rna=P.DETPPreferences.bl_rna, gpu_info="OpenGL: x\nembreex 4",
                            **{k: v for k, v in P.DEFAULTS.items() if k != "gpu_info"})
    P.DETPPreferences.draw(prefs, bpy.context)
    assert lay.rec["props"] == ["default_backend", "memory_mb", "bake_memory_mb", "workers", "cluster_workers",
                                "scheduler"]
    assert lay.rec["ops"] == ["detp.check_gpu"]
    assert "524,288 photons per batch" in lay.rec["labels"] and "embreex 4" in lay.rec["labels"]


def test_unregister_mid_bake_stops_the_worker(monkeypatch):
    import detp_bake
    from detp_bake.operators import bake_op, bake_job
    from detp_bake.operators.bake_runner import BakeRunner

    lit_plane(cuts=4, photons=20_000_000)
    runner = BakeRunner(bake_job.prepare(bpy.context)).start()
    monkeypatch.setattr(bake_op, "_active", runner)
    detp_bake.unregister()
    detp_bake.register()
    assert runner.state == runner.CANCELLED and runner.proc.poll() is not None and bake_op.active_runner() is None
