"""Statistics for comparing arms over training seeds, and for the clean rate (issue 18).

Pure functions over arrays, plus helpers that build those arrays from audit rows. Rates are
fractions in [0, 1]; sigmas are in the perturbation family's unit (radians for ``robot_joint``);
an AUC is :func:`~crest_train.audit.stats.small_disturbance_auc` over [0, ``upper``].

* :func:`seed_state_bootstrap`: the mean over training seeds of per-seed AUC gains, with a
  two-level (training seeds, then states) percentile interval; :func:`seed_wins` counts the seeds
  an arm wins; :func:`seed_state_gains` builds its input from rows carrying ``train_seed``.
* :func:`clean_drop_upper` and :func:`clean_held`: one-sided non-inferiority of the clean rate.
* :func:`clean_conditioned_gain`: the AUC gain on the states both policies solve clean, i.e.
  recovery alone; :func:`paired_state_curves` builds its input from rows.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence

import numpy as np
from scipy import optimize as _optimize
from scipy import stats as _scipy_stats

from crest_train.audit.stats import (
    _check_boot,
    _codes,
    _result,
    _same_length,
    _vector,
    paired_bootstrap_diff,
    small_disturbance_auc,
)
from crest_train.states.ids import row_task

_TIE = 1e-12  # |gain| at or below this is a tie (AUC differences of identical curves are exact 0)
_DESIGNS = ("crossed", "nested")


def _finite(fn: str, name: str, x) -> np.ndarray:
    arr = _vector(fn, name, x)
    try:
        arr = arr.astype(float)
    except (TypeError, ValueError):
        raise ValueError(f"{fn}: {name} must be numbers, got dtype {arr.dtype}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{fn}: {name} must be finite")
    return arr


def _grid(fn: str, sigmas, upper: float) -> np.ndarray:
    s = _finite(fn, "sigmas", sigmas)
    if not upper > 0:
        raise ValueError(f"{fn}: upper must be positive, got {upper}")
    if len(np.unique(s)) != s.size or not np.any(s == 0.0) or not np.any(np.isclose(s, upper)):
        raise ValueError(f"{fn}: sigmas {s.tolist()} must be distinct and contain 0 and {upper=}")
    return s


def _aucs(sigmas: np.ndarray, rates: np.ndarray, upper: float) -> np.ndarray:
    """(n,) AUC[0, upper] of each row of ``rates`` (n, k) on the grid ``sigmas`` (k,)."""
    return np.array([small_disturbance_auc(sigmas, r, upper=upper) for r in rates], dtype=float)


# --------------------------------------------------------------------------------------------
# Rows -> arrays. Rows are crest rows of one policy: ``state_id``, ``sigma``, ``success``,
# ``status``, ``task`` (optional), ``train_seed`` (optional: which training run of the arm).
# --------------------------------------------------------------------------------------------


def _state_rates(rows: Sequence[dict]) -> tuple[dict[str, dict[float, float]], dict[str, str]]:
    """Per state, sigma -> mean success over its ok rows, and its task.

    A (state, sigma) with an error row has no rate (its other seeds' rows are dropped too),
    so :func:`paired_state_curves` leaves the state out wherever that sigma is on the grid;
    a sigma whose rows all errored drops off the grid instead of taking every state with it.
    """
    per: dict = defaultdict(lambda: defaultdict(list))
    tasks, bad = {}, set()
    for r in rows:
        sid = str(r["state_id"])
        if r.get("status", "ok") != "ok":
            bad.add((sid, float(r["sigma"])))
            continue
        per[sid][float(r["sigma"])].append(float(bool(r["success"])))
        tasks[sid] = row_task(r)
    rates = {
        s: {g: float(np.mean(v)) for g, v in d.items() if (s, g) not in bad} for s, d in per.items()
    }
    return rates, tasks


def paired_state_curves(rows_a: Sequence[dict], rows_b: Sequence[dict]) -> dict:
    """Per-state R_sigma of two policies on their common states and common sigma grid.

    The grid is every sigma at which both sides have an error-free (state, sigma); a state is
    kept when both sides have ok rows and no error row at every grid sigma. States are sorted
    by id, so the result does not depend on row order.

    Args:
        rows_a: crest rows of the first policy (e.g. the arm), one training run.
        rows_b: crest rows of the second policy (e.g. the base or the twin) on the same states.

    Returns:
        ``sigmas`` (k,) sorted; ``a``, ``b`` (n, k) per-state R_sigma (mean success over noise
        seeds, fractions); ``states``, ``tasks`` (n,); ``left_out`` (states seen in either
        side's rows but not kept).
    """
    ra, ta = _state_rates(rows_a)
    rb, _ = _state_rates(rows_b)
    on = [{g for d in side.values() for g in d} for side in (ra, rb)]
    grid = sorted(on[0] & on[1])
    states = sorted(s for s in set(ra) & set(rb) if all(g in ra[s] and g in rb[s] for g in grid))
    seen = {str(r["state_id"]) for r in (*rows_a, *rows_b)}
    shape = (len(states), len(grid))
    return {
        "sigmas": np.array(grid, dtype=float),
        "a": np.array([[ra[s][g] for g in grid] for s in states], dtype=float).reshape(shape),
        "b": np.array([[rb[s][g] for g in grid] for s in states], dtype=float).reshape(shape),
        "states": np.array(states, dtype=str),
        "tasks": np.array([ta[s] for s in states], dtype=str),
        "left_out": len(seen) - len(states),
    }


def _by_train_seed(rows: Sequence[dict]) -> dict:
    out: dict = defaultdict(list)
    for r in rows:
        out[r.get("train_seed")].append(r)
    return dict(sorted(out.items(), key=lambda kv: (type(kv[0]).__name__, kv[0])))


def seed_state_gains(
    rows_arm: Sequence[dict],
    rows_other: Sequence[dict],
    upper: float = 0.03,
    clean_only: bool = False,
) -> dict:
    """Per-(training seed, state) AUC gains arm - other: the input of :func:`seed_state_bootstrap`.

    Rows are grouped by ``train_seed`` (absent = None). If ``rows_other`` has one training run
    (e.g. the BC base, trained once) it is compared with every seed of the arm; otherwise seeds
    are paired by equal ``train_seed`` (arm seed i vs twin seed i) and a seed on one side only is
    left out. Only states with a full ok grid on both sides in every paired seed are kept, so
    every seed has the same matched set (as :func:`seed_state_bootstrap`'s ``"crossed"`` needs).

    With ``clean_only`` each seed keeps instead the states both sides solve from the clean state
    (sigma-0 rate 1 on both: the clean-conditioned gain, recovery alone), which differ from seed
    to seed, so bootstrap them with ``design="nested"``. A seed that keeps no state (none solved
    clean, or every row errored) is never dropped from the mean: that raises.

    Args:
        rows_arm: crest rows of the arm, all its training seeds.
        rows_other: crest rows of the base (one run) or of the twin (the same ``train_seed``s).
        upper: AUC range [0, upper], in sigma's unit; the grid must contain 0 and ``upper``.
        clean_only: keep, per seed, only the states both sides solve clean.

    Returns:
        ``gains`` (n,) per-state AUC(arm) - AUC(other); ``train_seeds``, ``states``, ``tasks``
        (n,); ``left_out_states`` (states not in the matched set); ``unpaired_seeds`` (count).
    """
    fn = "seed_state_gains"
    arm, other = _by_train_seed(rows_arm), _by_train_seed(rows_other)
    if not arm or not other:
        raise ValueError(f"{fn}: {'rows_arm' if not arm else 'rows_other'} is empty")
    shared, only = len(other) == 1, next(iter(other.values()))
    pairs = {s: only if shared else other[s] for s in arm if shared or s in other}
    if not pairs:
        raise ValueError(f"{fn}: no train_seed of rows_arm {list(arm)} is in rows_other")
    per = {}
    for s, rows in pairs.items():
        c = paired_state_curves(arm[s], rows)
        grid = _grid(fn, c["sigmas"], upper) if len(c["states"]) else c["sigmas"]
        gain = _aucs(grid, c["a"], upper) - _aucs(grid, c["b"], upper)
        keep = np.ones(len(gain), dtype=bool)
        if clean_only and len(gain):
            clean = int(np.flatnonzero(grid == 0.0)[0])
            keep = (c["a"][:, clean] == 1.0) & (c["b"][:, clean] == 1.0)
        cells = zip(c["tasks"][keep].tolist(), gain[keep].tolist(), strict=True)
        per[s] = dict(zip(c["states"][keep].tolist(), cells, strict=True))
    empty = [s for s in per if not per[s]]
    if clean_only and empty and len(empty) < len(per):  # a seed left out would bias the mean
        raise ValueError(
            f"{fn}: train_seed {', '.join(map(str, empty))}: no state is solved clean by both "
            "sides (or every row errored), so the mean over seeds is undefined"
        )
    if clean_only:
        keys = [(s, st) for s in per for st in sorted(per[s])]
        common = sorted({st for _, st in keys})
    else:
        common = sorted(set.intersection(*(set(d) for d in per.values())))
        keys = [(s, st) for s in per for st in common]
    if not common:
        what = (
            "is solved clean by both sides in any" if clean_only else "has a full ok grid in every"
        )
        raise ValueError(f"{fn}: no state {what} train_seed")
    seen = {str(r["state_id"]) for r in (*rows_arm, *rows_other)}
    return {
        "gains": np.array([per[s][st][1] for s, st in keys], dtype=float),
        "train_seeds": np.array([s for s, _ in keys], dtype=object),
        "states": np.array([st for _, st in keys], dtype=str),
        "tasks": np.array([per[s][st][0] for s, st in keys], dtype=str),
        "left_out_states": len(seen) - len(common),
        "unpaired_seeds": 0 if shared else len(set(arm) ^ set(other)),
    }


# --------------------------------------------------------------------------------------------
# 1. Two-level bootstrap over training seeds and states.
# --------------------------------------------------------------------------------------------


def _seed_table(fn: str, gains, train_seeds, states, tasks):
    """(S, N) gains and presence mask over (seed, state), (N,) stratum code per state, labels."""
    g = _finite(fn, "gains", gains)
    sd, st = _vector(fn, "train_seeds", train_seeds), _vector(fn, "states", states)
    tk = None if tasks is None else _vector(fn, "tasks", tasks)
    _same_length(fn, gains=g, train_seeds=sd, states=st, tasks=tk)
    s_codes, s_labels = _codes(sd)
    c_codes, c_labels = _codes(st)
    cell = s_codes * len(c_labels) + c_codes
    if np.unique(cell).size != cell.size:
        raise ValueError(f"{fn}: (train_seeds, states) pairs must be unique")
    table = np.zeros((len(s_labels), len(c_labels)))
    mask = np.zeros(table.shape, dtype=bool)
    table[s_codes, c_codes], mask[s_codes, c_codes] = g, True
    strata = np.zeros(len(c_labels), dtype=int)
    if tk is not None:
        t_codes, _ = _codes(tk)
        strata[c_codes] = t_codes
        if not np.array_equal(strata[c_codes], t_codes):
            raise ValueError(f"{fn}: tasks must be the same for every row of a state")
    return table, mask, strata, s_labels


def _state_weights(rng: np.random.Generator, strata: np.ndarray, n_draws: int) -> np.ndarray:
    """(n_draws, N) counts: each stratum's states drawn with replacement, its size kept."""
    w = np.zeros((n_draws, strata.size))
    for t in np.unique(strata):
        cols = np.flatnonzero(strata == t)
        w[:, cols] = rng.multinomial(cols.size, np.full(cols.size, 1.0 / cols.size), size=n_draws)
    return w


def _seed_draws(rng, table, mask, strata, n_boot: int, design: str) -> np.ndarray:
    """(n_boot,) bootstrap means over resampled seed slots of resampled per-seed gains."""
    n_seeds = table.shape[0]
    idx = rng.integers(0, n_seeds, size=(n_boot, n_seeds))
    if design == "crossed":  # one state draw per replicate, shared by every seed slot
        per = _state_weights(rng, strata, n_boot) @ table.T / table.shape[1]
        return np.take_along_axis(per, idx, axis=1).mean(axis=1)
    slots = np.empty(idx.shape)  # nested: an independent state draw per seed slot
    for s in range(n_seeds):
        hit, cols = idx == s, mask[s]
        w = _state_weights(rng, strata[cols], int(hit.sum()))
        slots[hit] = w @ table[s, cols] / cols.sum()
    return slots.mean(axis=1)


def seed_wins(per_seed_gains, tol: float = _TIE) -> dict:
    """Paired seed-level win count: seeds whose gain (arm - twin) is > 0, tied, or < 0.

    Args:
        per_seed_gains: (S,) per-seed AUC gains, arm minus twin (or base), AUC units.
        tol: a gain with |gain| <= tol is a tie.

    Returns:
        ``wins``, ``ties``, ``losses``, ``n_seeds`` (counts) and ``p_win``, ``p_tie`` (fractions
        of seeds: ``p_win`` is the seed-level "probability the arm beats the twin").
    """
    g = _finite("seed_wins", "per_seed_gains", per_seed_gains)
    if not tol >= 0:
        raise ValueError(f"seed_wins: tol must be >= 0, got {tol}")
    wins, ties = int(np.sum(g > tol)), int(np.sum(np.abs(g) <= tol))
    n = int(g.size)
    out = {"wins": wins, "ties": ties, "losses": n - wins - ties, "n_seeds": n}
    return out | {"p_win": wins / n, "p_tie": ties / n}


def seed_state_bootstrap(
    gains,
    train_seeds,
    states,
    tasks=None,
    n_boot: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
    design: str = "crossed",
) -> dict:
    """Two-level bootstrap of the mean over training seeds of per-seed AUC gains.

    A unit is a (training seed, state) pair whose gain is the paired per-state difference
    AUC(arm) - AUC(other) on that state (:func:`seed_state_gains`), so any state draw is shared
    by both compared policies. The per-seed gain is the mean over its states (= the pooled AUC
    difference of a matched set); the estimate is the mean over seeds. Each replicate draws S
    seeds with replacement and then states with replacement (within each task when ``tasks`` is
    given: tasks fixed, each keeps its state count):

    * ``"crossed"`` (default): one state draw per replicate, applied to every drawn seed. Use it
      when every seed is audited on the same matched states (the audit's design); it keeps the
      state-to-state variance that all seeds share. Needs every seed to have every state.
    * ``"nested"``: an independent state draw per drawn seed (states nested in seeds). With
      common states it shrinks the shared state variance by ~1/S, so it is too narrow there.

    Args:
        gains: (n,) per-(seed, state) AUC gains, AUC units (a difference of fractions).
        train_seeds: (n,) training-seed label per unit (e.g. the rows' ``train_seed``).
        states: (n,) state label per unit (``state_id``); (seed, state) pairs must be unique.
        tasks: optional (n,) task per unit, constant per state: stratifies the state draw.
        n_boot: bootstrap draws.
        confidence: two-sided coverage of the percentile interval, in (0, 1).
        seed: seed of ``np.random.default_rng``.
        design: ``"crossed"`` or ``"nested"``.

    Returns:
        ``estimate`` (mean over seeds of per-seed gains), ``low``, ``high``, ``per_seed``
        (label -> gain), ``n_seeds``, ``n_states``, ``n``, ``design``, ``stratified``,
        ``p_mean_positive`` (fraction of draws with mean gain > 0), ``wins`` (:func:`seed_wins`
        of the per-seed gains), ``confidence``, ``n_boot``, ``method``; ``note`` for one seed.
    """
    fn = "seed_state_bootstrap"
    if design not in _DESIGNS:
        raise ValueError(f"{fn}: unknown design {design!r}; known: {', '.join(_DESIGNS)}")
    _check_boot(fn, n_boot, confidence)
    table, mask, strata, labels = _seed_table(fn, gains, train_seeds, states, tasks)
    if design == "crossed" and not mask.all():
        raise ValueError(f"{fn}: design='crossed' needs every state in every seed (see states)")
    per_seed = table.sum(axis=1, where=mask) / mask.sum(axis=1)
    draws = _seed_draws(np.random.default_rng(seed), table, mask, strata, n_boot, design)
    extra = {"per_seed": dict(zip(labels, per_seed.tolist(), strict=True))}
    extra |= {"n_seeds": len(labels), "n_states": table.shape[1], "n": int(mask.sum())}
    extra |= {"design": design, "stratified": tasks is not None}
    extra |= {"p_mean_positive": float(np.mean(draws > _TIE)), "wins": seed_wins(per_seed)}
    if len(labels) == 1:
        extra["note"] = "one training seed: the interval has no seed-to-seed variation"
    return _result(per_seed.mean(), draws, confidence, **extra)


# --------------------------------------------------------------------------------------------
# 2. One-sided non-inferiority of the clean rate (Tango's score bound, paired 2x2).
# --------------------------------------------------------------------------------------------


def _binary(fn: str, name: str, x) -> np.ndarray:
    arr = _finite(fn, name, x)
    if not np.all((arr == 0.0) | (arr == 1.0)):
        raise ValueError(f"{fn}: {name} must be 0/1 (or bool) clean outcomes")
    return arr.astype(bool)


def _tango_score(delta: float, n_drop: int, n_rise: int, n: int) -> float:
    """Tango's (1998) score statistic for H0: p_drop - p_rise = delta, paired 2x2 table.

    ``q`` is the restricted ML estimate of p_rise under H0 (root of 2n q^2 + w q - c d(1-d)).
    """
    w = (2 * n - n_drop + n_rise) * delta - n_drop - n_rise
    q = (math.sqrt(max(w * w + 8 * n * n_rise * delta * (1 - delta), 0.0)) - w) / (4 * n)
    return (n_drop - n_rise - n * delta) / math.sqrt(n * (2 * q + delta * (1 - delta)))


def clean_drop_upper(base, stage, confidence: float = 0.95) -> dict:
    """One-sided upper confidence bound of the clean-rate drop R_0(base) - R_0(stage).

    Tango's asymptotic score bound for a difference of paired proportions: the largest drop d
    that Tango's score test does not reject one-sidedly, i.e. the root of T(d) = -z with
    z = Phi^-1(confidence). Only the discordant states matter: ``n_drop`` (base succeeds, stage
    fails) and ``n_rise`` (the reverse). Closed forms: with ``n_rise = 0`` the bound is the
    Wilson upper bound of ``n_drop / n``; with no discordant state it is z^2 / (n + z^2) (n = 30:
    0.083; n = 64: 0.041), not 0, so a stage that matches the base on every state of a small
    set still cannot show a drop below a small margin (at margin 0.05 it needs n >= 52).

    Args:
        base: (n,) clean (sigma 0) outcomes of the base, 0/1 or bool, one per state.
        stage: (n,) clean outcomes of the stage on the same states, same order.
        confidence: one-sided coverage, in (0.5, 1); 0.95 is the usual non-inferiority level.

    Returns:
        ``drop`` (point estimate, a fraction; negative = the stage's R_0 rose), ``upper``,
        ``n``, ``n_drop``, ``n_rise``, ``confidence``, ``method`` (``"tango_score"``).
    """
    fn = "clean_drop_upper"
    xb, xs = _binary(fn, "base", base), _binary(fn, "stage", stage)
    _same_length(fn, base=xb, stage=xs)
    if not 0.5 < confidence < 1.0:
        raise ValueError(f"{fn}: confidence must be in (0.5, 1) (one-sided), got {confidence}")
    n, b, c = int(xb.size), int(np.sum(xb & ~xs)), int(np.sum(~xb & xs))
    drop, z = (b - c) / n, float(_scipy_stats.norm.ppf(confidence))
    upper = 1.0
    if b < n:  # T decreases from ~0 just above the estimate to -inf near 1
        f = lambda d: _tango_score(d, b, c, n) + z  # noqa: E731
        upper = float(_optimize.brentq(f, drop + 1e-12, 1.0 - 1e-12, xtol=1e-12))
    out = {"drop": drop, "upper": upper, "n": n, "n_drop": b, "n_rise": c}
    return out | {"confidence": confidence, "method": "tango_score"}


def clean_held(drop_upper: float, margin: float = 0.05, drop: float | None = None) -> bool:
    """Non-inferiority verdict of the clean rate: held when the drop's upper bound <= margin.

    One-sided: a rise of R_0 lowers the bound and never counts against a stage (unlike the
    two-sided |R_0 - R_0(base)| <= tol rule). Passing the point estimate ``drop`` makes every
    stage whose R_0 did not fall (rose, or stayed equal) hold outright, even on a set too small
    for its bound to reach the margin (with no changed state the bound is z^2 / (n + z^2):
    0.063 on 40 states); otherwise a stage that gained one clean state would hold while one
    that changed nothing would not.

    Args:
        drop_upper: upper confidence bound of R_0(base) - R_0(stage) (:func:`clean_drop_upper`).
        margin: largest tolerated drop, a fraction in [0, 1).
        drop: optional point estimate of the drop; one <= 0 (a rise, or no change) holds.

    Returns:
        True when the clean rate held.
    """
    if not math.isfinite(drop_upper):
        raise ValueError(f"clean_held: drop_upper must be finite, got {drop_upper}")
    if not (math.isfinite(margin) and 0.0 <= margin < 1.0):
        raise ValueError(f"clean_held: margin must be in [0, 1), got {margin}")
    if drop is not None and not math.isfinite(drop):
        raise ValueError(f"clean_held: drop must be finite or None, got {drop}")
    return bool(drop_upper <= margin + 1e-12 or (drop is not None and drop <= 0.0))


# --------------------------------------------------------------------------------------------
# 3. Clean-conditioned AUC gain.
# --------------------------------------------------------------------------------------------


def _rate_matrix(fn: str, name: str, x, k: int) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{fn}: {name} must be numbers") from None
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] != k:
        raise ValueError(f"{fn}: {name} must be (n_states, {k}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
        raise ValueError(f"{fn}: {name} must be rates in [0, 1]")
    return arr


def clean_conditioned_gain(
    sigmas,
    rates_a,
    rates_b,
    upper: float = 0.03,
    n_boot: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """AUC gain a - b on the states both policies solve from the clean state: recovery alone.

    A state is kept when its sigma-0 rate is 1 under both policies (every clean rollout
    succeeds), so R_0 = 1 on both sides and the gain cannot come from a changed clean rate. The
    interval is a paired bootstrap over the kept states (:func:`paired_bootstrap_diff` of their
    per-state AUCs), conditional on the kept set.

    Args:
        sigmas: (k,) distinct grid, containing 0 and ``upper`` (any order).
        rates_a: (n, k) per-state R_sigma of policy a (e.g. the arm), fractions.
        rates_b: (n, k) per-state R_sigma of policy b (the base or the twin), same states.
        upper: AUC range [0, upper], in sigma's unit.
        n_boot: bootstrap draws.
        confidence: two-sided coverage, in (0, 1).
        seed: seed of ``np.random.default_rng``.

    Returns:
        ``estimate`` (mean AUC(a) - AUC(b) over kept states), ``low``, ``high``, ``n_kept``,
        ``n_states``, ``auc_a``, ``auc_b`` (means over kept states), ``n``, ``n_clusters``,
        ``confidence``, ``n_boot``, ``method``.
    """
    fn = "clean_conditioned_gain"
    s = _grid(fn, sigmas, upper)
    ra, rb = (
        _rate_matrix(fn, "rates_a", rates_a, s.size),
        _rate_matrix(fn, "rates_b", rates_b, s.size),
    )
    _same_length(fn, rates_a=ra, rates_b=rb)
    _check_boot(fn, n_boot, confidence)
    clean = int(np.flatnonzero(s == 0.0)[0])
    kept = (ra[:, clean] == 1.0) & (rb[:, clean] == 1.0)
    if not kept.any():
        raise ValueError(
            f"{fn}: no state kept: none has sigma-0 rate 1 in both rates_a and rates_b"
        )
    auc_a, auc_b = _aucs(s, ra[kept], upper), _aucs(s, rb[kept], upper)
    res = paired_bootstrap_diff(auc_a, auc_b, n_boot=n_boot, confidence=confidence, seed=seed)
    res |= {"n_kept": int(kept.sum()), "n_states": int(kept.size)}
    return res | {"auc_a": float(auc_a.mean()), "auc_b": float(auc_b.mean())}


__all__ = [
    "clean_conditioned_gain",
    "clean_drop_upper",
    "clean_held",
    "paired_state_curves",
    "seed_state_bootstrap",
    "seed_state_gains",
    "seed_wins",
]
