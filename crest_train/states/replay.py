"""Open-loop replay of a recorded demo, and the start of a demo (exact when possible)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.envs.base import Observation, SimEnv
from crest_train.states.demo import Demo


def start_demo(env: SimEnv, demo: Demo) -> Observation:
    """Put ``env`` at the demo's first state.

    Our own files carry an exact snapshot (bitwise prefix replay); foreign robomimic files are
    started robomimic-style from ``states[0]`` and ``model_file``.
    """
    if demo.init_snapshot is not None:
        return env.restore(demo.init_snapshot)
    return env.reset_to_flat(demo.states[0], demo.model_file or None)


@dataclass(frozen=True)
class ReplayReport:
    """Result of replaying a demo's actions open-loop from its first state.

    Attributes:
        demo: demo name.
        deviation: per-step max-abs difference between replayed and recorded flattened
            states, (T,) float64 (``deviation[t]`` compares the state before ``actions[t]``).
        success: whether the task predicate fired at any step of the replay.
        success_step: first step (1-based count of actions) at which it fired, or -1.
    """

    demo: str
    deviation: np.ndarray
    success: bool
    success_step: int

    @property
    def max_deviation(self) -> float:
        """Largest per-step deviation."""
        return float(self.deviation.max()) if self.deviation.size else 0.0


def replay_demo(env: SimEnv, demo: Demo) -> ReplayReport:
    """Replay ``demo.actions`` open-loop from the demo's first state."""
    start_demo(env, demo)
    dev = np.zeros(demo.length)
    success_step = -1
    for t, action in enumerate(demo.actions):
        flat = env.flat_state()
        n = min(flat.size, demo.states.shape[1])
        dev[t] = float(np.max(np.abs(flat[:n] - demo.states[t, :n])))
        env.step(action)
        if success_step < 0 and env.success():
            success_step = t + 1
    return ReplayReport(demo.name, dev, success_step >= 0, success_step)
