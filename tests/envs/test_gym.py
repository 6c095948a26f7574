import gymnasium
import numpy as np

import crest_train.tasks.gym_env  # noqa: F401  (registers the ids)


def test_gym_make_and_step():
    env = gymnasium.make("crest_train/Lift-v0")
    obs, info = env.reset(seed=3)
    assert env.action_space.shape == (7,)
    assert obs["observation.state"].shape == (9,)
    assert obs in env.observation_space
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated and not truncated
        assert "is_success" in info
    env.close()


def test_gym_truncates_at_horizon():
    env = gymnasium.make("crest_train/Lift-v0", horizon=4)
    env.reset(seed=0)
    flags = [env.step(np.zeros(7, dtype=np.float32))[3] for _ in range(4)]
    assert flags == [False, False, False, True]
    env.close()
