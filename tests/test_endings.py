"""Every way a bake can end but success puts the file back as it was; bad input is refused with a reason.

A lightmap bake of a mesh without UV maps adds a ``DETP_Lightmap`` UV map in ``prepare`` (before the engine
runs), so it is the bake that has something to undo at every ending. ``file_state`` records everything a bake
could change: each mesh's UV maps (names, active, active render), colour attributes (data, active, render),
all attribute names, the images and their pixels, the selection, the active object, the mode, and the output
folder. These are exact comparisons: nothing here is random, a bake either changed the file or it did not.

The modal operator cannot run headless: ``BakeRunner`` (what the modal operator drives) is tested directly,
and the operator's own code through the fake window manager of test_ui.py.
"""
import os
import time

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")


def mesh_state(me):
    ca = me.color_attributes
    colours = {}
    for a in ca:
        buf = np.empty(len(a.data) * 4, dtype=np.float32)
        a.data.foreach_get("color", buf)
        colours[a.name] = (a.domain, a.data_type, buf.tobytes())
    uvs = me.uv_layers
    return {"uv": [(u.name, u.active, u.active_render) for u in uvs],
            "uv_active": uvs.active.name if uvs.active else None,
            "colours": colours, "active_colour": ca.active_color_name, "render_colour": ca.render_color_index,
            "attributes": sorted((a.name, a.domain, a.data_type) for a in me.attributes),
            "topology": (len(me.vertices), len(me.loops))}


def without_selection(state):
    """``state`` less the selection attributes (Edit Mode writes them: a user who enters it changes them)."""
    from detp_bake.operators.lightmap import SELECTION_PREFIXES

    out = dict(state, meshes={})
    for name, m in state["meshes"].items():
        out["meshes"][name] = dict(m, attributes=[a for a in m["attributes"]
                                                  if not a[0].startswith(SELECTION_PREFIXES)])
    return out


def file_state(folder=None):
    images = {}
    for im in bpy.data.images:
        px = np.empty(len(im.pixels), dtype=np.float32)
        im.pixels.foreach_get(px)
        images[im.name] = (tuple(im.size), px.tobytes())
    vl = bpy.context.view_layer
    return {"meshes": {o.name: mesh_state(o.data) for o in bpy.data.objects if o.type == "MESH"},
            "images": images, "selected": sorted(o.name for o in vl.objects if o.select_get()),
            "active": vl.objects.active.name if vl.objects.active else None, "mode": bpy.context.mode,
            "folder": sorted(os.listdir(folder)) if folder and os.path.isdir(folder) else None}


