"""The report: ``report.md``, ``metrics.json`` and ``r_sigma.png`` rebuilt from a run directory.

Usage: ``python -m crest_train.audit.report <run dir>``. Reads ``rows.jsonl`` (every number),
``run_info.json`` (stage order, wall times, the command) and the audit bounds (:func:`audit_bounds`:
``config.json``, else ``run_info.json``); the run itself writes its report through this same code.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from pathlib import Path

from crest_train import faults
from crest_train.audit.metrics import run_metrics
from crest_train.audit.rows import identity_rows, read_rows, run_config_hash, write_atomic
from crest_train.config import AuditConfig


def _undefined(x) -> bool:
    """None or NaN: a statistic the rows leave undefined."""
    return x is None or (isinstance(x, float) and math.isnan(x))


def _pct(d: dict | None) -> str:
    if not d or not d["n"]:
        return f"n/a (all {d['errors']} rows errored)" if d and d.get("errors") else "n/a"
    return f"{d['k']}/{d['n']} ({100 * d['rate']:.1f}%)"


def _ci(d: dict) -> str:
    lo, hi = d["wilson"]
    return "n/a" if _undefined(lo) else f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def _signed(x: float | None) -> str:
    return "—" if x is None else "n/a" if _undefined(x) else f"{x:+.3f}"


def _frac(x, fmt: str = ".1f") -> str:
    """A fraction as a percentage, or n/a for None / NaN."""
    return "n/a" if _undefined(x) else f"{100 * x:{fmt}}%"


def _auc_cell(m: dict) -> str:
    """A stage's AUC, ``n/a`` without the grid, ``n/a (<why>)`` where errors left it undefined."""
    if "auc" not in m:
        return "n/a"
    why = (m.get("undefined") or {}).get("auc")
    return f"n/a ({why})" if _undefined(m["auc"]) and why else _f(m["auc"])


def clean_cell(m: dict) -> str:
    """A later stage's clean-rate verdict in one cell: held or not, and why."""
    v = m.get("clean_verdict")
    if not v:
        return "yes" if m.get("clean_held") else "no"
    if v["held"] is None:
        return f"n/a ({v.get('reason', 'undefined')})"
    if v["rule"] == "tol":
        return ("yes" if v["held"] else "no") + f" (|R_0 change| vs {100 * v['tol']:g} pts)"
    bound = f"bound {v['upper']:+.3f}"
    if v["upper"] <= v["margin"] + 1e-12:
        return f"yes ({bound} <= {v['margin']:g})"
    if v["held"]:  # the bound is above the margin, but R_0 did not fall
        why = "R_0 rose" if v["drop"] < 0 else "R_0 unchanged"
        small = f"; n {v['n']} < {v['min_states']}" if v["n"] < v.get("min_states", 0) else ""
        return f"yes: {why} ({bound}{small})"
    return f"no ({bound} > {v['margin']:g}; {v['n_drop']} fell, {v['n_rise']} rose)"


