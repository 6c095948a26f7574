"""Success rates and episode lengths of the scripted experts under executed-action noise.

Run ``python -m scripts.measure_experts --tasks lift stack pick_place_can door
--seeds 50 --noise 0 0.1 0.2 0.3``: prints a markdown table (success rate, mean steps per
episode, simulated ms per step) per task and noise level. Noise is Gaussian, added to the six
arm dims of the executed action (the gripper stays clean), drawn from
``default_rng(10_000 + seed)``; episodes start from ``env.reset(seed)`` and end on success or
at the task's horizon.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from crest_train.tasks import SUITES, make_env, make_expert


@dataclass(frozen=True)
class Rate:
    """Outcome of one (task, noise) cell.

    Attributes:
        task: task name.
        noise: std of the Gaussian added to the executed arm action dims.
        successes: successful episodes.
        episodes: episodes run.
        mean_steps: mean control steps per episode (successes end early).
        ms_per_step: wall milliseconds per control step (expert + sim).
    """

    task: str
    noise: float
    successes: int
    episodes: int
    mean_steps: float
    ms_per_step: float

    @property
    def rate(self) -> float:
        """Success fraction."""
        return self.successes / self.episodes


def run_episode(env, expert, seed: int, noise: float = 0.0) -> tuple[bool, int]:
    """One expert episode from ``env.reset(seed)``; returns (success, steps)."""
    env.reset(seed)
    expert.reset()
    rng = np.random.default_rng(10_000 + seed)
    steps = 0
    while steps < env.horizon and not env.success():
        action = expert.action(env)
        if noise:
            action[:6] += rng.normal(0.0, noise, 6)
        env.step(np.clip(action, -1.0, 1.0))
        steps += 1
    return env.success(), steps


def measure(env, task: str, seeds, noise: float) -> Rate:
    """Run the task's default expert over ``seeds`` at ``noise``."""
    expert = make_expert(task)
    start = time.perf_counter()
    results = [run_episode(env, expert, seed, noise) for seed in seeds]
    wall = time.perf_counter() - start
    steps = sum(n for _, n in results)
    return Rate(
        task=task,
        noise=noise,
        successes=sum(ok for ok, _ in results),
        episodes=len(results),
        mean_steps=steps / len(results),
        ms_per_step=1000.0 * wall / max(steps, 1),
    )


def table(rates: list[Rate]) -> str:
    """Markdown table, one row per (task, noise)."""
    lines = [
        "| task | noise std | success | rate | mean steps | ms / step |",
        "|---|---|---|---|---|---|",
    ]
    for r in rates:
        lines.append(
            f"| {r.task} | {r.noise:g} | {r.successes}/{r.episodes} | {r.rate:.2f} "
            f"| {r.mean_steps:.1f} | {r.ms_per_step:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(SUITES["suite_default"]))
    parser.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3])
    args = parser.parse_args(argv)
    rates = []
    for task in args.tasks:
        env = make_env(task)
        for noise in args.noise:
            rates.append(measure(env, task, range(args.seeds), noise))
            print(table(rates[-1:]).splitlines()[-1], flush=True)
        env.close()
    print()
    print(table(rates))


if __name__ == "__main__":
    main()
