"""Steps 1-3 of CREST (Algorithm 1): candidates, validity and the zero-action control.

Prefix-replay candidates, expert-suffix validity and the zero-action sanity control give the
verified set.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from crest_train import faults
from crest_train.envs.base import SimEnv, SimState
from crest_train.states.demo import Demo
from crest_train.states.replay import start_demo


@dataclass(frozen=True)
class Candidate:
    """A mid-task state reached by replaying a demo's first k actions.

    Attributes:
        state_id: ``<task>/<demo>/tau<phase>``, stable across runs.
        phase: tau in [0, 1]; k = floor(tau * T) with T the demo's action count.
        remaining: T - k, the expert's remaining steps (the audit horizon adds a buffer).
        state: the exact snapshot after the prefix.
    """

    state_id: str
    task: str
    demo: str
    phase: float
    k: int
    remaining: int
    state: SimState


@dataclass(frozen=True)
class Verdict:
    """Validity of one candidate.

    ``valid``: the expert suffix fires the predicate; ``zero_terminal``: zero actions already
    fire it (trivial, dropped).
    """

    state_id: str
    valid: bool
    zero_terminal: bool

    @property
    def verified(self) -> bool:
        """Kept in the verified set."""
        return self.valid and not self.zero_terminal


def build_candidates(
    env: SimEnv, demos: Sequence[Demo], phases: Sequence[float], progress: bool = True
) -> list[Candidate]:
    """Replay each demo's expert prefix to every phase and snapshot the state there."""
    out = []
    for demo in tqdm(demos, desc="prefix replay", leave=False, disable=not progress):
        start_demo(env, demo)
        t = 0
        for phase in sorted(phases):
            k = math.floor(phase * demo.length)
            for action in demo.actions[t:k]:
                env.step(action)
            t = k
            sid = f"{env.task}/{demo.name}/tau{phase:g}"
            out.append(
                Candidate(sid, env.task, demo.name, phase, k, demo.length - k, env.snapshot())
            )
    return out


def suffix_succeeds(env: SimEnv, state: SimState, actions: np.ndarray) -> bool:
    """Open-loop rollout of ``actions`` from ``state``; True if the predicate fires at any step."""
    env.restore(state)
    if env.success():
        return True
    for action in actions:
        env.step(action)
        if env.success():
            return True
    return False


def judge(env: SimEnv, cand: Candidate, demo: Demo, zero_steps: int = 10) -> Verdict:
    """Expert-suffix validity and zero-action sanity for one candidate."""
    valid = suffix_succeeds(env, cand.state, demo.actions[cand.k :])
    zero = np.zeros((zero_steps, demo.actions.shape[1]))
    zero_terminal = suffix_succeeds(env, cand.state, zero)
    return Verdict(cand.state_id, valid, zero_terminal)


def verify(
    env: SimEnv,
    cands: Sequence[Candidate],
    demos: Sequence[Demo],
    zero_steps: int = 10,
    progress: bool = True,
) -> list[Verdict]:
    """Judge every candidate (one verdict each, same order)."""
    by_name = {d.name: d for d in demos}
    out = []
    for c in tqdm(cands, desc="validity", leave=False, disable=not progress):
        out.append(judge(env, c, by_name[c.demo], zero_steps))
        faults.point("verify.state")  # after the verdict, as the pooled path counts them
    return out


def subset_hash(state_ids: Sequence[str]) -> str:
    """Hash of a matched subset (sorted state ids), 12 hex digits, stored in every row."""
    return hashlib.sha256("\n".join(sorted(state_ids)).encode()).hexdigest()[:12]
