"""Direct-injection state constructions for CREST step 1, against prefix replay.

CREST's default candidate (``candidates.build_candidates``) replays demo d's first
k = floor(tau * T) actions from the demo's exact initial snapshot. *Direct injection* instead
writes the recorded flattened state ``demo.states[k]`` (time, qpos, qvel) into the simulator,
robomimic-style. In robosuite 1.4 the flattened state misses state that the next control step
reads:

- the OSC controller: its goal (``goal_pos`` is rewritten by every action, ``goal_ori`` only by
  actions with a non-zero rotation), its nullspace target ``initial_joint`` (the arm's joint
  configuration at the episode's reset, init noise included) and, right after a reset, its
  cached kinematics (``new_update`` is False: the first substep reads Jacobians and the
  end-effector pose cached at the reset pose);
- the gripper's integrated command ``robot.gripper.current_action`` (every substep adds
  +-0.01 * sign(action), clipped to [-1, 1]);
- model placements written into the compiled model at reset (Door places the door through
  ``model.body_pos`` / ``body_quat``; the XML keeps the default pose);
- MuJoCo's ``qacc_warmstart`` (the constraint solver's warm start: the last substep's
  accelerations).

Constructions (``CONSTRUCTIONS``), each ``(env, demo, k) -> SimState``:

- ``replay``: the default (prefix replay; ``build_candidates_by`` delegates to
  ``build_candidates`` unchanged).
- ``robomimic_injection``: robomimic's ``EnvRobosuite.reset_to({"model", "states"})`` verbatim
  (``reset_from_xml_string(edit_model_xml(xml))``, ``sim.reset()``, set the flat state,
  ``forward``), in a fresh env's gripper state (``current_action`` 0; robomimic itself keeps the
  previous episode's value).
- ``injection``: this package's robomimic-style ``RobosuiteEnv.reset_to_flat(states[k],
  model_file)`` on a model freshly compiled from ``model_file``. ``reset_to_flat`` already
  refreshes the controller's kinematics, resets its goal to the current pose and sets the
  gripper command from the finger opening.
- ``repaired_injection``: ``injection`` plus the missing state reconstructed from the demo's
  recorded states and actions (no physics is replayed): the model placement (from the demo's
  init snapshot: it is in no recorded state), the nullspace target (arm qpos of
  ``states[0]``), the OSC goal (``set_goal`` of the last actions, evaluated at the recorded
  states they were applied in), the gripper's integrated command (robosuite's own
  ``format_action`` over ``actions[:k]``, once per substep), fresh kinematics (at k = 0 the
  stale cache a reset leaves) and the env's step counters. The warm start stays zero: it is
  the previous substep's accelerations, which only physics gives. Measured: the repaired
  state's trajectory is bitwise the replayed state's with ``qacc_warmstart`` zeroed, and
  within 3.2e-5 of true replay after 20 steps (``experiments/injection_validity.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from crest_train.envs.base import SimEnv, SimState
from crest_train.states.candidates import Candidate, build_candidates
from crest_train.states.demo import Demo
from crest_train.states.replay import start_demo

REPAIRS = ("placement", "nullspace", "goal", "gripper")
"""What ``inject_repaired`` reconstructs on top of stock injection (all by default)."""

CLOSENESS_STEPS = (1, 20)
"""Control steps after which ``closeness`` compares qpos."""


# ---------------------------------------------------------------------------- constructions
def replay_prefix(env: SimEnv, demo: Demo, k: int) -> SimState:
    """The default construction for one state: replay ``actions[:k]`` from the demo's start."""
    start_demo(env, demo)
    for action in demo.actions[:k]:
        env.step(action)
    return env.snapshot()


def _require_robosuite(env: SimEnv) -> None:
    if not hasattr(env, "env") or not hasattr(env, "robot"):
        raise TypeError(f"direct injection needs a robosuite-backed env, got {type(env).__name__}")


def _compile(env, model_xml: str) -> None:
    """Compile ``model_xml`` afresh, as robomimic's ``reset_to`` does on every call.

    ``reset_to_flat`` skips the compile when the XML equals the current one and then keeps
    whatever ``model.body_pos`` an earlier reset or restore wrote (Door's XML is the same for
    every seed, so the door would sit wherever the env last put it): compiling here makes the
    stock constructions independent of the env's history.
    """
    env.env.reset_from_xml_string(env.env.edit_model_xml(model_xml))
    # The compiled model now comes from model_xml: reset_to_flat(flat, model_xml) soft-resets it.
    env._xml_source = model_xml


