"""``controller_realized``: drive the arm towards q* = q + sigma z through the OSC controller.

The physically realized counterpart of ``robot_joint`` (CREST Appendix, fidelity audit c):
``z ~ N(0, I_7)`` is drawn first (same seed, same direction at every sigma; sigma in rad), the
grip-site pose at q* is read (qpos set temporarily, forward, read, exact restore), then
``HANDOFF_STEPS`` OSC_POSE delta actions servo the grip site to that pose with the gripper
command held (0: the integrated finger command does not move). qvel, ctrl and the controller's
goals are therefore consistent at hand-off. The arm's nullspace is left to the controller, so the
realized configuration matches q* in task space, not exactly in joint space (``residual_l2``).
This consumes ``HANDOFF_STEPS`` env steps before the policy acts.
"""

from __future__ import annotations

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.fidelity import capture, measure_change
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.tasks.control import servo

HANDOFF_STEPS = 10
"""K: OSC delta steps spent realizing the target (the paper's K = 10)."""
POS_GAIN = 20.0
"""Action per metre of grip-site position error (1.0 action = 0.05 m: one step's full error)."""
ROT_GAIN = 2.0
"""Action per radian of grip-site orientation error (1.0 action = 0.5 rad)."""
GRIP_HOLD = 0.0
"""Gripper action while realizing: 0 keeps robosuite's integrated finger command."""


def target_pose(env: SimEnv, q_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grip-site pose at the arm configuration ``q_target``; the env state is restored exactly.

    Args:
        env: the env, at any state.
        q_target: arm joint positions, radians (7,), in ``arm_qpos_indices`` order.

    Returns:
        Position (3,), metres, and rotation matrix (3, 3), world frame.
    """
    state = env.snapshot()
    try:
        env.sim.data.qpos[np.asarray(env.arm_qpos_indices)] = q_target
        env.sim.forward()
        return env.eef_pos(), env.eef_mat()
    finally:
        env.restore(state)


@PERTURBATIONS.register("controller_realized")
def controller_realized(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Realize an arm-joint perturbation through ``HANDOFF_STEPS`` OSC steps, in place.

    Args:
        env: at the state to perturb (a ``RobosuiteEnv``: ``eef_mat`` and ``snapshot`` used).
        sigma: std of the per-joint target offset, radians.
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        ``target_l2`` (||sigma z||, rad), ``residual_l2`` (L2 of realized arm qpos minus q*,
        rad), ``target_eef_shift`` (grip-site distance start -> pose at q*, m),
        ``eef_residual`` (grip-site distance to the pose at q* at hand-off, m),
        ``handoff_steps`` (K) and the fidelity measurements (``measure_change`` of start vs
        hand-off: ``qpos_l2`` is the realized arm displacement, rad; ``eef_shift``, m).
    """
    idx = np.asarray(env.arm_qpos_indices)
    z = rng.standard_normal(idx.size)
    before = capture(env)
    q_target = before.qpos[idx] + sigma * z
    pos, mat = target_pose(env, q_target)
    for _ in range(HANDOFF_STEPS):
        env.step(servo(env, pos, mat, GRIP_HOLD, POS_GAIN, ROT_GAIN))
    return {
        "target_l2": float(np.linalg.norm(sigma * z)),
        "residual_l2": float(np.linalg.norm(env.qpos()[idx] - q_target)),
        "target_eef_shift": float(np.linalg.norm(pos - before.eef)),
        "eef_residual": float(np.linalg.norm(env.eef_pos() - pos)),
        "handoff_steps": HANDOFF_STEPS,
        **measure_change(env, before),
    }
