"""The writers (operators/write.py): what they refuse, what a written result looks like after a save and
reload, and what a failed re-bake leaves of the attribute a previous bake made active and rendered.
Written to kill what mutation testing left alive (docs/mutation.md); every check is exact.
"""
import os

import bpy
import numpy as np
import pytest

import blender_util as U
from test_rollback import _FailsOn, _image_state, assert_same_state, colour_state

pytestmark = pytest.mark.usefixtures("registered")


@pytest.mark.parametrize("name", ["", "   ", ".hidden", "position", "sharp_face", "material_index"])
def test_empty_and_reserved_attribute_names_are_refused(name):
    from detp_bake.operators.write import ColorAttributeWriter

    with pytest.raises(ValueError, match="empty|reserved"):
        ColorAttributeWriter(name)


@pytest.mark.parametrize("shape", [(8, 8), (8, 8, 4), (8, 8, 1), (2, 8, 8, 3)])
def test_lightmap_pixels_must_be_rgb(shape):
    from detp_bake.operators.write import LightmapWriter

    with pytest.raises(ValueError, match=r"must be \(H, W, 3\)"):
        LightmapWriter().stage("X", np.zeros(shape), "/nonexistent/X.exr", {})


def test_a_failed_rebake_keeps_the_previous_bake_active_and_rendered(monkeypatch):
    """A first bake makes DETP_Lighting active and the render colour; a re-bake that fails must leave both
    on it (the old attribute is removed and re-added at the end of the list on the way, so an index would
    point at another attribute). On a 41 x 41 grid: the old values' buffer is sized by its element count."""
    from detp_bake.operators import bake_job

    U.reset()
    plane = U.grid_plane("A", size=2.0, cuts=40, color=(0.5, 0.5, 0.5))
    other = U.grid_plane("B", size=2.0, cuts=2, location=(3, 0, 0), color=(0.5, 0.5, 0.5))
    U.add_light("POINT", location=(1.5, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    plane.data.color_attributes.new("Col", "BYTE_COLOR", "CORNER")
    U.select_only([plane, other])
    s = bpy.context.scene.detp
    s.photons, s.backend, s.write_noise = 5_000, "CPU", False
    assert bpy.ops.detp.bake() == {"FINISHED"}
    plane.data.color_attributes.new("Paint", "FLOAT_COLOR", "POINT")  # after DETP_Lighting in the list
    ca = plane.data.color_attributes
    assert ca.active_color_name == "DETP_Lighting" and ca[ca.render_color_index].name == "DETP_Lighting"
    before = colour_state(plane.data)
    job = bake_job.prepare(bpy.context)
    report = bake_job.run(job)
    monkeypatch.setattr(bake_job, "ColorAttributeWriter", _FailsOn("DETP_Lighting", other.data))
    with pytest.raises(Exception):
        bake_job.write(job, report)
    assert_same_state(before, colour_state(plane.data))
    monkeypatch.undo()
    bake_job.write(job, report)  # the same re-bake succeeds over the existing attribute
    ca = plane.data.color_attributes
    assert ca.active_color_name == "DETP_Lighting" and ca[ca.render_color_index].name == "DETP_Lighting"


def test_a_lightmap_survives_save_and_reload(tmp_path):
    """The image a bake creates is an RGB float image (depth 96), packed and kept by a fake user, so a file
    saved and opened again still has it with the same pixels, though no material uses it."""
    plane, s = U.lit_lightmap_plane(tmp_path / "lm")
    assert bpy.ops.detp.bake() == {"FINISHED"}
    img = bpy.data.images["Plane_DETP"]
    assert img.depth == 96 and img.use_fake_user and img.packed_file is not None and img.users == 1
    state = _image_state(img)
    path = str(tmp_path / "saved.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    img = bpy.data.images.get("Plane_DETP")
    assert img is not None
    again = _image_state(img)
    assert again[:2] == state[:2]
    np.testing.assert_allclose(again[2], state[2], rtol=1e-6, atol=1e-7)


def test_a_failed_write_does_not_pack_a_generated_image(tmp_path):
    """An unpacked float image of the target's name (a generated one a user made) that the failed write
    updated in place comes back unpacked, as it was."""
    from detp_bake.operators.write import LightmapWriter

    U.reset()
    img = bpy.data.images.new("A_DETP", 8, 8, alpha=False, float_buffer=True)
    assert img.packed_file is None and img.source == "GENERATED"
    (tmp_path / "B.exr").mkdir()
    (tmp_path / "B.exr" / "keep").write_text("a folder in the way")
    w = LightmapWriter()
    w.stage("A_DETP", np.full((8, 8, 3), 0.5), str(tmp_path / "A.exr"), {})
    w.stage("B_DETP", np.full((8, 8, 3), 0.5), str(tmp_path / "B.exr"), {})
    with pytest.raises(OSError):
        w.commit()
    assert bpy.data.images["A_DETP"].packed_file is None
    assert sorted(os.listdir(tmp_path)) == ["B.exr"]
