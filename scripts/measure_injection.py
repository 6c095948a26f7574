"""Validity of direct-injection candidates against prefix replay, per task (CLI).

For each task: record ``--demos`` scripted demos (``generate_demos``), build the CREST
candidates at ``--phases`` by every construction in ``injection.CONSTRUCTIONS`` (prefix replay
always, as the reference), judge each candidate (expert-suffix validity and the zero-action
control, ``candidates.verify``) and compare each constructed state with the replayed one
(``injection.closeness``: max-abs qpos difference after 1 and 20 demo actions). Prints one
markdown table per task and a total::

    python -m scripts.measure_injection --tasks lift door --demos 10
"""

from __future__ import annotations

import argparse
import datetime
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from crest_train.states.candidates import verify
from crest_train.states.injection import (
    CLOSENESS_STEPS,
    CONSTRUCTIONS,
    REPAIRS,
    build_candidates_by,
    build_candidates_with,
    closeness,
    repaired_without,
)


@dataclass(frozen=True)
class ConstructionRow:
    """Counts and closeness of one construction on one task.

    Attributes:
        identical: candidates whose qpos after 1 and after 20 demo actions equals the replayed
            state's bitwise.
        identical_cold: the same against the replayed state with ``qacc_warmstart`` zeroed.
        after: control steps -> (median, max) over candidates of the max-abs qpos difference
            to the replayed state after that many demo actions.
        build_s: wall seconds to build the candidates.
    """

    task: str
    construction: str
    candidates: int
    valid: int
    zero_terminal: int
    verified: int
    identical: int
    identical_cold: int
    after: dict[int, tuple[float, float]]
    build_s: float


def measure_task(
    task: str,
    n_demos: int,
    phases: Sequence[float],
    seed: int = 0,
    constructions: Sequence[str] = tuple(CONSTRUCTIONS),
    ablation: bool = False,
    zero_steps: int = 10,
    progress: bool = True,
) -> list[ConstructionRow]:
    """Record demos for ``task`` and measure the constructions.

    Prefix replay is always built first and reported: it is the reference of ``closeness``.

    Args:
        task: registered task name with a scripted expert.
        n_demos: demos to record (seeds ``seed, seed + 1, ...``; failed seeds are skipped).
        phases: tau values; k = floor(tau * T) per demo.
        seed: first demo seed.
        constructions: names from ``CONSTRUCTIONS``.
        ablation: also measure ``repaired_injection`` without each of ``REPAIRS``
            (``repaired-<repair>``).
        zero_steps: length of the zero-action control.
        progress: show tqdm bars.

    Raises:
        ValueError: unknown construction or task.
    """
    from crest_train.datasets.generate import generate_demos
    from crest_train.tasks import make_env, make_expert

    unknown = [c for c in constructions if c not in CONSTRUCTIONS]
    if unknown:
        raise ValueError(
            f"unknown construction(s) {unknown}; known: {', '.join(sorted(CONSTRUCTIONS))}"
        )
    demos = generate_demos(
        lambda: make_env(task), make_expert(task), n_demos, seed, progress=progress
    )
    by_name = {d.name: d for d in demos}
    env = make_env(task)
    builders = {c: None for c in ["replay", *[c for c in constructions if c != "replay"]]}
    if ablation:
        builders.update({f"repaired-{r}": repaired_without(r) for r in REPAIRS})
    rows, ref = [], None
    try:
        for name, build in builders.items():
            t0 = time.perf_counter()
            if build is None:
                cands = build_candidates_by(env, demos, phases, name, progress=progress)
            else:
                cands = build_candidates_with(env, demos, phases, build, progress, desc=name)
            build_s = time.perf_counter() - t0
            if ref is None:
                ref = cands
            verdicts = verify(env, cands, demos, zero_steps, progress=progress)
            close = [
                closeness(env, c, r, by_name[c.demo])
                for c, r in tqdm(
                    list(zip(cands, ref, strict=True)),
                    desc=f"closeness {name}",
                    leave=False,
                    disable=not progress,
                )
            ]
            after = {
                s: (
                    float(np.median([x.after[s] for x in close])),
                    float(np.max([x.after[s] for x in close])),
                )
                for s in CLOSENESS_STEPS
            }
            rows.append(
                ConstructionRow(
                    task,
                    name,
                    len(cands),
                    sum(v.valid for v in verdicts),
                    sum(v.zero_terminal for v in verdicts),
                    sum(v.verified for v in verdicts),
                    sum(all(d == 0.0 for d in x.after.values()) for x in close),
                    sum(all(d == 0.0 for d in x.cold_after.values()) for x in close),
                    after,
                    build_s,
                )
            )
    finally:
        env.close()
    return rows


