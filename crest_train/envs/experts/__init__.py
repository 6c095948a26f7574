"""Closed-loop scripted experts, one per task: ``make_expert(task)``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def _lift(**kwargs) -> Any:
    from crest_train.envs.experts.lift_expert import LiftExpert

    return LiftExpert(**kwargs)


def _stack(**kwargs) -> Any:
    from crest_train.envs.experts.stack_expert import StackExpert

    return StackExpert(**kwargs)


def _pick_place_can(**kwargs) -> Any:
    from crest_train.envs.experts.pick_place_can_expert import PickPlaceCanExpert

    return PickPlaceCanExpert(**kwargs)


def _door(**kwargs) -> Any:
    from crest_train.envs.experts.door_expert import DoorExpert

    return DoorExpert(**kwargs)


EXPERTS: dict[str, Callable[..., Any]] = {
    "lift": _lift,
    "stack": _stack,
    "pick_place_can": _pick_place_can,
    "door": _door,
}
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
