"""DART from CREST resets (Laskey et al. 2017, with the verified set as the reset source).

From verified train-split states, perturbed by the audit's family at a sigma drawn per episode,
the expert acts with Gaussian noise injected into the executed arm actions while its clean
actions are recorded as labels. The labelled states are aggregated with the demos and the policy
is fine-tuned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.algos import ALGOS
from crest_train.algos.resets import ResetStage
from crest_train.config import AlgoConfig, non_negative


@dataclass
class DartConfig(AlgoConfig):
    """DART's fields: the shared ones plus the injected action noise."""

    name: str = "dart"
    action_noise: float = 0.1
    """Std of the Gaussian noise on the executed arm action dims (action units, in [-1, 1])."""

    def __post_init__(self) -> None:
        super().__post_init__()
        non_negative(self, "action_noise")


@ALGOS.register("dart")
class DART(ResetStage):
    """DART stage.

    cfg fields: ``n_episodes``, ``reset_family``, ``reset_sigmas`` (drawn uniformly per
    episode; unit of the family), ``action_noise`` (std on arm action dims, action units),
    ``buffer_steps``, ``finetune_steps``, ``batch_size``, ``lr``, ``label_budget``.
    """

    name = "dart"
    config = DartConfig

    def rule_params(self, ctx) -> dict:
        """The injected noise's std."""
        return {"action_noise": float(self.cfg.action_noise)}

    @staticmethod
    def step_rule(env, expert, learner, rng, params) -> tuple[np.ndarray, np.ndarray]:
        """The expert's clean label; executed with N(0, action_noise^2) on the arm dims."""
        label = np.asarray(expert.action(env), dtype=np.float64)
        executed = label.copy()
        executed[:-1] += rng.normal(0.0, params["action_noise"], size=label.size - 1)
        return executed, label
