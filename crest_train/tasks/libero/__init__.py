"""The LIBERO task family: ``libero_<suite>/<i>``, resolved by name; its suites and expert.

Every LIBERO task resolves to a ``Task`` whose env is ``LiberoEnv(name)`` (which builds its
spec from the BDDL file); the basket tasks (``BASKET_TASKS``) have the scripted basket expert
(``tasks.libero.basket``). Nothing here imports LIBERO or the LIBERO backend until an env or
an expert is built.
"""

from __future__ import annotations

from functools import cache, partial
from typing import Any

from crest_train.envs.base import SimEnv
from crest_train.envs.libero_eval import is_libero_task
from crest_train.tasks.base import Expert, Task

PATTERN = "libero_<suite>/<i>"
"""The names this family resolves (``libero_object/3``, ``libero_10/7``)."""

BASKET_TASKS = (
    *(f"libero_object/{i}" for i in range(10)),
    "libero_10/0",
    "libero_10/1",
    "libero_10/7",
)
"""LIBERO tasks whose goal is only ``In <object> <basket>_contain_region`` (checked at run)."""

SUITES: dict[str, tuple[str, ...]] = {
    "libero_object": tuple(f"libero_object/{i}" for i in range(10)),
    "libero_10": ("libero_10/0", "libero_10/1", "libero_10/7"),
}
"""The LIBERO suites with scripted experts: all ten of ``libero_object`` and the three
two-object basket tasks of ``libero_10`` (0: alphabet soup and tomato sauce, 1: cream cheese
box and butter, 7: alphabet soup and cream cheese box). Their horizons are OFT's per-suite step
limits (``libero_eval.TASK_MAX_STEPS``)."""


def _make_env(name: str, **kwargs) -> SimEnv:
    from crest_train.envs.libero_env import LiberoEnv

    return LiberoEnv(name, **kwargs)


def _rebuild_env(name: str, env_args: dict, **overrides) -> SimEnv:
    """Our files: ``LiberoEnv.from_env_args``; LIBERO's own (no ``libero`` key): the defaults."""
    from crest_train.envs.libero_env import LiberoEnv

    if env_args.get("libero"):
        return LiberoEnv.from_env_args(env_args, **overrides)
    return LiberoEnv(name, **overrides)


def _basket_expert(**kwargs: Any) -> Expert:
    from crest_train.tasks.libero.basket import LiberoBasketExpert

    return LiberoBasketExpert(**kwargs)


@cache
def resolve(name: str) -> Task | None:
    """The plugin of LIBERO task ``name`` (``libero_<suite>/<i>``), else None; imports nothing."""
    if not is_libero_task(name):
        return None
    return Task(
        name=name,
        env_factory=partial(_make_env, name),
        rebuild_env=partial(_rebuild_env, name),
        expert_factory=_basket_expert if name in BASKET_TASKS else None,
    )


def task_for_env_args(env_args: dict) -> str | None:
    """The LIBERO task a robomimic ``env_args`` records, or None (not a LIBERO file).

    Our files carry ``env_args["libero"]["task"]``; LIBERO's own files (no such key, a
    ``bddl_file_name`` in ``env_kwargs``) are matched by their BDDL file
    (``libero_env.task_for_bddl``, imports LIBERO).
    """
    libero = env_args.get("libero") or {}
    if libero.get("task"):
        return str(libero["task"])
    bddl = (env_args.get("env_kwargs") or {}).get("bddl_file_name")
    if not bddl:
        return None
    from crest_train.envs.libero_env import task_for_bddl

    return task_for_bddl(str(bddl))
