"""Per-task specs for the robosuite backend: everything task-specific lives here.

Adding a task means adding one ``TaskSpec`` to ``TASK_SPECS`` (and its expert module under
``envs/experts``); the registry, the gymnasium ids and the suites pick it up from here. LIBERO
tasks (``libero_<suite>/<i>``) have no ``TaskSpec`` here: ``LiberoEnv`` builds theirs from the
BDDL file. This module does not import robosuite, so the registry can list tasks cheaply.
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
        gym_id: registered gymnasium id.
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
    gym_id: str = ""
    success_doc: str = ""


TASK_SPECS: dict[str, TaskSpec] = {
    "lift": TaskSpec(
        name="lift",
        env_name="Lift",
        horizon=150,
        object_joints=("cube_joint0",),
        env_state_keys=("cube_pos", "cube_quat", "gripper_to_cube_pos"),  # == "object-state"
        gym_id="crest_train/Lift-v0",
        success_doc="cube centre more than 4 cm above the table top",
    ),
    "stack": TaskSpec(
        name="stack",
        env_name="Stack",
        horizon=250,
        object_joints=("cubeA_joint0", "cubeB_joint0"),
        env_state_keys=(  # == "object-state" (23)
            "cubeA_pos",
            "cubeA_quat",
            "cubeB_pos",
            "cubeB_quat",
            "gripper_to_cubeA",
            "gripper_to_cubeB",
            "cubeA_to_cubeB",
        ),
        gym_id="crest_train/Stack-v0",
        success_doc="cubeA 4 cm above the table, touching cubeB, not grasped",
    ),
    "pick_place_can": TaskSpec(
        name="pick_place_can",
        env_name="PickPlaceCan",  # PickPlace(single_object_mode=2, object_type="can")
        horizon=300,
        # The other three objects' joints exist but robosuite parks them at (10, 10, 10).
        object_joints=("Can_joint0",),
        env_state_keys=("Can_pos", "Can_quat", "Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat"),
        helper_keys=("world_pose_in_gripper",),  # read by Can_to_robot0_eef_{pos,quat}
        gym_id="crest_train/PickPlaceCan-v0",
        success_doc="can in its bin quadrant, < 10 cm above the bin, grip site >= 7 cm away",
    ),
    "door": TaskSpec(
        name="door",
        env_name="Door",  # use_latch=True (robosuite default)
        horizon=300,
        # The door has no free joint: its hinge and latch are hinge joints (in qpos), and its
        # placement is a model body pose (``model.body_pos``), not a joint.
        object_joints=(),
        env_state_keys=(  # == "object-state" (14)
            "door_pos",
            "handle_pos",
            "door_to_eef_pos",
            "handle_to_eef_pos",
            "hinge_qpos",
            "handle_qpos",
        ),
        gym_id="crest_train/Door-v0",
        success_doc="door hinge opened more than 0.3 rad",
    ),
}

SUITES: dict[str, tuple[str, ...]] = {
    "suite_default": ("lift", "stack", "pick_place_can", "door"),
    "libero_object": tuple(f"libero_object/{i}" for i in range(10)),
    "libero_10": ("libero_10/0", "libero_10/1", "libero_10/7"),
}
"""Named task suites: suite name -> task names (in ``TASK_SPECS`` or LIBERO task names).

The LIBERO suites hold the tasks that have scripted experts (``envs.experts.LIBERO_EXPERTS``):
all ten of ``libero_object`` and the three two-object basket tasks of ``libero_10`` (0: alphabet
soup and tomato sauce, 1: cream cheese box and butter, 7: alphabet soup and cream cheese box).
Their horizons are LIBERO's (OFT's) per-suite step limits (``libero_eval.TASK_MAX_STEPS``)."""


def known_suites() -> list[str]:
    """Sorted names of the task suites."""
    return sorted(SUITES)


def task_for_env_args(env_args: dict) -> str:
    """The task name a robomimic ``env_args`` records.

    Our LIBERO files carry ``env_args["libero"]["task"]``; LIBERO's own files (no such key, a
    ``bddl_file_name`` in ``env_kwargs``) are matched to a task by their BDDL file
    (``libero_env.task_for_bddl``, imports LIBERO); robosuite files by ``env_name``.

    Raises:
        ValueError: no known task matches.
    """
    libero = env_args.get("libero") or {}
    if libero.get("task"):
        return str(libero["task"])
    bddl = (env_args.get("env_kwargs") or {}).get("bddl_file_name")
    if bddl:
        from crest_train.envs.libero_env import task_for_bddl

        return task_for_bddl(str(bddl))
    return spec_for_env_name(env_args["env_name"]).name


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
