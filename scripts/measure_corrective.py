"""Recovery of the demo-tracking corrective expert from joint-perturbed mid-task states.

Run ``python -m scripts.measure_corrective --tasks lift stack pick_place_can
door --demos 5 --sigma 0.03 --seeds 2``. Per task: scripted demos from seeds 0.. (
``generate_demos``), prefix-replay candidates at phases {0.25, 0.5, 0.75}, candidates whose
zero-action control already fires the predicate dropped, then ``robot_joint`` noise of std
``sigma`` rad with noise rng ``default_rng(seed)`` for seed in 0..seeds-1. From each perturbed
state three recoveries get ``remaining + 40`` control steps (success = predicate fires at any
step): (a) ``DemoTrackingExpert`` on the candidate's demo from index k, (b) the task's scripted
expert closed-loop, (c) the demo's recorded suffix open-loop (then zero actions). Prints a
markdown table per task and phase.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from crest_train.datasets.generate import generate_demos
from crest_train.states.candidates import build_candidates, suffix_succeeds
from crest_train.states.corrective import DemoTrackingExpert, TrackingParams
from crest_train.states.perturbations.robot_joint import robot_joint
from crest_train.tasks import make_env, make_expert

METHODS = ("corrective", "scripted", "open_loop")
BUFFER = 40
"""Extra control steps past the demo's remaining steps."""


def _rollout(env, policy, steps: int) -> bool:
    """Run ``policy(env) -> action`` for up to ``steps``; True once the predicate fires."""
    if env.success():
        return True
    for _ in range(steps):
        env.step(policy(env))
        if env.success():
            return True
    return False


def measure_task(
    task: str,
    n_demos: int,
    sigma: float,
    seeds: int,
    phases,
    params: TrackingParams | None = None,
    methods=METHODS,
) -> dict:
    """Successes per (phase, method) and counts for one task.

    Args:
        task: task name.
        n_demos: scripted demos (seeds 0..).
        sigma: joint noise std, rad.
        seeds: noise seeds 0..seeds-1.
        phases: prefix phases.
        params: corrective-expert parameters (defaults if None).
        methods: which of ``METHODS`` to run.

    Returns:
        ``{phase: {method: successes, "n": trials}}``.
    """
    demos = generate_demos(lambda: make_env(task), make_expert(task), n_demos, 0, progress=False)
    by_name = {d.name: d for d in demos}
    env = make_env(task)
    cands = build_candidates(env, demos, phases, progress=False)
    zero = np.zeros((10, 7))
    trackers = {d.name: DemoTrackingExpert(d, params=params) for d in demos}
    scripted = make_expert(task)
    out: dict = defaultdict(lambda: defaultdict(int))
    for c in cands:
        if suffix_succeeds(env, c.state, zero):
            continue  # trivially terminal: not a recovery test
        demo = by_name[c.demo]
        budget = c.remaining + BUFFER
        suffix = np.concatenate([demo.actions[c.k :], np.zeros((BUFFER, 7))])
        for seed in range(seeds):
            out[c.phase]["n"] += 1
            for method in methods:
                env.restore(c.state)
                robot_joint(env, sigma, np.random.default_rng(seed))
                if method == "corrective":
                    tracker = trackers[c.demo]
                    tracker.track(demo, c.k)
                    ok = _rollout(env, tracker.action, budget)
                elif method == "scripted":
                    scripted.reset()
                    ok = _rollout(env, scripted.action, budget)
                else:
                    it = iter(suffix)
                    ok = _rollout(env, lambda _e, it=it: next(it), budget)
                out[c.phase][method] += int(ok)
    env.close()
    return out


def table(task: str, counts: dict) -> str:
    """Markdown table: one row per phase plus an ``all`` row."""
    lines = [
        f"| {task} phase | n | corrective | scripted | open-loop suffix |",
        "|---|---|---|---|---|",
    ]
    rows = sorted(counts.items())
    total = {m: sum(c[m] for _, c in rows) for m in (*METHODS, "n")}
    for phase, c in [*rows, ("all", total)]:
        n = c["n"]
        cells = " | ".join(f"{c[m]}/{n} ({c[m] / max(n, 1):.2f})" for m in METHODS)
        label = phase if phase == "all" else f"{phase:g}"
        lines.append(f"| {label} | {n} | {cells} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["lift", "stack", "pick_place_can", "door"])
    parser.add_argument("--demos", type=int, default=5, help="scripted demos per task")
    parser.add_argument("--sigma", type=float, default=0.03, help="joint noise std, rad")
    parser.add_argument("--seeds", type=int, default=2, help="noise seeds 0..N-1")
    parser.add_argument("--phases", type=float, nargs="+", default=[0.25, 0.5, 0.75])
    parser.add_argument("--lookahead", type=int, default=None)
    parser.add_argument("--max-servo-steps", type=int, default=None)
    parser.add_argument("--pos-tol", type=float, default=None, help="metres")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    args = parser.parse_args(argv)
    overrides = {
        k: v
        for k, v in (
            ("lookahead", args.lookahead),
            ("max_servo_steps", args.max_servo_steps),
            ("pos_tol", args.pos_tol),
        )
        if v is not None
    }
    params = TrackingParams(**overrides)
    print(f"corrective params: {params}")
    for task in args.tasks:
        start = time.perf_counter()
        counts = measure_task(
            task, args.demos, args.sigma, args.seeds, args.phases, params, tuple(args.methods)
        )
        print(f"\n{task} ({time.perf_counter() - start:.0f} s)\n", flush=True)
        print(table(task, counts), flush=True)


if __name__ == "__main__":
    main()
