"""The scripted expert as a (privileged) policy: it reads the simulator, not the observation.

Used as the closed-loop-expert control of an audit and in tests. It is bound to the env list the
rollout loop steps, so ``act`` row i labels ``envs[i]``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.policies.base import ObservationBatch


class ScriptedPolicy:
    """``act`` returns ``expert.action(envs[i])`` for each row i of the batch.

    Args:
        make_expert: Zero-argument factory of an expert (``reset()``, ``action(env) -> (7,)``).
        envs: The envs the rollout loop steps, in batch-row order.
        policy_id: Recorded in rows (``scripted`` unless told otherwise).
    """

    def __init__(
        self,
        make_expert: Callable[[], object],
        envs: Sequence[SimEnv],
        policy_id: str = "scripted",
    ):
        self.envs = envs
        self._make_expert = make_expert
        self.experts = [make_expert() for _ in envs]
        self.policy_id = policy_id
        self.n_envs = len(envs)

    def reset(self, n_envs: int = 1) -> None:
        """Fresh expert state for every env (``n_envs`` of them act in the next batch)."""
        self.n_envs = n_envs
        for e in self.experts:
            e.reset()

    def reset_envs(self, env_ids) -> None:
        """Fresh expert state for some envs only."""
        for i in np.asarray(env_ids, dtype=int).reshape(-1):
            self.experts[i].reset()

    def needs_images(self) -> np.ndarray:
        """The expert reads the envs' states, never images: bool (B,) all False."""
        return np.zeros(self.n_envs, dtype=bool)

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """(B, 7) expert actions; B must not exceed the number of bound envs."""
        b = next(iter(obs.values())).shape[0]
        if b > len(self.envs):
            raise ValueError(f"ScriptedPolicy bound to {len(self.envs)} envs, got a batch of {b}")
        return np.stack([self.experts[i].action(self.envs[i]) for i in range(b)]).astype(np.float32)
