"""Filtered BC: the task predicate as the recovery reward (success-filtered self-imitation).

The policy itself rolls out from perturbed CREST resets; episodes whose predicate fires
(reward 1, sparse) are added to the training data with the policy's own actions as labels,
failures (reward 0) are dropped; then the policy is fine-tuned on demos + kept episodes. No
expert is queried, so it works for any LeRobot policy and any demo file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.algos import ALGOS
from crest_train.algos.resets import ResetStage
from crest_train.config import AlgoConfig, non_negative


@dataclass
class FilteredBCConfig(AlgoConfig):
    """Filtered BC's fields: the shared ones plus the exploration noise."""

    name: str = "filtered_bc"
    action_noise: float = 0.1
    """Std of the exploration noise on the policy's executed arm action dims (action units)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        non_negative(self, "action_noise")


@ALGOS.register("filtered_bc")
class FilteredBC(ResetStage):
    """Filtered-BC stage. cfg fields as DART's (``action_noise`` explores around the policy)."""

    name = "filtered_bc"
    config = FilteredBCConfig

    expert_labels = False
    policy_acts = True

    def rule_params(self, ctx) -> dict:
        """The exploration noise's std."""
        return {"action_noise": float(self.cfg.action_noise)}

    @staticmethod
    def step_rule(env, expert, learner, rng, params) -> tuple[np.ndarray, np.ndarray]:
        """The policy's action (+ exploration noise on the arm dims), recorded as executed."""
        executed = np.asarray(learner, np.float64).copy()
        if params["action_noise"]:
            executed[:-1] += rng.normal(0.0, params["action_noise"], size=executed.size - 1)
        executed = np.clip(executed, -1.0, 1.0)
        return executed, executed

    def keep(self, success: bool) -> bool:
        """Only episodes whose predicate fired (reward 1)."""
        return success
