"""Row-level audit tables of the CREST paper, as pure functions over lists of row dicts.

Each function says which paper table it reproduces. Rates are fractions in [0, 1]; sigma is in
the family's unit (rad for ``robot_joint``, m for ``object_xy``). Rows with
``status != "ok"`` are excluded and counted under ``errors``, never scored as failures. Pass
rows of one stage, kind and family (and, where a function says so, one sigma).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence

import numpy as np

from crest_train.audit.stats import (
    outcome_arrays,
    paired_bootstrap_diff,
    paired_outcome_arrays,
    recovery_radius,
    small_disturbance_auc,
    split_errors,
    state_clustered_bootstrap,
    task_clustered_bootstrap,
    task_clustered_paired_diff,
)
from crest_train.states.ids import row_task


def _count(rows: Sequence[dict]) -> dict:
    k, n = sum(bool(r["success"]) for r in rows), len(rows)
    return {"k": k, "n": n, "rate": k / n if n else float("nan")}


def _by(rows: Sequence[dict], key) -> dict:
    out: dict = defaultdict(list)
    for r in rows:
        out[key(r)].append(r)
    return dict(out)


def _sigma(row: dict) -> float:
    return round(float(row["sigma"]), 12)


def task_equal_rate(rows: Sequence[dict]) -> dict:
    """Mean over tasks of per-task success rates (Table X "Task-equal"; Table VII deltas).

    Args:
        rows: rows of one condition (stage, family, sigma).

    Returns:
        ``rate`` (task-equal), ``pooled`` (state-weighted), ``per_task`` (task -> k, n, rate),
        ``n_tasks``, ``errors``.
    """
    ok, errors = split_errors(rows)
    per_task = {t: _count(rs) for t, rs in sorted(_by(ok, row_task).items())}
    rates = [v["rate"] for v in per_task.values()]
    return {
        "rate": float(np.mean(rates)) if rates else float("nan"),
        "pooled": _count(ok)["rate"],
        "per_task": per_task,
        "n_tasks": len(per_task),
        "errors": errors,
    }


def leave_one_task_out(rows: Sequence[dict]) -> dict:
    """Range of the pooled rate with each task left out in turn (Table X "LOTO range").

    Args:
        rows: rows of one condition (stage, family, sigma).

    Returns:
        ``low``, ``high`` (fractions), ``per_task`` (left-out task -> pooled rate of the rest),
        ``errors``; with fewer than two tasks, ``low``/``high`` are NaN and ``reason`` says why.
    """
    ok, errors = split_errors(rows)
    tasks = sorted({row_task(r) for r in ok})
    if len(tasks) < 2:
        nan = float("nan")
        reason = f"leave-one-task-out needs >= 2 tasks, got {len(tasks)}"
        return {"low": nan, "high": nan, "per_task": {}, "errors": errors, "reason": reason}
    per_task = {t: _count([r for r in ok if row_task(r) != t])["rate"] for t in tasks}
    vals = list(per_task.values())
    return {"low": min(vals), "high": max(vals), "per_task": per_task, "errors": errors}


def excluded_state_bounds(k: int, n_matched: int, n_candidates: int) -> dict:
    """Pessimistic / optimistic rates over the full candidate denominator (Table IV).

    The ``n_candidates - n_matched`` candidates outside the matched set are scored all as
    failures (pessimistic) or all as successes (optimistic).

    Args:
        k: successes on the matched set.
        n_matched: matched-set size, 0 < n_matched <= n_candidates.
        n_candidates: all sampled candidate states.

    Returns:
        ``conditional`` (k / n_matched), ``pessimistic`` (k / n_candidates), ``optimistic``
        ((k + n_candidates - n_matched) / n_candidates), ``excluded`` (a count).
    """
    if not 0 < n_matched <= n_candidates:
        raise ValueError(
            "excluded_state_bounds: need 0 < n_matched <= n_candidates, "
            f"got n_matched={n_matched}, n_candidates={n_candidates}"
        )
    if not 0 <= k <= n_matched:
        raise ValueError(f"excluded_state_bounds: need 0 <= k <= n_matched, got k={k}")
    excluded = n_candidates - n_matched
    return {
        "conditional": k / n_matched,
        "pessimistic": k / n_candidates,
        "optimistic": (k + excluded) / n_candidates,
        "excluded": excluded,
    }


def per_task_auc(rows: Sequence[dict], upper: float | None = 0.03, top: int = 3) -> dict:
    """Per-task normalised AUC of R_sigma with a fragile/robust ranking (Table IX).

    Rates per (task, sigma) pool the noise seeds. The paper's Table IX ranks by the AUC over
    the full grid: pass ``upper=None`` for the largest sigma of the grid (every sigma run,
    error rows included, so a sigma whose rows all errored still ends the grid).

    A task's AUC is undefined (NaN, with ``undefined`` saying why) when one of its grid points
    in [0, upper] has no ok row (all errored, or never run); such tasks rank last.

    Args:
        rows: crest rows of one stage and family, all sigmas (the grid must contain 0).
        upper: right end of the AUC range (rad or m); None = the grid's largest sigma.
        top: how many tasks to list as fragile and as robust.

    Returns:
        ``per_task`` (task -> ``auc``, ``rates`` sigma -> fraction, ``errors`` and, when the
        AUC is NaN, ``undefined``), ``ranking`` (tasks, most fragile first; ties by name;
        undefined last), ``fragile``, ``robust`` (most robust first), ``upper``, ``errors``.
    """
    ok, errors = split_errors(rows)
    if not ok:
        raise ValueError("per_task_auc: no ok rows")
    grid = sorted({_sigma(r) for r in rows})
    hi = grid[-1] if upper is None else upper
    per_task = {}
    for task, rs in sorted(_by(rows, row_task).items()):
        mine, err = split_errors(rs)
        rates = {s: _count(g)["rate"] for s, g in sorted(_by(mine, _sigma).items())}
        need = sorted({0.0, hi} | {s for s in grid if s <= hi})
        gone = [s for s in need if not any(math.isclose(s, x, abs_tol=1e-12) for x in rates)]
        entry: dict = {"rates": rates, "errors": err}
        if gone:
            entry["auc"] = float("nan")
            entry["undefined"] = "no ok row at sigma " + ", ".join(f"{s:g}" for s in gone)
        else:
            entry["auc"] = small_disturbance_auc(list(rates), list(rates.values()), upper=hi)
        per_task[task] = entry
    defined = [t for t in per_task if not math.isnan(per_task[t]["auc"])]
    rest = [t for t in per_task if t not in defined]
    ranking = sorted(defined, key=lambda t: (per_task[t]["auc"], t)) + rest
    robust = sorted(defined, key=lambda t: (-per_task[t]["auc"], t)) + rest
    return {
        "per_task": per_task,
        "ranking": ranking,
        "fragile": ranking[:top],
        "robust": robust[:top],
        "upper": hi,
        "errors": errors,
    }


def _join_key(row: dict) -> tuple:
    return (row["state_id"], _sigma(row), int(row.get("seed_index", 0)))


def recovery_given_oracle(rows: Sequence[dict], oracle_rows: Sequence[dict]) -> dict:
    """Policy recovery split by whether the perturbed expert suffix succeeds (Table XI).

    Rows are joined on (``state_id``, ``sigma``, ``seed_index``): the oracle (open-loop expert
    suffix) and the policy start from the same perturbed state.

    Args:
        rows: policy crest rows of one stage and family.
        oracle_rows: oracle rows of the same states, sigmas and seeds (one per key).

    Returns:
        sigma -> ``oracle_success`` / ``oracle_failure`` (policy k, n, rate on each subset),
        ``unmatched`` (ok policy rows with no ok oracle row), ``errors`` (error rows, both
        sides).
    """
    ok, errors = split_errors(rows)
    ok_oracle, oracle_errors = split_errors(oracle_rows)
    oracle: dict = {}
    for r in ok_oracle:
        key = _join_key(r)
        if key in oracle:
            raise ValueError(f"recovery_given_oracle: duplicate oracle row for {key}")
        oracle[key] = bool(r["success"])
    out = {}
    for sigma, rs in sorted(_by(ok, _sigma).items()):
        hit = [r for r in rs if _join_key(r) in oracle]
        out[sigma] = {
            "oracle_success": _count([r for r in hit if oracle[_join_key(r)]]),
            "oracle_failure": _count([r for r in hit if not oracle[_join_key(r)]]),
            "unmatched": len(rs) - len(hit),
            "errors": errors + oracle_errors,
        }
    return out


def median_nn_distance(expert_states: Mapping[tuple, Sequence]) -> float:
    """Median same-task same-phase nearest-neighbour distance among expert states (§V).

    Args:
        expert_states: (task, phase) -> (m, d) array of arm qpos (rad) of expert states;
            groups with fewer than two states have no neighbour and are skipped.

    Returns:
        The median over all states of the L2 distance to their nearest other state of the
        same group (rad); NaN if no group has two states.
    """
    dists = []
    for x in expert_states.values():
        q = np.asarray(x, dtype=float)
        if q.ndim != 2:
            raise ValueError(f"median_nn_distance: each group must be (m, d), got {q.shape}")
        if len(q) < 2:
            continue
        d = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=-1)
        np.fill_diagonal(d, np.inf)
        dists.extend(d.min(axis=1).tolist())
    return float(np.median(dists)) if dists else float("nan")


def scale_audit(
    rows: Sequence[dict], expert_states: Mapping[tuple, Sequence] | None = None
) -> dict:
    """Measured perturbation scale per sigma (Table IV "qpos L2", "EEF", "Manifold %").

    Args:
        rows: crest rows of one stage and family (``qpos_l2`` in rad, ``eef_shift`` in m).
        expert_states: optional (task, phase) -> (m, d) expert arm qpos, for the manifold scale.

    Returns:
        ``per_sigma`` (sigma -> ``n``, ``mean_qpos_l2``, ``mean_eef_shift`` and, with expert
        states, ``manifold_fraction`` = mean_qpos_l2 / median NN distance, a fraction),
        ``median_nn`` (rad, or None), ``errors``.
    """
    ok, errors = split_errors(rows)
    nn = None if expert_states is None else median_nn_distance(expert_states)
    per_sigma = {}
    for sigma, rs in sorted(_by(ok, _sigma).items()):
        q = float(np.mean([r["qpos_l2"] for r in rs]))
        entry = {"n": len(rs), "mean_qpos_l2": q}
        entry["mean_eef_shift"] = float(np.mean([r["eef_shift"] for r in rs]))
        if nn is not None:
            entry["manifold_fraction"] = q / nn if nn > 0 else float("nan")
        per_sigma[sigma] = entry
    return {"per_sigma": per_sigma, "median_nn": nn, "errors": errors}


def _paired_vectors(a, b) -> tuple[np.ndarray, np.ndarray, list | None]:
    if isinstance(a, Mapping) != isinstance(b, Mapping):
        raise ValueError("pass both per-task vectors as mappings or both as sequences")
    if isinstance(a, Mapping):
        keys = sorted(set(a) & set(b))
        return np.array([a[k] for k in keys], float), np.array([b[k] for k in keys], float), keys
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"per-task vectors must be 1-D of equal length, got {x.shape}, {y.shape}")
    return x, y, None


def ranking_correlation(a, b) -> dict:
    """Pearson correlation of two per-task vectors (§VI-C "Pearson 0.18"; Table X).

    Args:
        a: task -> value mapping (joined with ``b`` on common tasks) or a sequence.
        b: the same for the other diagnostic.

    Returns:
        ``r`` (NaN when undefined), ``n`` (tasks used), ``tasks`` (if mappings) and ``reason``
        (None, or why ``r`` is NaN: fewer than 3 tasks or a constant vector).
    """
    x, y, keys = _paired_vectors(a, b)
    out: dict = {"r": float("nan"), "n": int(x.size), "tasks": keys, "reason": None}
    if x.size < 3:
        out["reason"] = f"need >= 3 tasks for a correlation, got {x.size}"
    elif np.ptp(x) == 0 or np.ptp(y) == 0:
        which = "first" if np.ptp(x) == 0 else "second"
        out["reason"] = f"the {which} vector is constant; Pearson r is undefined"
    else:
        out["r"] = float(np.corrcoef(x, y)[0, 1])
    return out


def validity_recovery_correlation(per_task_validity, per_task_recovery) -> dict:
    """Pearson r of per-task validity rate vs per-task recovery (Table X last column).

    Args:
        per_task_validity: task -> expert-suffix validity rate (valid / candidates).
        per_task_recovery: task -> policy recovery rate at one sigma.

    Returns:
        As :func:`ranking_correlation`.
    """
    return ranking_correlation(per_task_validity, per_task_recovery)


def retention_table(rows: Sequence[dict], per_task_validity: Mapping | None = None) -> dict:
    """Table X per sigma: state-weighted, task-equal, LOTO range, validity/recovery r.

    Args:
        rows: crest rows of one stage and family, all sigmas.
        per_task_validity: optional task -> validity rate (fraction).

    Returns:
        sigma -> ``state_weighted``, ``task_equal``, ``loto_low``, ``loto_high`` (fractions),
        ``validity_r`` (dict of :func:`ranking_correlation`, or None).
    """
    out = {}
    for sigma, rs in sorted(_by(rows, _sigma).items()):
        te, loto = task_equal_rate(rs), leave_one_task_out(rs)
        rec = {t: v["rate"] for t, v in te["per_task"].items()}
        out[sigma] = {
            "state_weighted": te["pooled"],
            "task_equal": te["rate"],
            "loto_low": loto["low"],
            "loto_high": loto["high"],
            "validity_r": None
            if per_task_validity is None
            else validity_recovery_correlation(per_task_validity, rec),
            "errors": te["errors"],
        }
    return out


_NO_PAIRS = {
    "estimate": float("nan"),
    "low": float("nan"),
    "high": float("nan"),
    "n": 0,
    "reason": "no state has ok rows at both sigmas",
}
"""A paired delta with no pair (every state errored on one side): undefined."""


def bootstrap_table(
    rows: Sequence[dict], n_boot: int = 10_000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """Tables III and VII: per-sigma intervals, adjacent-sigma and clean-to-sigma drops.

    Per sigma: the pooled rate with a state-clustered (Table III) and a task-clustered
    (Table VII, tasks only) interval. Adjacent sigmas: the paired delta, pairs = states, each
    side the state's mean over its seeds (Table III). Clean to each sigma: the task-equal and
    state-weighted task-clustered paired drops (Tables VII, XVII).

    Args:
        rows: crest rows of one stage and family, all sigmas.
        n_boot: bootstrap draws per interval.
        confidence: two-sided coverage, in (0, 1).
        seed: seed of every bootstrap (each interval reuses it).

    Returns:
        ``per_sigma`` (sigma -> ``k``, ``n``, ``rate``, ``state_clustered``,
        ``task_clustered``), ``adjacent`` and ``from_clean`` (``"a->b"`` -> ``paired`` or
        ``task_equal``/``pooled`` bootstrap dicts, ``unpaired``), ``errors``.
    """
    kw = {"n_boot": n_boot, "confidence": confidence, "seed": seed}
    _, errors = split_errors(rows)
    grid = sorted({_sigma(r) for r in rows})
    per_sigma = {}
    for s in grid:
        arr = outcome_arrays(rows, sigma=s)
        y = arr["successes"]
        if y.size == 0:
            continue
        per_sigma[s] = {
            "k": int(y.sum()),
            "n": int(y.size),
            "rate": float(y.mean()),
            "state_clustered": state_clustered_bootstrap(y, arr["states"], **kw),
            "task_clustered": task_clustered_bootstrap(y, arr["tasks"], **kw),
        }
    sig = list(per_sigma)
    adjacent = {}
    for s0, s1 in zip(sig[:-1], sig[1:], strict=True):
        p = paired_outcome_arrays(rows, s0, s1)
        paired = paired_bootstrap_diff(p["a"], p["b"], **kw) if p["a"].size else _NO_PAIRS
        adjacent[f"{s0:g}->{s1:g}"] = {"paired": paired, "unpaired": p["unpaired"]}
    from_clean = {}
    for s1 in sig[1:] if sig and sig[0] == 0.0 else []:
        p = paired_outcome_arrays(rows, 0.0, s1)
        from_clean[f"0->{s1:g}"] = {
            st: task_clustered_paired_diff(p["a"], p["b"], p["tasks"], statistic=st, **kw)
            if p["a"].size
            else _NO_PAIRS
            for st in ("task_equal", "pooled")
        } | {"unpaired": p["unpaired"]}
    return {
        "per_sigma": per_sigma,
        "adjacent": adjacent,
        "from_clean": from_clean,
        "errors": errors,
    }


def seed_groups(rows: Sequence[dict]) -> dict:
    """Per-seed recovery groups (Table V; Fig. 1 left "three 85-state seed groups per sigma").

    Each noise seed (``seed_index``) is one group over the matched states; the summary is the
    mean over seeds of the per-seed rates (the paper's "three-seed mean") and their spread.
    The grouping is done for all phases together and for each phase (``phase``) alone.

    Args:
        rows: crest rows of one stage and family, all sigmas (sigma 0 has one seed).

    Returns:
        ``groups``: ``"all"`` and ``"phase <tau>"`` -> sigma -> ``per_seed`` (seed index ->
        ``k``, ``n``, ``rate``), ``n_seeds``, ``mean`` (mean of per-seed rates), ``sd``
        (sample sd over seeds, ddof 1; NaN with one seed), ``min``, ``max`` (fractions);
        ``errors``.
    """
    ok, errors = split_errors(rows)

    def summarise(rs: Sequence[dict]) -> dict:
        out = {}
        for sigma, g in sorted(_by(rs, _sigma).items()):
            per_seed = {
                int(s): _count(x) for s, x in sorted(_by(g, lambda r: r["seed_index"]).items())
            }
            rates = np.array([v["rate"] for v in per_seed.values()], dtype=float)
            out[sigma] = {
                "per_seed": per_seed,
                "n_seeds": int(rates.size),
                "mean": float(rates.mean()),
                "sd": float(rates.std(ddof=1)) if rates.size > 1 else float("nan"),
                "min": float(rates.min()),
                "max": float(rates.max()),
            }
        return out

    groups = {"all": summarise(ok)}
    phases = _by([r for r in ok if r.get("phase") is not None], lambda r: float(r["phase"]))
    if len(phases) > 1:
        for phase, rs in sorted(phases.items()):
            groups[f"phase {phase:g}"] = summarise(rs)
    return {"groups": groups, "errors": errors}


FIDELITY_CHANGE_TOL = 1e-9
"""An L2 change at or below this counts as unchanged (float noise of a restore), in the
quantity's unit."""

_CHANGED = ("qpos_l2", "other_qpos_l2", "qvel_l2", "ctrl_l2")


def fidelity_table(rows: Sequence[dict], tol: float = FIDELITY_CHANGE_TOL) -> dict:
    """The perturbation fidelity audit per sigma (Table XV and Appendix E b).

    Rows carry ``crest_train.states.fidelity.measure_change`` of their perturbation:
    ``qpos_l2`` (arm qpos, rad), ``other_qpos_l2`` (gripper, objects), ``qvel_l2``,
    ``ctrl_l2``, ``contacts_before`` / ``contacts_after``, ``joint_limit_violations`` and
    ``joint_limit_margin`` (after; rad) and ``eef_shift`` (m). Rows without them (runs older
    than the fidelity fields) are counted under ``missing`` and left out.

    Args:
        rows: crest rows of one stage and family, all sigmas.
        tol: an L2 change <= tol counts as unchanged.

    Returns:
        ``per_sigma``: sigma -> ``n``; ``mean_<q>`` for each L2 quantity and ``eef_shift``;
        ``changed_<q>`` (rows whose ``<q>`` > tol, count) for the four L2 quantities;
        ``contacts_before`` / ``contacts_after`` (means); ``violations`` (rows with an arm
        joint outside its range after, count); ``mean_margin`` / ``min_margin`` (rad, after).
        ``pre``: the sigma-0 rows (the unperturbed verified states): ``n``, ``inside`` (rows
        with every arm joint inside its range), ``mean_margin`` (rad); None without sigma 0.
        ``missing``, ``errors``.
    """
    ok, errors = split_errors(rows)
    have = [r for r in ok if all(k in r for k in (*_CHANGED, "joint_limit_margin"))]
    per_sigma = {}
    for sigma, rs in sorted(_by(have, _sigma).items()):
        entry: dict = {"n": len(rs)}
        for q in (*_CHANGED, "eef_shift"):
            entry[f"mean_{q}"] = float(np.mean([r.get(q, 0.0) for r in rs]))
        for q in _CHANGED:
            entry[f"changed_{q}"] = int(sum(float(r[q]) > tol for r in rs))
        for q in ("contacts_before", "contacts_after"):
            entry[q] = float(np.mean([r.get(q, 0) for r in rs]))
        entry["violations"] = int(sum(int(r.get("joint_limit_violations", 0)) > 0 for r in rs))
        margins = [float(r["joint_limit_margin"]) for r in rs]
        entry["mean_margin"], entry["min_margin"] = float(np.mean(margins)), float(min(margins))
        per_sigma[sigma] = entry
    pre = None
    clean = [r for r in have if _sigma(r) == 0.0]
    if clean:
        m = [float(r["joint_limit_margin"]) for r in clean]
        pre = {
            "n": len(m),
            "inside": int(sum(x >= 0.0 for x in m)),
            "mean_margin": float(np.mean(m)),
        }
    return {"per_sigma": per_sigma, "pre": pre, "missing": len(ok) - len(have), "errors": errors}


def joint_limit_flags(rows: Sequence[dict]) -> dict:
    """Per sigma: the rows whose perturbation left an arm joint outside its range (issue 19).

    Counts every row carrying ``joint_limit_violations``, error rows included (a perturbation
    that pushes a joint far past its range often makes the simulation unstable, so its rows
    are errors; the perturbation still happened). At sigma 0 a violation is the verified state
    itself, not a perturbation.

    Args:
        rows: crest rows of one stage and family, all sigmas.

    Returns:
        sigma -> ``n`` (rows carrying the field), ``violations`` (rows with >= 1 arm joint
        outside its range after the perturbation), ``fraction`` (violations / n, a fraction),
        ``errors`` (error rows among the violations), ``min_margin`` (rad, the smallest
        ``joint_limit_margin`` of the rows, NaN without it); sigmas without the field are left
        out.
    """
    out = {}
    have = [r for r in rows if r.get("joint_limit_violations") is not None]
    for sigma, rs in sorted(_by(have, _sigma).items()):
        bad = [r for r in rs if int(r["joint_limit_violations"]) > 0]
        margins = [float(r["joint_limit_margin"]) for r in rs if "joint_limit_margin" in r]
        out[sigma] = {
            "n": len(rs),
            "violations": len(bad),
            "fraction": len(bad) / len(rs),
            "errors": sum(r.get("status", "ok") != "ok" for r in bad),
            "min_margin": float(min(margins)) if margins else float("nan"),
        }
    return out


def measured_axis_auc(points: Mapping[float, tuple[float, float]], upper: float) -> dict:
    """Normalised trapezoid of R over a measured displacement axis (§VI-B "measured EEF").

    The grid is walked in sigma order with each point placed at its measured displacement x
    (e.g. the mean EEF shift of its rows, m; 0 at sigma 0) instead of at sigma:
    (1 / x_upper) * sum_i (x_{i+1} - x_i) (R_i + R_{i+1}) / 2 over sigma in [0, upper].
    With x proportional to sigma it equals the AUC over sigma.

    Args:
        points: sigma -> (x, rate); must hold sigma 0 and ``upper``.
        upper: right end of the sigma range (sigma's unit).

    Returns:
        ``auc``, ``upper_x`` (x at ``upper``), ``monotone`` (x increases with sigma), ``xs``,
        ``rates`` (in sigma order, up to ``upper``).
    """
    sig = sorted(s for s in points if s <= upper + 1e-12)
    if not sig or sig[0] != 0.0 or not math.isclose(sig[-1], upper, abs_tol=1e-12):
        raise ValueError(f"measured_axis_auc: sigmas {sorted(points)} must contain 0 and {upper}")
    x = np.array([points[s][0] for s in sig], dtype=float)
    r = np.array([points[s][1] for s in sig], dtype=float)
    if not x[-1] > x[0]:
        raise ValueError(f"measured_axis_auc: no displacement at sigma {upper} (x = {x[-1]})")
    area = float(np.sum(np.diff(x) * (r[1:] + r[:-1]) / 2.0))
    return {
        "auc": area / float(x[-1] - x[0]),
        "upper_x": float(x[-1]),
        "monotone": bool(np.all(np.diff(x) > 0)),
        "xs": x.tolist(),
        "rates": r.tolist(),
    }


def eef_auc(rows: Sequence[dict], upper: float = 0.03) -> dict:
    """The small-disturbance AUC over the measured EEF displacement instead of sigma (§VI-B).

    Each sigma's point sits at the mean ``eef_shift`` (m) of its ok rows, with its pooled
    rate; see :func:`measured_axis_auc`.

    Args:
        rows: crest rows of one stage and family (the grid must contain 0 and ``upper``).
        upper: right end of the sigma range (rad).

    Returns:
        :func:`measured_axis_auc`'s dict plus ``errors``.
    """
    ok, errors = split_errors(rows)
    points = {
        s: (float(np.mean([r.get("eef_shift", 0.0) for r in rs])), _count(rs)["rate"])
        for s, rs in _by(ok, _sigma).items()
    }
    return measured_axis_auc(points, upper) | {"errors": errors}


def start_auc(rows: Sequence[dict], upper: float = 0.03) -> dict:
    """The start-perturbation slice: R over perturbed official starts and its AUC (§VI-C).

    The paper perturbs the official initial states (5 per task, sigma {0, 0.01, 0.03}: 49/50,
    47/50, 42/50, start-AUC 0.913) and compares the per-task start-AUC with CREST's.

    Args:
        rows: official-start rows of one stage: the unperturbed ones (sigma 0) and the
            ``start`` family's (sigma > 0, rad).
        upper: right end of the AUC range; when the start grid lacks it, the grid's largest
            sigma is used (``upper`` in the result says which).

    Returns:
        ``rates`` (sigma -> k, n, rate), ``auc``, ``upper``, ``per_task`` (task -> AUC over the
        same range), ``errors``; ``auc`` None with ``reason`` when there is no perturbed start
        or no unperturbed one.
    """
    ok, errors = split_errors(rows)
    rates = {s: _count(rs) for s, rs in sorted(_by(ok, _sigma).items())}
    out: dict = {"rates": rates, "auc": None, "upper": None, "per_task": {}, "errors": errors}
    grid = list(rates)
    run = _by(rows, _sigma)
    if 0.0 not in rates or len(grid) < 2:
        out["reason"] = "no perturbed official starts (audit.start_sigmas is empty)"
        if any(s > 0.0 for s in run):
            n = sum(len(rs) for s, rs in run.items() if s > 0.0)
            out["reason"] = f"all {n} perturbed official starts errored"
        if 0.0 not in rates:
            out["reason"] = "no unperturbed official starts"
            if 0.0 in run:
                out["reason"] = f"all {len(run[0.0])} unperturbed official starts errored"
        return out
    hi = upper if any(math.isclose(s, upper, abs_tol=1e-12) for s in grid) else grid[-1]
    out["upper"] = hi
    out["auc"] = small_disturbance_auc(grid, [v["rate"] for v in rates.values()], upper=hi)
    for task, rs in sorted(_by(ok, row_task).items()):
        t = {s: _count(g)["rate"] for s, g in sorted(_by(rs, _sigma).items())}
        if 0.0 in t and any(math.isclose(s, hi, abs_tol=1e-12) for s in t):
            out["per_task"][task] = small_disturbance_auc(list(t), list(t.values()), upper=hi)
    return out


RADIUS_ALPHAS = (0.5, 0.8, 0.9)
"""Fractions of R_0 at which the recovery radius is reported (the paper's default is 0.8)."""


def recovery_radii(sigmas, rates, alphas: Sequence[float] = RADIUS_ALPHAS) -> dict[float, float]:
    """The grid recovery radius max{sigma : R_sigma >= alpha R_0} at several alpha (§III-B).

    Args:
        sigmas: grid including 0 (sigma's unit).
        rates: R_sigma, fractions.
        alphas: fractions of the clean rate, each in (0, 1].

    Returns:
        alpha -> radius (sigma's unit; 0.0 when only the clean point qualifies).
    """
    bad = [a for a in alphas if not 0.0 < a <= 1.0]
    if bad:
        raise ValueError(f"recovery_radii: alphas must be in (0, 1], got {bad}")
    return {float(a): recovery_radius(sigmas, rates, alpha=a) for a in alphas}
