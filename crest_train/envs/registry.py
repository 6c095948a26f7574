"""Task registry: task name -> factory returning a ``SimEnv``.

Factories import their simulator lazily, so listing or registering tasks costs no robosuite
import (~1.5 s). Task families too many to list (LIBERO's ``libero_<suite>/<i>``) are resolved
by name at ``make_env`` time through ``register_task_resolver``; nothing imports LIBERO unless
such a task is built.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from crest_train.envs.base import SimEnv
from crest_train.envs.tasks import TASK_SPECS

TASKS: dict[str, Callable[..., SimEnv]] = {}
"""Registered tasks: name -> factory(**kwargs) -> SimEnv."""

TaskResolver = Callable[[str], Callable[..., SimEnv] | None]
"""Task name -> factory, or None when the name is not the resolver's."""

TASK_RESOLVERS: list[tuple[str, TaskResolver]] = []
"""Resolvers for unregistered names, tried in order: (pattern description, resolver)."""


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
        ValueError: ``task`` is neither registered nor resolved (``register_task_resolver``).
    """
    factory = TASKS.get(task) or resolve_task(task)
    if factory is None:
        patterns = "".join(f", {pattern}" for pattern, _ in TASK_RESOLVERS)
        raise ValueError(f"unknown task {task!r}; known: {', '.join(sorted(TASKS))}{patterns}")
    return factory(**kwargs)


def register_task_resolver(pattern: str) -> Callable[[TaskResolver], TaskResolver]:
    """Decorator registering a resolver for task names not in ``TASKS``.

    Args:
        pattern: the names it resolves, for error messages (``libero_<suite>/<i>``).
    """

    def decorator(resolver: TaskResolver) -> TaskResolver:
        TASK_RESOLVERS.append((pattern, resolver))
        return resolver

    return decorator


def resolve_task(task: str) -> Callable[..., SimEnv] | None:
    """The factory of an unregistered task name from the resolvers, or None."""
    for _, resolver in TASK_RESOLVERS:
        factory = resolver(task)
        if factory is not None:
            return factory
    return None


def _robosuite_factory(name: str) -> Callable[..., SimEnv]:
    def factory(**kwargs) -> SimEnv:
        from crest_train.envs.robosuite_env import RobosuiteEnv

        return RobosuiteEnv(name, **kwargs)

    factory.__name__ = f"make_{name}"
    factory.__doc__ = f"Build the robosuite task {name!r} (``RobosuiteEnv``)."
    return factory


for _name in TASK_SPECS:
    register_task(_name)(_robosuite_factory(_name))


_LIBERO_TASK = re.compile(r"^libero_[A-Za-z0-9_.]+/\d+$")  # == libero_env.LIBERO_TASK_RE


@register_task_resolver("libero_<suite>/<i>")
def _libero_resolver(name: str) -> Callable[..., SimEnv] | None:
    """LIBERO task ``i`` of ``suite`` (``libero_object/0``): ``LiberoEnv``, imported lazily."""
    if _LIBERO_TASK.match(name) is None:
        return None

    def factory(**kwargs) -> SimEnv:
        from crest_train.envs.libero_env import LiberoEnv

        return LiberoEnv(name, **kwargs)

    factory.__name__ = f"make_{name}"
    return factory


def env_from_env_args(env_args: dict, **overrides) -> SimEnv:
    """Rebuild the env a robomimic ``env_args`` records (``tasks.task_for_env_args``).

    Our files: ``RobosuiteEnv.from_env_args`` / ``LiberoEnv.from_env_args``; LIBERO's own
    files (a ``bddl_file_name``, no ``libero`` key): ``LiberoEnv`` of the matched task with its
    defaults (their recorded cameras and renderer flags are not ours).

    Args:
        env_args: robomimic env metadata (``read_env_args``).
        **overrides: keyword arguments for the env (e.g. ``horizon``).
    """
    from crest_train.envs.tasks import task_for_env_args

    task = task_for_env_args(env_args)
    if _LIBERO_TASK.match(task) is None:
        from crest_train.envs.robosuite_env import RobosuiteEnv

        return RobosuiteEnv.from_env_args(env_args, **overrides)
    from crest_train.envs.libero_env import LiberoEnv

    if env_args.get("libero"):
        return LiberoEnv.from_env_args(env_args, **overrides)
    return LiberoEnv(task, **overrides)
