"""One task's part of a run: its files, demos, envs, matched audit plan and reset states.

The app keeps one :class:`TaskRun` per task (one, or a suite's) and asks each for the parts of
a step; the parts themselves are built by the rooms that own them (``datasets.prepare``,
``states.verified``, ``audit``, ``algos``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from crest_train.config import AuditConfig, Config


def make_task_env(task: str, horizon: int, fast_step: bool = True):
    """A fresh env of the task (module-level so it pickles for worker processes)."""
    from crest_train.tasks import make_env

    env = make_env(task, **({} if fast_step else {"fast_step": False}))
    if horizon:
        env.horizon = horizon
    return env


@dataclass
class TaskRun:
    """One task of a run.

    The in-process envs (``envs``, ``n_envs`` of them; ``env0`` builds only the first) and the
    executor's pool are built on first use; ``release`` frees them between a suite's tasks (a
    LIBERO env holds ~0.3 GB: eight per task for ten tasks do not fit in 24 GB) and they are
    rebuilt on the next use (restores are exact, so rows do not depend on it).
    """

    task: str
    dir: Path
    make_env: object
    n_envs: int = 1
    train_demos: list = field(default_factory=list)
    audit_demos: list = field(default_factory=list)
    plan: object = None
    starts: list = field(default_factory=list)
    resets: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    entries: list = field(default_factory=list)
    reached: object = None
    pool: object = None
    """The audit's env pool (``audit.executor`` other than serial), built on first use."""
    _envs: list = field(default_factory=list)

    def _ensure(self, n: int) -> list:
        while len(self._envs) < n:
            self._envs.append(self.make_env())
        return self._envs

    @property
    def envs(self) -> list:
        """The ``n_envs`` in-process envs (built on first use)."""
        return self._ensure(self.n_envs)

    @property
    def env0(self):
        """The first in-process env (setup, oracles, official starts); builds only it."""
        return self._ensure(1)[0]

    def rollout_envs(self, a: AuditConfig) -> object:
        """Where audit rollouts step: the in-process envs, or the executor's pool."""
        if a.executor == "serial":
            return self.envs
        if self.pool is None:
            from crest_train.audit.executor import make_env_pool

            kw = {"init_kwargs": {"address": a.ray_address}} if a.ray_address else {}
            self.pool = make_env_pool(a.executor, self.make_env, a.n_envs, a.n_workers, **kw)
        return self.pool

    def release(self) -> None:
        """Close the envs and the pool; the next use builds them again."""
        for env in self._envs:
            env.close()
        self._envs.clear()
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    close = release

    def prepare(self, cfg: Config, progress: bool) -> None:
        """Demos, the verified sets (audit split; train split when stages run), official starts.

        Raises:
            RuntimeError: no audit (or, with stages, no train) candidate passed the filter.
        """
        from crest_train.datasets.prepare import prepare_demos
        from crest_train.states.verified import (
            official_starts,
            verdict_counts,
            verdict_entries,
            verified_set,
        )

        a = cfg.audit
        self.train_demos, self.audit_demos = prepare_demos(
            cfg.demos, self.task, self.make_env, self.dir, cfg.task.horizon, progress
        )
        self.n_envs = a.n_envs
        env0 = self.env0
        cands, verdicts, kept = verified_set(
            env0, self.audit_demos, a.phases, a.zero_steps, progress, a.construction
        )
        if cfg.stages:  # the train split's verified states are the stages' reset states
            _, _, self.resets = verified_set(
                env0, self.train_demos, a.phases, a.zero_steps, progress
            )
        if not kept:
            raise RuntimeError(f"{self.task}: no audit candidate passed the validity filter")
        if cfg.stages and not self.resets:
            raise RuntimeError(f"{self.task}: no train candidate passed the validity filter")
        self.plan = _plan(a, kept, env0.horizon)
        self.starts = official_starts(env0, a.official_starts, a.official_seed)
        self.counts = {**verdict_counts(verdicts), "train_verified": len(self.resets)}
        self.entries = verdict_entries(env0, cands, verdicts)

    def harvest_reached(self, a: AuditConfig, policy) -> dict:
        """Verify the base policy's own held-out states; plan their audit; returns counts."""
        from crest_train.audit.policy_states import harvest, verify_reached
        from crest_train.policies.scripted import ScriptedPolicy
        from crest_train.states.verified import verdict_counts
        from crest_train.tasks import make_expert

        cands = harvest(self.envs, policy, self.starts, a.phases, self.envs[0].horizon)
        verifier = ScriptedPolicy(lambda: make_expert(self.task), self.envs, "scripted_expert")
        verdicts = verify_reached(self.envs, verifier, cands, a.buffer_steps, a.zero_steps)
        kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
        self.reached = replace(
            self.plan, states=kept, split="policy_reached", kind="policy_reached"
        )
        entries = [
            {**asdict(v), "verifier": verifier.policy_id, "verified": v.verified} for v in verdicts
        ]
        (self.dir / "policy_reached.json").write_text(json.dumps(entries, indent=1))
        return {**verdict_counts(verdicts), "verifier": verifier.policy_id}


def _plan(a: AuditConfig, kept: list, task_horizon: int):
    from crest_train.audit.auditor import AuditPlan

    return AuditPlan(
        kept,
        a.family,
        a.sigmas,
        a.n_seeds,
        a.buffer_steps,
        a.seed,
        "",
        horizon_mode=a.horizon_mode,
        task_horizon=task_horizon,
    )
