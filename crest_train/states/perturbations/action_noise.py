"""``action_noise``: one expert step with N(0, sigma^2) on the 6 arm action dims (action units).

The task's scripted expert (``make_expert(env.task)``, reset to take over here) proposes the
action for the current state; ``sigma * z`` (``z ~ N(0, I_6)`` drawn first, so one seed gives
the same direction at every sigma) is added to the OSC_POSE delta dims (1.0 = 0.05 m / 0.5 rad
of goal offset), the result clipped to [-1, 1] and executed with ``env.step``. The gripper dim
is the expert's. This consumes one env step before the policy acts (CREST Appendix, fidelity
audit c: the calibrated single-step controller-action perturbation).
"""

from __future__ import annotations

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.fidelity import capture, measure_change
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.tasks import make_expert

ARM_DIMS = 6
"""Action dims perturbed: the OSC_POSE delta (dx, dy, dz, droll, dpitch, dyaw)."""
HANDOFF_STEPS = 1


@PERTURBATIONS.register("action_noise")
def action_noise(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Execute one noisy expert action in place.

    Args:
        env: at the state to perturb.
        sigma: std of the per-dim noise on the 6 arm action dims, action units ([-1, 1] scale).
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        ``action_noise_l2`` (L2 of the executed minus the expert's arm action, after clipping,
        action units), ``handoff_steps`` (1) and the fidelity measurements (``measure_change``
        of start vs after the step; ``qpos_l2`` in rad, ``eef_shift`` in m).
    """
    z = rng.standard_normal(ARM_DIMS)
    before = capture(env)
    expert = make_expert(env.task)
    expert.reset()
    clean = np.asarray(expert.action(env), dtype=np.float64)
    action = clean.copy()
    action[:ARM_DIMS] = np.clip(clean[:ARM_DIMS] + sigma * z, -1.0, 1.0)
    env.step(action)
    return {
        "action_noise_l2": float(np.linalg.norm(action[:ARM_DIMS] - clean[:ARM_DIMS])),
        "handoff_steps": HANDOFF_STEPS,
        **measure_change(env, before),
    }
