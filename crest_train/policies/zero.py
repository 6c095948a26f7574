"""``ZeroPolicy``: all-zero actions, the zero-action sanity baseline."""

from __future__ import annotations

import numpy as np

from crest_train.policies.base import ObservationBatch


class ZeroPolicy:
    """Returns zeros (B, action_dim): no arm motion, gripper command 0 (neither open nor close).

    Args:
        action_dim: Width of the action vector.
    """

    policy_id = "zero"

    def __init__(self, action_dim: int = 7):
        self.action_dim = action_dim
        self.n_envs = 1

    def reset(self, n_envs: int = 1) -> None:
        """Nothing to clear; records ``n_envs``."""
        self.n_envs = n_envs

    def reset_envs(self, env_ids) -> None:
        """Nothing to clear (stateless)."""

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """Zeros, float32 (B, action_dim), B read off the first observation array."""
        batch = len(next(iter(obs.values()))) if obs else self.n_envs
        return np.zeros((batch, self.action_dim), dtype=np.float32)

    def needs_images(self) -> np.ndarray:
        """It reads no observation: bool (B,) all False (the rollout renders nothing)."""
        return np.zeros(self.n_envs, dtype=bool)
