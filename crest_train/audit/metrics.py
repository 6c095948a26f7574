"""Per-stage audit metrics computed from rows alone (never from in-memory counters).

JSON-ready: sigma keys are strings (``f"{sigma:g}"``); rates are fractions; error rows are
excluded from every rate and counted. A statistic that error rows leave without data (a sigma
whose rows all errored, a stage with no ok clean row) is NaN here, null in ``metrics.json``
(``report.json_ready``), and each stage's ``undefined`` says why (statistic -> reason).
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np

from crest_train.audit.seed_metrics import arm_seed_metrics, clean_verdict, rank_arms
from crest_train.audit.stats import (
    paired_bootstrap_diff,
    recovery_radius,
    small_disturbance_auc,
    task_clustered_paired_diff,
    wilson_interval,
)
from crest_train.audit.tables import (
    bootstrap_table,
    eef_auc,
    excluded_state_bounds,
    fidelity_table,
    joint_limit_flags,
    leave_one_task_out,
    per_task_auc,
    ranking_correlation,
    recovery_given_oracle,
    recovery_radii,
    retention_table,
    scale_audit,
    seed_groups,
    start_auc,
)
from crest_train.config import AuditConfig
from crest_train.states.ids import row_task, state_task


def _rate(rows: Sequence[dict]) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    k, n = sum(bool(r["success"]) for r in ok), len(ok)
    lo, hi = wilson_interval(k, n) if n else (float("nan"), float("nan"))
    return {
        "k": k,
        "n": n,
        "rate": k / n if n else float("nan"),
        "wilson": [lo, hi],
        "errors": len(rows) - len(ok),
    }


def _mean(xs: Sequence[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else float("nan")


def _finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def errored(d: dict) -> str:
    """Why a rate dict (``_rate``) with no ok row is undefined: ``all N rows errored``."""
    return f"all {d['errors']} rows errored" if d["errors"] else "no rows"


def _by_sigma(rows: Sequence[dict]) -> dict[float, list[dict]]:
    out: dict[float, list[dict]] = defaultdict(list)
    for r in rows:
        out[float(r["sigma"])].append(r)
    return dict(sorted(out.items()))


def _jsonable(x):
    """Float sigma keys -> strings, numpy scalars -> Python, recursively."""
    if isinstance(x, dict):
        return {(f"{k:g}" if isinstance(k, float) else k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def curve_metrics(crest: Sequence[dict], auc_upper: float) -> dict:
    """R_sigma (Wilson), scale audit, AUC, gap and radius of one stage's crest rows.

    With the grid holding 0 and ``auc_upper``: ``auc``, ``gap`` (R_0 - R_upper), ``radius``
    (alpha 0.8), ``radii`` (alpha -> radius, ``tables.RADIUS_ALPHAS``), ``gaps`` (sigma ->
    R_0 - R_sigma) and ``eef_auc`` (the AUC over the measured EEF displacement,
    ``tables.eef_auc``; absent when no displacement was measured). ``undefined``: statistic ->
    why it is NaN (``R_<sigma>``: all its rows errored; ``auc`` and ``eef_auc``: a point in
    [0, auc_upper] is undefined; ``radius``: R_0 is undefined; the radius is otherwise taken
    over the defined points).
    """
    by_sigma = _by_sigma(crest)
    r_sigma = {s: _rate(rs) for s, rs in by_sigma.items()}
    out: dict = {
        "states": len({r["state_id"] for r in crest}),
        "r_sigma": {f"{s:g}": v for s, v in r_sigma.items()},
        "scale": {
            f"{s:g}": {
                "mean_qpos_l2": _mean([r.get("qpos_l2", 0.0) for r in rs if r["status"] == "ok"]),
                "mean_eef_shift": _mean(
                    [r.get("eef_shift", 0.0) for r in rs if r["status"] == "ok"]
                ),
            }
            for s, rs in by_sigma.items()
        },
    }
    sig = list(r_sigma)
    rates = [r_sigma[s]["rate"] for s in sig]
    undefined = {f"R_{s:g}": errored(d) for s, d in r_sigma.items() if not d["n"]}
    if 0.0 in r_sigma and any(abs(s - auc_upper) < 1e-12 for s in sig):
        out["auc"] = small_disturbance_auc(sig, rates, upper=auc_upper)
        up = min(sig, key=lambda s: abs(s - auc_upper))
        out["gap"] = r_sigma[0.0]["rate"] - r_sigma[up]["rate"]
        out["radius"] = recovery_radius(sig, rates)
        out["radii"] = {f"{a:g}": v for a, v in recovery_radii(sig, rates).items()}
        out["gaps"] = {f"{s:g}": r_sigma[0.0]["rate"] - r_sigma[s]["rate"] for s in sig if s}
        gone = [s for s in sig if s <= up and not r_sigma[s]["n"]]
        if len(gone) == 1:
            undefined["auc"] = f"R_{gone[0]:g}: {errored(r_sigma[gone[0]])}"
        elif gone:
            undefined["auc"] = ", ".join(f"R_{s:g}" for s in gone) + ": all rows errored"
        if gone:
            undefined["eef_auc"] = undefined["auc"]
        else:
            with contextlib.suppress(ValueError):  # no EEF displacement measured at auc_upper
                out["eef_auc"] = eef_auc(crest, auc_upper)
        if not r_sigma[0.0]["n"]:
            undefined["radius"] = undefined["gap"] = f"R_0: {errored(r_sigma[0.0])}"
    if undefined:
        out["undefined"] = undefined
    return out


def stage_metrics(
    rows: Sequence[dict],
    auc_upper: float = AuditConfig.auc_upper,
    n_candidates: int | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    oracle: Sequence[dict] = (),
    expert_states: dict | None = None,
    tracking: Sequence[dict] = (),
    per_task_validity: dict | None = None,
) -> dict:
    """Metrics of one stage's rows.

    Returns:
        ``official_start`` (rate dict), ``states``, ``r_sigma`` (sigma -> rate dict pooled over
        noise seeds; sigma 0 is the matched clean rate R_0), ``scale`` (mean arm-qpos L2 and EEF
        shift per sigma), ``auc``, ``gap`` (R_0 - R_upper), ``radius`` (alpha 0.8),
        ``bootstrap`` (state/task-clustered CIs, paired deltas: tables.bootstrap_table),
        ``per_task`` (AUC per task over the full grid, fragile first), ``excluded_bounds``
        (per sigma, when ``n_candidates`` is given), ``oracle`` (Tables XI, XVII, when oracle
        rows are given; ``oracle_tracking`` likewise for the EEF-tracking oracle's rows),
        ``scale_audit`` (with the manifold scale when ``expert_states``, a (task, phase) ->
        (m, 7) arm-qpos mapping, is given), ``official_start_perturbed`` (sigma -> rate of the
        ``start`` family), ``full_horizon`` (see :func:`full_horizon_metrics`),
        ``policy_reached`` (R_sigma and AUC of the policy-reached held-out states, as
        :func:`curve_metrics`), ``errors``; and (issue 21) ``seed_groups`` (Table V,
        ``tables.seed_groups``), ``retention`` (Table X, ``tables.retention_table`` with
        ``per_task_validity``, task -> valid / candidates), ``loto`` (sigma -> the
        leave-one-task-out rates and, with one task, the reason there are none),
        ``fidelity`` (Table XV, ``tables.fidelity_table``), ``start_slice`` (the
        start-perturbation AUC, ``tables.start_auc``, with ``crest_per_task`` and
        ``correlation``: Pearson r of per-task start-AUC vs CREST AUC[0, auc_upper]);
        ``joint_limits`` (issue 19: ``tables.joint_limit_flags`` of the crest rows, errors
        included: per sigma the rows whose perturbation pushed an arm joint past its range);
        ``undefined`` (statistic -> why it is NaN, see :func:`curve_metrics`).
    """
    starts = [r for r in rows if r["kind"] == "official_start"]
    official = [r for r in starts if float(r["sigma"]) == 0.0]
    crest = [r for r in rows if r["kind"] == "crest"]
    out: dict = {"official_start": _rate(official) if official else None}
    perturbed = _by_sigma([r for r in starts if float(r["sigma"]) > 0.0])
    if perturbed:
        out["official_start_perturbed"] = {f"{s:g}": _rate(rs) for s, rs in perturbed.items()}
    out.update(curve_metrics(crest, auc_upper))
    reached = [r for r in rows if r["kind"] == "policy_reached"]
    if reached:
        out["policy_reached"] = curve_metrics(reached, auc_upper)
    full = [r for r in rows if r["kind"] == "full_horizon"]
    if full:
        out["full_horizon"] = full_horizon_metrics(crest, full)
    out["errors"] = sum(r["status"] != "ok" for r in rows)
    if crest:
        out["bootstrap"] = _jsonable(bootstrap_table(crest, n_boot=n_boot, seed=seed))
        if any(float(r["sigma"]) == 0.0 and r["status"] == "ok" for r in crest):
            out["per_task"] = _jsonable(per_task_auc(crest, upper=None))
        out["scale_audit"] = _jsonable(scale_audit(crest, expert_states))
        out["seed_groups"] = _jsonable(seed_groups(crest))
        out["retention"] = _jsonable(retention_table(crest, per_task_validity))
        out["loto"] = _jsonable({s: leave_one_task_out(rs) for s, rs in _by_sigma(crest).items()})
        out["fidelity"] = _jsonable(fidelity_table(crest))
        out["joint_limits"] = _jsonable(joint_limit_flags(crest))
    if starts:
        out["start_slice"] = start_slice(starts, crest, auc_upper)
    if crest and oracle:
        out["oracle"] = oracle_metrics(crest, oracle, seed)
    if crest and tracking:
        out["oracle_tracking"] = oracle_metrics(crest, tracking, seed)
    if n_candidates and crest:
        bounds = {}
        for s, d in out["r_sigma"].items():
            run = d["n"] + d["errors"]  # the sigma's rollouts, ok or not
            n_cand = n_candidates * max(1, run // max(1, out["states"]))  # x noise seeds
            if not d["n"]:
                out.setdefault("undefined", {})[f"excluded_bounds_{s}"] = errored(d)
            elif d["n"] <= n_cand:
                bounds[s] = excluded_state_bounds(d["k"], d["n"], n_cand)
        out["excluded_bounds"] = bounds
    return out


def start_slice(starts: Sequence[dict], crest: Sequence[dict], auc_upper: float) -> dict:
    """The start-perturbation AUC and its per-task correlation with CREST's (§VI-C).

    Returns:
        ``tables.start_auc`` of the official-start rows (JSON keys), plus ``crest_per_task``
        (task -> CREST AUC over [0, ``auc_upper``]) and ``correlation``
        (``tables.ranking_correlation`` of per-task start-AUC vs CREST AUC; None without a
        start-AUC or a CREST AUC).
    """
    out = _jsonable(start_auc(starts, auc_upper))
    out["crest_per_task"], out["correlation"] = {}, None
    ok = [r for r in crest if r["status"] == "ok"]
    if out["auc"] is None or not any(abs(float(r["sigma"]) - auc_upper) < 1e-12 for r in ok):
        return out
    if not any(float(r["sigma"]) == 0.0 for r in ok):
        return out
    pt = per_task_auc(crest, upper=auc_upper)["per_task"]
    out["crest_per_task"] = {t: v["auc"] for t, v in pt.items()}
    both = {t: v for t, v in out["crest_per_task"].items() if _finite(v)}  # errored tasks out
    out["correlation"] = ranking_correlation(out["per_task"], both)
    return out


def _trial(r: dict) -> tuple:
    """(state, sigma, seed index): the same perturbed start across row kinds."""
    return r["state_id"], float(r["sigma"]), r["seed_index"]


def full_horizon_metrics(crest: Sequence[dict], full: Sequence[dict]) -> dict:
    """The full-horizon control next to the default horizon on the same (state, sigma, seed).

    Returns:
        sigma -> ``{"remaining": rate dict, "full": rate dict}`` over the jobs both ran.
    """
    full_keys = {_trial(r) for r in full}
    both = [r for r in crest if _trial(r) in full_keys]
    out = {}
    for sigma, rs in _by_sigma(full).items():
        out[f"{sigma:g}"] = {
            "remaining": _rate([r for r in both if float(r["sigma"]) == sigma]),
            "full": _rate(rs),
        }
    return out


def oracle_metrics(crest: Sequence[dict], oracle: Sequence[dict], seed: int = 0) -> dict:
    """Recovery split by the perturbed expert-suffix oracle, and oracle-conditioned drops.

    Table XI: policy recovery where the oracle succeeds / fails. Table XVII: the clean-to-sigma
    paired drop on oracle-recoverable (state, seed) pairs, with a task-clustered CI.
    """
    split = _jsonable(recovery_given_oracle(crest, oracle))
    ok_oracle = {
        (r["state_id"], float(r["sigma"]), r["seed_index"]): bool(r["success"])
        for r in oracle
        if r["status"] == "ok"
    }
    clean = {
        r["state_id"]: float(bool(r["success"]))
        for r in crest
        if float(r["sigma"]) == 0.0 and r["status"] == "ok"
    }
    drops = {}
    for sigma, rs in _by_sigma([r for r in crest if r["status"] == "ok"]).items():
        if sigma == 0.0:
            continue
        keep = [
            r
            for r in rs
            if ok_oracle.get((r["state_id"], sigma, r["seed_index"])) and r["state_id"] in clean
        ]
        if not keep:
            continue
        a = [clean[r["state_id"]] for r in keep]
        b = [float(bool(r["success"])) for r in keep]
        drops[f"{sigma:g}"] = task_clustered_paired_diff(
            a, b, [row_task(r) for r in keep], seed=seed
        )
    rate = {f"{s:g}": _rate(rs) for s, rs in _by_sigma(oracle).items()}
    return {"split": split, "recoverable_drop": drops, "oracle_rate": rate}


def state_aucs(crest: Sequence[dict], upper: float) -> dict[str, float]:
    """Per-state AUC over [0, upper] of the state's R_sigma (mean over its noise seeds).

    AUC is linear in the rates, so the mean of per-state AUCs is the pooled AUC of a matched
    set, and a paired bootstrap over states gives the AUC gain's interval. States with an
    error row in [0, upper] or a missing grid point are left out (an error above ``upper``,
    outside the AUC, leaves the state in).
    """
    per: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    bad = set()
    for r in crest:
        if r["status"] != "ok" and float(r["sigma"]) <= upper + 1e-12:
            bad.add(r["state_id"])
        per[r["state_id"]][float(r["sigma"])].append(float(bool(r["success"])))
    out = {}
    for sid, by_sigma in per.items():
        if sid in bad or 0.0 not in by_sigma or not any(abs(s - upper) < 1e-12 for s in by_sigma):
            continue
        sig = sorted(by_sigma)
        out[sid] = small_disturbance_auc(sig, [np.mean(by_sigma[s]) for s in sig], upper=upper)
    return out


def auc_gain_ci(base: Sequence[dict], stage: Sequence[dict], upper: float, seed: int = 0) -> dict:
    """Paired (over states) bootstrap interval of AUC(stage) - AUC(base) on the common states."""
    a, b = state_aucs(stage, upper), state_aucs(base, upper)
    common = sorted(set(a) & set(b))
    if not common:
        return {"estimate": float("nan"), "low": float("nan"), "high": float("nan"), "n": 0}
    res = paired_bootstrap_diff([a[s] for s in common], [b[s] for s in common], seed=seed)
    res["unpaired"] = len(set(a) ^ set(b))
    tasks = [state_task(s) for s in common]
    if len(set(tasks)) > 1:
        res["task_clustered"] = task_clustered_paired_diff(
            [a[s] for s in common], [b[s] for s in common], tasks, states=common, seed=seed
        )
    return res


def per_task_stages(rows: Sequence[dict], stages: Sequence[str], upper: float) -> dict:
    """Per task, per stage: official-start rate, R_0, AUC[0, upper] and state count.

    The AUC is the mean of per-state AUCs (``state_aucs``) of the task's matched states.
    """
    out: dict = defaultdict(dict)
    for s in stages:
        rs = [r for r in rows if r["stage"] == s]
        aucs = state_aucs([r for r in rs if r["kind"] == "crest"], upper)
        for task in sorted({row_task(r) for r in rs if r["kind"] in ("crest", "official_start")}):
            mine = [r for r in rs if row_task(r) == task]
            crest = [r for r in mine if r["kind"] == "crest" and float(r["sigma"]) == 0.0]
            official = [
                r for r in mine if r["kind"] == "official_start" and float(r["sigma"]) == 0.0
            ]
            ta = [v for sid, v in aucs.items() if state_task(sid) == task]
            out[task][s] = {
                "official_start": _rate(official) if official else None,
                "r0": _rate(crest) if crest else None,
                "auc": float(np.mean(ta)) if ta else float("nan"),
                "states": len(ta),
            }
    return dict(out)


def _twins_and_gaps(
    per: dict, crest: dict, stages: Sequence[str], upper: float, twins: dict | None = None
) -> None:
    """Add ``gap_closed`` and, where its twin exists, ``vs_twin`` (in place).

    A stage's twin is ``twins[stage]`` (an arm's explicit ``twin``), else ``<stage>_twin``.

    ``gap_closed`` = (R_upper(stage) - R_upper(base)) / (R_0(base) - R_upper(base)): the share
    of the base policy's clean-to-perturbed gap that the stage closes (None when the base has
    no gap). ``vs_twin`` is the paired AUC difference stage - twin (its initial-state twin).
    """
    if not stages:
        return
    key = f"{upper:g}"
    b = per[stages[0]].get("r_sigma", {})
    gap = b["0"]["rate"] - b[key]["rate"] if "0" in b and key in b else None
    for s in stages[1:]:
        r = per[s].get("r_sigma", {})
        if gap and gap > 0 and key in r:
            per[s]["gap_closed"] = (r[key]["rate"] - b[key]["rate"]) / gap
        twin = (twins or {}).get(s, f"{s}{TWIN}")
        if twin in per and crest.get(twin) and crest.get(s):
            per[s]["vs_twin"] = auc_gain_ci(crest[twin], crest[s], upper)
            per[s]["vs_twin"]["twin"] = twin


def clean_evidence(
    base: Sequence[dict], stage: Sequence[dict], upper: float, n_boot: int = 10_000
) -> dict | None:
    """The clean rate's one-sided evidence and the recovery-only gain of ``stage`` over ``base``.

    On the states both were audited on (``seed_stats.paired_state_curves``): ``drop`` is the
    Tango one-sided 95% upper bound of the paired R_0 drop (``seed_stats.clean_drop_upper``;
    needs one clean rollout per state), ``conditioned`` the AUC gain over [0, ``upper``] on the
    states both solve clean (``seed_stats.clean_conditioned_gain``). Either is None where it
    cannot be computed (no common state, no grid point at ``upper``, no state kept). ``drop``
    sets the clean-rate verdict (``seed_metrics.clean_verdict``).
    """
    from crest_train.audit import seed_stats

    curves = seed_stats.paired_state_curves(stage, base)
    sig, a, b = curves["sigmas"], curves["a"], curves["b"]
    if not len(curves["states"]) or 0.0 not in sig:
        return None
    clean = list(sig).index(0.0)
    out: dict = {"n": len(curves["states"]), "drop": None, "conditioned": None}
    with contextlib.suppress(ValueError):  # several clean rollouts per state: not 0/1
        out["drop"] = seed_stats.clean_drop_upper(b[:, clean], a[:, clean])
    with contextlib.suppress(ValueError):  # no state solved clean by both; no point at upper
        out["conditioned"] = seed_stats.clean_conditioned_gain(sig, a, b, upper, n_boot)
    return out


def headline_gain(m: dict) -> dict | None:
    """A later stage's headline gain at a fixed clean rate: the clean-conditioned AUC gain.

    That is the gain on the states both the stage and the base solve clean (recovery alone);
    where it cannot be computed, the plain paired AUC gain, marked ``kind: "plain"``.
    """
    c = (m.get("clean_evidence") or {}).get("conditioned")
    if c and c.get("n"):
        return {"kind": "clean_conditioned", **c}
    g = m.get("auc_gain_ci")
    return {"kind": "plain", **g} if g and g.get("n") else None


def rank_by_gain(per: dict, stages: Sequence[str]) -> dict:
    """The fixed-clean-rate ranking: stages that hold the clean rate, by headline gain.

    The headline gain is :func:`headline_gain` (clean-conditioned where it exists, best first).
    Returns ``{"held": [stage, ...], "not_held": [stage, ...]}``; the base is in neither.
    """
    later = [s for s in stages[1:] if "auc_gain_base" in per[s]]
    held = [s for s in later if per[s].get("clean_held")]

    def key(s: str) -> float:
        h = per[s].get("headline_gain")
        g = h["estimate"] if h else per[s]["auc_gain_base"]
        return -g if _finite(g) else math.inf  # an undefined gain ranks last

    held.sort(key=key)
    return {"held": held, "not_held": [s for s in later if s not in held]}


TWIN = "_twin"
"""Stage-name suffix of an arm's initial-state twin (``config.TWIN_SUFFIX``)."""


