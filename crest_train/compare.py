"""Collect several runs that share a base policy and audit set into one ranked comparison.

``python -m crest_train -m algo=dart,dagger`` makes one run directory per algo; each trains the
same base (same seed, same demos) and audits the same matched states. This module pools their
rows (a row's key names its stage and policy, so the shared base rows are written once and must
agree), merges their stage lists and parents, and builds one report in ``<out>`` with the
intervention table ranked at a fixed clean rate. Hydra calls it at the end of a multirun
(:class:`CollectOnMultirunEnd`, in ``conf/config.yaml``); by hand::

    python -m crest_train.compare multirun/2026-12-14/01-02-03 [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hydra.experimental.callback import Callback

from crest_train.audit.rows import read_rows, rollout_key


def find_runs(paths: list[Path]) -> list[Path]:
    """Run directories (with ``rows.jsonl`` and ``run_info.json``) at or one level below."""
    runs = []
    for p in paths:
        cands = [p] if (p / "rows.jsonl").exists() else sorted(p.iterdir()) if p.is_dir() else []
        runs += [c for c in cands if (c / "rows.jsonl").exists() and (c / "run_info.json").exists()]
    return runs


def merge_runs(runs: list[Path]) -> tuple[list[dict], dict]:
    """The runs' rows (shared keys once) and a merged run_info.

    Raises:
        ValueError: naming both runs when a shared row (same key) has different outcomes, or
            when the runs audited different matched sets (``subset_hash``).
    """
    rows: dict[tuple, tuple[dict, Path]] = {}
    infos = [json.loads((r / "run_info.json").read_text()) for r in runs]
    hashes = {i.get("subset_hash") for i in infos}
    if len(hashes) > 1:
        raise ValueError(f"runs audited different matched sets (subset_hash {sorted(hashes)})")
    for run in runs:
        for row in read_rows(run / "rows.jsonl"):
            k = rollout_key(row)  # runs of a sweep differ in config, not in a shared rollout
            if k in rows and rows[k][0]["success"] != row["success"]:
                raise ValueError(f"{run}: row {k} disagrees with {rows[k][1]}")
            rows.setdefault(k, (row, run))
    info = dict(next((i for i in infos if "0_base" in i.get("stages", [])), infos[0]))
    stages = list(dict.fromkeys(s for i in infos for s in i.get("stages", [])))
    info["stages"] = sorted(stages, key=lambda s: s != "0_base")  # the base first, then in order
    for key in ("parents", "arms", "budgets", "stage_times_s", "train_seeds", "twins"):
        info[key] = {k: v for i in infos for k, v in i.get(key, {}).items()}
    info["command"] = "; ".join(i.get("command", "") for i in infos)
    info["runs"] = [str(r) for r in runs]
    info.pop("wall_time_s", None)
    return [r for r, _ in rows.values()], info


def collect(
    paths: list[Path],
    out: Path,
    clean_tol: float | None = None,
    clean_margin: float | None = None,
) -> dict:
    """Merge the runs under ``paths`` into ``out`` (rows, run_info, report); returns metrics.

    ``clean_margin`` (a fraction) replaces the runs' clean-rate margin (the largest drop the
    one-sided bound may show) in the merged report, ``clean_tol`` the old two-sided rule's
    tolerance; None keeps the runs' own.
    """
    from crest_train.audit.report import build_report

    runs = find_runs(paths)
    if not runs:
        raise FileNotFoundError(f"no run directories (rows.jsonl + run_info.json) in {paths}")
    rows, info = merge_runs(runs)
    if clean_tol is not None:
        if not 0 <= clean_tol <= 1:
            raise ValueError(f"--clean-tol is a fraction in [0, 1], got {clean_tol}")
        info["audit"] = {**info.get("audit", {}), "clean_tol": clean_tol}
    if clean_margin is not None:
        if not 0 <= clean_margin < 1:
            raise ValueError(f"--clean-margin is a fraction in [0, 1), got {clean_margin}")
        info["audit"] = {**info.get("audit", {}), "clean_margin": clean_margin}
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "rows.jsonl.partial"
    tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))
    tmp.replace(out / "rows.jsonl")
    (out / "run_info.json").write_text(json.dumps(info, indent=2))
    for name in ("verified.json",):
        src = runs[0] / name
        if src.exists():
            (out / name).write_bytes(src.read_bytes())
    return build_report(out)


class CollectOnMultirunEnd(Callback):
    """Hydra callback: after a multirun, collect its runs into ``<sweep dir>/compare``."""

    def on_multirun_end(self, config, **kwargs) -> None:
        """Collect the sweep's runs; a sweep of one run or no finished run is skipped."""
        sweep = Path(config.hydra.sweep.dir)
        runs = find_runs([sweep])
        if len(runs) < 2:
            return
        collect([sweep], sweep / "compare")
        print(f"comparison: {sweep / 'compare' / 'report.md'}")


def main(argv: list[str] | None = None) -> int:
    """CLI: collect run directories (or a multirun sweep directory) into one report."""
    p = argparse.ArgumentParser(prog="python -m crest_train.compare", description=__doc__)
    p.add_argument("paths", type=Path, nargs="+", help="run dirs or a multirun sweep dir")
    p.add_argument("--out", type=Path, help="output dir (default: <first path>/compare)")
    p.add_argument(
        "--clean-tol", type=float, help="old two-sided clean-rate tolerance (default: runs')"
    )
    p.add_argument(
        "--clean-margin",
        type=float,
        help="clean-rate margin: largest R_0 drop the one-sided bound may show (default: runs')",
    )
    args = p.parse_args(argv)
    out = args.out or args.paths[0] / "compare"
    try:
        collect(args.paths, out, args.clean_tol, args.clean_margin)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
