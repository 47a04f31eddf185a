"""Make ``import detp_bake`` resolve to *this* checkout, whatever is installed.

The repository root is the package root, so a temporary folder with a link
named ``detp_bake`` pointing at the checkout goes first on ``sys.path``.
"""
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_link_dir = tempfile.mkdtemp(prefix="detp_bake_pkg_")
os.symlink(ROOT, os.path.join(_link_dir, "detp_bake"))
sys.path.insert(0, _link_dir)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def pkg_path():
    """A folder whose ``detp_bake`` is this checkout (for subprocesses: PYTHONPATH)."""
    return _link_dir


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
