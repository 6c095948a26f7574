"""Per-task specs for the robosuite backend: everything task-specific lives here.

Adding a task (stack, door, pick_place_can) means adding one ``TaskSpec`` to ``TASK_SPECS``.
This module does not import robosuite, so the registry can list tasks cheaply.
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
    """

    name: str
    env_name: str
    horizon: int
    object_joints: tuple[str, ...]
    env_state_keys: tuple[str, ...]
    state_keys: tuple[str, ...] = ROBOT_STATE_KEYS
    env_kwargs: dict = field(default_factory=dict)


TASK_SPECS: dict[str, TaskSpec] = {
    "lift": TaskSpec(
        name="lift",
        env_name="Lift",
        horizon=150,
        object_joints=("cube_joint0",),
        env_state_keys=("cube_pos", "cube_quat", "gripper_to_cube_pos"),  # == "object-state"
    ),
}


def spec_for_env_name(env_name: str) -> TaskSpec:
    """The spec whose robosuite class name is ``env_name``.

    Args:
        env_name: robosuite environment name as recorded in robomimic ``env_args``.

    Raises:
        ValueError: no registered task uses this robosuite environment.
    """
    for spec in TASK_SPECS.values():
        if spec.env_name == env_name:
            return spec
    known = ", ".join(sorted(s.env_name for s in TASK_SPECS.values()))
    raise ValueError(f"unsupported robosuite env_name {env_name!r}; supported: {known}")
