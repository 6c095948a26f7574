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

from crest_train.algos import register_algo
from crest_train.algos.base import Stage, StageContext, StageResult


@register_algo("residual_rl")
class ResidualRL(Stage):
    """Residual RL stage (PPO, sparse predicate reward, sigma curriculum from CREST resets).

    cfg fields: ``reset_family``, ``reset_sigmas`` (curriculum levels, the family's unit),
    ``buffer_steps``, ``rl_frames`` (env steps, rounded up to whole batches),
    ``rl_frames_per_batch``, ``ppo_epochs``, ``ppo_minibatch``, ``rl_lr``, ``residual_scale``,
    ``curriculum_threshold``. Budget: ``env_steps``, ``expert_labels`` (0), ``grad_steps``,
    ``episodes`` and ``successes`` (finished episodes); info: ``curriculum`` (per-batch trace),
    ``losses`` (per-batch mean PPO loss), ``final_loss``, timings.
    """

    def train(self, ctx: StageContext) -> StageResult:
        """PPO on a residual over ``ctx.policy`` (kept frozen); returns a ``ResidualPolicy``."""
        from crest_train.algos.residual_ppo import train_residual

        return train_residual(self.cfg, ctx)
