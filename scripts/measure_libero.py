"""Success of the LIBERO scripted experts from the official initial states.

Run ``python -m scripts.measure_libero --starts 20``: per task, episodes from
``env.reset(official_seed(k))`` (official initial state ``k`` plus OFT's 10 settle steps), ``k`` in
``0..starts-1``, the task's default expert acting until the object(s) are released in place
or the suite's OFT step limit (the env's horizon: 280 for libero_object, 520 for libero_10).
Prints a markdown table per task:

* ``LIBERO success``: LIBERO's ``check_success()`` held after some step within the limit (OFT's
  criterion, which is ``LiberoEnv.success()``; it may fire while the object is still held);
* ``released``: it held with no goal object in the gripper (the expert let go) within the
  limit;
* mean policy steps to the first LIBERO success and to the release (over the successes),
  and wall milliseconds per step (expert + sim).

``--sampled``: the starts of demo seeds ``0..starts-1`` instead (BDDL placement samplers, the
starts scripted demos are recorded from; ``LiberoEnv`` ``starts="split"``).

``--varied``: episode ``k`` is run by ``make_varied_expert(task, k)`` (the seeded variation
``demos.variation=true`` records demo seed ``k`` with) instead of the default expert.

Noise (``--noise``, default 0) is Gaussian, added to the six executed arm action dims, drawn
from ``default_rng(10_000 + k)``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from crest_train.tasks import make_env, make_expert
from crest_train.tasks.libero import BASKET_TASKS
from crest_train.tasks.libero.basket import goal_objects_held


@dataclass(frozen=True)
class Episode:
    """One expert episode.

    Attributes:
        start: official initial state index.
        first_success: policy steps to the first LIBERO success, or None.
        released: policy steps to a success with no goal object held, or None.
        steps: policy steps run.
    """

    start: int
    first_success: int | None
    released: int | None
    steps: int


def run_episode(
    env, expert, k: int, noise: float = 0.0, sampled: bool = False, varied: bool = False
) -> Episode:
    """One episode from official start ``k`` until released success or the env's horizon.

    ``sampled``: from the sampled start of demo seed ``k`` instead. ``varied``: ``expert``
    is replaced by ``make_varied_expert(env.task, k)``.
    """
    from crest_train.envs.libero_env import official_seed

    if varied:
        from crest_train.tasks.variation import make_varied_expert

        expert = make_varied_expert(env.task, k)

    env.reset(k if sampled else official_seed(k))
    expert.reset()
    rng = np.random.default_rng(10_000 + k)
    first = released = None
    t = 0
    while t < env.horizon and released is None:
        action = expert.action(env)
        if noise:
            action[:6] += rng.normal(0.0, noise, 6)
        env.step(np.clip(action, -1.0, 1.0))
        t += 1
        if env.success():
            first = t if first is None else first
            released = t if not goal_objects_held(env) else None
    return Episode(k, first, released, t)


def _mean(xs: list[int | None]) -> float:
    vals = [x for x in xs if x is not None]
    return float(np.mean(vals)) if vals else float("nan")


def row(task: str, episodes: list[Episode], wall_s: float, noise: float) -> str:
    """One markdown table row."""
    n = len(episodes)
    ok = sum(e.first_success is not None for e in episodes)
    rel = sum(e.released is not None for e in episodes)
    steps = sum(e.steps for e in episodes)
    failed = [e.start for e in episodes if e.first_success is None]
    return (
        f"| {task} | {noise:g} | {ok}/{n} ({ok / n:.2f}) | {rel}/{n} ({rel / n:.2f}) "
        f"| {_mean([e.first_success for e in episodes]):.0f} "
        f"| {_mean([e.released for e in episodes]):.0f} "
        f"| {1000 * wall_s / max(steps, 1):.1f} | {failed or '-'} |"
    )


HEADER = (
    "| task | noise std | LIBERO success | released | steps to success | steps to release "
    "| ms / step | failed starts |\n|---|---|---|---|---|---|---|---|"
)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(BASKET_TASKS))
    parser.add_argument("--starts", type=int, default=20, help="official initial states 0..N-1")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0])
    parser.add_argument(
        "--sampled",
        action="store_true",
        help="sampled starts of demo seeds 0..N-1 (the demos' starts) instead of official ones",
    )
    parser.add_argument(
        "--varied",
        action="store_true",
        help="make_varied_expert(task, k) for episode k (what demos.variation=true records)",
    )
    args = parser.parse_args(argv)
    rows = []
    t0 = time.perf_counter()
    for task in args.tasks:
        env = make_env(task)
        expert = make_expert(task)
        for noise in args.noise:
            start = time.perf_counter()
            eps = [
                run_episode(env, expert, k, noise, args.sampled, args.varied)
                for k in range(args.starts)
            ]
            rows.append(row(task, eps, time.perf_counter() - start, noise))
            print(rows[-1], flush=True)
        env.close()
    print(f"\n{HEADER}\n" + "\n".join(rows))
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