def run_metrics(
    rows: Sequence[dict],
    stages: Sequence[str],
    auc_upper: float = AuditConfig.auc_upper,
    clean_tol: float = AuditConfig.clean_tol,
    n_candidates: int | None = None,
    n_boot: int = 10_000,
    expert_states: dict | None = None,
    parents: dict[str, str] | None = None,
    per_task_validity: dict | None = None,
    clean_margin: float = AuditConfig.clean_margin,
    train_seeds: dict[str, int] | None = None,
    twins: dict[str, str] | None = None,
) -> dict:
    """Metrics for every stage in order, with AUC gains and the fixed-clean-rate rule.

    ``auc_gain_prev`` is against the stage's parent (``parents[stage]``; default the previous
    stage in order), ``auc_gain_base`` against the first (with ``auc_gain_ci``, a paired state
    bootstrap); ``clean_held`` is :func:`~crest_train.audit.seed_metrics.clean_verdict`'s: the
    one-sided 95% bound of the paired R_0 drop is <= ``clean_margin`` or R_0 did not fall
    (``clean_within_tol`` keeps the old |R_0 - R_0(base)| <= ``clean_tol`` rule);
    ``headline_gain`` the clean-conditioned AUC gain. With ``train_seeds`` (stage -> training
    seed) ``arms`` holds the seed-level metrics (``seed_metrics.arm_seed_metrics``) and
    ``arm_ranking`` their ranking.
    ``start_vs_crest_stages`` is the Pearson r over stages of the start-AUC vs the CREST AUC
    (``tables.ranking_correlation``; present when some stage has both).
    """
    by_stage = {s: [r for r in rows if r["stage"] == s] for s in stages}
    oracle = [r for r in rows if r["kind"] == "oracle_suffix"]
    tracking = [r for r in rows if r["kind"] == "oracle_tracking"]
    per = {
        s: stage_metrics(
            by_stage[s],
            auc_upper,
            n_candidates,
            n_boot,
            oracle=oracle,
            expert_states=expert_states,
            tracking=tracking,
            per_task_validity=per_task_validity,
        )
        for s in stages
    }
    crest = {s: [r for r in by_stage[s] if r["kind"] == "crest"] for s in stages}
    base = per[stages[0]] if stages else None
    parents = parents or {}
    for j, s in enumerate(stages):
        m = per[s]
        if base is not None and s != stages[0] and "auc" in m and "auc" in base:
            m["auc_gain_base"] = m["auc"] - base["auc"]
            m["auc_gain_ci"] = auc_gain_ci(crest[stages[0]], crest[s], auc_upper)
            r0, b0 = m["r_sigma"]["0"]["rate"], base["r_sigma"]["0"]["rate"]
            m["clean_within_tol"] = (
                bool(abs(r0 - b0) <= clean_tol + 1e-12) if _finite(r0 - b0) else None
            )
            m["clean_evidence"] = clean_evidence(crest[stages[0]], crest[s], auc_upper, n_boot)
            verdict = clean_verdict(m["clean_evidence"], r0, b0, clean_margin, clean_tol)
            m["clean_verdict"], m["clean_held"] = verdict, verdict["held"]
            m["headline_gain"] = headline_gain(m)
        parent = parents.get(s, stages[j - 1] if j else None)
        prev = per.get(parent) if parent else None
        if prev is not None and "auc" in m and "auc" in prev:
            m["auc_gain_prev"] = m["auc"] - prev["auc"]
            m["parent"] = parent
    _twins_and_gaps(per, crest, stages, auc_upper, twins)
    out = {
        "stages": list(stages),
        "per_stage": per,
        "auc_upper": auc_upper,
        "clean_tol": clean_tol,
        "clean_margin": clean_margin,
    }
    out["ranking"] = rank_by_gain(per, stages)
    if train_seeds:
        out["arms"] = arm_seed_metrics(crest, per, stages, train_seeds, auc_upper, n_boot, twins)
        out["arm_ranking"] = rank_arms(out["arms"])
    both = [
        s
        for s in stages
        if _finite(per[s].get("auc")) and _finite((per[s].get("start_slice") or {}).get("auc"))
    ]
    if both:
        out["start_vs_crest_stages"] = ranking_correlation(
            {s: per[s]["start_slice"]["auc"] for s in both}, {s: per[s]["auc"] for s in both}
        )
    tasks = per_task_stages(rows, stages, auc_upper)
    if len(tasks) > 1:
        out["per_task_stages"] = tasks
    out["error_rows"] = error_summary(rows)
    out["joint_limits"] = joint_limit_summary(per, stages)
    return out


