"""Session-wide test setup: a private demo cache, so tests never read or fill ~/.cache, and the
``offscreen_gl`` fixture camera tests share (``pytestmark = pytest.mark.usefixtures(...)``)."""

import os
import tempfile

import pytest

os.environ.setdefault("CREST_TRAIN_CACHE", tempfile.mkdtemp(prefix="crest_train_test_cache_"))


@pytest.fixture(scope="session")
def offscreen_gl() -> None:
    """Skip when no offscreen GL context can be made (MUJOCO_GL=egl with a GPU, or libosmesa6)."""
    from crest_train.envs import cameras

    error = cameras.offscreen_gl_error()
    if error is not None:
        pytest.skip(f"no offscreen GL backend: {error}")
