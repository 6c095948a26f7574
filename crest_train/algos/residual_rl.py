"""Residual RL from CREST resets: PPO (torchrl) on a small residual over the frozen policy.

The frozen base policy gives the base action; a small Gaussian MLP adds a residual, executed as
``clip(base + residual_scale * residual, -1, 1)``. Episodes start at verified train-split states
(cycled in order) perturbed by ``reset_family`` at the curriculum's current sigma; the reward is
the task predicate, sparse (1 on the step it fires). A torchrl ``Collector`` gathers batches,
GAE and ``ClipPPOLoss`` update the residual (its mean starts at exactly zero, i.e. at the frozen
policy) and a value net. The sigma curriculum starts at the smallest of ``reset_sigmas`` and
moves to the next when a batch's finished episodes at the current level succeed at a rate of at
least ``curriculum_threshold``. The result is a ``ResidualPolicy``; no expert labels are used.
The torchrl parts live in :mod:`crest_train.algos.residual_ppo` (imported when training).
"""

from __future__ import annotations

from dataclasses import dataclass

from crest_train.algos import ALGOS
from crest_train.algos.base import Stage, StageContext, StageResult
from crest_train.config import AlgoConfig, check


@dataclass
class ResidualRLConfig(AlgoConfig):
    """Residual RL's fields: the shared ones plus PPO's and the curriculum's."""

    name: str = "residual_rl"
    rl_frames: int = 4000
    """Env steps (frames) PPO collects in the stage (rounded up to whole batches)."""
    rl_frames_per_batch: int = 400
    """Frames per collected batch (one GAE + PPO update and curriculum check)."""
    ppo_epochs: int = 4
    """Passes of minibatch PPO updates over each collected batch."""
    ppo_minibatch: int = 100
    """Frames per PPO minibatch (one optimizer step each)."""
    rl_lr: float = 3e-4
    """Adam learning rate of the residual actor and its value net."""
    residual_scale: float = 0.2
    """Executed action = clip(base + residual_scale * residual, -1, 1)."""
    curriculum_threshold: float = 0.8
    """Success rate of a batch's episodes at the current sigma that moves the curriculum to
    the next larger of ``reset_sigmas``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("rl_frames", "rl_frames_per_batch", "ppo_epochs", "ppo_minibatch"):
            value = getattr(self, name)
            check(value >= 1, f"algo.{name}", f"must be >= 1, got {value}")
        check(self.rl_lr > 0, "algo.rl_lr", f"must be > 0, got {self.rl_lr}")
        check(
            self.residual_scale > 0,
            "algo.residual_scale",
            f"must be > 0, got {self.residual_scale}",
        )
        check(
            0 <= self.curriculum_threshold <= 1,
            "algo.curriculum_threshold",
            f"must be in [0, 1], got {self.curriculum_threshold}",
        )


@ALGOS.register("residual_rl")
class ResidualRL(Stage):
    """Residual RL stage (PPO, sparse predicate reward, sigma curriculum from CREST resets).

    cfg fields: ``reset_family``, ``reset_sigmas`` (curriculum levels, the family's unit),
    ``buffer_steps``, ``rl_frames`` (env steps, rounded up to whole batches),
    ``rl_frames_per_batch``, ``ppo_epochs``, ``ppo_minibatch``, ``rl_lr``, ``residual_scale``,
    ``curriculum_threshold``. Budget: ``env_steps``, ``expert_labels`` (0), ``grad_steps``,
    ``episodes`` and ``successes`` (finished episodes); info: ``curriculum`` (per-batch trace),
    ``losses`` (per-batch mean PPO loss), ``final_loss``, timings.
    """

    name = "residual_rl"
    config = ResidualRLConfig

    def train(self, ctx: StageContext) -> StageResult:
        """PPO on a residual over ``ctx.policy`` (kept frozen); returns a ``ResidualPolicy``."""
        from crest_train.algos.residual_ppo import train_residual

        return train_residual(self.cfg, ctx)
