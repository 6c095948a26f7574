"""gymnasium wrapper over a task's ``SimEnv``: sparse success reward, terminated on success.

One id per task plugin's ``Task.gym_id``: ``crest_train/Lift-v0``, ``crest_train/Stack-v0``,
``crest_train/PickPlaceCan-v0``, ``crest_train/Door-v0``. ``import crest_train`` registers them
(``crest_train.GYM_IDS``, string entry points naming :class:`CrestGymEnv` here), so
``import crest_train, gymnasium; gymnasium.make("crest_train/Lift-v0")`` works; importing this
module registers them too, from the plugins.

Two observation layouts (``obs_type``): ``"crest"`` (the default) keeps our LeRobot feature
names as keys; ``"lerobot"`` uses the raw keys that LeRobot's gym evaluation
(``lerobot.envs.utils.preprocess_observation``, run by ``lerobot-eval``) maps to those names:
``agent_pos`` -> ``observation.state``, ``environment_state`` ->
``observation.environment_state``, ``pixels`` (a dict camera -> image) ->
``observation.images.<camera>``. ``lerobot-eval --env.type=crest`` builds this env with
``obs_type="lerobot"`` (the ``crest`` EnvConfig of the ``lerobot_policy_crest_mlp`` plugin).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from crest_train import register_gym_envs
from crest_train.envs import cameras
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY, Observation
from crest_train.tasks import TASKS, make_env

GYM_IDS = {name: task.gym_id for name, task in TASKS.items() if task.gym_id}
"""Task name -> gymnasium id."""

OBS_TYPES = ("crest", "lerobot")
"""Observation layouts: our feature names, or LeRobot's raw gym keys (module docstring)."""

CONTROL_FPS = 20
"""Control steps per second (robosuite's ``control_freq``); the videos' frame rate."""


