"""Audit statistics: pure functions over counts, rates and rows.

All rates are fractions in [0, 1]; sigmas are in the perturbation family's unit (radians for
``robot_joint``, metres for ``object_xy``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as _scipy_stats

from crest_train.states.ids import row_task


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Args:
        k: successes, 0 <= k <= n.
        n: trials, n > 0.
        confidence: two-sided coverage, in (0, 1).

    Returns:
        (low, high) as fractions.
    """
    if n <= 0:
        raise ValueError(f"wilson_interval: n must be positive, got n={n}")
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"wilson_interval: confidence must be in (0, 1), got {confidence}")
    z = float(_scipy_stats.norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _sorted_curve(sigmas: Sequence[float], rates: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(sigmas, dtype=float)
    r = np.asarray(rates, dtype=float)
    if s.shape != r.shape or s.ndim != 1 or s.size == 0:
        raise ValueError(
            f"sigmas and rates must be 1-D and of equal length, got {s.shape} and {r.shape}"
        )
    if len(np.unique(s)) != len(s):
        raise ValueError(f"sigmas must be distinct, got {s.tolist()}")
    order = np.argsort(s)
    return s[order], r[order]


def small_disturbance_auc(
    sigmas: Sequence[float], rates: Sequence[float], upper: float = 0.03
) -> float:
    """Normalised trapezoidal AUC of R_sigma over [0, upper].

    The grid must contain 0 (the matched clean rate) and ``upper``; points above ``upper`` are
    ignored. A flat curve at rate r gives r.

    Args:
        sigmas: perturbation scales of the grid (any order).
        rates: R_sigma at each sigma, fractions.
        upper: right end of the small-disturbance range, same unit as sigma.

    Returns:
        (1 / upper) * integral_0^upper R_sigma d sigma, by the trapezoid rule.
    """
    if upper <= 0:
        raise ValueError(f"small_disturbance_auc: upper must be positive, got {upper}")
    s, r = _sorted_curve(sigmas, rates)
    if not np.any(s == 0.0):
        raise ValueError(
            f"small_disturbance_auc: the sigma grid {s.tolist()} must contain 0 "
            "(the matched clean rate)"
        )
    if not np.any(np.isclose(s, upper)):
        raise ValueError(
            f"small_disturbance_auc: the sigma grid {s.tolist()} must contain upper={upper}"
        )
    keep = (s >= 0.0) & ((s <= upper) | np.isclose(s, upper))
    s, r = s[keep], r[keep]
    area = float(np.sum((s[1:] - s[:-1]) * (r[1:] + r[:-1]) / 2.0))
    return area / upper


def recovery_radius(sigmas: Sequence[float], rates: Sequence[float], alpha: float = 0.8) -> float:
    """Grid-estimated recovery radius: the largest sigma with R_sigma >= alpha * R_0.

    An undefined rate (NaN: every rollout at that sigma errored) never qualifies, so the
    radius is taken over the defined points; with R_0 undefined the radius is undefined.

    Args:
        sigmas: grid including 0.
        rates: R_sigma, fractions (NaN where undefined).
        alpha: fraction of the clean rate that still counts as recovered.

    Returns:
        The largest qualifying sigma (0.0 if only the clean point qualifies); NaN when R_0 is
        NaN.
    """
    s, r = _sorted_curve(sigmas, rates)
    if not np.any(s == 0.0):
        raise ValueError(f"recovery_radius: the sigma grid {s.tolist()} must contain 0")
    r0 = float(r[s == 0.0][0])
    if math.isnan(r0):
        return float("nan")
    ok = s[r >= alpha * r0 - 1e-12]  # NaN compares False: an undefined point never qualifies
    return float(ok.max())


# --------------------------------------------------------------------------------------------
# Bootstraps (CREST §V "Metrics"; Tables III, VII, XVII). Percentile intervals, seeded through
# ``np.random.default_rng(seed)``; every statistic is a ratio of resampled sums, so a draw is one
# multinomial weight vector per cluster level and the whole bootstrap is a few matrix products.
# --------------------------------------------------------------------------------------------

_CHUNK = 2_000_000  # weight-matrix entries per chunk, bounds memory for many clusters
_STATISTICS = ("pooled", "task_equal")


def _vector(fn: str, name: str, x) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise ValueError(f"{fn}: {name} must be 1-D, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{fn}: {name} is empty")
    return arr


def _outcomes(fn: str, name: str, x) -> np.ndarray:
    arr = _vector(fn, name, x).astype(float)
    if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
        raise ValueError(f"{fn}: {name} must be outcomes in [0, 1] (success 0/1 or a rate)")
    return arr


def _same_length(fn: str, **arrays: np.ndarray | None) -> None:
    given = {k: len(v) for k, v in arrays.items() if v is not None}
    if len(set(given.values())) > 1:
        raise ValueError(f"{fn}: mismatched lengths {given}")


def _check_boot(fn: str, n_boot: int, confidence: float, statistic: str = "pooled") -> None:
    if n_boot < 1:
        raise ValueError(f"{fn}: n_boot must be >= 1, got {n_boot}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"{fn}: confidence must be in (0, 1), got {confidence}")
    if statistic not in _STATISTICS:
        raise ValueError(f"{fn}: unknown statistic {statistic!r}; known: {', '.join(_STATISTICS)}")


def _codes(labels) -> tuple[np.ndarray, list]:
    """Integer codes 0..C-1 for hashable labels, in order of first appearance."""
    index: dict = {}
    items = labels.tolist() if isinstance(labels, np.ndarray) else list(labels)
    codes = np.array([index.setdefault(lab, len(index)) for lab in items], dtype=int)
    return codes, list(index)


def _group_sums(codes: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups, k) column sums of ``values`` (n, k) per code."""
    return np.stack(
        [
            np.bincount(codes, weights=values[:, j], minlength=n_groups)
            for j in range(values.shape[1])
        ],
        axis=1,
    )


def _resampled_sums(rng: np.random.Generator, values: np.ndarray, n_draws: int) -> np.ndarray:
    """(n_draws, k) sums of ``values`` (C, k) over C rows drawn with replacement, per draw."""
    c = values.shape[0]
    out = np.empty((n_draws, values.shape[1]))
    step = max(1, _CHUNK // c)
    for start in range(0, n_draws, step):
        m = min(step, n_draws - start)
        out[start : start + m] = rng.multinomial(c, np.full(c, 1.0 / c), size=m) @ values
    return out


def _ratio(sums: np.ndarray) -> np.ndarray:
    """Rate (columns success, count) or paired difference (columns a, b, count) of sums."""
    num = sums[..., 0] - sums[..., 1] if sums.shape[-1] == 3 else sums[..., 0]
    return num / sums[..., -1]


def _result(estimate: float, draws: np.ndarray, confidence: float, **extra) -> dict:
    low, high = np.quantile(draws, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    out = {"estimate": float(estimate), "low": float(low), "high": float(high)}
    out.update(confidence=confidence, n_boot=int(draws.size), method="percentile", **extra)
    return out


def state_clustered_bootstrap(
    successes, clusters, n_boot: int = 10_000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """Cluster bootstrap of a pooled success rate (CREST Table III: three-seed proportions).

    Clusters (states) are drawn with replacement and all their rollouts (e.g. the noise seeds
    of one state) pooled, so seeds of one state are never treated as independent.

    Args:
        successes: (n,) outcomes per rollout, 0/1 (fractions in [0, 1] are accepted).
        clusters: (n,) cluster label per rollout, e.g. ``state_id``.
        n_boot: bootstrap draws.
        confidence: two-sided coverage of the percentile interval, in (0, 1).
        seed: seed of ``np.random.default_rng``.

    Returns:
        ``estimate`` (pooled rate), ``low``, ``high`` (fractions), ``n``, ``n_clusters``,
        ``confidence``, ``n_boot``, ``method``.
    """
    fn = "state_clustered_bootstrap"
    y = _outcomes(fn, "successes", successes)
    c = _vector(fn, "clusters", clusters)
    _same_length(fn, successes=y, clusters=c)
    _check_boot(fn, n_boot, confidence)
    codes, labels = _codes(c)
    vals = _group_sums(codes, np.stack([y, np.ones_like(y)], axis=1), len(labels))
    draws = _ratio(_resampled_sums(np.random.default_rng(seed), vals, n_boot))
    return _result(y.mean(), draws, confidence, n=int(y.size), n_clusters=len(labels))


def paired_bootstrap_diff(
    a, b, clusters=None, n_boot: int = 10_000, confidence: float = 0.95, seed: int = 0
) -> dict:
    """Paired bootstrap of mean(a) - mean(b) (CREST Table III paired deltas, §VI-B).

    Pair i is the same state (and seed) under two conditions; pairs, or clusters of pairs, are
    drawn with replacement, keeping each pair together.

    Args:
        a: (n,) outcomes under the first condition, 0/1 or fractions.
        b: (n,) outcomes of the same units under the second condition.
        clusters: optional (n,) cluster label per pair (e.g. ``state_id`` when pairs are
            (state, seed)); None draws pairs individually.
        n_boot: bootstrap draws.
        confidence: two-sided coverage, in (0, 1).
        seed: seed of ``np.random.default_rng``.

    Returns:
        ``estimate`` (mean(a) - mean(b), a fraction; positive = a higher), ``low``, ``high``,
        ``n`` (pairs), ``n_clusters``, ``confidence``, ``n_boot``, ``method``.
    """
    fn = "paired_bootstrap_diff"
    xa, xb = _outcomes(fn, "a", a), _outcomes(fn, "b", b)
    c = None if clusters is None else _vector(fn, "clusters", clusters)
    _same_length(fn, a=xa, b=xb, clusters=c)
    _check_boot(fn, n_boot, confidence)
    codes, labels = _codes(c) if c is not None else (np.arange(xa.size), list(range(xa.size)))
    vals = _group_sums(codes, np.stack([xa, xb, np.ones_like(xa)], axis=1), len(labels))
    draws = _ratio(_resampled_sums(np.random.default_rng(seed), vals, n_boot))
    est = xa.mean() - xb.mean()
    return _result(est, draws, confidence, n=int(xa.size), n_clusters=len(labels))


def _task_slots(
    rng: np.random.Generator, values: np.ndarray, tasks, states, n_boot: int
) -> tuple[np.ndarray, np.ndarray]:
    """Hierarchical draws: (n_boot, T, k) sums per resampled task slot, and (T, k) task sums.

    Tasks are drawn with replacement; with ``states``, each drawn task's states are then drawn
    with replacement within it (two-stage bootstrap). Rollouts of one state stay together.
    """
    t_codes, t_labels = _codes(tasks)
    n_t = len(t_labels)
    task_vals = _group_sums(t_codes, values, n_t)
    idx = rng.integers(0, n_t, size=(n_boot, n_t))
    if states is None:
        return task_vals[idx], task_vals
    s_codes, s_labels = _codes(
        [(t, s) for t, s in zip(t_codes.tolist(), np.asarray(states).tolist(), strict=True)]
    )
    state_vals = _group_sums(s_codes, values, len(s_labels))
    state_task = np.array([t for t, _ in s_labels])
    slots = np.empty(idx.shape + (values.shape[1],))
    for t in range(n_t):
        hit = idx == t
        slots[hit] = _resampled_sums(rng, state_vals[state_task == t], int(hit.sum()))
    return slots, task_vals


def _task_statistic(sums: np.ndarray, statistic: str) -> np.ndarray:
    """Pooled ratio of sums over the task axis (-2), or the task-equal mean of task ratios."""
    return _ratio(sums.sum(axis=-2)) if statistic == "pooled" else _ratio(sums).mean(axis=-1)


def _task_bootstrap(fn, values, tasks, states, n_boot, confidence, seed, statistic) -> dict:
    t = _vector(fn, "tasks", tasks)
    s = None if states is None else _vector(fn, "states", states)
    _same_length(fn, outcomes=values, tasks=t, states=s)
    _check_boot(fn, n_boot, confidence, statistic)
    rng = np.random.default_rng(seed)
    slots, task_vals = _task_slots(rng, values, t, s, n_boot)
    est = _task_statistic(task_vals, statistic)
    draws = _task_statistic(slots, statistic)
    extra = {"n": len(values), "n_tasks": len(task_vals), "statistic": statistic}
    if len(task_vals) == 1:
        extra["note"] = "one task: tasks-only resampling gives a zero-width interval"
    return _result(est, draws, confidence, two_stage=s is not None, **extra)


def task_clustered_bootstrap(
    successes,
    tasks,
    states=None,
    n_boot: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
    statistic: str = "pooled",
) -> dict:
    """Task-clustered (hierarchical) bootstrap of a success rate (CREST Table VII).

    Args:
        successes: (n,) outcomes per rollout, 0/1 or fractions.
        tasks: (n,) task label per rollout; tasks are drawn with replacement.
        states: optional (n,) state label per rollout; if given, states are then drawn with
            replacement within each drawn task (two-stage).
        n_boot: bootstrap draws.
        confidence: two-sided coverage, in (0, 1).
        seed: seed of ``np.random.default_rng``.
        statistic: ``"pooled"`` (state-weighted rate over all rollouts) or ``"task_equal"``
            (mean over tasks of per-task rates).

    Returns:
        ``estimate``, ``low``, ``high`` (fractions), ``n``, ``n_tasks``, ``statistic``,
        ``two_stage``, ``confidence``, ``n_boot``, ``method``.
    """
    y = _outcomes("task_clustered_bootstrap", "successes", successes)
    values = np.stack([y, np.ones_like(y)], axis=1)
    return _task_bootstrap(
        "task_clustered_bootstrap", values, tasks, states, n_boot, confidence, seed, statistic
    )


def task_clustered_paired_diff(
    a,
    b,
    tasks,
    states=None,
    n_boot: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
    statistic: str = "pooled",
) -> dict:
    """Task-clustered bootstrap of a paired drop mean(a) - mean(b) (CREST Tables VII, XVII).

    E.g. a = clean (sigma 0) and b = sigma 0.03 outcomes of the same states: the paper's
    "task-equal delta sigma 0 -> 0.03" is ``statistic="task_equal"``, its "state-weighted
    paired drop" is ``statistic="pooled"``.

    Args:
        a: (n,) outcomes under the first condition, 0/1 or fractions.
        b: (n,) outcomes of the same units under the second condition.
        tasks: (n,) task label per pair.
        states: optional (n,) state label per pair, resampled within each drawn task.
        n_boot: bootstrap draws.
        confidence: two-sided coverage, in (0, 1).
        seed: seed of ``np.random.default_rng``.
        statistic: ``"pooled"`` or ``"task_equal"`` (mean over tasks of per-task drops).

    Returns:
        As :func:`task_clustered_bootstrap`; ``estimate`` is the difference (a fraction,
        positive = a higher).
    """
    fn = "task_clustered_paired_diff"
    xa, xb = _outcomes(fn, "a", a), _outcomes(fn, "b", b)
    _same_length(fn, a=xa, b=xb)
    values = np.stack([xa, xb, np.ones_like(xa)], axis=1)
    return _task_bootstrap(fn, values, tasks, states, n_boot, confidence, seed, statistic)


# --------------------------------------------------------------------------------------------
# Arrays from rows. Error rows (status != "ok") are excluded and counted, never failures.
# --------------------------------------------------------------------------------------------


def split_errors(rows: Sequence[dict]) -> tuple[list[dict], int]:
    """The ``status == "ok"`` rows, and how many rows were left out as errors."""
    ok = [r for r in rows if r.get("status", "ok") == "ok"]
    return ok, len(rows) - len(ok)


def _at_sigma(rows: Sequence[dict], sigma: float | None) -> list[dict]:
    if sigma is None:
        return list(rows)
    return [r for r in rows if math.isclose(float(r["sigma"]), sigma, abs_tol=1e-12)]


def outcome_arrays(rows: Sequence[dict], sigma: float | None = None) -> dict:
    """Per-rollout arrays for the bootstraps, from rows of one stage/condition.

    Args:
        rows: row dicts (``success``, ``status``, ``state_id``, ``task``, ``seed_index``).
        sigma: keep only rows at this sigma (rad or m); None keeps all.

    Returns:
        ``successes`` (0/1 ints), ``states``, ``tasks``, ``seeds`` (arrays over ok rows) and
        ``errors`` (rows left out because ``status != "ok"``).
    """
    ok, errors = split_errors(_at_sigma(rows, sigma))
    return {
        "successes": np.array([int(bool(r["success"])) for r in ok], dtype=int),
        "states": np.array([str(r["state_id"]) for r in ok]),
        "tasks": np.array([row_task(r) for r in ok]),
        "seeds": np.array([int(r.get("seed_index", 0)) for r in ok], dtype=int),
        "errors": errors,
    }


def paired_outcome_arrays(
    rows: Sequence[dict], sigma_a: float, sigma_b: float, by: str = "state"
) -> dict:
    """Paired outcomes of the same units at two sigmas, from rows of one stage.

    Args:
        rows: row dicts of one stage and family.
        sigma_a: first condition (e.g. 0.0, the clean state).
        sigma_b: second condition (e.g. 0.03 rad).
        by: ``"state"`` pairs per ``state_id``, each side the mean success over its ok seeds
            (a fraction); ``"state_seed"`` pairs per (``state_id``, ``seed_index``), 0/1.

    Returns:
        ``a``, ``b``, ``states``, ``tasks`` (arrays over pairs), ``errors`` (error rows left
        out) and ``unpaired`` (units with ok rows on only one side, left out).
    """
    if by not in ("state", "state_seed"):
        raise ValueError(f"paired_outcome_arrays: unknown by={by!r}; known: state, state_seed")
    sides = []
    errors = 0
    for sigma in (sigma_a, sigma_b):
        ok, err = split_errors(_at_sigma(rows, sigma))
        errors += err
        acc: dict = {}
        for r in ok:
            key = (r["state_id"],) if by == "state" else (r["state_id"], r.get("seed_index", 0))
            acc.setdefault(key, [row_task(r), []])[1].append(float(bool(r["success"])))
        sides.append(acc)
    keys = [k for k in sides[0] if k in sides[1]]
    return {
        "a": np.array([np.mean(sides[0][k][1]) for k in keys]),
        "b": np.array([np.mean(sides[1][k][1]) for k in keys]),
        "states": np.array([str(k[0]) for k in keys]),
        "tasks": np.array([sides[0][k][0] for k in keys]),
        "errors": errors,
        "unpaired": len(sides[0]) + len(sides[1]) - 2 * len(keys),
    }