def lightmap_scene(tmp_path, photons=10_000):
    """A plane without UV maps (the lightmap bake will add one) that already has colour attributes and an
    image, under a point light; returns the plane and the output folder."""
    U.reset()
    plane = U.grid_plane(size=2.0, cuts=6, color=(0.5, 0.5, 0.5))
    U.add_light("POINT", location=(0, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    me = plane.data
    old = me.color_attributes.new("DETP_Lighting", "FLOAT_COLOR", "POINT")
    old.data.foreach_set("color", np.full(len(old.data) * 4, 0.25, dtype=np.float32))
    other = me.color_attributes.new("Paint", "BYTE_COLOR", "CORNER")
    me.color_attributes.active_color = other
    me.color_attributes.render_color_index = 0
    im = bpy.data.images.new("Plane_DETP", 8, 8, float_buffer=True)  # the name the bake would write
    im.pixels.foreach_set(np.full(8 * 8 * 4, 0.5, dtype=np.float32))
    U.select_only([plane])
    s = bpy.context.scene.detp
    s.target, s.resolution, s.photons, s.backend, s.seed = "IMAGE_TEXTURES", 16, photons, "CPU", 1
    folder = str(tmp_path / "lm")
    s.output_dir = folder + os.sep
    return plane, folder


def prepared_job():
    from detp_bake.operators import bake_job

    job = bake_job.prepare(bpy.context)
    assert [u.name for u in bpy.data.objects["Plane"].data.uv_layers] == ["DETP_Lightmap"]  # prepare made it
    return job


def running(runner, t_max=60.0):
    """Poll until the worker reports progress (it is tracing), so a cancel lands mid-bake."""
    from detp_bake.operators.bake_runner import EXTRACT_SHARE

    t_end = time.perf_counter() + t_max
    while runner.poll() == runner.RUNNING and runner.fraction <= EXTRACT_SHARE and time.perf_counter() < t_end:
        time.sleep(0.02)
    assert runner.state == runner.RUNNING and runner.fraction > EXTRACT_SHARE, (runner.state, runner.error)
    return runner


# -- the runner (what the modal operator drives) -----------------------------------
def test_success_keeps_the_uv_map_and_writes_the_image(tmp_path):
    """The control: a bake that succeeds does change what the other tests say stays unchanged."""
    from detp_bake.operators.bake_runner import BakeRunner

    from detp_bake.operators import bake_job

    plane, folder = lightmap_scene(tmp_path)
    before = file_state(folder)
    job = prepared_job()
    runner = BakeRunner(job).start()
    assert runner.wait(timeout=120) == runner.DONE, runner.error
    runner.finish()
    runner.cancel()  # (after success: nothing to stop, nothing is undone)
    bake_job.discard(job)  # nor through the job as prepared (finish works on a copy of it)
    after = file_state(folder)
    assert runner.state == runner.DONE
    assert [u[0] for u in after["meshes"]["Plane"]["uv"]] == ["DETP_Lightmap"]
    assert after["images"]["Plane_DETP"] != before["images"]["Plane_DETP"] and after["folder"] == ["Plane.exr"]
    assert {k: after[k] for k in ("selected", "active", "mode")} == {k: before[k] for k in ("selected", "active",
                                                                                           "mode")}


def test_cancel_mid_bake_removes_the_uv_map(tmp_path):
    from detp_bake.operators.bake_runner import BakeRunner

    plane, folder = lightmap_scene(tmp_path, photons=20_000_000)
    before = file_state(folder)
    job = prepared_job()
    job.settings.batch_size = 20_000  # many batches: the worker is still tracing when it is killed
    runner = running(BakeRunner(job).start())
    runner.cancel()
    assert runner.state == runner.CANCELLED and runner.proc.poll() is not None and runner.tmp is None
    assert file_state(folder) == before
    runner.cancel()  # twice is harmless
    assert file_state(folder) == before


def test_cancel_after_the_worker_finished_but_before_finish(tmp_path):
    """Blender ending the modal (a file load, the window closing) between the worker's end and the write."""
    from detp_bake.operators.bake_runner import BakeRunner

    plane, folder = lightmap_scene(tmp_path)
    before = file_state(folder)
    runner = BakeRunner(prepared_job()).start()
    assert runner.wait(timeout=120) == runner.DONE
    runner.cancel()
    assert runner.state == runner.CANCELLED and file_state(folder) == before
    with pytest.raises(RuntimeError, match="CANCELLED"):
        runner.finish()
    assert file_state(folder) == before


def test_worker_failure_removes_the_uv_map(tmp_path):
    from detp_bake.operators.bake_runner import BakeRunner

    plane, folder = lightmap_scene(tmp_path, photons=20_000_000)
    before = file_state(folder)
    runner = BakeRunner(prepared_job()).start()
    runner.proc.kill()  # the worker dies on its own (out of memory, a crash)
    assert runner.wait(timeout=30) == runner.FAILED and "exit code" in runner.error
    assert file_state(folder) == before


def test_failed_worker_start_removes_the_uv_map(tmp_path, monkeypatch):
    from detp_bake.operators import bake_runner

    plane, folder = lightmap_scene(tmp_path)
    before = file_state(folder)
    job = prepared_job()
    monkeypatch.setattr(bake_runner, "worker_command", lambda args: [str(tmp_path / "no-such-python")])
    runner = bake_runner.BakeRunner(job)
    with pytest.raises(OSError):
        runner.start()
    assert runner.state == runner.FAILED and "cannot start" in runner.error and runner.tmp is None
    assert file_state(folder) == before


def test_failed_finish_removes_the_uv_map(tmp_path):
    from detp_bake.detp_addon.errors import OutputError
    from detp_bake.operators.bake_runner import BakeRunner
    from detp_bake.operators.extract import ExtractError

    # (a) The output folder cannot be made (a file is in the way): the writer fails after the engine is done.
    plane, folder = lightmap_scene(tmp_path)
    (tmp_path / "lm").write_text("a file, not a folder")
    before = file_state()
    runner = BakeRunner(prepared_job()).start()
    assert runner.wait(timeout=120) == runner.DONE
    with pytest.raises(OutputError, match="cannot write the lightmaps"):  # the user's to fix, with the reason
        runner.finish()
    assert runner.state == runner.FAILED and file_state() == before
    (tmp_path / "lm").unlink()
    # (b) The object was renamed during the bake: refused at finish, and its UV map still goes.
    plane, folder = lightmap_scene(tmp_path)
    before = file_state(folder)
    runner = BakeRunner(prepared_job()).start()
    assert runner.wait(timeout=120) == runner.DONE
    plane.name = "Renamed"
    with pytest.raises(ExtractError, match="removed or renamed"):
        runner.finish()
    plane.name = "Plane"
    assert file_state(folder) == before
    # (c) The user entered Edit Mode during the bake: refused at finish; the UV map goes from the edit mesh too.
    plane, folder = lightmap_scene(tmp_path)
    before = file_state(folder)
    runner = BakeRunner(prepared_job()).start()
    assert runner.wait(timeout=120) == runner.DONE
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        with pytest.raises(ExtractError, match="Edit Mode"):
            runner.finish()
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert without_selection(file_state(folder)) == without_selection(before)


def test_deleted_object_during_the_bake_is_no_error(tmp_path):
    """The user deletes the baked object mid-bake: cancel must not touch the freed mesh (found by its id)."""
    from detp_bake.operators.bake_runner import BakeRunner

    plane, folder = lightmap_scene(tmp_path, photons=20_000_000)
    job = prepared_job()
    job.settings.batch_size = 20_000
    runner = running(BakeRunner(job).start())
    me = plane.data
    bpy.data.objects.remove(plane)
    bpy.data.meshes.remove(me)
    runner.cancel()
    assert runner.state == runner.CANCELLED and "Plane" not in bpy.data.objects


# -- the modal operator's shell ------------------------------------------------------
def test_modal_escape_worker_failure_and_failed_start_leave_the_file_as_it_was(tmp_path, monkeypatch):
    from test_ui import fake_event, fake_operator_and_context

    from detp_bake.operators import bake_op, bake_runner

    timer = fake_event(type="TIMER", value="NOTHING")
    # Esc.
    plane, folder = lightmap_scene(tmp_path, photons=20_000_000)
    before = file_state(folder)
    op, ctx, wm, texts = fake_operator_and_context(monkeypatch)
    ctx.view_layer = bpy.context.view_layer  # (the lightmap UV unwrap needs it)
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    assert [u.name for u in plane.data.uv_layers] == ["DETP_Lightmap"]
    for _ in range(10):
        assert op.modal(ctx, timer) == {"PASS_THROUGH"}
        time.sleep(0.02)
    assert op.modal(ctx, fake_event(type="ESC", value="PRESS")) == {"CANCELLED"}
    assert op.reports[-1] == ("WARNING", "Bake cancelled: nothing was written")
    assert file_state(folder) == before and bake_op.active_runner() is None
    # The worker fails.
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    op._runner.proc.kill()
    t_end = time.perf_counter() + 30
    while (r := op.modal(ctx, timer)) == {"PASS_THROUGH"} and time.perf_counter() < t_end:
        time.sleep(0.02)
    assert r == {"CANCELLED"} and op.reports[-1][0] == "ERROR" and "exit code" in op.reports[-1][1]
    assert file_state(folder) == before and bake_op.active_runner() is None
    # Blender ends the modal itself (a file is loaded, the window closes).
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    op.cancel(ctx)
    assert file_state(folder) == before and bake_op.active_runner() is None
    # The worker cannot be started.
    monkeypatch.setattr(bake_runner, "worker_command", lambda args: [str(tmp_path / "no-such-python")])
    assert op.invoke(ctx, None) == {"CANCELLED"}
    assert op.reports[-1][0] == "ERROR" and "cannot start the worker process" in op.reports[-1][1]
    assert file_state(folder) == before and bake_op.active_runner() is None


def test_modal_failed_finish_leaves_the_file_as_it_was(tmp_path, monkeypatch):
    from test_ui import fake_event, fake_operator_and_context

    from detp_bake.operators import bake_op

    timer = fake_event(type="TIMER", value="NOTHING")
    plane, folder = lightmap_scene(tmp_path)
    (tmp_path / "lm").write_text("a file, not a folder")
    before = file_state()
    op, ctx, wm, texts = fake_operator_and_context(monkeypatch)
    ctx.view_layer = bpy.context.view_layer  # (the lightmap UV unwrap needs it)
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    t_end = time.perf_counter() + 120
    while (r := op.modal(ctx, timer)) == {"PASS_THROUGH"} and time.perf_counter() < t_end:
        time.sleep(0.02)
    assert r == {"CANCELLED"} and op.reports[-1][0] == "ERROR", op.reports
    assert file_state() == before and bake_op.active_runner() is None
    # Blender left Object Mode while the worker ran (checked before finish is called).
    (tmp_path / "lm").unlink()
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    assert op._runner.wait(timeout=120) == "DONE"
    ctx.mode = "EDIT_MESH"
    assert op.modal(ctx, timer) == {"CANCELLED"} and "Object Mode" in op.reports[-1][1]
    ctx.mode = "OBJECT"
    assert file_state(folder) == before and bake_op.active_runner() is None


# -- bad input, through the operator ---------------------------------------------------
@pytest.mark.parametrize("target", ["VERTEX_COLORS", "IMAGE_TEXTURES"])
def test_bad_input_gets_a_reason_and_writes_nothing(tmp_path, target):
    plane, folder = lightmap_scene(tmp_path)
    bpy.context.scene.detp.target = target
    light = bpy.data.objects["Point"]
    # Nothing selected.
    plane.select_set(False)
    before = file_state(folder)
    with pytest.raises(RuntimeError, match="nothing selected: select the mesh objects to bake"):
        bpy.ops.detp.bake()
    assert file_state(folder) == before
    # A light selected with the mesh: refused (docs/blenders.md says why), the mesh is not baked either.
    U.select_only([plane, light])
    before = file_state(folder)
    for how in ("EXEC_DEFAULT", "INVOKE_DEFAULT"):
        with pytest.raises(RuntimeError, match="'Point' is a light, not a mesh"):
            bpy.ops.detp.bake(how)
        assert file_state(folder) == before
    # Edit Mode: the operator runs (so the Bake button's click gets a report) and refuses with the reason.
    U.select_only([plane])
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        assert bpy.ops.detp.bake.poll()
        before = file_state(folder)
        for how in ("EXEC_DEFAULT", "INVOKE_DEFAULT"):
            with pytest.raises(RuntimeError, match="baking needs Object Mode: leave Edit Mode"):
                bpy.ops.detp.bake(how)
        assert file_state(folder) == before
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    # Vertex Paint (any mode but Object Mode).
    bpy.ops.object.mode_set(mode="VERTEX_PAINT")
    try:
        before = file_state(folder)
        with pytest.raises(RuntimeError, match="baking needs Object Mode, not Vertex Paint"):
            bpy.ops.detp.bake()
        assert file_state(folder) == before
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    # And the same scene bakes once the input is right (so the refusals above were about the input).
    assert bpy.ops.detp.bake() == {"FINISHED"}
    assert file_state(folder) != before


def test_bad_input_in_the_modal_path_starts_no_worker(tmp_path, monkeypatch):
    from test_ui import fake_operator_and_context

    from detp_bake.operators import bake_op

    plane, folder = lightmap_scene(tmp_path)
    U.select_only([plane, bpy.data.objects["Point"]])
    before = file_state(folder)
    op, ctx, wm, texts = fake_operator_and_context(monkeypatch)
    ctx.view_layer = bpy.context.view_layer  # (the lightmap UV unwrap needs it)
    assert op.invoke(ctx, None) == {"CANCELLED"}
    assert op.reports[-1] == ("ERROR", "Bake failed: 'Point' is a light, not a mesh: only meshes are baked "
                                       "(lights light the bake whether selected or not): deselect it")
    ctx.selected_objects, ctx.mode = [plane], "EDIT_MESH"
    assert op.invoke(ctx, None) == {"CANCELLED"} and "baking needs Object Mode" in op.reports[-1][1]
    assert wm.calls == [] and bake_op.active_runner() is None and file_state(folder) == before
