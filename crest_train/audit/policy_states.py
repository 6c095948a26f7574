"""Policy-reached held-out states (CREST §V "a stronger probe").

States the audited policy itself reaches on its way to a *successful* official-start rollout,
so they are in no demo and in no training data. Each is kept only when a verifier completes the
task from it (the task's scripted expert, closed loop) and zero actions do not (the zero-action
sanity control); the kept ones are audited like demo states, as rows of kind
``policy_reached``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from crest_train.audit.rollout import Job, run_jobs, stack_obs
from crest_train.envs.base import SimEnv, SimState
from crest_train.policies.base import Policy
from crest_train.states.candidates import Candidate, Verdict


def rollout_snapshots(
    envs: Sequence[SimEnv], policy: Policy, starts: Sequence[SimState], horizon: int
) -> list[tuple[int, list[SimState]]]:
    """Roll ``policy`` from each start (in lockstep batches of ``len(envs)``).

    Returns:
        Per start: (success step t* or -1, snapshots before each executed action, up to t*).
    """
    out = []
    for i0 in range(0, len(starts), len(envs)):
        chunk = starts[i0 : i0 + len(envs)]
        obs = [env.restore(s) for env, s in zip(envs, chunk, strict=False)]
        snaps: list[list[SimState]] = [[] for _ in chunk]
        done = [-1] * len(chunk)
        policy.reset(len(chunk))
        for t in range(horizon):
            alive = [i for i in range(len(chunk)) if done[i] < 0]
            if not alive:
                break
            actions = policy.act(stack_obs(obs))
            for i in alive:
                snaps[i].append(envs[i].snapshot())
                obs[i] = envs[i].step(actions[i])
                if envs[i].success():
                    done[i] = t + 1
        out += list(zip(done, snaps, strict=True))
    return out


def harvest(
    envs: Sequence[SimEnv],
    policy: Policy,
    starts: Sequence[tuple[int, SimState]],
    phases: Sequence[float],
    horizon: int,
) -> list[Candidate]:
    """Candidates at phase tau of each successful policy rollout (k = floor(tau * t*)).

    ``state_id`` is ``<task>/policy_seed<seed>/tau<phase>``; ``remaining`` is t* - k, the
    policy's own remaining steps.
    """
    if hasattr(envs, "apply"):  # an env pool: the snapshots stay in the workers until picked
        return _harvest_pooled(envs, policy, starts, phases, horizon)
    task = envs[0].task
    rolled = rollout_snapshots(envs, policy, [s for _, s in starts], horizon)
    cands = []
    for (seed, _), (t_star, snaps) in zip(starts, rolled, strict=True):
        if t_star < 0:
            continue
        for phase in sorted(phases):
            k = math.floor(phase * t_star)
            sid = f"{task}/policy_seed{seed}/tau{phase:g}"
            cands.append(Candidate(sid, task, f"policy_seed{seed}", phase, k, t_star - k, snaps[k]))
    return cands


def _restore(env: SimEnv, slot: dict, state: SimState):
    slot["snapshots"] = []
    return env.restore(state)


def _snap_step(env: SimEnv, slot: dict, action) -> tuple[object, bool]:
    slot["snapshots"].append(env.snapshot())
    obs = env.step(action)
    return obs, bool(env.success())


def _pick(env: SimEnv, slot: dict, ks: Sequence[int]) -> tuple[str, list[SimState]]:
    snaps = slot.pop("snapshots", [])
    return env.task, [snaps[k] for k in ks]


def _harvest_pooled(pool, policy, starts, phases, horizon) -> list[Candidate]:
    """:func:`harvest` on an env pool: the same lockstep batches, policy here, envs there."""
    cands = []
    for i0 in range(0, len(starts), len(pool)):
        chunk = starts[i0 : i0 + len(pool)]
        obs = pool.apply(_restore, [(i, s) for i, (_, s) in enumerate(chunk)])
        done = [-1] * len(chunk)
        policy.reset(len(chunk))
        for t in range(horizon):
            alive = [i for i in range(len(chunk)) if done[i] < 0]
            if not alive:
                break
            actions = policy.act(stack_obs(obs))
            for i, (o, success) in zip(
                alive, pool.apply(_snap_step, [(i, actions[i]) for i in alive]), strict=True
            ):
                obs[i] = o
                if success:
                    done[i] = t + 1
        ks = [
            [math.floor(p * t_star) for p in sorted(phases)] if t_star > 0 else []
            for t_star in done
        ]
        picked = pool.apply(_pick, list(enumerate(ks)))
        for (seed, _), t_star, k_list, (task, snaps) in zip(chunk, done, ks, picked, strict=True):
            if t_star < 0:
                continue
            for phase, k, snap in zip(sorted(phases), k_list, snaps, strict=True):
                sid = f"{task}/policy_seed{seed}/tau{phase:g}"
                cands.append(Candidate(sid, task, f"policy_seed{seed}", phase, k, t_star - k, snap))
    return cands


def _jobs(cands: Sequence[Candidate], horizon) -> list[Job]:
    return [Job({"state_id": c.state_id}, c.state, "none", 0.0, 0, horizon(c), {}) for c in cands]


def verify_reached(
    envs: Sequence[SimEnv],
    verifier: Policy,
    cands: Sequence[Candidate],
    buffer_steps: int,
    zero_steps: int = 10,
) -> list[Verdict]:
    """Verifier success (within remaining + buffer steps) and zero-action sanity per candidate.

    Returns:
        One :class:`~crest_train.states.candidates.Verdict` per candidate (the same verdict
        type as the demo states'): ``valid`` is the verifier's success.
    """
    from crest_train.policies.zero import ZeroPolicy

    valid = run_jobs(envs, verifier, _jobs(cands, lambda c: c.remaining + buffer_steps), "", False)
    zero = run_jobs(envs, ZeroPolicy(), _jobs(cands, lambda c: zero_steps), "", False)
    return [
        Verdict(
            c.state_id,
            bool(v["status"] == "ok" and v["success"]),
            bool(z["status"] == "ok" and z["success"]),
        )
        for c, v, z in zip(cands, valid, zero, strict=True)
    ]
