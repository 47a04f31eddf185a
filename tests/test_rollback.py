"""A failed write leaves the file (and the lightmap folder) exactly as it was.

Every check here is exact: the state before the bake (attribute names, domains, types and values, the active
and the render colour attribute; image pixels, size and colour space; EXR bytes and the folder's listing) is
read back and compared with what is there after the failure. Colour values compare to 1e-6 (float32 round
trips through Blender; byte colours round trip through their own bytes).
"""
import os

import bpy
import numpy as np
import pytest

import blender_util as U

pytestmark = pytest.mark.usefixtures("registered")


def colour_state(mesh):
    """Everything about a mesh's colour attributes that a rollback must put back."""
    ca = mesh.color_attributes
    out = {}
    for a in ca:
        buf = np.empty(len(a.data) * 4, dtype=np.float32)
        a.data.foreach_get("color", buf)
        out[a.name] = (a.domain, a.data_type, buf)
    render = ca[ca.render_color_index].name if 0 <= ca.render_color_index < len(ca) else None
    return out, ca.active_color_name, render


def assert_same_state(before, after):
    (attrs_b, active_b, render_b), (attrs_a, active_a, render_a) = before, after
    assert sorted(attrs_a) == sorted(attrs_b)
    for name, (domain, dtype, buf) in attrs_b.items():
        assert attrs_a[name][:2] == (domain, dtype), name
        np.testing.assert_allclose(attrs_a[name][2], buf, atol=1e-6, err_msg=name)
    assert active_a == active_b, "the active colour attribute"
    assert render_a == render_b, "the render colour attribute"


def painted(mesh, name, dtype, domain, value):
    a = mesh.color_attributes.new(name, dtype, domain)
    rng = np.random.default_rng(len(name))
    buf = np.clip(rng.random(len(a.data) * 4) * value, 0, 1).astype(np.float32)
    a.data.foreach_set("color", buf)
    return a


def two_planes_with_colours():
    """A lit scene of two planes; A carries three colour attributes, the render one not the active one, and
    an older DETP_Lighting in the middle of the list (removing and re-adding it moves it to the end)."""
    U.reset()
    a = U.grid_plane("A", size=2.0, cuts=4, color=(0.5, 0.5, 0.5))
    b = U.grid_plane("B", size=2.0, cuts=4, location=(3, 0, 0), color=(0.5, 0.5, 0.5))
    U.add_light("POINT", location=(1.5, 0, 1.5), energy=100.0, shadow_soft_size=0.0)
    ca = a.data.color_attributes
    painted(a.data, "Col", "BYTE_COLOR", "CORNER", 1.0)
    painted(a.data, "DETP_Lighting", "BYTE_COLOR", "CORNER", 0.7)
    painted(a.data, "Paint", "FLOAT_COLOR", "POINT", 2.0)
    ca.active_color = ca["Col"]
    ca.render_color_index = list(ca).index(ca["Paint"])
    painted(b.data, "Paint", "FLOAT_COLOR", "POINT", 0.3)
    U.select_only([a, b])
    s = bpy.context.scene.detp
    s.photons, s.backend, s.write_noise = 5_000, "CPU", True
    return a, b


class _FailsOn:
    """A ColorAttributeWriter factory whose writer of ``name`` fails on ``mesh`` in the middle of its commit
    (after writing the meshes before it), as a full disk or a Blender error would."""

    def __init__(self, name, mesh):
        from detp_bake.operators.write import ColorAttributeWriter

        self.name, self.mesh, self.base = name, mesh, ColorAttributeWriter

    def __call__(self, name):
        w = self.base(name)
        if name == self.name:
            stage, mesh = w.stage, self.mesh

            def bad_stage(m, domain, values):
                stage(m, domain, values)
                if m == mesh:
                    w.staged[-1] = (m, domain, "not an array")
            w.stage = bad_stage
        return w


@pytest.mark.parametrize("failing", ["DETP_Lighting", "DETP_Lighting_noise"])
def test_a_failed_vertex_write_leaves_every_attribute_as_it_was(monkeypatch, failing):
    """The noise is written first, then the result: the result's failure must take the noise back too."""
    from detp_bake.operators import bake_job

    a, b = two_planes_with_colours()
    before = [colour_state(a.data), colour_state(b.data)]
    job = bake_job.prepare(bpy.context)
    report = bake_job.run(job)
    monkeypatch.setattr(bake_job, "ColorAttributeWriter", _FailsOn(failing, b.data))
    with pytest.raises(Exception):
        bake_job.write(job, report)
    assert_same_state(before[0], colour_state(a.data))
    assert_same_state(before[1], colour_state(b.data))
    # The same bake without the failure writes both, the result active and rendered.
    monkeypatch.undo()
    bake_job.write(job, report)
    for ob in (a, b):
        ca = ob.data.color_attributes
        assert {"DETP_Lighting", "DETP_Lighting_noise"} <= set(ca.keys())
        assert ca.active_color_name == "DETP_Lighting"
        assert ca[ca.render_color_index].name == "DETP_Lighting"


