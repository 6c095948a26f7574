"""``start``: the ``robot_joint`` injection applied to an official initial state (sigma in rad).

For official-start rollouts (the state right after ``env.reset(seed)``): independent
N(0, sigma^2) on the 7 Panda arm qpos entries, qvel and ctrl untouched. The code is
``robot_joint``'s; the separate name makes rows say ``family=start``.
"""

from __future__ import annotations

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.perturbations.robot_joint import perturb_arm_joints


@PERTURBATIONS.register("start")
def start(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Perturb the arm joints of an initial state in place.

    Args:
        env: at the official initial state to perturb.
        sigma: std of the per-joint noise, radians.
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        The fidelity measurements (``crest_train.states.fidelity.measure_change``), among them
        ``qpos_l2`` (rad) and ``eef_shift`` (m).
    """
    return perturb_arm_joints(env, sigma, rng)
