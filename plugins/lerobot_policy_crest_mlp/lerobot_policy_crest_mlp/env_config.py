"""LeRobot ``EnvConfig`` ``crest``: crest_train's gymnasium tasks for ``lerobot-eval``.

``lerobot-eval --policy.path=<pretrained_model> --env.type=crest --env.task=lift`` evaluates a
policy on our robosuite tasks. LeRobot turns the config into envs through
``EnvConfig.create_envs``: ``gymnasium.make(self.gym_id, **self.gym_kwargs)`` per batch element,
in a ``SyncVectorEnv`` (``AsyncVectorEnv`` for ``--eval.batch_size`` > 1 with async envs),
SAME_STEP autoreset. The gym id is the task's registered ``crest_train/<Name>-v0``
(``crest_train.GYM_IDS``; registered on ``import crest_train``), built with
``obs_type="lerobot"``, whose raw keys LeRobot's ``preprocess_observation`` maps to the
policy's names: ``agent_pos`` -> ``observation.state``, ``environment_state`` ->
``observation.environment_state``, ``pixels/<camera>`` -> ``observation.images.<camera>``
(only with ``--env.cameras``). The eval reads success from ``info["is_success"]`` (from
``final_info`` on the step an episode ends), the episode cap from the ``TimeLimit`` wrapper's
``_max_episode_steps`` (``episode_length``, default the task's horizon), and renders
``render_camera`` into its videos (``lerobot-eval`` always renders up to 10 episodes unless
``--eval.recording=true``; rendering needs ``MUJOCO_GL=egl`` or ``osmesa``).

Importing this module imports no simulator: task dimensions come from the task plugins.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

import crest_train


@EnvConfig.register_subclass("crest")
@dataclass
class CrestEnvConfig(EnvConfig):
    """One crest_train task as a LeRobot sim env.

    Args:
        task: task name with a gymnasium id (``lift``, ``stack``, ``pick_place_can``, ``door``).
        fps: control steps per second (robosuite's 20 Hz); the videos' frame rate.
        episode_length: steps before truncation; None: the task's horizon.
        cameras: cameras in every observation as ``pixels/<camera>`` (``agentview``, ``wrist``
            or robosuite names), for image policies; empty: state only.
        camera_size: observation image side in pixels (square).
        render_mode: ``rgb_array`` (videos of ``render_camera``) or None.
        render_camera: camera of the videos.
        render_size: video frame side in pixels (square, even for yuv420p).
    """

    task: str | None = "lift"
    fps: int = 20
    episode_length: int | None = None
    cameras: list[str] = field(default_factory=list)
    camera_size: int = 84
    render_mode: str | None = "rgb_array"
    render_camera: str = "agentview"
    render_size: int = 256
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task not in crest_train.GYM_IDS:
            known = ", ".join(sorted(crest_train.GYM_IDS))
            raise ValueError(f"unknown crest task {self.task!r}; known: {known}")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"episode_length: must be >= 1 or None, got {self.episode_length}")
        for name in ("camera_size", "render_size", "fps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        # LeRobot's pattern: the features are the env's, filled in from the task
        self.features = {**self._features(), **self.features}
        self.features_map = {**self._features_map(), **self.features_map}

    def _plugin(self):
        from crest_train.tasks import TASKS

        return TASKS.get(self.task)

    def _features(self) -> dict[str, PolicyFeature]:
        state_dim, env_dim = self._plugin().obs_dims
        features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_dim,)),
        }
        for camera in self.cameras:
            features[f"pixels/{camera}"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.camera_size, self.camera_size, 3)
            )
        return features

    def _features_map(self) -> dict[str, str]:
        mapping = {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }
        for camera in self.cameras:
            mapping[f"pixels/{camera}"] = f"{OBS_IMAGES}.{camera}"
        return mapping

    @property
    def package_name(self) -> str:
        """The module whose import registers the gym ids (LeRobot imports it on a miss)."""
        return "crest_train.tasks.gym_env"

    @property
    def gym_id(self) -> str:
        """The task's gymnasium id (``crest_train/Lift-v0``)."""
        return crest_train.GYM_IDS[self.task]

    @property
    def max_episode_steps(self) -> int:
        """``episode_length``, or the task's horizon."""
        return self.episode_length or self._plugin().spec.horizon

    @property
    def gym_kwargs(self) -> dict:
        """Keyword arguments of ``gymnasium.make`` (``max_episode_steps`` adds the TimeLimit)."""
        kwargs = {
            "obs_type": "lerobot",
            "horizon": self.max_episode_steps,
            "max_episode_steps": self.max_episode_steps,
            "render_mode": self.render_mode,
            "render_camera": self.render_camera,
            "render_size": self.render_size,
        }
        if self.cameras:
            kwargs["cameras"] = tuple(self.cameras)
            kwargs["camera_size"] = self.camera_size
        return kwargs