def inject_robomimic(env: SimEnv, demo: Demo, k: int) -> SimState:
    """Verbatim robomimic ``EnvRobosuite.reset_to({"model": ..., "states": states[k]})``.

    The controller is rebuilt at the robot's noise-free ``init_qpos`` and keeps the kinematics
    and goal cached there (robomimic refreshes nothing); the gripper command is a fresh env's
    (zero: the fingers relax to half-open).
    """
    _require_robosuite(env)
    _compile(env, demo.model_file)
    sim = env.env.sim
    sim.reset()
    sim.set_state_from_flattened(np.asarray(demo.states[k], dtype=np.float64))
    sim.forward()
    gripper = env.robot.gripper
    gripper.current_action = np.zeros(gripper.dof)
    return env.snapshot()


def inject_stock(env: SimEnv, demo: Demo, k: int) -> SimState:
    """``reset_to_flat(states[k], model_file)`` on a freshly compiled model, then snapshot."""
    _require_robosuite(env)
    _compile(env, demo.model_file)
    env.reset_to_flat(demo.states[k], demo.model_file)
    return env.snapshot()


def inject_repaired(
    env: SimEnv, demo: Demo, k: int, repairs: Collection[str] = REPAIRS
) -> SimState:
    """Stock injection plus the controller / model state reconstructed from the demo's records.

    Args:
        env: a ``RobosuiteEnv`` of the demo's task.
        demo: the demo; ``states[: k + 1]`` and ``actions[:k]`` are read, and for the model
            placement ``init_snapshot`` (no recorded state holds it: foreign robomimic files,
            which carry no snapshot, keep the XML's placement and Door fails as stock).
        k: number of demo actions before the state (0 <= k < T).
        repairs: subset of ``REPAIRS`` to apply (ablations); unknown names raise ValueError.
    """
    unknown = set(repairs) - set(REPAIRS)
    if unknown:
        raise ValueError(f"unknown repairs {sorted(unknown)}; known: {', '.join(REPAIRS)}")
    inject_stock(env, demo, k)
    sim, robot = env.sim, env.robot
    ctrl = robot.controller
    states = np.asarray(demo.states, dtype=np.float64)
    if "placement" in repairs and demo.init_snapshot is not None:
        _restore_placement(env, demo.init_snapshot)
    if "nullspace" in repairs:
        # The controller is built at reset, after the arm's init noise: target = states[0]'s arm.
        _set_flat(sim, states[0])
        ctrl.update(force=True)
        ctrl.initial_joint = np.array(ctrl.joint_pos)
        ctrl.initial_ee_pos = np.array(ctrl.ee_pos)
        ctrl.initial_ee_ori_mat = np.array(ctrl.ee_ori_mat)
    goal = _reconstruct_goal(env, demo, k) if "goal" in repairs else None
    if "gripper" in repairs:
        robot.gripper.current_action = _integrate_gripper(env, demo.actions[:k])
    if k == 0:
        _reset_kinematics_cache(env, states[0])
        _set_flat(sim, states[0])
    else:
        # Fresh kinematics at state k, re-read on the next set_goal as after a control step.
        _set_flat(sim, states[k])
        ctrl.update(force=True)
        ctrl.new_update = True
    if goal is not None:
        ctrl.goal_pos, ctrl.goal_ori = goal
    rs = env.env  # step counters (no effect on the dynamics; kept for snapshot parity)
    rs.timestep, rs.cur_time, rs.done = k, 0.0, False
    for _ in range(k):  # the float sum robosuite accumulates, step by step
        rs.cur_time += rs.control_timestep
    env.observation()
    return env.snapshot()


def _reset_kinematics_cache(env, flat0: np.ndarray) -> None:
    """The kinematics a fresh reset leaves cached (``new_update`` False until the first step).

    robosuite builds the controller right after writing the arm's (noisy) init qpos into a
    freshly compiled sim, before the fingers and objects are placed: the cache is the forward
    kinematics of the model's ``qpos0`` with the arm at ``states[0]``, at rest. The first
    substep of the episode uses it (for the Jacobians and mass matrix, the fingers' position
    matters).
    """
    sim, ctrl = env.sim, env.robot.controller
    model = sim.model
    qpos = np.array(model.qpos0, dtype=np.float64)
    arm = np.asarray(ctrl.qpos_index)
    qpos[arm] = flat0[1 : 1 + model.nq][arm]
    _set_flat(sim, np.concatenate([[0.0], qpos, np.zeros(model.nv)]))
    ctrl.update(force=True)  # leaves new_update False, as after the controller's __init__


