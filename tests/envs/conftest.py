import numpy as np
import pytest

from crest_train.tasks import make_env


@pytest.fixture(scope="module")
def lift_env():
    env = make_env("lift")
    yield env
    env.close()


def _mixed_actions(seed: int, n: int) -> np.ndarray:
    """Random arm actions in [-1, 1] with the gripper toggling open/close in runs."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(n, 7))
    actions[:, :3] *= 0.6  # stay in the workspace, still reaching the cube often
    gripper = np.where((np.arange(n) // 7) % 2 == 0, 1.0, -1.0)
    actions[:, 6] = gripper
    return actions


@pytest.fixture(scope="session")
def mixed_actions():
    return _mixed_actions
