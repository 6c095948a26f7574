"""Closed-loop scripted experts, one per task: ``make_expert(task)``.

Built-in robosuite tasks are in ``EXPERTS``; LIBERO tasks (``libero_<suite>/<i>``) whose goal a
LIBERO expert handles are in ``LIBERO_EXPERTS`` (all ten ``libero_object`` tasks and the three
two-object basket tasks of ``libero_10``: ``LiberoBasketExpert``).
"""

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


def _libero_basket(**kwargs) -> Any:
    from crest_train.envs.experts.libero_basket_expert import LiberoBasketExpert

    return LiberoBasketExpert(**kwargs)


LIBERO_EXPERTS: dict[str, Callable[..., Any]] = {
    **{f"libero_object/{i}": _libero_basket for i in range(10)},
    **{f"libero_10/{i}": _libero_basket for i in (0, 1, 7)},
}
"""LIBERO task (``libero_<suite>/<i>``, task order 0) -> expert factory(**kwargs)."""


def has_expert(task: str) -> bool:
    """Whether ``make_expert(task)`` has an expert for ``task`` (imports nothing)."""
    return task in EXPERTS or task in LIBERO_EXPERTS


def make_expert(task: str, **kwargs) -> Any:
    """The scripted expert for ``task`` (an object with ``reset()`` and ``action(env)``).

    Args:
        task: registered task name (``lift``) or LIBERO task (``libero_object/3``).
        **kwargs: passed to the expert (e.g. ``params``, ``rng``).

    Raises:
        ValueError: no expert for ``task``.
    """
    factory = EXPERTS.get(task) or LIBERO_EXPERTS.get(task)
    if factory is None:
        known = ", ".join([*sorted(EXPERTS), *LIBERO_EXPERTS])
        raise ValueError(f"no expert for task {task!r}; known: {known}")
    return factory(**kwargs)
