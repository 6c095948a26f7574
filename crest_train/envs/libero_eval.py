"""LIBERO's task names and OpenVLA-OFT's official-start conventions (no LIBERO import).

Task names are ``libero_<suite>/<i>`` (``parse_task``, ``is_libero_task``). One official-start
trial of task ``libero_<suite>/<i>`` from official initial state ``k``, as OpenVLA-OFT's
``run_libero_eval.py`` runs it (``run_trial``):

1. ``env.reset()`` then ``env.set_init_state(get_task_init_states(i)[k])``
   (``LiberoEnv.reset_to_init_state(k)``);
2. ``NUM_SETTLE_STEPS`` (10) steps of ``SETTLE_ACTION`` = ``[0, 0, 0, 0, 0, 0, -1]`` (no motion,
   gripper open) while the objects settle: the policy is not queried and success is not checked;
3. up to ``TASK_MAX_STEPS[suite]`` policy steps (220 / 280 / 300 / 520 / 400 for libero_spatial /
   libero_object / libero_goal / libero_10 / libero_90); the trial succeeds as soon as LIBERO's
   ``check_success()`` holds after a policy step.

Trial ``k`` of a task uses official initial state ``k`` (OFT runs 50 trials per task: all 50
states). Actions follow LIBERO's convention (OSC_POSE delta in [-1, 1], gripper -1 open / +1
close); a policy trained on OFT's flipped gripper must invert it itself.

``LiberoEnv.reset(official_seed(k))`` is the state after steps 1-2 (``settle_steps=10``), so an
audit rollout from ``reset(official_seed(k))`` for ``horizon`` steps is trial ``k`` of this loop
(the audit's official starts: ``audit.official_seed`` = ``OFFICIAL_SEED0``).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from crest_train.envs.base import Observation

LIBERO_TASK_RE = re.compile(r"^(libero_[A-Za-z0-9_.]+)/(\d+)$")
"""``libero_<suite>/<task index>``, e.g. ``libero_object/0``, ``libero_10/9``."""

SETTLE_ACTION = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
"""OFT's ``get_libero_dummy_action``: no arm motion, gripper open."""

NUM_SETTLE_STEPS = 10
"""OFT's ``num_steps_wait``: settle steps before the policy's first step (not counted)."""

NUM_TRIALS_PER_TASK = 50
"""OFT's ``num_trials_per_task``: one trial per official initial state."""

TASK_MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
"""OFT's per-suite policy-step limits (the settle steps come on top)."""

_SUITE_PREFIX = re.compile(
    r"^(libero_spatial|libero_object|libero_goal|libero_10|libero_90)(?:_|$)"
)


def parse_task(task: str) -> tuple[str, int]:
    """``libero_object/3`` -> ``("libero_object", 3)``.

    Raises:
        ValueError: not of the form ``libero_<suite>/<index>``.
    """
    match = LIBERO_TASK_RE.match(task)
    if match is None:
        raise ValueError(f"not a LIBERO task name (libero_<suite>/<index>): {task!r}")
    return match.group(1), int(match.group(2))


def is_libero_task(task: str) -> bool:
    """Whether ``task`` names a LIBERO task (``libero_<suite>/<index>``); imports nothing."""
    return LIBERO_TASK_RE.match(task) is not None


def suite_of(task: str) -> str:
    """The suite of a task name: ``libero_object/3`` -> ``libero_object``."""
    return task.split("/", 1)[0]


def max_steps_for(suite_or_task: str) -> int:
    """OFT's policy-step limit for a suite or task name.

    LIBERO-PRO variants (``libero_goal_swap``, ``libero_10_with_mug``) take their base suite's
    limit.

    Raises:
        ValueError: no OFT limit for this suite (``libero_100``, ``libero_mine``, ...).
    """
    suite = suite_of(suite_or_task)
    match = _SUITE_PREFIX.match(suite)
    if match is None:
        known = ", ".join(TASK_MAX_STEPS)
        raise ValueError(f"no OFT step limit for LIBERO suite {suite!r}; known: {known}")
    return TASK_MAX_STEPS[match.group(1)]


@dataclass(frozen=True)
class Trial:
    """One official-start trial.

    Attributes:
        init_state: index ``k`` of the official initial state.
        success: LIBERO's ``check_success()`` held after some policy step.
        steps: policy steps taken (the success step included; settle steps excluded).
    """

    init_state: int
    success: bool
    steps: int


def as_step_fn(policy: Any) -> tuple[Callable[[Observation], np.ndarray], Callable[[], None]]:
    """``(act, reset)`` for a policy-like object.

    Accepted: a ``crest_train.policies.base.Policy`` (batched ``act`` over (1, D) observations,
    ``reset(n_envs)``), or a callable ``obs -> action (7,)`` (its ``reset()`` is called per trial
    when it has one).
    """
    reset = getattr(policy, "reset", None)
    reset_fn = reset if callable(reset) else (lambda: None)
    if hasattr(policy, "act"):

        def act(obs: Observation) -> np.ndarray:
            batch = {k: np.asarray(v)[None] for k, v in obs.items()}
            return np.asarray(policy.act(batch))[0]

        return act, reset_fn
    if not callable(policy):
        raise TypeError(f"policy must be callable or have .act, got {type(policy).__name__}")
    return policy, reset_fn


def run_trial(
    env,
    policy: Any,
    init_state: int,
    max_steps: int | None = None,
    num_settle_steps: int = NUM_SETTLE_STEPS,
) -> Trial:
    """One OFT trial from official initial state ``init_state``.

    Args:
        env: a ``LiberoEnv``.
        policy: see ``as_step_fn``; reset before the trial.
        init_state: official initial state index ``k``.
        max_steps: policy-step limit; default OFT's for the env's suite.
        num_settle_steps: settle steps of ``SETTLE_ACTION`` before the policy starts.
    """
    act, reset = as_step_fn(policy)
    limit = max_steps_for(env.suite) if max_steps is None else int(max_steps)
    obs = env.reset_to_init_state(init_state)
    for _ in range(num_settle_steps):
        obs = env.step(SETTLE_ACTION)
    reset()
    for t in range(limit):
        obs = env.step(act(obs))
        if env.success():
            return Trial(int(init_state), True, t + 1)
    return Trial(int(init_state), False, limit)
