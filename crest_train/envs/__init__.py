"""Simulator backends behind the ``SimEnv`` protocol, a task registry and gymnasium ids.

Importing this package registers the gymnasium ids (``crest_train/Lift-v0``) but does not
import robosuite; that happens when an env is built.
"""

from crest_train.envs import gym_env  # noqa: F401  (registers gymnasium ids)
from crest_train.envs.base import (
    ACTION_KEY,
    ENV_STATE_KEY,
    STATE_KEY,
    Observation,
    SimEnv,
    SimState,
)
from crest_train.envs.registry import TASKS, known_tasks, make_env, register_task
from crest_train.envs.tasks import SUITES, TASK_SPECS, TaskSpec, known_suites

__all__ = [
    "ACTION_KEY",
    "ENV_STATE_KEY",
    "STATE_KEY",
    "TASKS",
    "SUITES",
    "TASK_SPECS",
    "Observation",
    "SimEnv",
    "SimState",
    "TaskSpec",
    "known_suites",
    "known_tasks",
    "make_env",
    "register_task",
]
