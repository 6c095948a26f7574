"""The task plugin: everything task-specific about one task, in one ``Task``.

A built-in task is one module of this package defining ``TASK`` (``robosuite_task``: its
``TaskSpec``, scripted expert, instruction, observation dims, demo variation, gymnasium id);
the registry (``crest_train.tasks.TASKS``), the gymnasium ids, the LeRobot export and the
demo variation read it from there. Task families too many to list (LIBERO) resolve a ``Task``
by name. Nothing here imports a simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.envs.spec import TaskSpec

if TYPE_CHECKING:
    from crest_train.tasks.variation import DemoVariation


class Expert(Protocol):
    """A closed-loop scripted expert: the action of any state, read from the simulator.

    Attributes:
        phase: name of the phase of the last ``action`` (``approach``, ``lift``, ...).
    """

    phase: str

    def reset(self) -> None:
        """Forget the short-term memory (at episode start or when taking over)."""
        ...

    def action(self, env: Any) -> np.ndarray:
        """The action (7,) in [-1, 1] for the env's current state; the sim is not changed."""
        ...


@dataclass(frozen=True)
class Task:
    """One task plugin.

    Attributes:
        name: task name (``lift``, ``libero_object/3``).
        env_factory: ``(**kwargs) -> SimEnv`` (``horizon``, ``cameras``, backend kwargs).
        rebuild_env: ``(env_args, **overrides) -> SimEnv``: the env a robomimic ``env_args``
            of this task records.
        expert_factory: ``(params=None, rng=None) -> Expert``, or None (no scripted expert).
        instruction: default language instruction ("" when the env carries its own).
        obs_dims: (``observation.state``, ``observation.environment_state``) sizes, or None
            when only a built env knows them.
        variation: default demo variation (``tasks.variation``); None: ``DEFAULT_VARIATION``.
        gym_id: registered gymnasium id ("" for none).
        spec: the robosuite backend's spec (None for tasks whose backend builds its own).
    """

    name: str
    env_factory: Callable[..., SimEnv]
    rebuild_env: Callable[..., SimEnv]
    expert_factory: Callable[..., Expert] | None = None
    instruction: str = ""
    obs_dims: tuple[int, int] | None = None
    variation: DemoVariation | None = None
    gym_id: str = ""
    spec: TaskSpec | None = None

    def make_env(self, **kwargs) -> SimEnv:
        """A fresh env of this task (``**kwargs`` to its factory)."""
        return self.env_factory(**kwargs)


def robosuite_task(
    spec: TaskSpec,
    expert: Callable[..., Expert],
    instruction: str,
    obs_dims: tuple[int, int],
    gym_id: str,
    variation: DemoVariation | None = None,
) -> Task:
    """The plugin of a built-in robosuite task: ``RobosuiteEnv(spec)``, imported lazily.

    Args:
        spec: how the robosuite backend builds and observes the task.
        expert: the scripted expert class (or factory).
        instruction: default language instruction.
        obs_dims: (state, environment-state) observation sizes (checked against the sim).
        gym_id: gymnasium id (``crest_train/<Name>-v0``).
        variation: default demo variation where it differs from ``DEFAULT_VARIATION``.
    """

    def make(**kwargs) -> SimEnv:
        from crest_train.envs.robosuite_env import RobosuiteEnv

        return RobosuiteEnv(spec, **kwargs)

    def rebuild(env_args: dict, **overrides) -> SimEnv:
        from crest_train.envs.robosuite_env import RobosuiteEnv

        return RobosuiteEnv.from_env_args(env_args, spec, **overrides)

    make.__name__, rebuild.__name__ = f"make_{spec.name}", f"rebuild_{spec.name}"
    return Task(
        name=spec.name,
        env_factory=make,
        rebuild_env=rebuild,
        expert_factory=expert,
        instruction=instruction,
        obs_dims=obs_dims,
        variation=variation,
        gym_id=gym_id,
        spec=spec,
    )