def test_rollback_of_a_committed_writer_restores_active_and_render():
    """rollback() after a commit that succeeded (a later writer of the same bake failed)."""
    from detp_bake.operators.write import ColorAttributeWriter

    a, b = two_planes_with_colours()
    before = [colour_state(a.data), colour_state(b.data)]
    w = ColorAttributeWriter("DETP_Lighting")
    w.stage(a.data, "POINT", np.ones((len(a.data.vertices), 3)))
    w.stage(b.data, "CORNER", np.ones((len(b.data.loops), 3)))
    w.commit()
    assert a.data.color_attributes.active_color_name == "DETP_Lighting"
    w.rollback()
    assert_same_state(before[0], colour_state(a.data))
    assert_same_state(before[1], colour_state(b.data))


def _float_image(name, W, H, value, colorspace):
    img = bpy.data.images.new(name, W, H, alpha=False, float_buffer=True)
    img.colorspace_settings.name = colorspace
    px = np.random.default_rng(W * H).random(W * H * 4).astype(np.float32) * value
    img.pixels.foreach_set(px)
    return img


def _image_state(img):
    buf = np.empty(len(img.pixels), dtype=np.float32)
    img.pixels.foreach_get(buf)
    return tuple(img.size), img.colorspace_settings.name, buf


@pytest.mark.parametrize("colorspace", ["Non-Color", "Linear Rec.709"])
def test_a_failed_lightmap_write_restores_images_and_exrs(tmp_path, colorspace):
    """Object A's image exists (a float image of another size, updated in place by a bake) and so does its
    EXR; B's EXR path is taken by a folder, so moving B's file into place fails after A's EXR was replaced
    and both images were filled. The writer must put A's pixels, size and colour space back, restore A.exr
    from its backup, remove B's new image, and leave no temporary file."""
    from detp_bake.operators.write import LightmapWriter

    U.reset()
    lm = tmp_path / "lm"
    lm.mkdir()
    old_a = np.random.default_rng(1).random((8, 12, 3)).astype(np.float32)
    LightmapWriter.write_exr(str(lm / "A.exr"), old_a, {})
    exr_before = (lm / "A.exr").read_bytes()
    (lm / "B.exr").mkdir()
    (lm / "B.exr" / "keep").write_text("a folder in the way")
    img_a = _float_image("A_DETP", 12, 8, 3.0, colorspace)
    state_a = _image_state(img_a)
    n_images = len(bpy.data.images)
    listing = sorted(os.listdir(lm))

    w = LightmapWriter()
    w.stage("A_DETP", np.full((16, 16, 3), 0.5), str(lm / "A.exr"), {})
    w.stage("B_DETP", np.full((16, 16, 3), 0.25), str(lm / "B.exr"), {})
    with pytest.raises(OSError):
        w.commit()
    assert (lm / "A.exr").read_bytes() == exr_before
    assert sorted(os.listdir(lm)) == listing  # no .detp_ temporary or backup left
    assert len(bpy.data.images) == n_images and "B_DETP" not in bpy.data.images
    size, cs, px = _image_state(bpy.data.images["A_DETP"])
    assert (size, cs) == state_a[:2]
    np.testing.assert_array_equal(px, state_a[2])
    assert w.created_images == []

    # With the folder out of the way the same writer succeeds and replaces both.
    (lm / "B.exr" / "keep").unlink()
    (lm / "B.exr").rmdir()
    w.commit()
    import OpenEXR

    assert np.allclose(OpenEXR.File(str(lm / "A.exr")).channels()["RGB"].pixels, 0.5)
    assert tuple(bpy.data.images["A_DETP"].size) == (16, 16) and "B_DETP" in bpy.data.images
    assert sorted(os.listdir(lm)) == ["A.exr", "B.exr"]


def test_rebaking_a_lightmap_at_another_resolution(tmp_path):
    """A lightmap baked at 16 x 16, then again at 24 x 24: the packed image is updated in place to the new
    size. The same re-bake failing at its last step (its EXR path taken by a folder) leaves the image as the
    first bake made it: size, pixels, packed."""
    plane, s = U.lit_lightmap_plane(tmp_path / "a")
    assert bpy.ops.detp.bake() == {"FINISHED"}
    first = _image_state(bpy.data.images["Plane_DETP"])
    assert first[0] == (16, 16) and bpy.data.images["Plane_DETP"].packed_file is not None
    s.resolution = 24
    (tmp_path / "b" / "Plane.exr").mkdir(parents=True)
    s.output_dir = str(tmp_path / "b") + os.sep
    with pytest.raises(RuntimeError, match="Bake failed"):
        bpy.ops.detp.bake()
    img = bpy.data.images["Plane_DETP"]
    after = _image_state(img)
    assert after[:2] == first[:2] and img.packed_file is not None
    np.testing.assert_array_equal(after[2], first[2])
    assert sorted(os.listdir(tmp_path / "b")) == ["Plane.exr"]
    s.output_dir = str(tmp_path / "a") + os.sep
    assert bpy.ops.detp.bake() == {"FINISHED"}
    img = bpy.data.images["Plane_DETP"]
    assert tuple(img.size) == (24, 24) and img.packed_file is not None
    assert [i.name for i in bpy.data.images] == ["Plane_DETP"]