def error_summary(rows: Sequence[dict]) -> dict:
    """Every error row of the run, grouped by (stage, kind, sigma), with its commonest reason.

    Returns:
        ``n`` (error rows), ``n_rows`` (all rows), ``groups``: one dict per (stage, kind,
        sigma) group with an error, in stage / kind / sigma order: ``stage``, ``kind``,
        ``sigma`` (string), ``errors``, ``rows`` (the group's rows, ok or not), ``message``
        (the commonest ``error`` text), ``messages`` (distinct texts).
    """
    groups: dict = defaultdict(list)
    for r in rows:
        groups[(r["stage"], r["kind"], float(r["sigma"]))].append(r)
    out = []
    for (stage, kind, sigma), rs in sorted(groups.items()):
        bad = [str(r.get("error") or "") for r in rs if r["status"] != "ok"]
        if not bad:
            continue
        msgs = Counter(bad)
        out.append(
            {
                "stage": stage,
                "kind": kind,
                "sigma": f"{sigma:g}",
                "errors": len(bad),
                "rows": len(rs),
                "message": msgs.most_common(1)[0][0] or "(no message)",
                "messages": len(msgs),
            }
        )
    return {"n": sum(g["errors"] for g in out), "n_rows": len(rows), "groups": out}


def joint_limit_summary(per: dict, stages: Sequence[str]) -> dict:
    """Per perturbed sigma, the crest rows of all stages that pushed an arm joint past its limit.

    Sums each stage's ``joint_limits`` (``tables.joint_limit_flags``); sigma 0 is left out (a
    violation there is the verified state's own, see the fidelity table's ``pre``).

    Returns:
        sigma -> ``n``, ``violations``, ``fraction``, ``errors`` (error rows among the
        violations), ``stages`` (stages with a violation at that sigma); only sigmas with a
        violation.
    """
    out: dict = {}
    for s in stages:
        for sig, d in (per[s].get("joint_limits") or {}).items():
            if float(sig) == 0.0:
                continue
            e = out.setdefault(sig, {"n": 0, "violations": 0, "errors": 0, "stages": []})
            e["n"] += d["n"]
            e["violations"] += d["violations"]
            e["errors"] += d["errors"]
            if d["violations"]:
                e["stages"].append(s)
    for e in out.values():
        e["fraction"] = e["violations"] / e["n"] if e["n"] else float("nan")
    return {k: v for k, v in sorted(out.items(), key=lambda kv: float(kv[0])) if v["violations"]}
