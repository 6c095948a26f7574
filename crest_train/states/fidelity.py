"""Perturbation fidelity measurements (CREST Appendix, Table XV "fidelity audit").

Every perturbation family reports what it changed between the verified state it started from
and the state the policy is handed: the arm-qpos displacement, whatever else moved (other qpos,
qvel, actuator ``ctrl``), contact counts before / after, arm joint-limit violations and the
end-effector shift. ``capture`` records the quantities of the env's current state;
``measure_change`` compares two captures (or ``SimState`` snapshots, evaluated on a scratch
``MjData`` so the env is not touched).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.envs.base import SimEnv, SimState

FIDELITY_KEYS = (
    "qpos_l2",
    "other_qpos_l2",
    "qvel_l2",
    "ctrl_l2",
    "contacts_before",
    "contacts_after",
    "joint_limit_violations",
    "joint_limit_margin",
    "eef_shift",
)
"""Keys of ``measure_change``'s result, in report order."""


@dataclass(frozen=True)
class Capture:
    """The fidelity-relevant quantities of one sim state (after ``mj_forward``).

    Attributes:
        qpos: MuJoCo ``qpos``, float64 (nq,), radians / metres.
        qvel: MuJoCo ``qvel``, float64 (nv,), rad/s / m/s.
        ctrl: actuator controls ``ctrl``, float64 (nu,), actuator units (torques for the OSC arm).
        ncon: number of active contacts (``data.ncon``).
        eef: grip-site position, world frame, metres (3,).
    """

    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    ncon: int
    eef: np.ndarray


def _mj(env: SimEnv):
    """Raw ``mujoco.MjModel`` / ``MjData`` of a robosuite-backed env."""
    return env.sim.model._model, env.sim.data._data


def _eef_site_id(env: SimEnv) -> int:
    return int(env.robot.eef_site_id)


def _from_data(env: SimEnv, data) -> Capture:
    """Copy the measured fields out of a ``MjData``."""
    return Capture(
        qpos=np.array(data.qpos, dtype=np.float64),
        qvel=np.array(data.qvel, dtype=np.float64),
        ctrl=np.array(data.ctrl, dtype=np.float64),
        ncon=int(data.ncon),
        eef=np.array(data.site_xpos[_eef_site_id(env)], dtype=np.float64),
    )


def capture(env: SimEnv) -> Capture:
    """Record the env's current state (no ``mj_forward`` here: the env's observation path runs it).

    Args:
        env: a robosuite-backed env whose derived quantities (contacts, site poses) are current,
            i.e. after ``restore`` / ``set_qpos`` / ``step`` / ``observation``.
    """
    _, data = _mj(env)
    return _from_data(env, data)


def capture_state(env: SimEnv, state: SimState) -> Capture:
    """Evaluate a snapshot on a scratch ``MjData`` of the env's model (the env is untouched).

    Args:
        env: an env of the same task whose current model was compiled from ``state.model_xml``.
        state: the snapshot to measure.

    Raises:
        ValueError: the snapshot's task or model XML differs from the env's current model.
    """
    import mujoco

    if state.task != env.task or state.model_xml != env.model_xml():
        raise ValueError("capture_state: snapshot is not of the env's current model")
    model, _ = _mj(env)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state.mujoco, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(model, data)
    return _from_data(env, data)


def _as_capture(env: SimEnv, x: Capture | SimState | None) -> Capture:
    if x is None:
        return capture(env)
    if isinstance(x, Capture):
        return x
    if isinstance(x, SimState):
        return capture_state(env, x)
    raise TypeError(f"expected Capture, SimState or None, got {type(x).__name__}")


def arm_joint_ranges(env: SimEnv) -> np.ndarray:
    """``model.jnt_range`` of the arm joints, in ``arm_qpos_indices`` order, radians (7, 2).

    Unlimited joints get ``(-inf, inf)``.
    """
    model, _ = _mj(env)
    idx = np.asarray(env.arm_qpos_indices)
    ranges = np.empty((idx.size, 2))
    for k, adr in enumerate(idx):
        (jid,) = np.flatnonzero(np.asarray(model.jnt_qposadr) == adr)
        limited = bool(model.jnt_limited[jid])
        ranges[k] = model.jnt_range[jid] if limited else (-np.inf, np.inf)
    return ranges


def measure_change(
    env: SimEnv,
    before: Capture | SimState,
    after: Capture | SimState | None = None,
) -> dict[str, float]:
    """What a perturbation changed between ``before`` and ``after`` (Table XV quantities).

    Args:
        env: the env the states belong to (its arm indices, joint ranges and model are used).
        before: the state the perturbation started from (a ``capture`` or a snapshot).
        after: the perturbed state; ``None`` reads the env's current state.

    Returns:
        ``qpos_l2`` (L2 of the arm-qpos change, rad), ``other_qpos_l2`` (L2 of the change of
        every other qpos entry: gripper fingers, objects, mixed rad / m), ``qvel_l2`` (L2 of
        the full qvel change, rad/s / m/s mixed), ``ctrl_l2`` (L2 of the actuator ``ctrl``
        change, actuator units), ``contacts_before`` / ``contacts_after`` (``data.ncon``),
        ``joint_limit_violations`` (arm joints outside ``model.jnt_range`` after, count),
        ``joint_limit_margin`` (smallest distance of an arm joint to its range bound after,
        rad; negative when violated) and ``eef_shift`` (grip-site displacement, m).
    """
    b, a = _as_capture(env, before), _as_capture(env, after)
    idx = np.asarray(env.arm_qpos_indices)
    other = np.setdiff1d(np.arange(a.qpos.size), idx)
    dq = a.qpos - b.qpos
    ranges = arm_joint_ranges(env)
    q_arm = a.qpos[idx]
    margin = np.minimum(q_arm - ranges[:, 0], ranges[:, 1] - q_arm)
    return {
        "qpos_l2": float(np.linalg.norm(dq[idx])),
        "other_qpos_l2": float(np.linalg.norm(dq[other])),
        "qvel_l2": float(np.linalg.norm(a.qvel - b.qvel)),
        "ctrl_l2": float(np.linalg.norm(a.ctrl - b.ctrl)),
        "contacts_before": int(b.ncon),
        "contacts_after": int(a.ncon),
        "joint_limit_violations": int(np.count_nonzero(margin < 0.0)),
        "joint_limit_margin": float(np.min(margin)),
        "eef_shift": float(np.linalg.norm(a.eef - b.eef)),
    }


def no_change(env: SimEnv) -> dict[str, float]:
    """``measure_change`` of the current state against itself (an unperturbed row's values)."""
    c = capture(env)
    return measure_change(env, c, c)
