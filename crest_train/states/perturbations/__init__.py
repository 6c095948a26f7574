"""Perturbation families: one module each, one registry (:data:`PERTURBATIONS`).

A family maps (env at a verified state, sigma, rng) to a perturbed state in place and returns
what it changed (the fidelity audit's measurements). Each module of :data:`BUILTIN` registers
its family with ``@PERTURBATIONS.register(name)``; the registry imports them on first lookup.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.registry import Registry

Perturbation = Callable[[SimEnv, float, np.random.Generator], dict[str, float]]
"""``(env, sigma in the family's unit, rng) -> measurements``; perturbs ``env`` in place."""

BUILTIN = ("action_noise", "controller_realized", "object_xy", "robot_joint", "start")
"""The modules of ``crest_train.states.perturbations`` that register a family."""


def _load_builtin() -> None:
    for name in BUILTIN:
        importlib.import_module(f"crest_train.states.perturbations.{name}")


PERTURBATIONS: Registry[Perturbation] = Registry("perturbation family", loader=_load_builtin)
"""Family name -> its :data:`Perturbation` (``PERTURBATIONS.get("robot_joint")``)."""
