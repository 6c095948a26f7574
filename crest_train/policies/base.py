"""The policy protocol every adapter implements (LeRobot, scripted, zero, remote)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

ObservationBatch = dict[str, np.ndarray]
"""Batched observations: feature name -> float32 array (B, D)."""


@runtime_checkable
class Policy(Protocol):
    """A batched closed-loop controller over B parallel environments.

    ``reset(n)`` starts n fresh episodes (clears action-chunk queues); ``act`` maps a batch of
    observations (B, D) per key to actions (B, 7) in [-1, 1]. Action chunking, normalisation and
    device placement are the adapter's business.
    """

    policy_id: str

    def reset(self, n_envs: int = 1) -> None:
        """Clear per-episode state for ``n_envs`` parallel episodes."""
        ...

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """Actions for a batch of observations, float32 (B, 7)."""
        ...
