"""DART from CREST resets (Laskey et al. 2017, with the verified set as the reset source).

From verified train-split states, perturbed by the audit's family at a sigma drawn per episode,
the expert acts with Gaussian noise injected into the executed arm actions while its clean
actions are recorded as labels. The labelled states are aggregated with the demos and the policy
is fine-tuned.
"""

from __future__ import annotations

import numpy as np

from crest_train.algos import register_algo
from crest_train.algos.resets import ResetStage


@register_algo("dart")
class DART(ResetStage):
    """DART stage.

    cfg fields: ``n_episodes``, ``reset_family``, ``reset_sigmas`` (drawn uniformly per
    episode; unit of the family), ``action_noise`` (std on arm action dims, action units),
    ``buffer_steps``, ``finetune_steps``, ``batch_size``, ``lr``, ``label_budget``.
    """

    def step_action(self, ctx, env, obs, rng) -> tuple[np.ndarray, np.ndarray]:
        """The expert's clean label; executed with N(0, action_noise^2) on the arm dims."""
        label = np.asarray(ctx.expert.action(env), dtype=np.float64)
        executed = label.copy()
        executed[:-1] += rng.normal(0.0, self.cfg.action_noise, size=label.size - 1)
        return executed, label
