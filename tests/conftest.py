"""The tests import the engine by its fixed name, ``detp_bake``: the venv's editable install of this
checkout (`make` runs `pip install -e .`; pyproject.toml maps the name onto the repository root). No
link and no path surgery: if the name is another checkout's, the session stops and says so.
"""
import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.find_spec("detp_bake")
_where = list(_spec.submodule_search_locations or []) if _spec else []
if not _where or os.path.realpath(_where[0]) != os.path.realpath(ROOT):
    raise pytest.UsageError(f"'detp_bake' imports from {_where or 'nowhere'}, not this checkout {ROOT}: run the "
                            "tests with this checkout's venv (make test), or `pip install -e .` here")


@pytest.fixture(scope="session")
def pkg_path():
    """The PYTHONPATH a subprocess needs to import this checkout as ``detp_bake``: none beyond the venv's
    own (its editable install), so the caller's PYTHONPATH as it is."""
    return os.environ.get("PYTHONPATH", "")


@pytest.fixture(scope="session")
def registered():
    """The extension's classes registered once for the bpy tests."""
    import detp_bake

    detp_bake.register()
    yield detp_bake
    detp_bake.unregister()


@pytest.fixture(scope="module")
def gc():
    """The GL context of the GPU backend (EGL; llvmpipe without a GPU), or the test is skipped."""
    from detp_bake.gpu import context as gpu_context

    try:
        return gpu_context.GPUContext.get()
    except gpu_context.GPUUnavailable as e:
        pytest.skip(f"no GL 4.3 EGL context: {e}")
