"""DAgger from CREST resets (Ross et al. 2011), one round per stage.

In round i (stage i) the executed action is the expert's with probability
beta_i = ``beta`` * ``beta_decay`` ** (i - 1), else the learner's; the expert labels every
visited state. Each round's data are aggregated with the demos and with every earlier round of
the run, and the policy is retrained (fine-tuned) on the aggregate, then audited.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.algos import ALGOS
from crest_train.algos.resets import ResetStage
from crest_train.config import AlgoConfig, check


def beta_schedule(beta: float, decay: float):
    """The mixing schedule as a callable: round i (1-based) -> beta * decay ** (i - 1)."""
    return lambda i: float(beta * decay ** (i - 1))


@dataclass
class DaggerConfig(AlgoConfig):
    """DAgger's fields: the shared ones plus the expert-mixing schedule."""

    name: str = "dagger"
    beta: float = 1.0
    """Probability that the expert's action is executed in round 1."""
    beta_decay: float = 0.5
    """beta of round i is ``beta * beta_decay ** (i - 1)``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check(0 <= self.beta <= 1, "algo.beta", f"is a probability, got {self.beta}")
        check(
            0 <= self.beta_decay <= 1,
            "algo.beta_decay",
            f"must be in [0, 1], got {self.beta_decay}",
        )


@ALGOS.register("dagger")
class DAgger(ResetStage):
    """DAgger stage. cfg fields as DART's plus ``beta`` and ``beta_decay``."""

    name = "dagger"
    config = DaggerConfig

    aggregate_rounds = True
    policy_acts = True

    def __init__(self, cfg, schedule=None):
        super().__init__(cfg)
        self.schedule = schedule or beta_schedule(cfg.beta, cfg.beta_decay)

    def rule_params(self, ctx) -> dict:
        """The round's beta."""
        return {"beta": self.schedule(max(1, ctx.round))}

    @staticmethod
    def step_rule(env, expert, learner, rng, params) -> tuple[np.ndarray, np.ndarray]:
        """Label = expert; executed = expert with probability beta, else the learner.

        The learner acted on the batch of the pool's envs (state keys float32 (B, D), camera
        images uint8 (B, H, W, 3), the images the stage's envs rendered).
        """
        label = np.asarray(expert.action(env), dtype=np.float64)
        use_expert = rng.random() < params["beta"]
        return (label if use_expert else np.asarray(learner, np.float64)), label
