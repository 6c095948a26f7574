"""Closed-loop scripted experts, one per task: ``make_expert(task)``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def _lift(**kwargs) -> Any:
    from crest_train.envs.experts.lift_expert import LiftExpert

    return LiftExpert(**kwargs)


EXPERTS: dict[str, Callable[..., Any]] = {"lift": _lift}
"""Task name -> expert factory(**kwargs)."""


def make_expert(task: str, **kwargs) -> Any:
    """The scripted expert for ``task`` (an object with ``reset()`` and ``action(env)``).

    Args:
        task: registered task name (``lift``).
        **kwargs: passed to the expert (e.g. ``params``, ``rng``).

    Raises:
        ValueError: no expert for ``task``.
    """
    if task not in EXPERTS:
        raise ValueError(f"no expert for task {task!r}; known: {', '.join(sorted(EXPERTS))}")
    return EXPERTS[task](**kwargs)
