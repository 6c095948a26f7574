"""Task plugins: the task registry, building envs and experts by task name, the suites.

Each built-in task is one module of this package defining ``TASK`` (a ``base.Task``: its
robosuite ``TaskSpec``, scripted expert, instruction, observation dims, demo variation and
gymnasium id); the registry finds the modules itself, so adding a built-in task is adding its
module (plus its ``conf/task/<name>.yaml`` and a test). LIBERO's tasks (``libero_<suite>/<i>``)
are resolved by name (``tasks.libero``). Importing this package imports no simulator; the
first lookup imports the task modules (numpy, scipy), building an env imports its simulator.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

from crest_train.envs.base import SimEnv
from crest_train.registry import Registry
from crest_train.tasks import libero
from crest_train.tasks.base import Expert, Task

SUPPORT_MODULES = frozenset({"base", "control", "grasping", "gym_env", "libero", "variation"})
"""Modules of this package that are not task modules."""


def _discover() -> None:
    """Register the ``TASK`` of every task module of this package."""
    for info in pkgutil.iter_modules(__path__):
        if info.name in SUPPORT_MODULES:
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        task = getattr(module, "TASK", None)
        if not isinstance(task, Task):
            raise TypeError(f"task module {module.__name__} defines no TASK = Task(...)")
        TASKS.register(task.name, task)


TASKS: Registry[Task] = Registry("task", loader=_discover)
"""Task name -> ``Task`` plugin (built-ins listed; LIBERO's resolved by name)."""
TASKS.add_resolver(libero.PATTERN)(libero.resolve)

SUITES: dict[str, tuple[str, ...]] = {
    "suite_default": ("lift", "stack", "pick_place_can", "door"),
    **libero.SUITES,
}
"""Named task suites: suite name -> task names, in run order (``tasks.libero.SUITES``)."""


def known_suites() -> list[str]:
    """Sorted names of the task suites."""
    return sorted(SUITES)


def make_env(task: str, **kwargs) -> SimEnv:
    """A fresh env of ``task``.

    Args:
        task: task name (``lift``, ``libero_object/3``).
        **kwargs: passed to the task's env factory (``horizon``, ``cameras``, backend kwargs).

    Raises:
        ValueError: ``unknown task '<task>'; known: ...``.
    """
    return TASKS.get(task).make_env(**kwargs)


def has_expert(task: str) -> bool:
    """Whether ``task`` is a known task with a scripted expert (imports no simulator)."""
    plugin = TASKS.find(task)
    return plugin is not None and plugin.expert_factory is not None


def expert_tasks() -> list[str]:
    """The registered tasks with experts (sorted), then the suites' other ones (in order)."""
    names = [name for name, plugin in TASKS.items() if plugin.expert_factory is not None]
    for suite in SUITES.values():
        names += [t for t in suite if t not in names and has_expert(t)]
    return names


def make_expert(task: str, **kwargs: Any) -> Expert:
    """The scripted expert of ``task`` (``reset()``, ``action(env)``, ``phase``).

    Args:
        task: task name (``lift``, ``libero_object/3``).
        **kwargs: passed to the expert (``params``, ``rng``).

    Raises:
        ValueError: ``task`` has no expert.
    """
    plugin = TASKS.find(task)
    if plugin is None or plugin.expert_factory is None:
        raise ValueError(f"no expert for task {task!r}; known: {', '.join(expert_tasks())}")
    return plugin.expert_factory(**kwargs)


def task_for_env_name(env_name: str) -> Task:
    """The registered task whose robosuite class name is ``env_name`` (``Lift``).

    Raises:
        ValueError: no registered task uses this robosuite environment.
    """
    for _, plugin in TASKS.items():
        if plugin.spec is not None and plugin.spec.env_name == env_name:
            return plugin
    known = ", ".join(sorted(p.spec.env_name for _, p in TASKS.items() if p.spec is not None))
    raise ValueError(f"unsupported robosuite env_name {env_name!r}; supported: {known}")


def task_for_env_args(env_args: dict) -> str:
    """The task name a robomimic ``env_args`` records.

    LIBERO files: ``tasks.libero.task_for_env_args``; robosuite files by ``env_name``.

    Raises:
        ValueError: no known task matches.
    """
    return libero.task_for_env_args(env_args) or task_for_env_name(env_args["env_name"]).name


def env_from_env_args(env_args: dict, **overrides) -> SimEnv:
    """Rebuild the env a robomimic ``env_args`` records (``task_for_env_args``'s task).

    Args:
        env_args: robomimic env metadata (``read_env_args``).
        **overrides: keyword arguments for the env (e.g. ``horizon``).
    """
    return TASKS.get(task_for_env_args(env_args)).rebuild_env(env_args, **overrides)


__all__ = [
    "SUITES",
    "TASKS",
    "Expert",
    "Task",
    "env_from_env_args",
    "expert_tasks",
    "has_expert",
    "known_suites",
    "make_env",
    "make_expert",
    "task_for_env_args",
    "task_for_env_name",
]
