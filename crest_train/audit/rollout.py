"""One batched rollout loop: (start state, perturbation, seed) jobs in, outcome dicts out.

Envs step in lockstep so the policy sees one batch (B, D) per control step, LeRobot-style. A job
that raises or goes numerically unstable ends as ``status="error"`` with its reason: never a
silent success or failure.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from crest_train.audit.perturbations import make_perturbation
from crest_train.envs.base import Observation, SimEnv, SimState
from crest_train.policies.base import Policy


@dataclass(frozen=True)
class Job:
    """One rollout to run.

    Attributes:
        key: the row key fields (state id, stage, family, sigma, seed index, ...), copied into
            the outcome.
        start: state to restore before perturbing.
        family: perturbation family name (``none`` for unperturbed starts).
        sigma: perturbation scale in the family's unit.
        noise_seed: seed of the perturbation's generator.
        horizon: control steps allowed.
    """

    key: dict
    start: SimState
    family: str
    sigma: float
    noise_seed: int
    horizon: int
    meta: dict = field(default_factory=dict)


def _start(env: SimEnv, job: Job) -> tuple[Observation, dict]:
    env.restore(job.start)
    if job.family == "none" or job.sigma == 0.0:
        from crest_train.audit.fidelity import no_change

        return env.observation(), no_change(env)
    measures = make_perturbation(job.family)(env, job.sigma, np.random.default_rng(job.noise_seed))
    return env.observation(), measures


def _stack(obs: Sequence[Observation]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs]).astype(np.float32) for k in obs[0]}


def _unstable(env: SimEnv) -> str | None:
    q = env.qpos()
    if not np.all(np.isfinite(q)):
        return "non-finite qpos"
    return None


def run_batch(envs: Sequence[SimEnv], policy: Policy, jobs: Sequence[Job]) -> list[dict]:
    """Run ``len(jobs) <= len(envs)`` rollouts in lockstep; one outcome dict per job.

    Outcome: the job's key and meta, plus ``success`` (bool, predicate fired before the
    horizon), ``steps`` (int), ``status`` (``ok`` / ``error``), ``error`` (str), ``noise_seed``,
    ``horizon`` and the perturbation's measurements.
    """
    n = len(jobs)
    outs: list[dict] = []
    obs: list[Observation] = []
    for env, job in zip(envs, jobs, strict=False):
        out = {**job.key, **job.meta, "noise_seed": job.noise_seed, "horizon": job.horizon}
        out.update(success=False, steps=0, status="ok", error="")
        try:
            o, measures = _start(env, job)
            out.update(measures)
            out["success"] = bool(env.success())
        except Exception as exc:  # a crash is an error row, reported and counted
            o = None
            out.update(status="error", error=f"start: {type(exc).__name__}: {exc}")
        outs.append(out)
        obs.append(o)
    alive = [o["status"] == "ok" and not o["success"] for o in outs]
    template = next((o for o in obs if o is not None), None)
    policy.reset(n)
    for t in range(max(j.horizon for j in jobs)):
        if not any(alive):
            break
        batch = _stack([o if o is not None else template for o in obs])
        actions = policy.act(batch)
        for i in range(n):
            if not alive[i] or t >= jobs[i].horizon:
                alive[i] = False
                continue
            try:
                obs[i] = envs[i].step(actions[i])
                outs[i]["steps"] = t + 1
                reason = _unstable(envs[i])
                if reason:
                    raise FloatingPointError(reason)
                if envs[i].success():
                    outs[i]["success"] = True
                    alive[i] = False
            except Exception as exc:
                outs[i].update(status="error", error=f"step {t}: {type(exc).__name__}: {exc}")
                outs[i]["success"] = False
                alive[i] = False
    return outs


def _chunks(jobs: Sequence[Job], size: int) -> Iterator[Sequence[Job]]:
    for i in range(0, len(jobs), size):
        yield jobs[i : i + size]


def run_jobs(
    envs: Sequence[SimEnv],
    policy: Policy,
    jobs: Sequence[Job],
    desc: str = "rollouts",
    progress: bool = True,
) -> Iterator[dict]:
    """Run all jobs in batches of ``len(envs)``, yielding outcomes as each batch finishes."""
    bar = tqdm(total=len(jobs), desc=desc, disable=not progress, leave=False)
    for chunk in _chunks(jobs, len(envs)):
        outs = run_batch(envs, policy, chunk)
        bar.update(len(chunk))
        yield from outs
    bar.close()


def run_open_loop(env: SimEnv, job: Job, actions: np.ndarray) -> dict:
    """Restore, perturb, then execute ``actions`` open loop (the perturbed expert-suffix oracle).

    Same outcome fields and success/error semantics as :func:`run_batch`; the horizon is
    ``len(actions)``.
    """
    out = {**job.key, **job.meta, "noise_seed": job.noise_seed, "horizon": len(actions)}
    out.update(success=False, steps=0, status="ok", error="")
    try:
        _, measures = _start(env, job)
        out.update(measures)
        out["success"] = bool(env.success())
        for t, action in enumerate(actions):
            if out["success"]:
                break
            env.step(action)
            out["steps"] = t + 1
            reason = _unstable(env)
            if reason:
                raise FloatingPointError(reason)
            out["success"] = bool(env.success())
    except Exception as exc:
        out.update(status="error", error=f"{type(exc).__name__}: {exc}", success=False)
    return out
