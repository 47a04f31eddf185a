"""The installable extension: build the zip with Blender's extension CLI, validate it, install it into an
empty user profile, enable it and bake through it.

``BLENDER_USER_RESOURCES`` must be set before bpy is imported, so the install runs in a subprocess. In
that subprocess the venv's own moderngl, glcontext, embreex and OpenEXR are hidden, so the bake can only
work with the wheels the zip bundles (in Blender's process and in the worker process).
"""
import glob
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def blender_ext():
    d = os.path.dirname(importlib.util.find_spec("bpy").origin)
    found = glob.glob(os.path.join(d, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py"))
    assert found, "blender_ext.py not found in the bpy package"
    return found[0]


def manifest_wheels():
    text = open(os.path.join(ROOT, "blender_manifest.toml")).read()
    return re.findall(r'"\./(wheels/[^"]+\.whl)"', text)


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    missing = [w for w in manifest_wheels() if not os.path.isfile(os.path.join(ROOT, w))]
    if missing:  # download them (needs PyPI)
        r = subprocess.run(["make", "-C", ROOT, "wheels", f"PY={sys.executable}"], capture_output=True, text=True,
                           timeout=600)
        if r.returncode != 0:
            pytest.skip(f"the wheels could not be downloaded: {(r.stdout + r.stderr)[-500:]}")
    out = str(tmp_path_factory.mktemp("dist") / "detp_bake.zip")
    r = subprocess.run([sys.executable, blender_ext(), "build", "--source-dir", ROOT, "--output-filepath", out],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def test_manifest_and_zip_validate(extension_zip):
    import zipfile

    for target in (ROOT, extension_zip):
        r = subprocess.run([sys.executable, blender_ext(), "validate", target], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "detp_addon/worker.py" in names
    assert not any(n.startswith(("tests/", "dist/", ".git")) or "__pycache__" in n for n in names)
    wheels = [n for n in names if n.endswith(".whl")]
    assert sorted(wheels) == sorted(manifest_wheels())
    assert not any(os.path.basename(w).startswith("numpy") for w in wheels)  # Blender ships numpy
    # Every dependency for every platform in the manifest, for Python 3.11 (Blender 4.2-5.0) and 3.13 (5.1+).
    for pkg in ("moderngl", "glcontext", "embreex", "openexr"):
        for plat in ("manylinux", "win_amd64", "macosx"):
            for tag in ("cp311", "cp313"):
                assert any(os.path.basename(w).lower().startswith(pkg) and plat in w and f"-{tag}-" in w
                           for w in wheels), (pkg, plat, tag)
    # Blender admits the zip on the Python versions its CLI reads from the wheels' names (a zip with only cp311
    # wheels is refused by Blender 5.1+: "This Python version (3.13) isn't compatible with (3.11)").
    spec = importlib.util.spec_from_file_location("blender_ext_cli", blender_ext())
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    assert set(cli.python_versions_from_wheels(wheels)) == {(3, 11), (3, 13)}
    print(f"\nzip: {os.path.getsize(extension_zip) / 2 ** 20:.1f} MiB, {len(wheels)} wheels")


CHILD = textwrap.dedent(r'''
    import importlib.machinery, json, os, sys, time

    # Hide the venv's copies of the bundled dependencies: only the extension's wheels may serve them.
    HIDE = {"moderngl", "glcontext", "embreex", "OpenEXR", "Imath", "_moderngl"}
    VENV = {os.path.realpath(p) for p in sys.path if p.endswith("site-packages")}

    class Hide:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] not in HIDE or path is not None:
                return None
            paths = [p for p in sys.path if os.path.realpath(p) not in VENV]
            spec = importlib.machinery.PathFinder.find_spec(name, paths)
            if spec is None:
                raise ModuleNotFoundError(f"{name} (hidden in the venv for this test)", name=name)
            return spec

    sys.meta_path.insert(0, Hide())
    zip_path, out_json = sys.argv[1], sys.argv[2]
    t0 = time.perf_counter()
    import bpy
    import numpy as np

    res = {}
    r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    res["install"] = sorted(r)
    res["install_s"] = time.perf_counter() - t0
    mod = "bl_ext.user_default.detp_bake"
    res["enabled"] = mod in bpy.context.preferences.addons
    prefs = bpy.context.preferences.addons[mod].preferences
    res["prefs"] = [prefs.default_backend, prefs.memory_mb, prefs.workers]
    import embreex
    res["embreex_in_blender"] = embreex.__file__

    # A small scene: a grid plane under a point light.
    bpy.ops.wm.read_homefile(use_empty=True)  # (read_factory_settings would reset the preferences)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=12, y_subdivisions=12, size=2.0)
    plane = bpy.context.active_object
    light = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    light.data.energy = 100.0
    light.data.shadow_soft_size = 0.0
    light.location = (0, 0, 1.5)
    bpy.context.scene.collection.objects.link(light)
    s = bpy.context.scene.detp
    s.photons, s.backend, s.seed = 20_000, "CPU", 3
    t = time.perf_counter()
    res["bake"] = sorted(bpy.ops.detp.bake())
    res["bake_s"] = time.perf_counter() - t
    a = plane.data.color_attributes["DETP_Lighting"]
    sync = np.empty(len(a.data) * 4, dtype=np.float32)
    a.data.foreach_get("color", sync)
    res["max"] = float(sync.max())
    res["last_bake"] = s.last_bake
    res["domain"] = a.domain
    # The installed bake against the closed form: a point light of radius 0 by shadow rays (the default)
    # over a single plane is exact, E/pi = P/(4 pi) h / d^3 / pi per vertex (the photons that bounce off the
    # plane go up and cross no disc from its front).
    co = np.empty(len(plane.data.vertices) * 3, dtype=np.float32)
    plane.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    expect = 100.0 / (4 * np.pi) * 1.5 / (1.5 ** 2 + (co[:, :2] ** 2).sum(axis=1)) ** 1.5 / np.pi
    res["closed_form_max_rel_err"] = float(np.abs(sync.reshape(-1, 4)[:, :3] / expect[:, None] - 1).max())

    # The worker process of the installed extension (module bl_ext.user_default.detp_bake...).
    import importlib
    bake_job = importlib.import_module(mod + ".operators.bake_job")
    runner_mod = importlib.import_module(mod + ".operators.bake_runner")
    plane.data.color_attributes.remove(a)
    t = time.perf_counter()
    runner = runner_mod.BakeRunner(bake_job.prepare(bpy.context)).start()
    res["worker_state"] = runner.wait(timeout=120)
    res["worker_error"] = runner.error
    runner.finish()
    res["worker_s"] = time.perf_counter() - t
    a = plane.data.color_attributes["DETP_Lighting"]
    w = np.empty(len(a.data) * 4, dtype=np.float32)
    a.data.foreach_get("color", w)
    res["worker_equal"] = bool(np.array_equal(w, sync))
    prefs_mod = importlib.import_module(mod + ".operators.preferences")
    ok, lines = prefs_mod.check_gpu()
    res["probe"] = lines
    probe = __import__("subprocess").run(runner_mod.worker_command(["--probe"]), env=runner_mod.worker_env(),
                                         capture_output=True, text=True, timeout=60).stdout
    res["worker_embreex"] = json.loads(probe.split("PROBE ", 1)[1])["embreex_path"]
    res["ext_dir"] = bpy.utils.user_resource("EXTENSIONS")
    json.dump(res, open(out_json, "w"))
''')


def test_install_enable_and_bake(extension_zip, tmp_path):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    profile = tmp_path / "profile"
    profile.mkdir()
    out = tmp_path / "result.json"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(profile))
    env.pop("PYTHONPATH", None)
    r = subprocess.run([sys.executable, str(script), extension_zip, str(out)], capture_output=True, text=True,
                       env=env, timeout=300, cwd=str(tmp_path))
    assert r.returncode == 0 and out.exists(), (r.stdout + r.stderr)[-4000:]
    res = json.loads(out.read_text())
    print("\n" + json.dumps(res, indent=1))
    ext = os.path.realpath(res["ext_dir"])
    assert res["install"] == ["FINISHED"] and res["enabled"]
    assert res["prefs"] == ["GPU", 200, 1]  # the default Ray Memory (MB)
    assert res["bake"] == ["FINISHED"] and res["domain"] == "POINT"
    assert res["closed_form_max_rel_err"] < 1e-5  # float32 storage
    assert res["max"] == pytest.approx(100.0 / (4 * math.pi) / 1.5 ** 2 / math.pi, rel=1e-5)  # under the light
    assert "20,000 photons" in res["last_bake"]
    assert res["worker_state"] == "DONE", res["worker_error"]
    assert res["worker_equal"]
    # The bundled wheels served embreex, in Blender's process and in the worker.
    assert os.path.realpath(res["embreex_in_blender"]).startswith(ext)
    assert os.path.realpath(res["worker_embreex"]).startswith(ext)
    assert any("embreex 4.4" in line for line in res["probe"])
