"""Open-loop replay of a recorded demo, and the start of a demo (exact when possible)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.envs.base import Observation, SimEnv
from crest_train.states.demo import Demo


def start_demo(env: SimEnv, demo: Demo) -> Observation:
    """Put ``env`` at the demo's first state.

    Our own files carry an exact snapshot (bitwise prefix replay). Files recorded elsewhere
    start as stock robosuite / robomimic play them back: ``env.reset_to_demo_start(states[0],
    model_file)`` (``RobosuiteEnv``'s). Envs without that method, or demos without a model
    XML, fall back to ``reset_to_flat(states[0], model_file or None)``.
    """
    if demo.init_snapshot is not None:
        return env.restore(demo.init_snapshot)
    stock = getattr(env, "reset_to_demo_start", None)
    if stock is not None and demo.model_file:
        return stock(demo.states[0], demo.model_file)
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
        obs: with ``observe``, observation key -> the T observations seen before each action
            (a list of arrays per key); else None.
    """

    demo: str
    deviation: np.ndarray
    success: bool
    success_step: int
    obs: dict[str, list[np.ndarray]] | None = None

    @property
    def max_deviation(self) -> float:
        """Largest per-step deviation."""
        return float(self.deviation.max()) if self.deviation.size else 0.0


def replay_demo(
    env: SimEnv, demo: Demo, observe: bool = False, started: Observation | None = None
) -> ReplayReport:
    """Replay ``demo.actions`` open-loop from the demo's first state (``start_demo``).

    Args:
        env: an env of the demo's task (for files recorded elsewhere: the env the file records).
        demo: the demo.
        observe: also keep the observation before every action (``ReplayReport.obs``).
        started: the observation ``start_demo(env, demo)`` returned when the caller has just
            started the demo itself (then it is not started again).
    """
    obs = start_demo(env, demo) if started is None else started
    seen: dict[str, list[np.ndarray]] | None = {k: [] for k in obs} if observe else None
    dev = np.zeros(demo.length)
    success_step = -1
    for t, action in enumerate(demo.actions):
        flat = env.flat_state()
        n = min(flat.size, demo.states.shape[1])
        dev[t] = float(np.max(np.abs(flat[:n] - demo.states[t, :n])))
        if seen is not None:
            for k, v in obs.items():
                seen[k].append(v)
        obs = env.step(action)
        if success_step < 0 and env.success():
            success_step = t + 1
    return ReplayReport(demo.name, dev, success_step >= 0, success_step, seen)
