"""Simulator backends behind the ``SimEnv`` protocol: robosuite, LIBERO, fast stepping, cameras.

Importing this package imports no simulator; a backend imports robosuite when an env is built.
Tasks (which spec, expert, instruction) are plugins in ``crest_train.tasks``.
"""

from crest_train.envs.base import (
    ACTION_KEY,
    ENV_STATE_KEY,
    STATE_KEY,
    Observation,
    SimEnv,
    SimState,
)
from crest_train.envs.spec import ROBOT_STATE_KEYS, TaskSpec

__all__ = [
    "ACTION_KEY",
    "ENV_STATE_KEY",
    "ROBOT_STATE_KEYS",
    "STATE_KEY",
    "Observation",
    "SimEnv",
    "SimState",
    "TaskSpec",
]
