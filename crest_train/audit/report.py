"""The report: ``report.md``, ``metrics.json`` and ``r_sigma.png`` rebuilt from a run directory.

Usage: ``python -m crest_train.audit.report <run dir>``. Reads ``rows.jsonl`` (every number) and
``run_info.json`` (stage order, wall times, the command); the run itself writes its report
through this same code.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from crest_train.audit.metrics import run_metrics
from crest_train.audit.rows import read_rows


def _pct(d: dict | None) -> str:
    if not d or not d["n"]:
        return "n/a"
    return f"{d['k']}/{d['n']} ({100 * d['rate']:.1f}%)"


def _ci(d: dict) -> str:
    lo, hi = d["wilson"]
    return "n/a" if math.isnan(lo) else f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def _signed(x: float | None) -> str:
    return "—" if x is None else f"{x:+.3f}"


def stage_table(metrics: dict) -> list[str]:
    """The per-stage comparison table (markdown lines)."""
    stages = metrics["stages"]
    per = metrics["per_stage"]
    sigmas = sorted({s for m in per.values() for s in m["r_sigma"]}, key=float)
    head = ["stage", "official start", "states"] + [f"R_{s}" for s in sigmas]
    head += [f"AUC[0,{metrics['auc_upper']:g}]", "gain vs prev", "gain vs base", "clean held"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in stages:
        m = per[s]
        cells = [s, _pct(m["official_start"]), str(m["states"])]
        cells += [_pct(m["r_sigma"].get(sig)) for sig in sigmas]
        cells.append(f"{m['auc']:.3f}" if "auc" in m else "n/a")
        cells += [_signed(m.get("auc_gain_prev")), _signed(m.get("auc_gain_base"))]
        held = m.get("clean_held")
        cells.append("—" if s == stages[0] else ("yes" if held else "no"))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def ci_table(metrics: dict, stage: str) -> list[str]:
    """R_sigma with Wilson intervals and the scale audit for one stage."""
    m = metrics["per_stage"][stage]
    lines = [
        "| sigma | R_sigma | Wilson 95% | mean arm-qpos L2 | mean EEF shift (m) | errors |",
        "|---|---|---|---|---|---|",
    ]
    for sig, d in m["r_sigma"].items():
        sc = m["scale"][sig]
        lines.append(
            f"| {sig} | {_pct(d)} | {_ci(d)} | {sc['mean_qpos_l2']:.4f} | "
            f"{sc['mean_eef_shift']:.4f} | {d['errors']} |"
        )
    return lines


def render_markdown(metrics: dict, info: dict) -> str:
    """The whole report.md."""
    out = ["# crest_train report", ""]
    if info.get("command"):
        out += [f"Command: `{info['command']}`", ""]
    if "wall_time_s" in info:
        out += [f"Wall time: {info['wall_time_s']:.0f} s ({info['wall_time_s'] / 60:.1f} min)", ""]
    for key in ("candidates", "valid", "zero_terminal", "verified", "train_verified"):
        if key in info:
            out.append(f"- {key.replace('_', ' ')}: {info[key]}")
    out += ["", "## Stages", ""] + stage_table(metrics)
    out += ["", "R_sigma pools the noise seeds: n = states x seeds for sigma > 0.", ""]
    out += [
        f"AUC is the normalised trapezoid of R_sigma over [0, {metrics['auc_upper']:g}] "
        "including the matched clean point. 'clean held': R_0 within "
        f"{100 * metrics['clean_tol']:g} points of the base stage.",
        "",
    ]
    for s in metrics["stages"]:
        out += [f"## Stage `{s}`", ""] + ci_table(metrics, s) + [""]
        if s in info.get("stage_times_s", {}):
            out += [f"Stage time: {info['stage_times_s'][s]:.0f} s", ""]
    out += ["![R_sigma per stage](r_sigma.png)", ""]
    return "\n".join(out)


def plot_r_sigma(metrics: dict, path: Path) -> None:
    """R_sigma curves with Wilson bands, one per stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for s in metrics["stages"]:
        rs = metrics["per_stage"][s]["r_sigma"]
        xs = [float(k) for k in rs]
        ys = [rs[k]["rate"] for k in rs]
        lo = [rs[k]["wilson"][0] for k in rs]
        hi = [rs[k]["wilson"][1] for k in rs]
        ax.plot(xs, ys, marker="o", label=s)
        ax.fill_between(xs, lo, hi, alpha=0.15)
    ax.set_xlabel("sigma (rad, arm joints)")
    ax.set_ylabel("R_sigma (success fraction)")
    ax.set_ylim(0, 1.02)
    ax.axvspan(0, metrics["auc_upper"], color="grey", alpha=0.08, label="AUC range")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def build_report(run_dir: str | Path) -> dict:
    """Rebuild report.md, metrics.json and r_sigma.png of a run from its rows; returns metrics."""
    run_dir = Path(run_dir)
    rows_path = run_dir / "rows.jsonl"
    if not rows_path.exists():
        raise FileNotFoundError(f"{rows_path}: no rows to report on")
    info_path = run_dir / "run_info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    rows = read_rows(rows_path)
    stages = info.get("stages") or sorted({r["stage"] for r in rows})
    cfg = info.get("audit", {})
    metrics = run_metrics(rows, stages, cfg.get("auc_upper", 0.03), cfg.get("clean_tol", 0.02))
    metrics["wall_time_s"] = info.get("wall_time_s")
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    (run_dir / "report.md").write_text(render_markdown(metrics, info))
    plot_r_sigma(metrics, run_dir / "r_sigma.png")
    return metrics


def main(argv: list[str] | None = None) -> int:
    """CLI: rebuild the report of a run directory."""
    p = argparse.ArgumentParser(prog="python -m crest_train.audit.report", description=__doc__)
    p.add_argument("run_dir", type=Path)
    args = p.parse_args(argv)
    try:
        build_report(args.run_dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.run_dir / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
