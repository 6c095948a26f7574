"""gymnasium wrapper over a task's ``SimEnv``: sparse success reward, terminated on success.

One id per task plugin's ``Task.gym_id``: ``crest_train/Lift-v0``, ``crest_train/Stack-v0``,
``crest_train/PickPlaceCan-v0``, ``crest_train/Door-v0``. ``import crest_train`` registers them
(``crest_train.GYM_IDS``, string entry points naming :class:`CrestGymEnv` here), so
``import crest_train, gymnasium; gymnasium.make("crest_train/Lift-v0")`` works; importing this
module registers them too, from the plugins.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from crest_train import register_gym_envs
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY, Observation
from crest_train.tasks import TASKS, make_env

GYM_IDS = {name: task.gym_id for name, task in TASKS.items() if task.gym_id}
"""Task name -> gymnasium id."""


class CrestGymEnv(gymnasium.Env):
    """A registered task as a gymnasium env.

    Observations are a ``Dict`` of ``observation.state`` and ``observation.environment_state``
    (float32), plus ``observation.images.<camera>`` (uint8 (H, W, 3) in [0, 255]) when the env
    is built with ``cameras``, e.g. ``gymnasium.make("crest_train/Lift-v0",
    cameras=("agentview", "wrist"), camera_size=(84, 84))``. Reward is 1.0 on the step where the
    task predicate holds, else 0.0; the episode terminates on success and is truncated after
    ``horizon`` steps.

    Args:
        task: registered task name.
        horizon: steps before truncation; defaults to the task's.
        **env_kwargs: passed to ``make_env`` (``cameras``, ``camera_size``, robosuite kwargs).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str = "lift", horizon: int | None = None, **env_kwargs):
        self.sim_env = make_env(task, horizon=horizon, **env_kwargs)
        self.horizon = self.sim_env.horizon
        self.action_space = spaces.Box(
            -1.0, 1.0, shape=(self.sim_env.action_dim,), dtype=np.float32
        )
        self.observation_space = self._obs_space(task)
        self._t = 0

    def _obs_space(self, task: str) -> spaces.Dict:
        dims = TASKS.get(task).obs_dims
        if dims is None:
            obs = self.sim_env.observation()
            dims = (obs[STATE_KEY].shape[0], obs[ENV_STATE_KEY].shape[0])
        boxes = {
            STATE_KEY: spaces.Box(-np.inf, np.inf, shape=(dims[0],), dtype=np.float32),
            ENV_STATE_KEY: spaces.Box(-np.inf, np.inf, shape=(dims[1],), dtype=np.float32),
        }
        for key, shape in getattr(self.sim_env, "image_shapes", {}).items():
            boxes[key] = spaces.Box(0, 255, shape=shape, dtype=np.uint8)
        return spaces.Dict(boxes)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        """Reset; without ``seed`` the sim seed is drawn from the wrapper's ``np_random``."""
        super().reset(seed=seed)
        sim_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        self._t = 0
        return self.sim_env.reset(sim_seed), {"sim_seed": sim_seed}

    def step(self, action: np.ndarray) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        """One control step; returns (obs, reward, terminated, truncated, info)."""
        obs = self.sim_env.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        self._t += 1
        success = self.sim_env.success()
        truncated = not success and self._t >= self.horizon
        return obs, float(success), success, truncated, {"is_success": success}

    def close(self) -> None:
        """Release the simulator."""
        self.sim_env.close()


register_gym_envs(GYM_IDS)
