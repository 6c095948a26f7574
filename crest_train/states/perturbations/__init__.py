"""Perturbation families: one module each, one registry.

A family maps (env at a verified state, sigma, rng) to a perturbed state in place and returns
what it changed (the fidelity audit's measurements).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from crest_train.envs.base import SimEnv

Perturbation = Callable[[SimEnv, float, np.random.Generator], dict[str, float]]
_FAMILIES: dict[str, Perturbation] = {}


def register_perturbation(name: str) -> Callable[[Perturbation], Perturbation]:
    """Decorator registering a perturbation family under ``name``."""

    def deco(fn: Perturbation) -> Perturbation:
        if name in _FAMILIES:
            raise ValueError(f"perturbation family '{name}' registered twice")
        _FAMILIES[name] = fn
        return fn

    return deco


def make_perturbation(name: str) -> Perturbation:
    """The registered family ``name``; a miss lists the known ones."""
    if name not in _FAMILIES:
        raise ValueError(
            f"unknown perturbation family '{name}'; known: {', '.join(sorted(_FAMILIES))}"
        )
    return _FAMILIES[name]


def known_perturbations() -> list[str]:
    """Sorted registered names."""
    return sorted(_FAMILIES)


from crest_train.states.perturbations import (  # noqa: E402,F401  (registers)
    action_noise,
    controller_realized,
    object_xy,
    robot_joint,
    start,
)
