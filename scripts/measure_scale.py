"""The report's scale audit without a policy: sigma as a fraction of the demo manifold scale.

Run ``python -m scripts.measure_scale --tasks lift stack pick_place_can door``: per task and
demo setting (``--settings default varied``: ``demos.variation`` false / true), the run's own
recipe up to the audit's first rollout, then the report's arithmetic:

1. scripted demos as ``prepare_demos`` makes them (``cache.scripted_demos``: ``demos.n_train
   + demos.n_audit`` successes from ``demos.seed``, failed seeds skipped); the audit split is
   the last ``n_audit``;
2. candidates at ``audit.phases`` by ``audit.construction``, judged (expert suffix and the
   zero-action control, ``audit.zero_steps``) and written as ``verdict_entries``, read back by
   ``report.expert_states`` (valid, not zero-terminal: the verified states' arm qpos, grouped
   by (task, phase));
3. every verified state perturbed as its audit rows are (``PERTURBATIONS[audit.family]``,
   generator ``default_rng(stable_seed(audit.seed, state_id, i))`` for i < ``audit.n_seeds``)
   at each sigma, giving the rows' ``qpos_l2`` (rad);
4. ``tables.scale_audit``: ``manifold_fraction`` = mean ``qpos_l2`` / median same-phase
   nearest-neighbour distance (``tables.median_nn_distance``, rad): the report's "% of
   manifold scale" for a single-task run with the default config.

Also printed: the expert's success rate over the seeds tried (``n / seeds``: how many seeds
``generate_demos`` needed for its successes), the median NN distance per phase, and with
``--windows K`` the fraction on K disjoint windows of ``n_audit`` demos (the audit split is
the last; the others are what the audit would see with other demos, for the spread).
Config fields come from the dataclass defaults (``DemoConfig``, ``AuditConfig``).

``--success-seeds N``: also the expert's success rate on N consecutive seeds from
``demos.seed`` (``env.reset(s)``, ``make_expert(task)`` or ``make_varied_expert(task, s)``,
until success or the horizon), with the failed seeds and their last phase; ``--no-scale``
skips the scale audit (success only).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crest_train.audit.report import expert_states
from crest_train.audit.tables import median_nn_distance, scale_audit
from crest_train.config import AuditConfig, DemoConfig
from crest_train.datasets.cache import scripted_demos
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.seeds import stable_seed
from crest_train.states.verified import verdict_entries, verified_set
from crest_train.taskrun import make_task_env

SETTINGS = {"default": False, "varied": True}
"""Demo setting name -> ``demos.variation``."""


@dataclass(frozen=True)
class Window:
    """The scale audit of one window of demos (the audit split, or another for the spread).

    Attributes:
        first: index of the window's first demo among the generated ones.
        verified: verified states (the report's expert states).
        candidates: candidates built.
        median_nn: median same-phase NN distance of the verified arm qpos, rad.
        per_phase: phase -> median NN distance of that phase's states, rad.
        mean_qpos_l2: sigma -> mean arm-qpos L2 of the perturbation rows, rad.
        fraction: sigma -> mean_qpos_l2 / median_nn (the report's manifold fraction).
    """

    first: int
    verified: int
    candidates: int
    median_nn: float
    per_phase: dict[float, float]
    mean_qpos_l2: dict[float, float]
    fraction: dict[float, float]


def scale_of(env, demos, first: int, a: AuditConfig, sigmas) -> Window:
    """Steps 2-4 of the module doc on one window of demos."""
    cands, verdicts, kept = verified_set(
        env, demos, a.phases, a.zero_steps, progress=False, construction=a.construction
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "verified.json"
        path.write_text(json.dumps(verdict_entries(env, cands, verdicts)))
        groups = expert_states(path) or {}
    rows = []
    for c in kept:
        for i in range(a.n_seeds):
            for sigma in sigmas:
                env.restore(c.state)
                rng = np.random.default_rng(stable_seed(a.seed, c.state_id, i))
                m = PERTURBATIONS.get(a.family)(env, float(sigma), rng)
                rows.append({"status": "ok", "sigma": float(sigma), **m})
    audit = scale_audit(rows, groups)
    per_sigma = audit["per_sigma"]
    return Window(
        first=first,
        verified=len(kept),
        candidates=len(cands),
        median_nn=float(audit["median_nn"]),
        per_phase={k[1]: median_nn_distance({k: v}) for k, v in sorted(groups.items())},
        mean_qpos_l2={s: per_sigma[s]["mean_qpos_l2"] for s in per_sigma},
        fraction={s: per_sigma[s]["manifold_fraction"] for s in per_sigma},
    )


@dataclass(frozen=True)
class Result:
    """One (task, setting): the expert's success over the seeds tried and the windows."""

    task: str
    setting: str
    successes: int
    seeds_tried: int
    windows: list[Window]
    seconds: float


def measure(task: str, setting: str, sigmas, n_windows: int) -> Result:
    """Demos of ``task`` in ``setting``, then the scale audit of the last ``n_windows``."""
    d, a = DemoConfig(), AuditConfig()
    start = time.perf_counter()
    n = d.n_train + d.n_audit
    demos = scripted_demos(
        lambda: make_task_env(task, 0), task, n, d.seed, SETTINGS[setting], progress=False
    )
    tried = int(demos[-1].attrs["seed"]) - d.seed + 1
    env = make_task_env(task, 0)
    windows = []
    for w in range(n_windows):
        first = n - (w + 1) * d.n_audit
        if first < 0:
            break
        windows.append(scale_of(env, demos[first : first + d.n_audit], first, a, sigmas))
    env.close()
    return Result(task, setting, n, tried, windows, time.perf_counter() - start)


def success_rate(task: str, setting: str, n_seeds: int) -> tuple[int, list[tuple[int, str]]]:
    """(successes, [(failed seed, last phase)]) of the setting's expert on ``n_seeds`` seeds."""
    from crest_train.tasks import make_expert
    from crest_train.tasks.variation import make_varied_expert

    first = DemoConfig().seed
    env = make_task_env(task, 0)
    wins, failed = 0, []
    for s in range(first, first + n_seeds):
        expert = make_varied_expert(task, s) if SETTINGS[setting] else make_expert(task)
        env.reset(s)
        expert.reset()
        for _ in range(env.horizon):
            env.step(expert.action(env))
            if env.success():
                break
        if env.success():
            wins += 1
        else:
            failed.append((s, str(expert.phase)))
    env.close()
    return wins, failed


def table(results: list[Result], sigma: float) -> str:
    """Markdown table: one row per (task, setting); the audit split's fraction first."""
    head = [
        "task",
        "demos",
        "expert success (seeds)",
        "verified",
        "median NN (rad)",
        f"mean qpos L2 @ {sigma:g} (rad)",
        f"sigma {sigma:g} / manifold",
        "NN per phase (rad)",
        "other windows",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        w = r.windows[0]
        phases = ", ".join(f"{p:g}: {v:.3f}" for p, v in w.per_phase.items())
        others = ", ".join(f"{x.fraction[sigma]:.0%}" for x in r.windows[1:]) or "-"
        cells = [
            r.task,
            r.setting,
            f"{r.successes}/{r.seeds_tried} ({r.successes / r.seeds_tried:.2f})",
            f"{w.verified}/{w.candidates}",
            f"{w.median_nn:.3f}",
            f"{w.mean_qpos_l2[sigma]:.4f}",
            f"{w.fraction[sigma]:.0%}",
            phases,
            others,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["lift", "stack", "pick_place_can", "door"])
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--sigma", type=float, default=0.03, help="rad; the table's sigma")
    parser.add_argument(
        "--windows", type=int, default=1, help="windows of n_audit demos (1: the audit split)"
    )
    parser.add_argument(
        "--success-seeds", type=int, default=0, help="also the success rate on this many seeds"
    )
    parser.add_argument("--no-scale", action="store_true", help="skip the scale audit")
    args = parser.parse_args(argv)
    results = []
    for task in args.tasks:
        for setting in args.settings:
            if not args.no_scale:
                results.append(measure(task, setting, [args.sigma], args.windows))
                line = table(results[-1:], args.sigma).splitlines()[-1]
                print(line, f"{results[-1].seconds:.0f} s", flush=True)
            if args.success_seeds > 0:
                wins, failed = success_rate(task, setting, args.success_seeds)
                fails = ", ".join(f"{s} ({p})" for s, p in failed) or "-"
                print(f"{task} {setting}: {wins}/{args.success_seeds}; failed: {fails}", flush=True)
    if results:
        print()
        print(table(results, args.sigma))


if __name__ == "__main__":
    main()
