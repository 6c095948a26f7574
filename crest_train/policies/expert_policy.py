"""``expert``: the task's scripted expert as a privileged Policy (the closed-loop control).

``POLICIES.make("expert", envs=envs, task="lift")`` binds one expert per env of the rollout's env
list; row i of every ``act`` batch is labelled from ``envs[i]``'s simulator state, not from the
observation. It is the audit's expert control (what a perfect closed-loop policy scores from
the same verified starts).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

from crest_train.envs.base import SimEnv
from crest_train.policies.scripted import ScriptedPolicy


def make_expert_policy(
    envs: Sequence[SimEnv], task: str | None = None, **expert_kwargs: Any
) -> ScriptedPolicy:
    """The scripted expert of ``task`` bound to ``envs``.

    Args:
        envs: The envs the rollout loop steps, in batch-row order.
        task: Registered task name; defaults to ``envs[0].task`` (all envs must share it).
        **expert_kwargs: Passed to ``tasks.make_expert`` (e.g. ``params``, ``rng``).

    Returns:
        A ``ScriptedPolicy`` with ``policy_id`` ``expert-<task>``.

    Raises:
        ValueError: no envs, envs of another task, or no expert for ``task``.
    """
    from crest_train.tasks import expert_tasks, has_expert, make_expert

    if not len(envs):
        raise ValueError("expert policy needs envs=[...] (the envs the rollout steps)")
    pooled = hasattr(envs, "apply")  # an env pool: the experts live in its workers
    task = task or getattr(envs, "task", None) or (None if pooled else envs[0].task)
    if not task:
        raise ValueError("expert policy on an env pool needs task=...")
    if not has_expert(task):
        raise ValueError(f"no expert for task {task!r}; known: {', '.join(expert_tasks())}")
    if not pooled:
        other = sorted({e.task for e in envs if getattr(e, "task", task) != task})
        if other:
            raise ValueError(f"expert for task {task!r} bound to envs of task(s) {other}")
    factory = functools.partial(make_expert, task, **expert_kwargs)  # pickles (env workers)
    return ScriptedPolicy(factory, envs, policy_id=f"expert-{task}")
