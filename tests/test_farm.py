"""A Dask farm worker is `pip install detp_bake[farm]` in a Python with no bpy (pyproject.toml): built here
exactly so, in a fresh venv from this checkout (a real install, no PYTHONPATH, no symlink), it serves a
cluster bake that equals the in-process bake bit for bit (the same batches summed in the same tree, so any
difference is a bug; see test_distributed.py). Needs PyPI or pip's cache for the engine's dependencies."""
import os
import shutil
import subprocess
import sys

import pytest

pytest.importorskip("distributed")

from detp_bake.detp_addon import distributed as D  # noqa: E402
from detp_bake.detp_addon.bake import bake  # noqa: E402

from test_distributed import SETTINGS, _on, _room, _same, dask_farm  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def farm_python(tmp_path_factory):
    venv = tmp_path_factory.mktemp("farm") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = str(venv / "bin" / "python")
    # From a copy of the checkout's sources: an in-tree build would reuse a stale build/ folder.
    src = tmp_path_factory.mktemp("farm_src") / "detp_bake"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".*", "build", "dist", "wheels", "matrix", "out",
                                                             "bench", "docs", "*.egg-info", "__pycache__"))
    r = subprocess.run([py, "-m", "pip", "install", "-q", "--disable-pip-version-check", f"{src}[farm]"],
                       capture_output=True, text=True, timeout=900, cwd=str(venv))
    if r.returncode != 0 and "Could not find a version" in r.stderr + r.stdout:
        pytest.skip(f"PyPI unreachable: {r.stderr[-300:]}")
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    return py


def test_the_farm_install_has_no_bpy_and_imports_the_engine_by_name(farm_python):
    code = ("import importlib.util, sys; assert importlib.util.find_spec('bpy') is None, 'bpy installed'; "
            "import detp_bake.detp_addon.distributed as d, detp_bake.detp_addon.bake, detp_bake.gpu.estimate; "
            "print(d.__file__)")
    r = subprocess.run([farm_python, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "site-packages" in r.stdout and ROOT not in r.stdout  # the installed copy, not this checkout
    # Every engine, backend and Blender-side source file is installed (pyproject's package list once left
    # out gpu/fragment: the fragment mode of a pip install could not import).
    installed = os.path.dirname(os.path.dirname(r.stdout.strip()))

    def sources(top):
        return {os.path.relpath(os.path.join(d, f), top) for sub in ("detp_addon", "gpu", "operators")
                for d, _, fs in os.walk(os.path.join(top, sub)) for f in fs if f.endswith((".py", ".glsl"))}

    assert sources(installed) == sources(ROOT)


def test_a_farm_worker_without_bpy_serves_the_bake_bit_for_bit(farm_python):
    scene, mesh = _room()
    want = bake(scene, [mesh], SETTINGS)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    with dask_farm(os.path.join(os.path.dirname(farm_python), "dask"), env, cwd="/") as addr:
        with D.Cluster.open(scheduler=addr, connect_timeout=60, probe_timeout=60) as cluster:
            got = _on(cluster, scene, mesh, SETTINGS)
    _same(got, want)