class CrestGymEnv(gymnasium.Env):
    """A registered task as a gymnasium env.

    Observations (``obs_type="crest"``, the default) are a ``Dict`` of ``observation.state`` and
    ``observation.environment_state`` (float32), plus ``observation.images.<camera>`` (uint8
    (H, W, 3) in [0, 255]) when the env is built with ``cameras``, e.g.
    ``gymnasium.make("crest_train/Lift-v0", cameras=("agentview", "wrist"),
    camera_size=(84, 84))``. With ``obs_type="lerobot"`` the same arrays are under
    ``agent_pos``, ``environment_state`` and ``pixels`` (camera -> image). Reward is 1.0 on the
    step where the task predicate holds, else 0.0; the episode terminates on success and is
    truncated after ``horizon`` steps; ``info["is_success"]`` is the predicate after each step.

    Args:
        task: registered task name.
        horizon: steps before truncation; defaults to the task's.
        obs_type: ``"crest"`` or ``"lerobot"`` (see above).
        render_mode: None, or ``"rgb_array"``: ``render()`` returns ``render_camera`` as RGB
            uint8 (H, W, 3), top row first, of the current state (needs offscreen GL:
            ``MUJOCO_GL=egl`` or ``osmesa``; checked when the env is built).
        render_camera: camera of ``render()`` (``agentview``, ``wrist`` or a robosuite name).
        render_size: ``render()`` image (height, width) in pixels, or an int for square.
        **env_kwargs: passed to ``make_env`` (``cameras``, ``camera_size``, robosuite kwargs).

    Raises:
        ValueError: an unknown ``obs_type`` or ``render_mode`` (the known ones are named).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}

    def __init__(
        self,
        task: str = "lift",
        horizon: int | None = None,
        obs_type: str = "crest",
        render_mode: str | None = None,
        render_camera: str = "agentview",
        render_size: int | tuple[int, int] = (256, 256),
        **env_kwargs,
    ):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"unknown obs_type {obs_type!r}; known: {', '.join(OBS_TYPES)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; known: None, "
                f"{', '.join(self.metadata['render_modes'])}"
            )
        self.task = task
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.render_camera = render_camera
        self.render_size = cameras.image_size(render_size)
        self.sim_env = make_env(task, horizon=horizon, **env_kwargs)
        self.horizon = self.sim_env.horizon
        self.action_space = spaces.Box(
            -1.0, 1.0, shape=(self.sim_env.action_dim,), dtype=np.float32
        )
        self.observation_space = self._obs_space(task)
        self._t = 0
        if render_mode is not None:
            cameras.require_offscreen_gl()

    @property
    def task_description(self) -> str:
        """The task's language instruction (LeRobot's eval reads it as the batch's ``task``)."""
        return TASKS.get(self.task).instruction

    def _obs_space(self, task: str) -> spaces.Dict:
        dims = TASKS.get(task).obs_dims
        if dims is None:
            obs = self.sim_env.observation()
            dims = (obs[STATE_KEY].shape[0], obs[ENV_STATE_KEY].shape[0])
        state = spaces.Box(-np.inf, np.inf, shape=(dims[0],), dtype=np.float32)
        env_state = spaces.Box(-np.inf, np.inf, shape=(dims[1],), dtype=np.float32)
        images = {
            key: spaces.Box(0, 255, shape=shape, dtype=np.uint8)
            for key, shape in getattr(self.sim_env, "image_shapes", {}).items()
        }
        if self.obs_type == "lerobot":
            boxes = {"agent_pos": state, "environment_state": env_state}
            if images:
                boxes["pixels"] = spaces.Dict(
                    {key.removeprefix(cameras.IMAGE_KEY_PREFIX): box for key, box in images.items()}
                )
            return spaces.Dict(boxes)
        return spaces.Dict({STATE_KEY: state, ENV_STATE_KEY: env_state, **images})

    def _obs(self, obs: Observation) -> dict[str, Any]:
        """``obs`` in this env's ``obs_type`` layout (the same arrays, float32 / uint8)."""
        if self.obs_type == "crest":
            return obs
        out: dict[str, Any] = {
            "agent_pos": np.asarray(obs[STATE_KEY], dtype=np.float32),
            "environment_state": np.asarray(obs[ENV_STATE_KEY], dtype=np.float32),
        }
        pixels = {
            k.removeprefix(cameras.IMAGE_KEY_PREFIX): v
            for k, v in obs.items()
            if k.startswith(cameras.IMAGE_KEY_PREFIX)
        }
        if pixels:
            out["pixels"] = pixels
        return out

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset; without ``seed`` the sim seed is drawn from the wrapper's ``np_random``.

        ``options`` are accepted and ignored (LeRobot's eval passes a new-rollout marker).
        """
        super().reset(seed=seed)
        sim_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        self._t = 0
        return self._obs(self.sim_env.reset(sim_seed)), {"sim_seed": sim_seed}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """One control step; returns (obs, reward, terminated, truncated, info)."""
        obs = self.sim_env.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        self._t += 1
        success = self.sim_env.success()
        truncated = not success and self._t >= self.horizon
        return self._obs(obs), float(success), success, truncated, {"is_success": success}

    def render(self) -> np.ndarray | None:
        """``render_camera`` of the current state, RGB uint8 (H, W, 3); None without a mode.

        Raises:
            TypeError: the task's backend exposes no robosuite ``sim`` to render from.
        """
        if self.render_mode is None:
            return None
        sim = getattr(self.sim_env, "sim", None)
        if sim is None:
            raise TypeError(f"{type(self.sim_env).__name__} has no sim to render from")
        camera_id = sim.model.camera_name2id(cameras.robosuite_camera(self.render_camera))
        settings = getattr(self.sim_env, "render_settings", None)
        return cameras.render_rgb(sim, camera_id, *self.render_size, settings)

    def close(self) -> None:
        """Release the simulator."""
        self.sim_env.close()


register_gym_envs(GYM_IDS)
