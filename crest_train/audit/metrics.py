"""Per-stage audit metrics computed from rows alone (never from in-memory counters)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

from crest_train.audit.stats import recovery_radius, small_disturbance_auc, wilson_interval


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


def stage_metrics(rows: Sequence[dict], auc_upper: float = 0.03) -> dict:
    """Metrics of one stage's rows.

    Returns:
        ``official_start`` (rate dict), ``states`` (matched set size), ``r_sigma`` (sigma ->
        rate dict, pooled over noise seeds; sigma 0 is the matched clean rate R_0), ``auc``
        (normalised trapezoid over [0, auc_upper]), ``gap`` (R_0 - R_upper), ``radius``
        (recovery radius, alpha 0.8), ``mean_qpos_l2`` / ``mean_eef_shift`` per sigma, ``errors``.
    """
    official = [r for r in rows if r["kind"] == "official_start"]
    crest = [r for r in rows if r["kind"] == "crest"]
    by_sigma: dict[float, list[dict]] = defaultdict(list)
    for r in crest:
        by_sigma[float(r["sigma"])].append(r)
    r_sigma = {s: _rate(rs) for s, rs in sorted(by_sigma.items())}
    out: dict = {
        "official_start": _rate(official) if official else None,
        "states": len({r["state_id"] for r in crest}),
        "r_sigma": {f"{s:g}": v for s, v in r_sigma.items()},
        "scale": {
            f"{s:g}": {
                "mean_qpos_l2": _mean([r.get("qpos_l2", 0.0) for r in rs]),
                "mean_eef_shift": _mean([r.get("eef_shift", 0.0) for r in rs]),
            }
            for s, rs in sorted(by_sigma.items())
        },
        "errors": sum(r["status"] != "ok" for r in rows),
    }
    sig = list(r_sigma)
    rates = [r_sigma[s]["rate"] for s in sig]
    if 0.0 in r_sigma and any(abs(s - auc_upper) < 1e-12 for s in sig):
        out["auc"] = small_disturbance_auc(sig, rates, upper=auc_upper)
        up = min(sig, key=lambda s: abs(s - auc_upper))
        out["gap"] = r_sigma[0.0]["rate"] - r_sigma[up]["rate"]
        out["radius"] = recovery_radius(sig, rates)
    return out


def _mean(xs: Sequence[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else 0.0


def run_metrics(
    rows: Sequence[dict], stages: Sequence[str], auc_upper: float = 0.03, clean_tol: float = 0.02
) -> dict:
    """Metrics for every stage in order, with AUC gains and the fixed-clean-rate rule.

    ``auc_gain_prev`` is against the previous stage, ``auc_gain_base`` against the first;
    ``clean_held`` says whether |R_0 - R_0(base)| <= ``clean_tol`` (fraction).
    """
    per = {s: stage_metrics([r for r in rows if r["stage"] == s], auc_upper) for s in stages}
    base = per[stages[0]] if stages else None
    prev = None
    for s in stages:
        m = per[s]
        if base is not None and s != stages[0] and "auc" in m and "auc" in base:
            m["auc_gain_base"] = m["auc"] - base["auc"]
            r0, b0 = m["r_sigma"]["0"]["rate"], base["r_sigma"]["0"]["rate"]
            m["clean_held"] = bool(abs(r0 - b0) <= clean_tol + 1e-12)
        if prev is not None and "auc" in m and "auc" in prev:
            m["auc_gain_prev"] = m["auc"] - prev["auc"]
        prev = m
    return {
        "stages": list(stages),
        "per_stage": per,
        "auc_upper": auc_upper,
        "clean_tol": clean_tol,
    }
