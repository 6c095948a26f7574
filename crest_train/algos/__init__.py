"""Training interventions ("stages"): one module each, one registry.

Every algo is a :class:`~crest_train.algos.base.Stage`: ``train(ctx) -> StageResult`` turns the
current policy, the CREST reset source (verified train-split states x perturbed neighbourhoods)
and an expert into a new policy under a recorded budget.
"""

from __future__ import annotations

from collections.abc import Callable

_ALGOS: dict[str, Callable] = {}


def register_algo(name: str):
    """Class decorator registering a Stage subclass under ``name``."""

    def deco(cls):
        if name in _ALGOS:
            raise ValueError(f"algo '{name}' registered twice")
        cls.name = name
        _ALGOS[name] = cls
        return cls

    return deco


def known_algos() -> list[str]:
    """Sorted registered names."""
    return sorted(_ALGOS)


def make_algo(name: str, cfg):
    """Build the registered algo ``name`` with its config; a miss lists the known names."""
    if name not in _ALGOS:
        raise ValueError(f"unknown algo '{name}'; known: {', '.join(known_algos())}")
    return _ALGOS[name](cfg)


from crest_train.algos import (  # noqa: E402,F401  (registers)
    bc,
    dagger,
    dart,
    filtered_bc,
    residual_rl,
)
