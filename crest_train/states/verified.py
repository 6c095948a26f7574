"""The verified set of a run (Algorithm 1, steps 1-3) and the other start states it uses.

Both roles come from here: the audit split's verified states are the audit's matched
denominator, the train split's are the stages' reset states (``RESET_STATES``); official starts
are the task's own held-out seeded starts.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from crest_train.errors import InputError
from crest_train.registry import Registry
from crest_train.states.candidates import Candidate, Verdict, verify
from crest_train.states.injection import build_candidates_by


def verified_set(env, demos, phases, zero_steps, progress: bool = True, construction="replay"):
    """Candidates (by ``construction``), their verdicts, and the verified ones (in order).

    Args:
        env: an env of the demos' task.
        demos: the demos to build candidates from (one split).
        phases: the taus (fractions of each demo's length) to build states at.
        zero_steps: control steps of the zero-action control.
        progress: show progress bars.
        construction: how mid-task states are built (``states.injection.CONSTRUCTIONS``).

    Returns:
        (candidates, verdicts, verified candidates).
    """
    cands = build_candidates_by(env, demos, phases, construction, progress)
    verdicts = verify(env, cands, demos, zero_steps, progress)
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    return cands, verdicts, kept


def verdict_counts(verdicts) -> dict[str, int]:
    """``candidates``, ``valid``, ``zero_terminal`` and ``verified`` counts of verdicts."""
    return {
        "candidates": len(verdicts),
        "valid": sum(v.valid for v in verdicts),
        "zero_terminal": sum(v.zero_terminal for v in verdicts),
        "verified": sum(v.verified for v in verdicts),
    }


def verdict_entries(env, cands: list[Candidate], verdicts: list[Verdict]) -> list[dict]:
    """One JSON entry per candidate (``verified.json``): its verdict, phase, k and arm qpos."""
    arm = np.asarray(env.arm_qpos_indices)
    return [
        {
            **asdict(v),
            "task": c.task,
            "phase": c.phase,
            "k": c.k,
            "arm_qpos": c.state.flat[1 + arm].tolist(),
        }
        for c, v in zip(cands, verdicts, strict=True)
    ]


def official_starts(env, n: int, seed0: int):
    """The task's own seeded starts (held-out seeds, disjoint from demo seeds).

    LIBERO: seeds ``official_seed(0..49)`` are the official initial states (``audit.official_seed``
    = ``OFFICIAL_SEED0``, the default), any other seed a sampled start.

    Returns:
        [(seed, snapshot)] for seeds ``seed0 .. seed0 + n - 1``.

    Raises:
        InputError: the seeds run past a LIBERO task's official initial states.
    """
    index = getattr(env, "official_index", None)
    if index is not None and n and index(seed0) is not None and index(seed0 + n - 1) is None:
        raise InputError(
            f"audit.official_starts={n} from audit.official_seed={seed0}: {env.task} has "
            f"{env.n_init_states} official initial states"
        )
    out = []
    for i in range(n):
        env.reset(seed=seed0 + i)
        out.append((seed0 + i, env.snapshot()))
    return out


RESET_STATES: Registry = Registry("reset states")
"""Where a stage's episodes start: name -> ``fn(train_verified, train_demos, algo=None) ->
[Candidate]`` (``algo``: the stage's algo config, for a source's own settings)."""


@RESET_STATES.register("crest")
def crest_resets(train_verified: list[Candidate], train_demos, algo=None) -> list[Candidate]:
    """The verified mid-task states of the train split (CREST resets)."""
    return list(train_verified)


@RESET_STATES.register("initial_states")
def demo_starts(train_verified: list[Candidate], train_demos, algo=None) -> list[Candidate]:
    """The train demos' own initial states (the twin that shows what CREST resets add)."""
    return [
        Candidate(
            f"{d.init_snapshot.task}/{d.name}/start",
            d.init_snapshot.task,
            d.name,
            0.0,
            0,
            d.length,
            d.init_snapshot,
        )
        for d in train_demos
    ]


@RESET_STATES.register("mixed")
def mixed_resets(train_verified: list[Candidate], train_demos, algo=None) -> list[Candidate]:
    """CREST resets interleaved with the demos' initial states, ``algo.mixed_initial_fraction``.

    Every verified state appears once, in order; initial states fill a fraction f of the
    list, spread evenly (position i is an initial state when floor((i + 1) f) > floor(i f)),
    cycling through the demos. Episodes cycle through the list, so f of them start from an
    initial state. f = 0 is ``crest``; f = 1 is ``initial_states``.
    """
    f = 0.5 if algo is None else float(algo.mixed_initial_fraction)
    crest, starts = list(train_verified), demo_starts(train_verified, train_demos)
    if f <= 0 or not starts:
        return crest
    if f >= 1 or not crest:
        return starts
    total = int(np.ceil(len(crest) / (1 - f) - 1e-9))
    out, c, k = [], iter(crest), 0
    for i in range(total):
        if np.floor((i + 1) * f + 1e-9) > np.floor(i * f + 1e-9):
            out.append(starts[k % len(starts)])
            k += 1
        else:
            nxt = next(c, None)
            if nxt is not None:
                out.append(nxt)
    out += list(c)
    return out


def at_phases(resets: list[Candidate], phases) -> list[Candidate]:
    """The reset states at the given phases (empty ``phases``: all): phase-targeted resets.

    Raises:
        InputError: no reset state is at any of ``phases`` (names ``algo.reset_phases``).
    """
    if not phases:
        return list(resets)
    want = {round(float(p), 6) for p in phases}
    kept = [c for c in resets if round(float(c.phase), 6) in want]
    if not kept:
        have = sorted({float(c.phase) for c in resets})
        raise InputError(
            f"algo.reset_phases={list(phases)}: no verified train state at those phases "
            f"(the train states are at {have}: audit.phases)"
        )
    return kept
