"""``TaskSpec``: what the robosuite backend needs to build and observe one task.

The task plugins (``crest_train.tasks``) hand a spec to ``RobosuiteEnv``; ``LiberoEnv`` builds
its own from the BDDL file. This module imports no simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

ROBOT_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
"""robosuite observables concatenated into ``observation.state`` (3 + 4 + 2 = 9)."""


@dataclass(frozen=True)
class TaskSpec:
    """How to build and observe one robosuite task.

    Attributes:
        name: our task name (``lift``).
        env_name: robosuite environment class name (``Lift``).
        horizon: default episode length in control steps (20 Hz).
        object_joints: names of the objects' free joints.
        env_state_keys: robosuite observables concatenated into ``observation.environment_state``.
        state_keys: robosuite observables concatenated into ``observation.state``.
        env_kwargs: extra keyword arguments for ``robosuite.make`` beyond the shared defaults.
        helper_keys: observables that must stay enabled (not observed) because others read
            them from robosuite's observation cache.
        success_doc: the task predicate (robosuite ``_check_success``) in words.
    """

    name: str
    env_name: str
    horizon: int
    object_joints: tuple[str, ...]
    env_state_keys: tuple[str, ...]
    state_keys: tuple[str, ...] = ROBOT_STATE_KEYS
    env_kwargs: dict = field(default_factory=dict)
    helper_keys: tuple[str, ...] = ()
    success_doc: str = ""