def _sci(x: float) -> str:
    return "0" if x == 0.0 else f"{x:.1e}"


def format_table(rows: Sequence[ConstructionRow]) -> str:
    """One markdown table (one line per construction) for the rows of one task."""
    steps = CLOSENESS_STEPS
    head = (
        "| construction | candidates | valid | zero-terminal | verified | identical to replay "
        "| identical to cold replay "
        + "".join(f"| qpos diff after {s} (median / max) " for s in steps)
        + "| build s |"
    )
    lines = [head, "|---" + "|---:" * (6 + len(steps) + 1) + "|"]  # 6 counts, closeness, time
    for r in rows:
        close = "".join(f"| {_sci(r.after[s][0])} / {_sci(r.after[s][1])} " for s in steps)
        lines.append(
            f"| {r.construction} | {r.candidates} | {r.valid} | {r.zero_terminal} "
            f"| {r.verified} | {r.identical} | {r.identical_cold} {close}| {r.build_s:.1f} |"
        )
    return "\n".join(lines)


def format_totals(rows: Sequence[ConstructionRow]) -> str:
    """Counts summed over tasks, one line per construction."""
    names = list(dict.fromkeys(r.construction for r in rows))
    lines = [
        "| construction | candidates | valid | zero-terminal | verified | identical to replay "
        "| identical to cold replay |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for n in names:
        sel = [r for r in rows if r.construction == n]
        tot = [sum(getattr(r, f) for r in sel) for f in ("candidates", "valid")]
        tot += [sum(getattr(r, f) for r in sel) for f in ("zero_terminal", "verified")]
        tot += [sum(r.identical for r in sel), sum(r.identical_cold for r in sel)]
        lines.append(f"| {n} | " + " | ".join(str(t) for t in tot) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: print the per-task tables and the totals (markdown)."""
    p = argparse.ArgumentParser(
        prog="python -m scripts.measure_injection",
        description="Validity of direct-injection CREST candidates vs prefix replay.",
    )
    p.add_argument("--tasks", nargs="+", default=["lift"], help="registered task names")
    p.add_argument("--demos", type=int, default=10, help="scripted demos per task")
    p.add_argument("--phases", type=float, nargs="+", default=[0.25, 0.5, 0.75])
    p.add_argument("--seed", type=int, default=0, help="first demo seed")
    p.add_argument(
        "--constructions",
        nargs="+",
        default=list(CONSTRUCTIONS),
        help=f"subset of {', '.join(CONSTRUCTIONS)} (replay is always built as reference)",
    )
    p.add_argument(
        "--ablation",
        action="store_true",
        help=f"also repaired injection without each repair ({', '.join(REPAIRS)})",
    )
    p.add_argument("--zero-steps", type=int, default=10, help="zero-action control length")
    p.add_argument("--no-progress", action="store_true", help="hide the tqdm bars")
    args = p.parse_args(argv)
    unknown = [c for c in args.constructions if c not in CONSTRUCTIONS]
    if unknown:
        p.error(f"unknown construction(s) {unknown}; known: {', '.join(sorted(CONSTRUCTIONS))}")
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"# direct injection vs prefix replay ({stamp})\n")
    words = sys.argv[1:] if argv is None else argv
    print(f"`{' '.join(['python -m scripts.measure_injection', *words])}`\n")
    all_rows = []
    for task in tqdm(args.tasks, desc="tasks", disable=args.no_progress):
        t0 = time.perf_counter()
        try:
            rows = measure_task(
                task,
                args.demos,
                args.phases,
                args.seed,
                args.constructions,
                args.ablation,
                args.zero_steps,
                progress=not args.no_progress,
            )
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        all_rows += rows
        wall = time.perf_counter() - t0
        print(f"## {task} ({args.demos} demos, phases {args.phases}, {wall:.0f} s)\n")
        print(format_table(rows) + "\n", flush=True)
    if len(args.tasks) > 1:
        print("## total\n")
        print(format_totals(all_rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
