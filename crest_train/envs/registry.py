"""Task registry: task name -> factory returning a ``SimEnv``.

Factories import their simulator lazily, so listing or registering tasks costs no robosuite
import (~1.5 s).
"""

from __future__ import annotations

from collections.abc import Callable

from crest_train.envs.base import SimEnv
from crest_train.envs.tasks import TASK_SPECS

TASKS: dict[str, Callable[..., SimEnv]] = {}
"""Registered tasks: name -> factory(**kwargs) -> SimEnv."""


def register_task(name: str) -> Callable[[Callable[..., SimEnv]], Callable[..., SimEnv]]:
    """Decorator registering ``factory`` under ``name``.

    Args:
        name: task name; must not be registered yet.
    """

    def decorator(factory: Callable[..., SimEnv]) -> Callable[..., SimEnv]:
        if name in TASKS:
            raise ValueError(f"task {name!r} is already registered")
        TASKS[name] = factory
        return factory

    return decorator


def known_tasks() -> list[str]:
    """Sorted names of the registered tasks."""
    return sorted(TASKS)


def make_env(task: str, **kwargs) -> SimEnv:
    """Build the env registered as ``task``.

    Args:
        task: registered task name (``lift``).
        **kwargs: passed to the task's factory (e.g. ``horizon``, robosuite env kwargs).

    Raises:
        ValueError: ``task`` is not registered.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[task](**kwargs)


def _robosuite_factory(name: str) -> Callable[..., SimEnv]:
    def factory(**kwargs) -> SimEnv:
        from crest_train.envs.robosuite_env import RobosuiteEnv

        return RobosuiteEnv(name, **kwargs)

    factory.__name__ = f"make_{name}"
    factory.__doc__ = f"Build the robosuite task {name!r} (``RobosuiteEnv``)."
    return factory


for _name in TASK_SPECS:
    register_task(_name)(_robosuite_factory(_name))
