"""``CrestGymEnv(obs_type="lerobot")``: LeRobot's raw gym keys, the same arrays; ``render()``."""

import gymnasium
import numpy as np
import pytest

import crest_train.tasks.gym_env  # noqa: F401  (registers the ids)
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY

AGENT = "observation.images.agentview"


def test_lerobot_layout_is_the_crest_layout_renamed():
    crest = gymnasium.make("crest_train/Lift-v0")
    lerobot = gymnasium.make("crest_train/Lift-v0", obs_type="lerobot")
    ours, _ = crest.reset(seed=4)
    theirs, _ = lerobot.reset(seed=4)
    assert set(theirs) == {"agent_pos", "environment_state"} and theirs in lerobot.observation_space
    assert theirs["agent_pos"].dtype == np.float32 == theirs["environment_state"].dtype
    action = np.full(7, 0.3, dtype=np.float32)
    for _ in range(2):
        np.testing.assert_array_equal(theirs["agent_pos"], ours[STATE_KEY])
        np.testing.assert_array_equal(theirs["environment_state"], ours[ENV_STATE_KEY])
        ours, _, _, _, _ = crest.step(action)
        theirs, reward, terminated, truncated, info = lerobot.step(action)
    assert reward == 0.0 and not terminated and info["is_success"] is False
    for env in (crest, lerobot):
        env.close()


def test_unknown_obs_type_and_render_mode_are_named():
    with pytest.raises(ValueError, match="unknown obs_type 'pixels'; known: crest, lerobot"):
        gymnasium.make("crest_train/Lift-v0", obs_type="pixels")
    # (gymnasium.make wraps "human" in HumanRendering over rgb_array itself)
    with pytest.raises(ValueError, match="unknown render_mode 'ansi'; known: None, rgb_array"):
        gymnasium.make("crest_train/Lift-v0", render_mode="ansi")


def test_render_none_without_a_mode():
    env = gymnasium.make("crest_train/Lift-v0")
    env.reset(seed=0)
    assert env.render() is None and env.metadata["render_fps"] == 20
    env.close()


@pytest.mark.usefixtures("offscreen_gl")
def test_pixels_and_render_with_cameras():
    kwargs = {"cameras": ("agentview",), "camera_size": 32}
    crest = gymnasium.make("crest_train/Lift-v0", **kwargs)
    lerobot = gymnasium.make(
        "crest_train/Lift-v0",
        obs_type="lerobot",
        render_mode="rgb_array",
        render_camera="agentview",
        render_size=(32, 32),
        **kwargs,
    )
    ours, _ = crest.reset(seed=2)
    theirs, _ = lerobot.reset(seed=2)
    assert theirs in lerobot.observation_space and set(theirs["pixels"]) == {"agentview"}
    np.testing.assert_array_equal(theirs["pixels"]["agentview"], ours[AGENT])
    frame = lerobot.render()  # the same camera and size as the observation image
    assert frame.dtype == np.uint8 and frame.shape == (32, 32, 3)
    np.testing.assert_array_equal(frame, ours[AGENT])
    for env in (crest, lerobot):
        env.close()
