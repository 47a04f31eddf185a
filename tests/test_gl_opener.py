"""The GL context opener (gpu/opener.py): the routes each platform tries, each step of the fallback chain
failing, the routes present in the glcontext wheels the zip ships, and a real bake on the GPU through GLX
with EGL's loader gone (what a Windows or macOS wheel amounts to: no ``glcontext.egl``)."""
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import zipfile

import pytest

from detp_bake.gpu import context as gpu_context
from detp_bake.gpu import opener

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class FakeGL:
    """``create`` for open_context: the routes in ``works`` give a context, the others raise; records calls."""

    def __init__(self, *works):
        self.works, self.calls = set(works), []

    def __call__(self, route, require):
        self.calls.append((route, require))
        if route not in self.works:
            raise ImportError(f"cannot import name '{opener.GLCONTEXT_MODULE[route]}' from 'glcontext'")
        return f"ctx-{route}"


def test_linux_tries_egl_then_glx_where_a_display_is_set():
    gl = FakeGL("egl", "glx")
    got = opener.open_context(430, system="Linux", env={"DISPLAY": ":1"}, create=gl)
    assert (got.ctx, got.route, got.label, gl.calls) == ("ctx-egl", "egl", "EGL", [("egl", 430)])
    gl = FakeGL("glx")
    got = opener.open_context(430, system="Linux", env={"DISPLAY": ":1"}, create=gl)
    assert got.route == "glx" and [c[0] for c in gl.calls] == ["egl", "glx"]
    assert "DISPLAY=:1" in got.why and "after EGL: ImportError" in got.why  # the log says why not EGL


def test_every_route_failing_names_each_reason():
    with pytest.raises(opener.NoContext) as e:
        opener.open_context(330, system="Linux", env={}, create=FakeGL())
    assert "EGL: ImportError" in str(e.value) and "GLX: no DISPLAY set" in str(e.value)
    gl = FakeGL()
    with pytest.raises(opener.NoContext, match=r"GL >= 3\.3.*EGL: ImportError.*GLX: ImportError"):
        opener.open_context(330, system="Linux", env={"DISPLAY": ":0"}, create=gl)
    assert [c[0] for c in gl.calls] == ["egl", "glx"]
    # ...and GPUContext turns it into GPUUnavailable, the backend's own refusal (the bake falls back to the CPU).
    with pytest.raises(gpu_context.GPUUnavailable, match="unknown route"):
        gpu_context.GPUContext(backend="no-such-route", require=330)


@pytest.mark.parametrize("system, route", [("Windows", "wgl"), ("Darwin", "cgl")])
def test_windows_and_macos_try_their_own_loader_only(system, route):
    gl = FakeGL(route)
    got = opener.open_context(330, system=system, env={"DISPLAY": ":0"}, create=gl)
    assert got.route == route and gl.calls == [(route, 330)]
    with pytest.raises(opener.NoContext, match=opener.LABEL[route]):
        opener.open_context(330, system=system, env={}, create=FakeGL())


def test_the_environment_forces_a_route():
    gl = FakeGL("egl", "glx")
    got = opener.open_context(330, system="Linux", env={"DISPLAY": ":0", opener.ENV_ROUTES: "glx"}, create=gl)
    assert got.route == "glx" and gl.calls == [("glx", 330)]
    with pytest.raises(opener.NoContext, match="unknown route 'vulkan'"):
        opener.open_context(330, system="Linux", env={opener.ENV_ROUTES: "vulkan"}, create=gl)


def _shipped_glcontext_wheels():
    text = open(os.path.join(ROOT, "blender_manifest.toml")).read()
    wheels = [w for w in re.findall(r'"\./(wheels/[^"]+\.whl)"', text) if os.path.basename(w).startswith("glcontext")]
    if any(not os.path.isfile(os.path.join(ROOT, w)) for w in wheels):  # as test_extension.py: download them
        r = subprocess.run(["make", "-C", ROOT, "wheels", f"PY={sys.executable}"], capture_output=True, text=True,
                           timeout=600)
        if r.returncode != 0:
            pytest.skip(f"the wheels could not be downloaded: {(r.stdout + r.stderr)[-500:]}")
    return wheels


def test_each_platforms_routes_are_in_the_glcontext_wheel_the_zip_ships():
    wheels = _shipped_glcontext_wheels()
    system_of = {"manylinux": "linux", "win": "windows", "macosx": "darwin"}
    seen = set()
    for w in wheels:
        tag = os.path.basename(w).split("-")[-1]
        system = next(s for k, s in system_of.items() if tag.startswith(k))
        names = zipfile.ZipFile(os.path.join(ROOT, w)).namelist()
        for route in opener.ROUTES[system]:
            mod = opener.GLCONTEXT_MODULE[route]
            assert any(n.startswith(f"glcontext/{mod}.") for n in names), (w, route, mod)
        seen.add((system, os.path.basename(w).split("-")[2]))
    # Every platform of the manifest, for both Pythons the zip serves.
    assert seen == {(s, py) for s in ("linux", "windows", "darwin") for py in ("cp311", "cp313")}, seen


# A bake with glcontext's EGL loader hidden, as on Windows and macOS: the engine at the defaults' backend
# (GPU), a lit plane; it prints what ran. And the probe behind "Check GPU", in the same process.
_NO_EGL_BAKE = textwrap.dedent("""
    import json, sys
    sys.modules["glcontext.egl"] = None  # what a Windows or macOS glcontext wheel amounts to
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_engine import _plane_mesh
    from detp_bake.detp_addon.bake import BakeSettings, bake
    from detp_bake.detp_addon.scene import PointLight, Scene
    from detp_bake.detp_addon.worker import probe
    from detp_bake.gpu.preview import create_context
    tris, mesh = _plane_mesh(n=8)
    scene = Scene(tris, np.full((len(tris), 3), 0.5), np.zeros((len(tris), 3)),
                  lights=[PointLight(np.array([0, 0, 1.0]), np.array([30.0] * 3))])
    rep = bake(scene, [mesh], BakeSettings(photons=20_000, backend="GPU", seed=3))
    p = probe()
    print("RESULT " + json.dumps({{"backend": rep.backend, "renderer": rep.renderer, "warnings": rep.warnings,
                                  "mean": float(rep.values[0].mean()), "probe_context": p.get("gl_context"),
                                  "probe_error": p.get("gl_error"), "preview": type(create_context()).__name__}}))
""")


@pytest.fixture
def xvfb_display():
    if shutil.which("Xvfb") is None:
        if os.environ.get("CI"):
            pytest.fail("Xvfb is missing: `make test` installs it (Makefile target egl)")
        pytest.skip("Xvfb is not installed (apt-get install xvfb)")
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "64x64x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    try:
        with os.fdopen(r) as f:
            num = f.readline().strip()
        assert num.isdigit(), "Xvfb did not say its display"
        yield f":{num}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_bake_runs_on_the_gpu_through_glx_when_egl_is_missing(pkg_path, xvfb_display):
    env = dict(os.environ, PYTHONPATH=pkg_path, DISPLAY=xvfb_display)
    env.pop(opener.ENV_ROUTES, None)
    script = _NO_EGL_BAKE.format(tests=os.path.join(ROOT, "tests"))
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    out = json.loads(next(line[7:] for line in r.stdout.splitlines() if line.startswith("RESULT ")))
    assert out["backend"] == "GPU" and out["renderer"].endswith("(GLX)"), out
    assert not out["warnings"] and out["mean"] > 0, out
    assert out["probe_context"] == "GLX" and out["probe_error"] is None, out  # "Check GPU" says what a bake gets
    assert out["preview"] == "Context"
