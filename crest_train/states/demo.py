"""The demonstration in memory, the substrate every state is built from.

File formats that read and write it live in ``crest_train.datasets``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from crest_train.envs.base import SimState


@dataclass
class Demo:
    """One demonstration, in memory.

    Attributes:
        name: group name in the file (``demo_0``).
        states: flattened states (T, S) float64; ``states[t]`` is the state before ``actions[t]``.
        actions: executed actions (T, 7) float, in [-1, 1].
        obs: observation key -> (T, D) float32, observed before each action.
        model_file: pre-compile model XML.
        rewards: (T,) float; ``dones``: (T,) int.
        init_snapshot: exact initial SimState if the file carries one.
        labels: optional clean expert labels (T, 7) when ``actions`` were executed with noise.
    """

    name: str
    states: np.ndarray
    actions: np.ndarray
    obs: dict[str, np.ndarray]
    model_file: str
    rewards: np.ndarray
    dones: np.ndarray
    init_snapshot: SimState | None = None
    attrs: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        """Number of actions, T."""
        return int(self.actions.shape[0])
