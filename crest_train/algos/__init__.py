"""Training interventions ("stages"): one module each, one registry.

Every algo is a :class:`~crest_train.algos.base.Stage`: ``train(ctx) -> StageResult`` turns the
current policy, the CREST reset source (verified train-split states x perturbed neighbourhoods)
and an expert into a new policy under a recorded budget. Each module registers its Stage class
in :data:`ALGOS` and declares the algorithm's config dataclass (an ``AlgoConfig`` subclass) as
the class's ``config``; ``ALGOS.make(name, cfg)`` builds one.
"""

from __future__ import annotations

import importlib

from crest_train.registry import Registry

BUILTIN = ("bc", "dagger", "dart", "filtered_bc", "residual_rl")
"""The modules of ``crest_train.algos`` that register an algo."""


def _load_builtin() -> None:
    for name in BUILTIN:
        importlib.import_module(f"crest_train.algos.{name}")


ALGOS: Registry[type] = Registry("algo", loader=_load_builtin)
"""Algo name -> its Stage class (``cls.config`` is its config dataclass)."""


def algo_schemas() -> dict[str, type]:
    """Algo name -> its config dataclass, for the ConfigStore (``algo/<name>_schema``)."""
    return {name: cls.config for name, cls in ALGOS.items()}
