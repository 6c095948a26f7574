"""Session-wide test setup: a private demo cache, so tests never read or fill ~/.cache, and the
``offscreen_gl`` fixture camera tests share (``pytestmark = pytest.mark.usefixtures(...)``).

Under pytest-xdist the workers of one run share one cache dir (cache writes are atomic), so a
task's scripted demos are reused across workers (two may race on a miss: both write, one wins).
"""

import os
import tempfile

import pytest


def _test_cache() -> str:
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run is None:
        return tempfile.mkdtemp(prefix="crest_train_test_cache_")
    path = os.path.join(tempfile.gettempdir(), f"crest_train_test_cache_{run}")
    os.makedirs(path, exist_ok=True)
    return path


os.environ.setdefault("CREST_TRAIN_CACHE", _test_cache())


@pytest.fixture(autouse=True)
def _wandb_environ_kept():
    """Undo a test's ``WANDB_*`` environment changes (the in-process wandb logger sets
    ``WANDB_DATA_DIR`` for its process; a later CLI test in the same worker would inherit it and
    stage its artifacts in the earlier test's directory)."""
    saved = {k: v for k, v in os.environ.items() if k.startswith("WANDB_")}
    yield
    for k in [k for k in os.environ if k.startswith("WANDB_")]:
        if k not in saved:
            del os.environ[k]
    os.environ.update(saved)


@pytest.fixture(scope="session")
def offscreen_gl() -> None:
    """Skip when no offscreen GL context can be made (MUJOCO_GL=egl with a GPU, or libosmesa6)."""
    from crest_train.envs import cameras

    error = cameras.offscreen_gl_error()
    if error is not None:
        pytest.skip(f"no offscreen GL backend: {error}")