def _set_flat(sim, flat: np.ndarray) -> None:
    sim.set_state_from_flattened(flat)
    sim.forward()


def _restore_placement(env, init: SimState) -> None:
    """Write the demo's reset-time model body poses (Door's door, PickPlace's bins)."""
    model = env.sim.model
    for attr in ("body_pos", "body_quat"):
        value = init.extras.get(f"model.{attr}")
        target = getattr(model, attr)
        if value is not None and np.shape(value) == target.shape:
            target[:] = value


def _goal_at(ctrl, sim, flat: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The OSC goal ``set_goal(action)`` produces at the recorded state ``flat``."""
    _set_flat(sim, flat)
    ctrl.update(force=True)
    ctrl.set_goal(np.asarray(action[: ctrl.control_dim], dtype=np.float64))
    return np.array(ctrl.goal_pos), np.array(ctrl.goal_ori)


def _reconstruct_goal(env, demo: Demo, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The OSC goal after ``actions[:k]``.

    The position comes from action k-1 (every ``set_goal`` rewrites it), the orientation from
    the last action with a non-zero rotation (robosuite keeps ``goal_ori`` when it is 0), each
    evaluated at the recorded state the action was applied in.
    """
    sim, ctrl = env.sim, env.robot.controller
    states = np.asarray(demo.states, dtype=np.float64)
    # At reset the goal is the reset pose (states[0]'s end effector).
    _set_flat(sim, states[0])
    ctrl.update(force=True)
    goal_pos, goal_ori = np.array(ctrl.ee_pos), np.array(ctrl.ee_ori_mat)
    if k == 0:
        return goal_pos, goal_ori
    goal_pos, ori = _goal_at(ctrl, sim, states[k - 1], demo.actions[k - 1])
    for j in range(k - 1, -1, -1):
        scaled = ctrl.scale_action(np.asarray(demo.actions[j][: ctrl.control_dim], float))
        if any(not math.isclose(x, 0.0) for x in scaled[3:6]):
            goal_ori = ori if j == k - 1 else _goal_at(ctrl, sim, states[j], demo.actions[j])[1]
            break
    return goal_pos, goal_ori


def _integrate_gripper(env, actions: np.ndarray) -> np.ndarray:
    """The gripper's integrated command after ``actions``.

    robosuite's own ``format_action`` (the +-speed * sign(a) step, clipped to [-1, 1]) once per
    substep, from a fresh gripper's zero.
    """
    robot = env.robot
    gripper, dim = robot.gripper, robot.controller.control_dim
    n_sub = int(round(env.env.control_timestep / env.env.model_timestep))
    gripper.current_action = np.zeros(gripper.dof)
    for action in actions:
        g = np.asarray(action[dim:], dtype=np.float64)
        for _ in range(n_sub):
            gripper.format_action(g)
    return np.array(gripper.current_action)


Construction = Callable[[SimEnv, Demo, int], SimState]

CONSTRUCTIONS: dict[str, Construction] = {
    "replay": replay_prefix,
    "injection": inject_stock,
    "robomimic_injection": inject_robomimic,
    "repaired_injection": inject_repaired,
}
"""Construction name -> ``(env, demo, k) -> SimState``."""


def get_construction(name: str) -> Construction:
    """The construction registered as ``name``.

    Raises:
        ValueError: unknown name (the message lists the known ones).
    """
    if name not in CONSTRUCTIONS:
        raise ValueError(
            f"unknown construction {name!r}; known: {', '.join(sorted(CONSTRUCTIONS))}"
        )
    return CONSTRUCTIONS[name]


def repaired_without(missing: str) -> Construction:
    """Ablation: ``inject_repaired`` with one of ``REPAIRS`` left out.

    Raises:
        ValueError: ``missing`` is not in ``REPAIRS``.
    """
    if missing not in REPAIRS:
        raise ValueError(f"unknown repair {missing!r}; known: {', '.join(REPAIRS)}")
    kept = tuple(r for r in REPAIRS if r != missing)

    def build(env: SimEnv, demo: Demo, k: int) -> SimState:
        return inject_repaired(env, demo, k, repairs=kept)

    build.__name__ = f"inject_repaired_without_{missing}"
    return build


def build_candidates_with(
    env: SimEnv,
    demos: Sequence[Demo],
    phases: Sequence[float],
    build: Construction,
    progress: bool = True,
    desc: str = "injection",
) -> list[Candidate]:
    """Candidates whose states ``build(env, demo, k)`` constructs, one (demo, phase) at a time.

    Ids, ``k`` and ``remaining`` are the replay candidates' (``build_candidates``), so
    constructions can be matched state by state.
    """
    out = []
    for demo in tqdm(demos, desc=desc, leave=False, disable=not progress):
        for phase in sorted(phases):
            k = math.floor(phase * demo.length)
            sid = f"{env.task}/{demo.name}/tau{phase:g}"
            state = build(env, demo, k)
            out.append(Candidate(sid, env.task, demo.name, phase, k, demo.length - k, state))
    return out


def build_candidates_by(
    env: SimEnv,
    demos: Sequence[Demo],
    phases: Sequence[float],
    construction: str = "replay",
    progress: bool = True,
) -> list[Candidate]:
    """``build_candidates`` with the states built by the construction named ``construction``.

    ``replay`` is ``build_candidates`` itself (incremental prefix replay, same objects, same
    order); the others go through ``build_candidates_with``.

    Raises:
        ValueError: unknown construction (the message lists the known ones).
    """
    build = get_construction(construction)
    if construction == "replay":
        return build_candidates(env, demos, phases, progress=progress)
    return build_candidates_with(env, demos, phases, build, progress, desc=construction)


# ---------------------------------------------------------------------------- closeness
@dataclass(frozen=True)
class Closeness:
    """How far a constructed state is from the replayed one, state by state.

    Attributes:
        state_id: the candidate.
        qpos0, qvel0: max-abs difference of qpos / qvel at the state itself.
        after: control steps -> max-abs qpos difference after that many demo actions
            (after ``steps_run`` when the demo ends first).
        cold_after: the same against the replayed state with MuJoCo's ``qacc_warmstart``
            zeroed (the one thing no injection can rebuild without physics).
        steps_run: demo actions actually applied (min(max(steps), remaining)).
    """

    state_id: str
    qpos0: float
    qvel0: float
    after: dict[int, float]
    cold_after: dict[int, float]
    steps_run: int


def _trajectory(
    env: SimEnv, state: SimState, actions: np.ndarray, cold: bool = False
) -> list[np.ndarray]:
    """(qpos, qvel) at ``state`` and after each of ``actions``."""
    env.restore(state)
    if cold:
        env.sim.data.qacc_warmstart[:] = 0.0
    out = [np.concatenate([env.qpos(), env.sim.data.qvel])]
    for action in actions:
        env.step(action)
        out.append(np.concatenate([env.qpos(), env.sim.data.qvel]))
    return out


def closeness(
    env: SimEnv,
    cand: Candidate,
    ref: Candidate,
    demo: Demo,
    steps: Sequence[int] = CLOSENESS_STEPS,
) -> Closeness:
    """Roll the demo's actions from ``cand`` and from the replayed ``ref`` and compare qpos."""
    if cand.state_id != ref.state_id:
        raise ValueError(f"comparing different states: {cand.state_id} vs {ref.state_id}")
    n = min(max(steps), cand.remaining)
    actions = demo.actions[cand.k : cand.k + n]
    a = _trajectory(env, cand.state, actions)
    b = _trajectory(env, ref.state, actions)
    c = _trajectory(env, ref.state, actions, cold=True)
    nq = env.qpos().size

    def diff(x: list[np.ndarray], s: int) -> float:
        return float(np.max(np.abs(a[min(s, n)][:nq] - x[min(s, n)][:nq])))

    return Closeness(
        cand.state_id,
        float(np.max(np.abs(a[0][:nq] - b[0][:nq]))),
        float(np.max(np.abs(a[0][nq:] - b[0][nq:]))),
        {s: diff(b, s) for s in steps},
        {s: diff(c, s) for s in steps},
        n,
    )
