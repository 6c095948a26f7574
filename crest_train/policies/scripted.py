"""The scripted expert as a (privileged) policy: it reads the simulator, not the observation.

Used as the closed-loop-expert control of an audit and in tests. It is bound to the env list the
rollout loop steps, so ``act`` row i labels ``envs[i]``.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.policies.base import ObservationBatch


def _pooled_expert(slot: dict, arg: tuple[str, Callable[[], object]]):
    """The env's expert of the policy whose token ``arg`` carries (built on first use)."""
    token, make_expert = arg
    experts = slot.setdefault("scripted_experts", {})
    if token not in experts:
        experts[token] = make_expert()
    return experts[token]


def _pooled_reset(env: SimEnv, slot: dict, arg) -> None:
    _pooled_expert(slot, arg).reset()


def _pooled_action(env: SimEnv, slot: dict, arg) -> np.ndarray:
    return np.asarray(_pooled_expert(slot, arg).action(env), dtype=np.float32)


class ScriptedPolicy:
    """``act`` returns ``expert.action(envs[i])`` for each row i of the batch.

    ``envs`` is a list of envs (one expert each, here) or an env pool with ``apply``
    (``audit.executor``'s pools): then each env's expert lives beside it, in its worker, and
    ``act`` asks the pool for the actions (``make_expert`` must pickle: a module-level
    function or a ``functools.partial``).

    Args:
        make_expert: Zero-argument factory of an expert (``reset()``, ``action(env) -> (7,)``).
        envs: The envs the rollout loop steps, in batch-row order, or their pool.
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
        self.pooled = hasattr(envs, "apply")
        self.experts = [] if self.pooled else [make_expert() for _ in envs]
        self._arg = (uuid.uuid4().hex, make_expert)  # names this policy's experts in the slots
        self.policy_id = policy_id
        self.n_envs = len(envs)

    def reset(self, n_envs: int = 1) -> None:
        """Fresh expert state for every env (``n_envs`` of them act in the next batch)."""
        self.n_envs = n_envs
        if self.pooled:
            self.envs.apply(_pooled_reset, [(i, self._arg) for i in range(n_envs)])
            return
        for e in self.experts:
            e.reset()

    def reset_envs(self, env_ids) -> None:
        """Fresh expert state for some envs only."""
        ids = [int(i) for i in np.asarray(env_ids, dtype=int).reshape(-1)]
        if self.pooled:
            self.envs.apply(_pooled_reset, [(i, self._arg) for i in ids])
            return
        for i in ids:
            self.experts[i].reset()

    def needs_images(self) -> np.ndarray:
        """The expert reads the envs' states, never images: bool (B,) all False."""
        return np.zeros(self.n_envs, dtype=bool)

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """(B, 7) expert actions; B must not exceed the number of bound envs."""
        b = next(iter(obs.values())).shape[0]
        if b > len(self.envs):
            raise ValueError(f"ScriptedPolicy bound to {len(self.envs)} envs, got a batch of {b}")
        if self.pooled:
            acts = self.envs.apply(_pooled_action, [(i, self._arg) for i in range(b)])
            return np.stack(acts).astype(np.float32)
        return np.stack([self.experts[i].action(self.envs[i]) for i in range(b)]).astype(np.float32)
