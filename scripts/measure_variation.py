"""Success, episode length and state diversity of the varied vs the default scripted experts.

Run ``python -m scripts.measure_variation --tasks lift stack pick_place_can
door --seeds 50``: per task, the default expert (``make_expert(task)``) and the varied one
(``make_varied_expert(task, seed)``, ``default_variation(task)`` with any flags' overrides)
from ``env.reset(seed)``, seeds 0..N-1, clean and at each ``--noise`` std (measure.py's
protocol: Gaussian on the six executed arm dims, ``default_rng(10_000 + seed)``; episodes end
on success or at the horizon). Diversity: ``median_nn_distance`` of the arm qpos (rad) at
step ``floor(tau * T)`` (T = actions to success, as ``build_candidates`` picks audit states)
for tau in {0.25, 0.5, 0.75}, over the clean successful episodes, grouped by tau; on the
first 10 successes (the audit's scale: 10 demos x 3 phases) and on all of them.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from crest_train.audit.tables import median_nn_distance
from crest_train.tasks import SUITES, make_env, make_expert
from crest_train.tasks.variation import DemoVariation, default_variation, make_varied_expert

PHASES = (0.25, 0.5, 0.75)


@dataclass(frozen=True)
class Episode:
    """One rollout: success, control steps and the arm qpos before each action (T, 7) rad."""

    success: bool
    steps: int
    arm_qpos: np.ndarray


def run_episode(env, expert, seed: int, noise: float = 0.0) -> Episode:
    """One episode from ``env.reset(seed)`` (measure.py's noise protocol)."""
    env.reset(seed)
    expert.reset()
    rng = np.random.default_rng(10_000 + seed)
    idx = np.asarray(env.arm_qpos_indices)
    qs = []
    while len(qs) < env.horizon and not env.success():
        qs.append(env.sim.data.qpos[idx].copy())
        action = np.asarray(expert.action(env), dtype=np.float64).copy()
        if noise:
            action[:6] += rng.normal(0.0, noise, 6)
        env.step(np.clip(action, -1.0, 1.0))
    return Episode(env.success(), len(qs), np.stack(qs) if qs else np.zeros((0, idx.size)))


def phase_states(episodes: list[Episode], limit: int | None = None) -> dict:
    """(tau,) -> (m, 7) arm qpos at ``floor(tau * T)`` of the first ``limit`` successes."""
    ok = [e for e in episodes if e.success][:limit]
    return {(tau,): np.stack([e.arm_qpos[math.floor(tau * e.steps)] for e in ok]) for tau in PHASES}


@dataclass(frozen=True)
class Row:
    """One (task, expert) row: success per noise, mean steps per noise, diversity (rad)."""

    task: str
    expert: str
    successes: dict[float, int]
    mean_steps: dict[float, float]
    episodes: int
    nn_10: float
    nn_all: float
    n_success: int
    seconds: float


def measure(env, task: str, kind: str, seeds, noises, variation: DemoVariation) -> Row:
    """Run the default (``kind="default"``) or varied expert over ``seeds`` at each noise."""

    def expert(seed: int):
        if kind == "default":
            return make_expert(task)
        return make_varied_expert(task, seed, variation)

    start = time.perf_counter()
    successes, steps, clean = {}, {}, []
    for noise in noises:
        eps = [run_episode(env, expert(s), s, noise) for s in seeds]
        successes[noise] = sum(e.success for e in eps)
        steps[noise] = float(np.mean([e.steps for e in eps]))
        if noise == 0:
            clean = eps
    return Row(
        task=task,
        expert=kind,
        successes=successes,
        mean_steps=steps,
        episodes=len(seeds),
        nn_10=median_nn_distance(phase_states(clean, 10)) if clean else float("nan"),
        nn_all=median_nn_distance(phase_states(clean)) if clean else float("nan"),
        n_success=sum(e.success for e in clean),
        seconds=time.perf_counter() - start,
    )


def table(rows: list[Row]) -> str:
    """Markdown table, one row per (task, expert)."""
    noises = list(rows[0].successes)
    head = ["task", "expert"]
    head += [f"success @ {n:g}" for n in noises] + [f"mean steps @ {n:g}" for n in noises]
    head += ["NN rad (10 demos)", "NN rad (all successes)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.task, r.expert]
        cells += [
            f"{r.successes[n]}/{r.episodes} ({r.successes[n] / r.episodes:.2f})" for n in noises
        ]
        cells += [f"{r.mean_steps[n]:.1f}" for n in noises]
        cells += [f"{r.nn_10:.3f}", f"{r.nn_all:.3f} (n={r.n_success})"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def variation_from_args(args: argparse.Namespace, task: str) -> DemoVariation:
    """``default_variation(task)`` with the fields given on the command line replaced."""
    overrides = {
        "via_centre": None if args.via_centre is None else tuple(args.via_centre),
        "via_box": None if args.via_box is None else tuple(args.via_box),
        "via_yaw": None if args.via_yaw is None else tuple(args.via_yaw),
        "via_timeout": args.via_timeout,
        "speed": None if args.speed is None else tuple(args.speed),
        "approach_offset": None if args.approach_offset is None else tuple(args.approach_offset),
        "phase_speeds": args.phase_speeds,
        "expert_rng": False if args.no_expert_rng else None,
    }
    return replace(default_variation(task), **{k: v for k, v in overrides.items() if v is not None})


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(SUITES["suite_default"]))
    parser.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.2], help="besides 0")
    parser.add_argument("--no-default", action="store_true", help="skip the default expert")
    parser.add_argument("--via-centre", type=float, nargs=3)
    parser.add_argument("--via-box", type=float, nargs=3)
    parser.add_argument("--via-yaw", type=float, nargs=2)
    parser.add_argument("--via-timeout", type=int)
    parser.add_argument("--speed", type=float, nargs=2)
    parser.add_argument("--approach-offset", type=float, nargs=2)
    parser.add_argument("--phase-speeds", type=int)
    parser.add_argument("--no-expert-rng", action="store_true")
    args = parser.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    noises = [0.0] + [n for n in args.noise if n != 0]
    rows = []
    for task in args.tasks:
        variation = variation_from_args(args, task)
        print(task, variation, flush=True)
        env = make_env(task)
        for kind in ([] if args.no_default else ["default"]) + ["varied"]:
            rows.append(measure(env, task, kind, seeds, noises, variation))
            print(table(rows[-1:]).splitlines()[-1], f"{rows[-1].seconds:.0f} s", flush=True)
        env.close()
    print()
    print(table(rows))


if __name__ == "__main__":
    main()