def stage_table(metrics: dict) -> list[str]:
    """The per-stage comparison table (markdown lines)."""
    stages = metrics["stages"]
    per = metrics["per_stage"]
    sigmas = sorted({s for m in per.values() for s in m["r_sigma"]}, key=float)
    head = ["stage", "official start", "states"] + [f"R_{s}" for s in sigmas]
    head += [f"AUC[0,{metrics['auc_upper']:g}]", "gain vs prev", "gain vs base (95% CI)"]
    head += ["clean held"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in stages:
        m = per[s]
        cells = [s, _pct(m["official_start"]), str(m["states"])]
        cells += [_pct(m["r_sigma"].get(sig)) for sig in sigmas]
        cells.append(_auc_cell(m))
        gain = _signed(m.get("auc_gain_base"))
        ci = m.get("auc_gain_ci")
        if ci and ci.get("n") and not _undefined(ci.get("low")):
            gain += f" [{ci['low']:+.3f}, {ci['high']:+.3f}]"
        cells += [_signed(m.get("auc_gain_prev")), gain]
        cells.append("—" if s == stages[0] else clean_cell(m))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def clean_evidence_table(metrics: dict) -> list[str]:
    """Per later stage: the one-sided bound of its R_0 drop and its clean-conditioned gain."""
    per, upper = metrics["per_stage"], metrics["auc_upper"]
    ev = {s: per[s].get("clean_evidence") for s in metrics["stages"][1:]}
    if not any(ev.values()):
        return []
    head = ["stage", "states", "R_0 drops / rises", "R_0 drop, one-sided 95% upper bound"]
    head += [f"clean-conditioned AUC[0,{upper:g}] gain (95% CI)", "states solved clean by both"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s, e in ev.items():
        if not e:
            continue
        d, c = e.get("drop"), e.get("conditioned")
        cells = [s, str(e["n"])]
        cells += [f"{d['n_drop']} / {d['n_rise']}", f"{d['upper']:+.3f}"] if d else ["n/a"] * 2
        cells += [_gain_cell(c), str(c["n_kept"])] if c else ["n/a", "0"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _cost(info: dict, stage: str) -> str:
    b = info.get("budgets", {}).get(stage, {}).get("budget")
    if not b:
        return "—"
    return " / ".join(f"{b.get(k, 0):,}" for k in ("env_steps", "expert_labels", "grad_steps"))


def _gain_cell(d: dict | None) -> str:
    if not d or not d.get("n"):
        return "—"
    if _undefined(d.get("estimate")) or _undefined(d.get("low")):
        return "n/a"
    return f"{d['estimate']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}]"


def intervention_table(metrics: dict, info: dict) -> list[str]:
    """Interventions ranked by clean-conditioned gain among the stages that hold the clean rate.

    Stages that do not hold it come last, marked; ``cost`` is env steps / expert labels /
    gradient steps of the stage (summed over tasks).
    """
    per, upper, rank = metrics["per_stage"], metrics["auc_upper"], metrics.get("ranking")
    if not rank or len(rank["held"]) + len(rank["not_held"]) < 2:
        return []
    sig = ["0", "0.01", f"{upper:g}"]
    head = ["rank", "intervention"] + [f"R_{s}" for s in dict.fromkeys(sig)]
    head += [f"AUC[0,{upper:g}]", "clean-conditioned gain vs base (95% CI)"]
    head += ["AUC gain vs base (paired 95% CI)", "task-clustered 95% CI"]
    head += ["gap closed", "vs initial-state twin", "clean held", "cost (env / labels / grad)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    base = metrics["stages"][0]
    order = [(str(i + 1), s) for i, s in enumerate(rank["held"])]
    order = [("—", base)] + order + [("not held", s) for s in rank["not_held"]]
    for r, s in order:
        m = per[s]
        ci = m.get("auc_gain_ci") or {}
        gap = m.get("gap_closed")
        cells = [r, f"`{s}`"] + [_pct(m["r_sigma"].get(x)) for x in dict.fromkeys(sig)]
        h = m.get("headline_gain") or {}
        cells += [_auc_cell(m)]
        cells += [_gain_cell(h) if h.get("kind") == "clean_conditioned" else "—", _gain_cell(ci)]
        cells += [_gain_cell(ci.get("task_clustered")), "—" if _undefined(gap) else f"{gap:.0%}"]
        cells += [_gain_cell(m.get("vs_twin"))]
        cells += ["—" if s == base else clean_cell(m)]
        cells.append(_cost(info, s))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def per_task_stage_table(metrics: dict) -> list[str]:
    """A suite's tasks x stages: official start, R_0 and AUC per task (markdown lines)."""
    pts = metrics.get("per_task_stages")
    if not pts:
        return []
    stages, upper = metrics["stages"], metrics["auc_upper"]
    head = ["task", "stage", "official start", "R_0", f"AUC[0,{upper:g}]", "states"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, by_stage in pts.items():
        for s in stages:
            d = by_stage.get(s)
            if d is None:
                continue
            auc = "n/a" if math.isnan(d["auc"]) else f"{d['auc']:.3f}"
            cells = [task, s, _pct(d["official_start"]), _pct(d["r0"]), auc, str(d["states"])]
            lines.append("| " + " | ".join(cells) + " |")
    gains = []
    for s in stages[1:]:
        tc = (metrics["per_stage"][s].get("auc_gain_ci") or {}).get("task_clustered")
        if tc and not _undefined(tc.get("estimate")):
            gains.append(
                f"- `{s}`: AUC gain vs base {tc['estimate']:+.3f}, task-clustered 95% CI "
                f"[{tc['low']:+.3f}, {tc['high']:+.3f}] ({len(pts)} tasks; tasks resampled, "
                "then states within each task)"
            )
    return lines + ([""] + gains if gains else [])


def _boot(d: dict | None) -> str:
    if not d or d.get("low") is None or math.isnan(d["low"]):
        return "n/a"
    return f"[{100 * d['low']:.1f}, {100 * d['high']:.1f}]"


def _pp(d: dict) -> str:
    if _undefined(d.get("estimate")):
        return f"n/a ({d['reason']})" if d.get("reason") else "n/a"
    return f"{100 * d['estimate']:+.1f} pp {_boot(d)}"


def ci_table(metrics: dict, stage: str) -> list[str]:
    """R_sigma with Wilson and clustered intervals, and the scale audit, for one stage."""
    m = metrics["per_stage"][stage]
    boot = m.get("bootstrap", {}).get("per_sigma", {})
    lines = [
        "| sigma | R_sigma | Wilson 95% | state-clustered 95% | task-clustered 95% "
        "| mean arm-qpos L2 (rad) | mean EEF shift (m) | errors |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for sig, d in m["r_sigma"].items():
        sc, b = m["scale"][sig], boot.get(sig, {})
        lines.append(
            f"| {sig} | {_pct(d)} | {_ci(d)} | {_boot(b.get('state_clustered'))} | "
            f"{_boot(b.get('task_clustered'))} | {_f(sc['mean_qpos_l2'], '.4f')} | "
            f"{_f(sc['mean_eef_shift'], '.4f')} | {d['errors']} |"
        )
    n_tasks = len(m.get("per_task", {}).get("per_task", {}))
    if n_tasks == 1:
        lines += ["", "One task: task-clustered intervals are degenerate (zero width)."]
    return lines


def deltas_table(metrics: dict, stage: str) -> list[str]:
    """Paired deltas: adjacent sigmas (state pairs) and clean -> sigma (task-clustered)."""
    b = metrics["per_stage"][stage].get("bootstrap")
    if not b:
        return []
    lines = ["| comparison | paired drop, 95% CI | unpaired |", "|---|---|---|"]
    for sig, r in metrics["per_stage"][stage]["r_sigma"].items():
        if not r["n"]:  # left out of every comparison below
            lines.append(f"| any with R_{sig} | {_pct(r)} | — |")
    for key, d in b["adjacent"].items():
        lines.append(
            f"| R_{key.replace('->', ' - R_')} (state pairs) | {_pp(d['paired'])} | "
            f"{d['unpaired']} |"
        )
    single_task = len(metrics["per_stage"][stage].get("per_task", {}).get("per_task", {})) == 1
    for key, d in {} if single_task else b["from_clean"].items():
        lines.append(
            f"| R_{key.replace('->', ' - R_')} task-equal (task-clustered) | "
            f"{_pp(d['task_equal'])} | {d['unpaired']} |"
        )
        lines.append(
            f"| R_{key.replace('->', ' - R_')} state-weighted (task-clustered) | "
            f"{_pp(d['pooled'])} | {d['unpaired']} |"
        )
    return lines


def bounds_table(metrics: dict, stage: str) -> list[str]:
    """Excluded-state bounds (CREST Table IV) over the full candidate denominator."""
    eb = metrics["per_stage"][stage].get("excluded_bounds")
    if eb is None:
        return []
    lines = ["| sigma | conditional | excluded = fail | excluded = success |", "|---|---|---|---|"]
    for sig, r in metrics["per_stage"][stage]["r_sigma"].items():
        d = eb.get(sig)
        if d is None:
            if not r["n"]:
                lines.append(f"| {sig} | {_pct(r)} | n/a | n/a |")
            continue
        n_cand = r["n"] + d["excluded"]
        lines.append(
            f"| {sig} | {_pct(r)} | {r['k']}/{n_cand} ({100 * d['pessimistic']:.1f}%) | "
            f"{r['k'] + d['excluded']}/{n_cand} ({100 * d['optimistic']:.1f}%) |"
        )
    return lines


def task_table(metrics: dict, stage: str) -> list[str]:
    """Per-task AUC over the full grid, most fragile first (CREST Table IX)."""
    pt = metrics["per_stage"][stage].get("per_task")
    if not pt:
        return []
    lines = [f"| task | AUC[0, {pt['upper']:g}] | R_sigma by sigma |", "|---|---|---|"]
    for task in pt["ranking"]:
        d = pt["per_task"][task]
        rates = ", ".join(f"{k}: {_frac(v, '.0f')}" for k, v in d["rates"].items())
        auc = f"n/a ({d['undefined']})" if d.get("undefined") else _f(d["auc"])
        errs = f" ({d['errors']} error rows)" if d.get("errors") else ""
        lines.append(f"| {task} | {auc} | {rates or 'none'}{errs} |")
    return lines


def core_table(metrics: dict, info: dict) -> list[str]:
    """CREST Table I for the base stage: the lenses with their counts."""
    m = metrics["per_stage"][metrics["stages"][0]]
    cand, valid = info.get("candidates"), info.get("valid")
    lines = ["| lens | measurement | result |", "|---|---|---|"]
    lines.append(f"| Official start | base policy | {_pct(m['official_start'])} |")
    for sig, d in m.get("official_start_perturbed", {}).items():
        lines.append(f"| Official start, start sigma = {sig} | base policy | {_pct(d)} |")
    if cand:
        how = info.get("construction", "replay")
        lines.append(
            f"| Validity | expert suffix ({how}) | {valid}/{cand} ({100 * valid / cand:.1f}%) |"
        )
        zt = info.get("zero_terminal", 0)
        lines.append(f"| Sanity | zero-action terminal | {zt}/{cand} ({100 * zt / cand:.1f}%) |")
    for sig, d in m["r_sigma"].items():
        label = "Matched clean" if sig == "0" else f"Joint sigma = {sig}"
        lines.append(f"| {label} | {m['states']} states | {_pct(d)} |")
    return lines


def inputs_section(info: dict) -> list[str]:
    """What each task's policy saw and which demos were replayed and kept (new runs only)."""
    out: list[str] = []
    views = info.get("views") or {}
    if any(v.get("convention") != "crest" or v.get("cameras") for v in views.values()):
        out += ["## What the policy sees", "", "| task | convention | cameras | image | horizon |"]
        out += ["|---|---|---|---|---|"]
        for t, v in views.items():
            how = " (from the checkpoint)" if v.get("detected") else ""
            cams = ", ".join(v.get("cameras") or []) or "none"
            size = f"{v['image_size']} px" if v.get("cameras") else "-"
            out.append(
                f"| {t} | {v['convention']}{how} | {cams} | {size} | {v.get('horizon') or '-'} |"
            )
        out.append("")
        flags = info.get("render")
        if flags:
            off = [k for k, on in flags.items() if not on]
            look = "robosuite's look" if not off else f"{', '.join(off)} off"
            out += [f"Images rendered with {look} (`task.render`; in every row as `render`).", ""]
    replay = info.get("demo_replay") or {}
    if replay:
        out += ["## Demo file replay", "", "| task | demos | replayed ok | excluded | max dev |"]
        out += ["|---|---|---|---|---|"]
        for t, r in replay.items():
            out.append(
                f"| {t} | {r['demos']} | {r['succeeded']} | {r['excluded']} | "
                f"{r['max_state_deviation']:.3g} |"
            )
        out += [
            "",
            "Demos of a file recorded elsewhere are replayed open-loop from their "
            "first state before the split; a demo whose replay fails is excluded.",
            "",
        ]
    return out


def _full_horizon_cell(m: dict) -> str:
    fh = m.get("full_horizon")
    if not fh:
        return "not run"
    return "; ".join(
        f"R_{s}: {_pct(d['remaining'])} -> {_pct(d['full'])} full" for s, d in fh.items()
    )


def diagnostic_panel(metrics: dict, info: dict) -> list[str]:
    """CREST Table II: each lens, what it measured here, for the base stage."""
    s0 = metrics["stages"][0]
    m = metrics["per_stage"][s0]
    cand, valid = info.get("candidates"), info.get("valid")
    r0 = m["r_sigma"].get("0")
    auc = _auc_cell(m)
    rows = [
        ("Official-start success", _pct(m["official_start"]), "policy weak on nominal starts"),
        (
            "Expert-suffix validity",
            f"{valid}/{cand}" if cand else "n/a",
            "states the demonstrator cannot complete",
        ),
        ("Clean CREST completion (matched)", _pct(r0), "trivial mid-trajectory failures"),
        (
            "Zero-action control",
            f"{info.get('zero_terminal', 'n/a')}/{cand} terminal" if cand else "n/a",
            "retained states already satisfying the predicate",
        ),
        (
            f"Small-disturbance AUC [0, {metrics['auc_upper']:g}]",
            auc,
            "loss not visible from official-start or clean",
        ),
        (
            "Full-horizon control",
            _full_horizon_cell(m),
            "failures caused by too little suffix time",
        ),
        (
            "Excluded-state bounds",
            "see below" if m.get("excluded_bounds") else "n/a",
            "dependence on the validity filter",
        ),
        ("Errors (excluded, counted)", str(m["errors"]), "crashes / numerical instability"),
    ]
    lines = ["| lens | measured (base stage) | rules out |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return lines


def _f(x, fmt: str = ".3f") -> str:
    """A number, or n/a for None / NaN."""
    return "n/a" if _undefined(x) else format(x, fmt)


def margin_scalars_table(metrics: dict) -> list[str]:
    """Per stage: the recovery-margin scalars of §III-B (AUC, radius at several alpha, gaps).

    Also the AUC over the measured EEF displacement (§VI-B) and, with several seeds, nothing
    more: the per-seed groups are in each stage's section.
    """
    per, upper = metrics["per_stage"], metrics["auc_upper"]
    stages = [s for s in metrics["stages"] if "radii" in per[s]]
    if not stages:
        return [f"No stage has a grid with 0 and {upper:g}: no AUC, radius or gap."]
    alphas = sorted({a for s in stages for a in per[s]["radii"]}, key=float)
    sigmas = sorted({x for s in stages for x in per[s]["gaps"]}, key=float)
    head = ["stage", f"AUC[0,{upper:g}] over sigma", "AUC over measured EEF (m)"]
    head += [f"radius, alpha {a}" for a in alphas] + [f"gap R_0 - R_{x}" for x in sigmas]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in stages:
        m = per[s]
        e = m.get("eef_auc")
        eef = "n/a" if not e else f"{e['auc']:.3f} over [0, {e['upper_x']:.4f}]"
        cells = [s, _auc_cell(m), eef] + [_f(m["radii"].get(a), "g") for a in alphas]
        cells += [_signed(m["gaps"].get(x)) for x in sigmas]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def seed_group_table(metrics: dict, stage: str) -> list[str]:
    """Per-seed recovery groups, then their mean and spread, per phase and sigma (Table V)."""
    sg = metrics["per_stage"][stage].get("seed_groups")
    if not sg or not sg["groups"].get("all"):
        return ["No CREST rows: no seed groups."]
    sigmas = sorted({x for g in sg["groups"].values() for x in g}, key=float)
    head = ["setting"] + [f"sigma {x}" for x in sigmas]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, g in sg["groups"].items():
        cells = ["all audited phases" if name == "all" else name]
        for x in sigmas:
            d = g.get(x)
            if not d:
                cells.append("—")
                continue
            seeds = ", ".join(f"{100 * v['rate']:.1f}" for v in d["per_seed"].values())
            cell = f"{100 * d['mean']:.1f}"
            if d["n_seeds"] > 1:
                cell += f" ± {100 * d['sd']:.1f} (seeds {seeds})"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    n = max(d["n_seeds"] for g in sg["groups"].values() for d in g.values())
    lines += [
        "",
        f"Mean ± sample sd over noise seeds of the per-seed recovery % over the matched states "
        f"({n} seed(s) at most; sigma 0 has one clean rollout per state, so one group).",
    ]
    return lines


def retention_section(metrics: dict, stage: str) -> list[str]:
    """Task-equal mean, leave-one-task-out range, validity/recovery r per sigma (Table X)."""
    m = metrics["per_stage"][stage]
    ret = m.get("retention")
    if not ret:
        return ["No CREST rows: no retention table."]
    n_tasks = len(m.get("per_task", {}).get("per_task", {}))
    if n_tasks < 2:
        return [
            f"One task only ({n_tasks}): task-equal = state-weighted, and leave-one-task-out "
            "and the validity/recovery correlation need >= 2 and >= 3 tasks."
        ]
    lines = [
        "| sigma | state-weighted | task-equal | LOTO range | validity/recovery r |",
        "|---|---|---|---|---|",
    ]
    for x, d in ret.items():
        v = d.get("validity_r")
        r = "n/a (no per-task validity)" if v is None else _f(v["r"], "+.2f")
        if v is not None and v.get("reason"):
            r = f"n/a ({v['reason']})"
        loto = "n/a"
        if not _undefined(d["loto_low"]):
            loto = f"{100 * d['loto_low']:.1f}-{100 * d['loto_high']:.1f}%"
        sw = _frac(d["state_weighted"])
        if _undefined(d["state_weighted"]) and d.get("errors"):
            sw = f"n/a (all {d['errors']} rows errored)"
        lines.append(f"| {x} | {sw} | {_frac(d['task_equal'])} | {loto} | {r} |")
    lines += [
        "",
        "LOTO: the pooled rate with each task left out in turn; validity: the task's "
        "expert-suffix valid / candidates.",
    ]
    return lines


FIDELITY_ROWS = (
    ("arm qpos (7) L2 mean (rad)", "mean_qpos_l2", ".4f"),
    ("remaining qpos L2 mean", "mean_other_qpos_l2", ".4f"),
    ("qvel L2 mean", "mean_qvel_l2", ".4f"),
    ("controller ctrl L2 mean", "mean_ctrl_l2", ".4f"),
    ("EEF shift mean (m)", "mean_eef_shift", ".4f"),
)


def fidelity_section(metrics: dict) -> list[str]:
    """The perturbation fidelity audit of the base stage's rows, per sigma (Table XV)."""
    stage = metrics["stages"][0] if metrics["stages"] else None
    fid = metrics["per_stage"][stage].get("fidelity") if stage else None
    if not fid or not fid["per_sigma"]:
        missing = fid["missing"] if fid else 0
        errs = f"; {fid['errors']} error rows left out" if fid and fid["errors"] else ""
        line = f"No ok rows carry the fidelity fields ({missing} rows without them{errs})."
        if not errs:
            line = f"No rows carry the fidelity fields ({missing} rows without them)."
        return [line] + (_joint_limit_lines(metrics, stage) if stage else [])
    ps = fid["per_sigma"]
    sigmas = list(ps)
    head = ["quantity"] + [f"sigma {x} (n = {ps[x]['n']})" for x in sigmas]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, key, fmt in FIDELITY_ROWS:
        lines.append("| " + " | ".join([label] + [format(ps[x][key], fmt) for x in sigmas]) + " |")
    for label, key in (
        ("rows changing arm qpos", "qpos_l2"),
        ("rows changing remaining qpos", "other_qpos_l2"),
        ("rows changing qvel", "qvel_l2"),
        ("rows changing ctrl", "ctrl_l2"),
    ):
        cells = [f"{ps[x]['changed_' + key]}/{ps[x]['n']}" for x in sigmas]
        lines.append("| " + " | ".join([label, *cells]) + " |")
    cells = [f"{ps[x]['contacts_before']:.1f}/{ps[x]['contacts_after']:.1f}" for x in sigmas]
    lines.append("| " + " | ".join(["contact count, pre / post", *cells]) + " |")
    cells = [f"{ps[x]['violations']}/{ps[x]['n']}" for x in sigmas]
    lines.append("| " + " | ".join(["rows with an arm joint-limit violation", *cells]) + " |")
    cells = [f"{ps[x]['mean_margin']:.3f} / {ps[x]['min_margin']:.3f}" for x in sigmas]
    lines.append("| " + " | ".join(["joint-limit margin after, mean / min (rad)", *cells]) + " |")
    pre = fid.get("pre")
    lines.append("")
    if pre:
        lines.append(
            f"Pre-states inside the arm joint ranges: {pre['inside']}/{pre['n']} (mean margin "
            f"{pre['mean_margin']:.3f} rad). A row 'changes' a component when its L2 exceeds "
            "1e-9. The perturbation precedes the policy, so every stage's rows give this table."
        )
    if fid["missing"]:
        lines.append(f"{fid['missing']} ok rows carry no fidelity fields and are left out.")
    return lines + _joint_limit_lines(metrics, stage)


def _joint_limit_lines(metrics: dict, stage: str) -> list[str]:
    """The stage's joint-limit violations per sigma over every row, error rows included."""
    jl = metrics["per_stage"][stage].get("joint_limits") or {}
    cells = [
        f"sigma {s}: {d['violations']}/{d['n']} ({100 * d['fraction']:.0f}%"
        + (f", {d['errors']} errored" if d["errors"] else "")
        + ")"
        for s, d in jl.items()
        if d["violations"]
    ]
    if not cells:
        return []
    return [
        "",
        "Rows with an arm joint past its limit, error rows included: " + "; ".join(cells) + ".",
    ]


def start_section(metrics: dict) -> list[str]:
    """Per stage: perturbed official starts, start-AUC and its per-task r with CREST (§VI-C)."""
    per = metrics["per_stage"]
    stages = [s for s in metrics["stages"] if per[s].get("start_slice")]
    with_auc = [s for s in stages if per[s]["start_slice"]["auc"] is not None]
    if not with_auc:
        why = per[stages[0]]["start_slice"].get("reason") if stages else "no official starts"
        return [f"No start-perturbation rows: {why}."]
    sigmas = sorted({x for s in with_auc for x in per[s]["start_slice"]["rates"]}, key=float)
    head = ["stage"] + [f"start R_{x}" for x in sigmas]
    head += ["start-AUC", "CREST AUC", "tasks", "per-task Pearson r (start vs CREST)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in with_auc:
        st = per[s]["start_slice"]
        cells = [s] + [_pct(st["rates"].get(x)) for x in sigmas]
        cells += [f"{st['auc']:.3f} [0, {st['upper']:g}]", _f(per[s].get("auc"))]
        c = st.get("correlation")
        r = "n/a" if c is None else _f(c["r"], "+.2f")
        if c is not None and c.get("reason"):
            r = f"n/a ({c['reason']})"
        cells += [str(len(st["per_task"])), r]
        lines.append("| " + " | ".join(cells) + " |")
    across = metrics.get("start_vs_crest_stages")
    if across and across["n"] < 3:
        lines += ["", f"Across stages: {across['n']} stage(s), a correlation needs >= 3."]
    elif across:
        r = f"n/a ({across['reason']})" if across.get("reason") else f"{across['r']:+.2f}"
        lines += ["", f"Across stages (start-AUC vs CREST AUC, {across['n']} stages): r = {r}."]
    lines += [
        "",
        "Start-AUC: the normalised trapezoid of the official-start rate over the start grid "
        "(the `start` family perturbs the arm joints of each official initial state, one noise "
        "seed per start); r: Pearson over tasks of the per-task start-AUC vs the per-task "
        f"CREST AUC[0, {metrics['auc_upper']:g}].",
    ]
    return lines


def _seed_gain_cell(d: dict | None) -> str:
    if not d:
        return "—"
    if "error" in d:
        return "n/a"
    per = ", ".join(f"{v:+.3f}" for v in d["per_seed"].values())
    return f"{d['estimate']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}] (seeds {per})"


def arm_seed_section(metrics: dict) -> list[str]:
    """Arms trained over several training seeds: seed-level gains, twin comparison, clean rate."""
    arms, upper = metrics.get("arms"), metrics["auc_upper"]
    if not arms or max(m["n_seeds"] for m in arms.values()) < 2:
        return []
    rank = metrics.get("arm_ranking") or {"held": list(arms), "not_held": []}
    head = ["rank", "arm (seed-0 stage)", "seeds", "clean-conditioned gain vs base"]
    head += [f"AUC[0,{upper:g}] gain vs base", "gap closed (per seed)"]
    head += ["clean-conditioned vs twin", "AUC vs twin", "seeds beating the twin"]
    head += ["clean held (seeds)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    order = [(str(i + 1), k) for i, k in enumerate(rank["held"])]
    order += [("not held", k) for k in rank["not_held"]]
    for r, k in order:
        m = arms[k]
        gaps = m["gap_closed"]
        per = ", ".join("—" if _undefined(g) else f"{g:.0%}" for g in gaps["per_seed"])
        gap = "—" if _undefined(gaps["mean"]) else f"{gaps['mean']:.0%} ({per})"
        wins = (m.get("vs_twin") or {}).get("wins")
        cells = [r, f"`{k}`", str(m["n_seeds"]), _seed_gain_cell(m["conditioned_base"])]
        cells += [_seed_gain_cell(m["gain_base"]), gap]
        cells += [_seed_gain_cell(m.get("conditioned_twin")), _seed_gain_cell(m.get("vs_twin"))]
        cells += [f"{wins['wins']}/{wins['n_seeds']}" if wins else "—"]
        c = m["clean"]
        und = f", {c['undefined_seeds']} undefined" if c.get("undefined_seeds") else ""
        cells += [("yes" if c["held"] else "**no**") + f" ({c['held_seeds']}/{c['n_seeds']}{und})"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Each arm is trained once per training seed from the same base and audited on the same "
        "matched states and noise seeds. Gains are the mean over seeds of the paired per-state "
        "AUC gains, with a two-level percentile interval (95%: seeds drawn with replacement, "
        "then states, task-stratified on a suite; the clean-conditioned gain keeps each seed's "
        "states that both policies solve clean, states nested in seeds). 'seeds beating the "
        "twin': seeds whose paired gain over the twin's same seed is > 0. An arm holds the "
        "clean rate when every seed does.",
    ]
    return lines


def selection_section(info: dict) -> list[str]:
    """Checkpoint selection on the validation split: each stage's candidates and the kept one.

    From ``run_info.json``'s ``selection`` (stage -> task -> ``algos.selection`` record); empty
    when no stage selected.
    """
    sel = info.get("selection") or {}
    if not sel:
        return []
    head = ["stage", "task", "candidate", "val R_0", "val AUC", "R_0 drop (bound)"]
    head += ["non-inferior", "kept"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    notes = []
    for stage, per in sel.items():
        for task, rec in per.items():
            b = rec["base"]
            lines.append(
                f"| `{stage}` | {task} | base | {_frac(b['r0'])} | {_f(b['auc'])} | — | — | |"
            )
            for c in rec["candidates"]:
                drop = "—" if c.get("upper") is None else f"{c['drop']:+.3f} ({c['upper']:.3f})"
                kept = "**kept**" if c["name"] == rec["kept"] else ""
                lines.append(
                    f"| `{stage}` | {task} | {c['name']} | {_frac(c['r0'])} | {_f(c['auc'])} | "
                    f"{drop} | {'yes' if c['non_inferior'] else 'no'} | {kept} |"
                )
            if rec["fallback"]:
                notes.append(f"- `{stage}` {task}: fallback: {rec['reason']}.")
    first = next(iter(next(iter(sel.values())).values()))
    lines += [""] + notes + ([""] if notes else [])
    lines.append(
        f"Each stage kept one of its fine-tuning checkpoints by its validation rollouts "
        f"({first['val_states']} train-side verified states of held-out train demos, which start "
        "no episode and are never audit states; sigma "
        f"{', '.join(f'{x:g}' for x in first['sigmas'])} x {first['n_seeds']} seed(s), noise "
        f"seeds of their own): {first['rule']}. The audit above measures the kept one. Rows: "
        "`validation_rows.jsonl`; records: `selection.json`."
    )
    return lines


def joint_limit_warnings(metrics: dict) -> list[str]:
    """One warning line per perturbed sigma whose rows pushed an arm joint past its limit."""
    out = []
    for sig, d in (metrics.get("joint_limits") or {}).items():
        errs = f" ({d['errors']} of them errored)" if d["errors"] else ""
        where = f"{len(d['stages'])} stage(s)" if len(d["stages"]) > 1 else f"`{d['stages'][0]}`"
        out.append(
            f"> **Warning: sigma {sig}: {d['violations']}/{d['n']} rows pushed an arm joint past "
            f"its limit{errs}; its R_sigma measures an infeasible state** (crest rows of "
            f"{where}; `joint_limit_violations` > 0 after the perturbation)."
        )
    return out


def errors_section(metrics: dict) -> list[str]:
    """The run's error rows, grouped by stage, kind and sigma, with their commonest reason."""
    er = metrics.get("error_rows") or {}
    if not er.get("n"):
        return []
    lines = [
        f"{er['n']} of {er['n_rows']} rows are errors: left out of every rate and counted; a "
        "statistic with no ok row left is n/a here and null in metrics.json.",
        "",
        "| stage | kind | sigma | errors / rows | commonest reason | distinct reasons |",
        "|---|---|---|---|---|---|",
    ]
    for g in er["groups"]:
        msg = g["message"].replace("|", "\\|").replace("\n", " ")
        msg = msg if len(msg) <= 160 else msg[:157] + "..."
        lines.append(
            f"| {g['stage']} | {g['kind']} | {g['sigma']} | {g['errors']}/{g['rows']} | "
            f"{msg} | {g['messages']} |"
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
    errors = errors_section(metrics)
    if errors:
        out += ["", "## Errors", ""] + errors
    warn = joint_limit_warnings(metrics)
    out += ["", "## Stages", ""] + (warn + [""] if warn else []) + stage_table(metrics)
    out += ["", "Gain CI: paired bootstrap over matched states (10,000 draws, percentile)."]
    out += ["", "R_sigma pools the noise seeds: n = states x seeds for sigma > 0.", ""]
    out += [
        f"AUC is the normalised trapezoid of R_sigma over [0, {metrics['auc_upper']:g}] "
        "including the matched clean point. 'clean held': the one-sided 95% upper bound of the "
        "paired R_0 drop against the base (Tango's score bound) is within "
        f"{metrics.get('clean_margin', 0.05):g} (`audit.clean_margin`), or R_0 did not fall: "
        "a rise never fails. With no state changed the bound is z^2 / (n + z^2), so below "
        "the state count shown an unchanged stage holds only because nothing fell.",
        "",
    ]
    evidence = clean_evidence_table(metrics)
    if evidence:
        out += ["### Clean rate, one-sided, and recovery alone", ""] + evidence
        out += [
            "",
            "The bound is Tango's score bound on the paired clean outcomes (base vs stage, same "
            "states): a rise never counts against a stage. The clean-conditioned gain is the AUC "
            "gain on the states both policies solve from the clean state, so it is recovery "
            "alone: it is the headline gain 'at a fixed clean rate'.",
            "",
        ]
    out += [
        "### Recovery-margin scalars (§III-B: AUC, radius at several alpha, gaps; §VI-B: AUC "
        "over measured EEF displacement)",
        "",
    ]
    out += margin_scalars_table(metrics) + [""]
    out += [
        "Radius: the largest grid sigma with R_sigma >= alpha R_0 (the paper's default alpha is "
        "0.8). EEF AUC: each sigma's point placed at its rows' mean measured EEF shift, "
        "normalised over [0, EEF shift at the AUC's upper sigma].",
        "",
    ]
    ranked = intervention_table(metrics, info)
    if ranked:
        out += ["## Interventions, ranked at a fixed clean rate", ""] + ranked
        out += [
            "",
            "Ranked by the clean-conditioned AUC gain (the AUC gain on the states both the "
            "stage and the base solve clean: recovery alone) among the stages that hold the "
            "clean rate; the plain paired gain is beside it; 'gap closed' is the share of "
            f"the base's R_0 - R_{metrics['auc_upper']:g} gap closed at "
            f"sigma {metrics['auc_upper']:g}; 'vs initial-state twin' is the paired AUC "
            "difference against the same algo reset only to the train demos' initial states.",
            "",
        ]
    arms = arm_seed_section(metrics)
    if arms:
        out += ["## Arms over training seeds", ""] + arms + [""]
    selection = selection_section(info)
    if selection:
        out += ["## Checkpoint selection (validation split)", ""] + selection + [""]
    if info.get("base_training"):
        out += ["## Base policy training", "", "| task | demos | frames | BC steps | time (s) |"]
        out += ["|---|---|---|---|---|"]
        for t, r in info["base_training"].items():
            out.append(
                f"| {t} | {r['demos']} | {r['frames']} | {r['bc_steps']} | "
                f"{r['train_time_s']:.0f} |"
            )
        out.append("")
    if metrics.get("per_task_stages"):
        out += ["## Per task", ""] + per_task_stage_table(metrics) + [""]
    out += inputs_section(info)
    out += ["## Core audit (base stage)", ""] + core_table(metrics, info) + [""]
    out += ["## Diagnostic panel", ""] + diagnostic_panel(metrics, info) + [""]
    out += ["## Start-perturbation slice (§VI-C: start-AUC and its ranking correlation)", ""]
    out += start_section(metrics) + [""]
    out += ["## Perturbation fidelity audit (Table XV, base stage)", ""]
    out += fidelity_section(metrics) + [""]
    for s in metrics["stages"]:
        out += [f"## Stage `{s}`", ""]
        und = metrics["per_stage"][s].get("undefined")
        if und:
            what = "; ".join(f"{k} ({v})" for k, v in und.items())
            out += [f"Undefined (null in metrics.json), error rows left nothing: {what}.", ""]
        out += ci_table(metrics, s) + [""]
        for title, table in (
            ("Paired deltas", deltas_table(metrics, s)),
            ("Per-seed recovery groups (Table V)", seed_group_table(metrics, s)),
            ("Retention sensitivity (Table X)", retention_section(metrics, s)),
            (
                "Excluded-state bounds (candidates outside the matched set)",
                bounds_table(metrics, s),
            ),
            (
                "Per-task fragility (AUC over the full grid, most fragile first)",
                task_table(metrics, s),
            ),
            ("Oracle-conditioned recovery", oracle_table(metrics, s)),
            ("Tracking-oracle-conditioned recovery", oracle_table(metrics, s, "oracle_tracking")),
            ("Full-horizon control", full_horizon_table(metrics, s)),
            ("Policy-reached held-out states", reached_table(metrics, s, info)),
            ("Scale audit", scale_table(metrics, s)),
        ):
            if table:
                out += [f"### {title}", ""] + table + [""]
        if s in info.get("stage_times_s", {}):
            out += [f"Stage time: {info['stage_times_s'][s]:.0f} s", ""]
        if s in info.get("budgets", {}):
            out += [f"Budget: {json.dumps(info['budgets'][s]['budget'], sort_keys=True)}", ""]
    out += ["![R_sigma per stage](r_sigma.png)", "", "![AUC per stage](stages.png)", ""]
    out += ["![Per-task AUC](per_task_auc.png)", ""]
    return "\n".join(out)


def plot_r_sigma(metrics: dict, path: Path) -> None:
    """R_sigma curves with Wilson bands, one per stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for s in metrics["stages"]:
        rs = metrics["per_stage"][s]["r_sigma"]
        rs = {k: v for k, v in rs.items() if math.isfinite(float(k))}  # sigma inf: no point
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
    _save_fig(fig, path)
    plt.close(fig)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_stages(metrics: dict, path: Path) -> None:
    """AUC per stage with the paired gain interval shifted onto the base AUC."""
    plt = _pyplot()
    stages = [s for s in metrics["stages"] if not _undefined(metrics["per_stage"][s].get("auc"))]
    fig, ax = plt.subplots(figsize=(max(3.5, 1.2 * len(stages) + 2), 3.4))
    aucs = [metrics["per_stage"][s]["auc"] for s in stages]
    base = aucs[0] if aucs else 0.0
    errs = [[0.0], [0.0]] if stages else [[], []]
    for s in stages[1:]:
        ci = metrics["per_stage"][s].get("auc_gain_ci") or {}
        est = metrics["per_stage"][s]["auc"]
        lo = base + ci.get("low", float("nan"))
        hi = base + ci.get("high", float("nan"))
        errs[0].append(max(0.0, est - lo) if not math.isnan(lo) else 0.0)
        errs[1].append(max(0.0, hi - est) if not math.isnan(hi) else 0.0)
    ax.bar(stages, aucs, yerr=errs, capsize=4, color="tab:blue", alpha=0.8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel(f"AUC over [0, {metrics['auc_upper']:g}]")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save_fig(fig, path)
    plt.close(fig)


def plot_per_task(metrics: dict, path: Path) -> None:
    """Per-task AUC bars, one group per task, one bar per stage."""
    plt = _pyplot()
    stages = [s for s in metrics["stages"] if metrics["per_stage"][s].get("per_task")]
    tasks = sorted({t for s in stages for t in metrics["per_stage"][s]["per_task"]["per_task"]})
    fig, ax = plt.subplots(figsize=(max(3.5, 1.5 * len(tasks) + 2), 3.4))
    width = 0.8 / max(1, len(stages))
    for i, s in enumerate(stages):
        pt = metrics["per_stage"][s]["per_task"]["per_task"]
        xs = [j + i * width for j in range(len(tasks))]
        ys = [pt.get(t, {}).get("auc", 0.0) for t in tasks]
        ax.bar(xs, [0.0 if _undefined(y) else y for y in ys], width, label=s)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))], tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("AUC over the full grid")
    if stages:
        ax.legend()
    fig.tight_layout()
    _save_fig(fig, path)
    plt.close(fig)


def expert_states(path: Path) -> dict | None:
    """(task, phase) -> (m, 7) arm qpos (rad) of the verified audit states, for the scale audit."""
    if not path.exists():
        return None
    groups: dict = {}
    for e in json.loads(path.read_text()):
        if e.get("valid") and not e.get("zero_terminal") and "arm_qpos" in e:
            groups.setdefault((e.get("task", ""), e["phase"]), []).append(e["arm_qpos"])
    return groups or None


ORACLE_NAMES = {"oracle": "perturbed expert suffix", "oracle_tracking": "EEF-tracking expert"}


def oracle_table(metrics: dict, stage: str, key: str = "oracle") -> list[str]:
    """Policy recovery split by an oracle (Tables XI, XVII).

    ``key`` ``oracle`` is the open-loop expert suffix, ``oracle_tracking`` the demo-tracking
    (IK/OSC) corrective expert.
    """
    o = metrics["per_stage"][stage].get(key)
    if not o:
        return []
    lines = [
        f"| sigma | oracle ({ORACLE_NAMES[key]}) | policy where oracle succeeds "
        "| policy where oracle fails | clean -> sigma drop on oracle-recoverable, task-clustered |",
        "|---|---|---|---|---|",
    ]
    for sig, d in o["split"].items():
        drop = o["recoverable_drop"].get(sig)
        lines.append(
            f"| {sig} | {_pct(o['oracle_rate'].get(sig))} | {_pct(d['oracle_success'])} | "
            f"{_pct(d['oracle_failure'])} | {_pp(drop) if drop else 'n/a'} |"
        )
    return lines


def reached_table(metrics: dict, stage: str, info: dict) -> list[str]:
    """R_sigma on the states the base policy reached itself (verified by the scripted expert)."""
    pr = metrics["per_stage"][stage].get("policy_reached")
    if not pr:
        return []
    counts = info.get("policy_reached", {})
    lines = [
        "Harvested / verifier-valid / zero-terminal / kept per task: "
        + ", ".join(
            f"{t} {c['candidates']}/{c['valid']}/{c['zero_terminal']}/{c['verified']}"
            for t, c in counts.items()
        ),
        "",
        "| sigma | R_sigma | Wilson 95% |",
        "|---|---|---|",
    ]
    for sig, d in pr["r_sigma"].items():
        lines.append(f"| {sig} | {_pct(d)} | {_ci(d)} |")
    if "auc" in pr:
        lines += ["", f"AUC[0, {metrics['auc_upper']:g}] = {pr['auc']:.3f}"]
    return lines


def full_horizon_table(metrics: dict, stage: str) -> list[str]:
    """The default remaining-horizon rate next to the full-horizon control (Table VI)."""
    fh = metrics["per_stage"][stage].get("full_horizon")
    if not fh:
        return []
    lines = ["| sigma | remaining + buffer | full task horizon |", "|---|---|---|"]
    for sig, d in fh.items():
        lines.append(f"| {sig} | {_pct(d['remaining'])} | {_pct(d['full'])} |")
    return lines


def scale_table(metrics: dict, stage: str) -> list[str]:
    """The scale audit: sigma's measured shift vs the expert-state manifold (Table IV)."""
    sa = metrics["per_stage"][stage].get("scale_audit")
    if not sa or sa.get("median_nn") is None:
        return []
    lines = [
        f"Median same-task same-phase nearest-neighbour distance among verified expert states: "
        f"{sa['median_nn']:.3f} rad (arm qpos L2).",
        "",
        "| sigma | mean arm-qpos L2 (rad) | mean EEF shift (m) | % of manifold scale |",
        "|---|---|---|---|",
    ]
    for sig, d in sa["per_sigma"].items():
        frac = d.get("manifold_fraction")
        pct = "n/a" if frac is None or math.isnan(frac) else f"{100 * frac:.0f}%"
        lines.append(f"| {sig} | {d['mean_qpos_l2']:.4f} | {d['mean_eef_shift']:.4f} | {pct} |")
    return lines


def audit_value(run_dir: Path, info: dict, key: str):
    """One ``audit`` field of the run: ``config.json``'s, else ``run_info.json``'s, else default.

    ``run_info.json``'s ``audit`` carries older records' values and a comparison's overrides
    (``crest-compare --clean-tol / --clean-margin``).
    """
    path = run_dir / "config.json"
    saved = json.loads(path.read_text()).get("audit", {}) if path.exists() else {}
    merged = {**info.get("audit", {}), **saved}
    return merged.get(key, getattr(AuditConfig, key))


def audit_bounds(run_dir: Path, info: dict) -> tuple[float, float]:
    """The run's ``(auc_upper, clean_tol)``: AUC range upper end (family unit, rad) and clean tol.

    Each is read from ``run_dir/config.json``'s ``audit`` (the resolved config a run saves),
    else from ``info["audit"]`` (``run_info.json``: older records, and a comparison's
    ``--clean-tol``), else the :class:`~crest_train.config.AuditConfig` default.
    """
    path = run_dir / "config.json"
    saved = json.loads(path.read_text()).get("audit", {}) if path.exists() else {}
    bounds = {"auc_upper": AuditConfig.auc_upper, "clean_tol": AuditConfig.clean_tol}
    bounds |= {k: v for k, v in {**info.get("audit", {}), **saved}.items() if k in bounds}
    return bounds["auc_upper"], bounds["clean_tol"]


def per_task_validity(info: dict) -> dict[str, float] | None:
    """Task -> expert-suffix validity (valid / candidates, a fraction) from ``run_info.json``.

    None when the run recorded no per-task counts (older runs, rows without a run).
    """
    per = info.get("per_task") or {}
    out = {t: c["valid"] / c["candidates"] for t, c in per.items() if c.get("candidates")}
    return out or None


def json_ready(x):
    """``x`` with every NaN / inf float as None: strict JSON, undefined statistics as null."""
    if isinstance(x, dict):
        return {k: json_ready(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_ready(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _save_fig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, dpi=120, format="png")
    write_atomic(path, buf.getvalue())


def build_report(run_dir: str | Path, n_boot: int = 10_000) -> dict:
    """Rebuild report.md, metrics.json and the plots of a run from its rows; returns metrics.

    Error rows never stop it: they are counted (``error_rows``, each stage's ``errors``) and
    what they leave undefined is NaN in the returned metrics and null in ``metrics.json``
    (strict JSON). Each file is written atomically (:func:`write_atomic`). ``n_boot``:
    bootstrap draws per interval.
    """
    run_dir = Path(run_dir)
    rows_path = run_dir / "rows.jsonl"
    if not rows_path.exists():
        raise FileNotFoundError(f"{rows_path}: no rows to report on")
    info_path = run_dir / "run_info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    rows = identity_rows(read_rows(rows_path), run_config_hash(run_dir))
    if not rows:
        raise FileNotFoundError(f"{rows_path}: no rows to report on")
    stages = info.get("stages") or sorted(
        {r["stage"] for r in rows if r["kind"] != "oracle_suffix"}
    )
    auc_upper, clean_tol = audit_bounds(run_dir, info)
    metrics = run_metrics(
        rows,
        stages,
        auc_upper,
        clean_tol,
        n_candidates=info.get("candidates"),
        expert_states=expert_states(run_dir / "verified.json"),
        parents=info.get("parents"),
        per_task_validity=per_task_validity(info),
        clean_margin=audit_value(run_dir, info, "clean_margin"),
        train_seeds=info.get("train_seeds"),
        twins=info.get("twins"),
        n_boot=n_boot,
    )
    metrics["wall_time_s"] = info.get("wall_time_s")
    for s, b in info.get("budgets", {}).items():  # env steps / labels / grad steps per stage
        if s in metrics["per_stage"]:
            metrics["per_stage"][s]["budget"] = b["budget"]
    text = json.dumps(json_ready(metrics), indent=2, sort_keys=True, allow_nan=False)
    write_atomic(run_dir / "metrics.json", text)
    faults.point("report.write")
    write_atomic(run_dir / "report.md", render_markdown(metrics, info))
    plot_r_sigma(metrics, run_dir / "r_sigma.png")
    plot_stages(metrics, run_dir / "stages.png")
    plot_per_task(metrics, run_dir / "per_task_auc.png")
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
