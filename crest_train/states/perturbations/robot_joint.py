"""``robot_joint``: independent N(0, sigma^2) on the 7 Panda arm qpos entries (sigma in rad).

qvel and ctrl are untouched; ``mj_forward`` runs and the observation is refreshed, so the policy
sees the perturbed state (CREST eq. 3, the paper's primary family). ``perturb_arm_joints`` is
shared with the ``start`` family.
"""

from __future__ import annotations

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.fidelity import capture, measure_change
from crest_train.states.perturbations import PERTURBATIONS


def perturb_arm_joints(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Add ``sigma * z``, ``z ~ N(0, I_7)``, to the arm qpos in place (direct injection).

    ``z`` is drawn before ``sigma`` is used, so one seed gives the same direction at every
    sigma. ``sigma == 0`` leaves the state bitwise untouched.

    Args:
        env: at the state to perturb.
        sigma: std of the per-joint noise, radians.
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        ``measure_change`` of the injection (``qpos_l2`` = ||sigma z||, rad; ``eef_shift``, m;
        qvel / ctrl / other-qpos changes, which are zero by construction; contacts; joint
        limits).
    """
    idx = np.asarray(env.arm_qpos_indices)
    z = rng.standard_normal(idx.size)
    before = capture(env)
    if sigma != 0.0:
        q = env.qpos()
        q[idx] += sigma * z
        env.set_qpos(q)
    return measure_change(env, before)


@PERTURBATIONS.register("robot_joint")
def robot_joint(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Perturb arm joints of a verified mid-task state in place.

    Args:
        env: at the state to perturb.
        sigma: std of the per-joint noise, radians.
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        The fidelity measurements (``crest_train.states.fidelity.measure_change``), among them
        ``qpos_l2`` (L2 of the arm-qpos change, rad) and ``eef_shift`` (end-effector
        displacement, m).
    """
    return perturb_arm_joints(env, sigma, rng)
