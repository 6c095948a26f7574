"""``robot_joint``: independent N(0, sigma^2) on the 7 Panda arm qpos entries (sigma in rad).

qvel and ctrl are untouched; ``mj_forward`` runs and the observation is refreshed, so the policy
sees the perturbed state (CREST eq. 3, the paper's primary family).
"""

from __future__ import annotations

import numpy as np

from crest_train.audit.perturbations import register_perturbation
from crest_train.envs.base import SimEnv


@register_perturbation("robot_joint")
def robot_joint(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Perturb arm joints in place.

    Args:
        env: at the state to perturb.
        sigma: std of the per-joint noise, radians.
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        ``qpos_l2`` (L2 of the arm-qpos change, rad) and ``eef_shift`` (end-effector
        displacement, m).
    """
    idx = np.asarray(env.arm_qpos_indices)
    z = rng.standard_normal(idx.size)
    if sigma == 0.0:
        return {"qpos_l2": 0.0, "eef_shift": 0.0}
    eef0 = env.eef_pos().copy()
    q = env.qpos()
    q[idx] += sigma * z
    env.set_qpos(q)
    return {
        "qpos_l2": float(np.linalg.norm(sigma * z)),
        "eef_shift": float(np.linalg.norm(env.eef_pos() - eef0)),
    }
