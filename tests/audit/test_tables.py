import math

import numpy as np
import pytest

from crest_train.audit.tables import (
    bootstrap_table,
    excluded_state_bounds,
    leave_one_task_out,
    median_nn_distance,
    per_task_auc,
    ranking_correlation,
    recovery_given_oracle,
    retention_table,
    scale_audit,
    task_equal_rate,
    validity_recovery_correlation,
)


def _row(task, i, success, sigma=0.03, seed=0, status="ok", **extra):
    return dict(
        task=task,
        state_id=f"{task}/demo_{i}/tau0.75",
        sigma=sigma,
        seed_index=seed,
        success=success,
        status=status,
        **extra,
    )


def _task_rows(task, k, n, sigma=0.03, seed=0):
    return [_row(task, i, i < k, sigma=sigma, seed=seed) for i in range(n)]


def test_task_equal_rate_excludes_errors():
    # A 3/4, B 1/2 (+ one error row): task-equal (3/4 + 1/2) / 2 = 0.625, pooled 4/6
    rows = _task_rows("A", 3, 4) + _task_rows("B", 1, 2) + [_row("B", 9, False, status="error")]
    r = task_equal_rate(rows)
    assert r["rate"] == pytest.approx((3 / 4 + 1 / 2) / 2)
    assert r["pooled"] == pytest.approx(4 / 6)
    assert r["errors"] == 1 and r["per_task"]["B"]["n"] == 2


def test_leave_one_task_out():
    # A 3/4, B 1/2, C 0/2: without A 1/4, without B 3/6, without C 4/6
    rows = _task_rows("A", 3, 4) + _task_rows("B", 1, 2) + _task_rows("C", 0, 2)
    r = leave_one_task_out(rows)
    assert r["per_task"] == pytest.approx({"A": 1 / 4, "B": 3 / 6, "C": 4 / 6})
    assert (r["low"], r["high"]) == pytest.approx((1 / 4, 4 / 6))
    one = leave_one_task_out(_task_rows("A", 3, 4))
    assert math.isnan(one["low"]) and "2 tasks" in one["reason"]


@pytest.mark.parametrize("k, lo, hi", [(81, 81, 116), (63, 63, 98), (39, 39, 74), (13, 13, 48)])
def test_excluded_state_bounds_table_iv(k, lo, hi):
    # Table IV: 85 matched of 120 candidates -> 35 excluded; optimistic = (k + 35) / 120
    b = excluded_state_bounds(k, 85, 120)
    assert b["pessimistic"] == pytest.approx(lo / 120)
    assert b["optimistic"] == pytest.approx(hi / 120) == pytest.approx((k + 35) / 120)
    assert b["conditional"] == pytest.approx(k / 85) and b["excluded"] == 35


def test_excluded_state_bounds_errors():
    with pytest.raises(ValueError, match="n_matched"):
        excluded_state_bounds(3, 10, 5)
    with pytest.raises(ValueError, match="0 <= k <= n_matched"):
        excluded_state_bounds(11, 10, 20)


def _curve_rows(task, ks, n=2, seeds=(0,)):
    return [
        _row(task, i, i < k, sigma=s, seed=seed)
        for s, k in ks.items()
        for seed in seeds
        for i in range(n)
    ]


def test_per_task_auc_ranking():
    rows = _curve_rows("A", {0.0: 2, 0.01: 2, 0.03: 2, 0.1: 1})  # 1, 1, 1, 0.5
    rows += _curve_rows("B", {0.0: 2, 0.01: 1, 0.03: 0, 0.1: 0})  # 1, 0.5, 0, 0
    rows += _curve_rows("C", {0.0: 2, 0.01: 2, 0.03: 1, 0.1: 0})  # 1, 1, 0.5, 0
    r = per_task_auc(rows, top=1)
    # B: (0.01 * (1 + 0.5) / 2 + 0.02 * (0.5 + 0) / 2) / 0.03
    assert r["per_task"]["B"]["auc"] == pytest.approx((0.0075 + 0.005) / 0.03)
    assert r["per_task"]["A"]["auc"] == pytest.approx(1.0)
    assert r["ranking"] == ["B", "C", "A"] and r["fragile"] == ["B"] and r["robust"] == ["A"]
    full = per_task_auc(rows, upper=None)
    # A over [0, 0.1]: (0.01*1 + 0.02*1 + 0.07*(1 + 0.5)/2) / 0.1
    assert full["upper"] == 0.1
    assert full["per_task"]["A"]["auc"] == pytest.approx((0.01 + 0.02 + 0.07 * 0.75) / 0.1)


def test_recovery_given_oracle_table_xi():
    # Table XI sigma=0.01: expert succeeds on 72 of 85, policy 70/72 there and 11/13 elsewhere
    oracle = [_row("T", i, i < 72, sigma=0.01) for i in range(85)]
    policy = [_row("T", i, (i < 70) or (72 <= i < 83), sigma=0.01) for i in range(85)]
    policy += [_row("T", 99, True, sigma=0.01)]  # no oracle row: unmatched, not scored
    policy += [_row("T", 98, False, sigma=0.01, status="error")]
    r = recovery_given_oracle(policy, oracle)[0.01]
    assert (r["oracle_success"]["k"], r["oracle_success"]["n"]) == (70, 72)
    assert (r["oracle_failure"]["k"], r["oracle_failure"]["n"]) == (11, 13)
    assert r["unmatched"] == 1 and r["errors"] == 1


def test_recovery_given_oracle_joins_on_seed():
    oracle = [_row("T", 0, True, seed=0), _row("T", 0, False, seed=1)]
    policy = [_row("T", 0, True, seed=0), _row("T", 0, True, seed=1)]
    r = recovery_given_oracle(policy, oracle)[0.03]
    assert r["oracle_success"]["n"] == 1 and r["oracle_failure"]["n"] == 1
    with pytest.raises(ValueError, match="duplicate oracle row"):
        recovery_given_oracle(policy, oracle + oracle)


def test_scale_audit_manifold_fraction():
    # group 1 on a line 0, 0.3, 0.7 -> NN 0.3, 0.3, 0.4; group 2: 0, 0.322 -> 0.322, 0.322;
    # a one-state group is skipped; median of [0.3, 0.3, 0.322, 0.322, 0.4] = 0.322
    expert = {
        ("A", 0.75): np.array([[0.0, 0.0], [0.3, 0.0], [0.7, 0.0]]),
        ("A", 0.5): np.array([[0.0, 0.0], [0.0, 0.322]]),
        ("B", 0.5): np.array([[1.0, 1.0]]),
    }
    assert median_nn_distance(expert) == pytest.approx(0.322)
    rows = [
        _row("A", 0, True, qpos_l2=0.07, eef_shift=0.02),
        _row("A", 1, True, qpos_l2=0.08, eef_shift=0.036),
        _row("A", 2, True, status="error", qpos_l2=9.0, eef_shift=9.0),
    ]
    r = scale_audit(rows, expert)
    s = r["per_sigma"][0.03]
    assert s["mean_qpos_l2"] == pytest.approx(0.075) and s["mean_eef_shift"] == pytest.approx(0.028)
    # the paper: 0.075 / 0.322 = 23%
    assert s["manifold_fraction"] == pytest.approx(0.075 / 0.322)
    assert round(100 * s["manifold_fraction"]) == 23 and r["errors"] == 1
    assert "manifold_fraction" not in scale_audit(rows)["per_sigma"][0.03]


def test_ranking_correlation_hand_computed():
    # x = 1, 2, 3; y = 1, 3, 2: deviations (-1, 0, 1), (-1, 1, 0) -> r = 1 / sqrt(2 * 2) = 0.5
    r = ranking_correlation([1, 2, 3], [1, 3, 2])
    assert r["r"] == pytest.approx(0.5) and r["reason"] is None
    m = ranking_correlation({"a": 1, "b": 2, "c": 3, "z": 7}, {"a": 1, "b": 3, "c": 2})
    assert m["r"] == pytest.approx(0.5) and m["tasks"] == ["a", "b", "c"]


def test_correlation_nan_with_reason():
    c = ranking_correlation([0.5, 0.5, 0.5], [0.1, 0.2, 0.3])
    assert math.isnan(c["r"]) and "first vector is constant" in c["reason"]
    short = validity_recovery_correlation({"a": 0.9, "b": 0.8}, {"a": 0.5, "b": 0.1})
    assert math.isnan(short["r"]) and ">= 3 tasks" in short["reason"]
    with pytest.raises(ValueError, match="equal length"):
        ranking_correlation([1, 2, 3], [1, 2])


def test_validity_recovery_correlation():
    validity = {"A": 1.0, "B": 0.8, "C": 0.6}
    recovery = {"A": 0.2, "B": 0.4, "C": 0.6}  # exactly linear, decreasing -> r = -1
    assert validity_recovery_correlation(validity, recovery)["r"] == pytest.approx(-1.0)


def test_retention_and_bootstrap_tables():
    rows = _curve_rows("A", {0.0: 4, 0.03: 3}, n=4) + _curve_rows("B", {0.0: 2, 0.03: 1}, n=2)
    rows += _curve_rows("C", {0.0: 2, 0.03: 0}, n=2)
    ret = retention_table(rows, per_task_validity={"A": 0.9, "B": 0.8, "C": 0.5})
    # sigma 0.03: A 3/4, B 1/2, C 0/2 -> state-weighted 4/8, task-equal (0.75 + 0.5 + 0) / 3
    assert ret[0.03]["state_weighted"] == pytest.approx(0.5)
    assert ret[0.03]["task_equal"] == pytest.approx(1.25 / 3)
    assert (ret[0.03]["loto_low"], ret[0.03]["loto_high"]) == pytest.approx((1 / 4, 4 / 6))
    assert ret[0.03]["validity_r"]["n"] == 3
    bt = bootstrap_table(rows, n_boot=500)
    assert bt["per_sigma"][0.03]["k"] == 4 and bt["per_sigma"][0.03]["n"] == 8
    drop = bt["from_clean"]["0->0.03"]
    # per-task drops A 1/4, B 1/2, C 1 -> task-equal 1.75 / 3; pooled (8 - 4) / 8
    assert drop["task_equal"]["estimate"] == pytest.approx(1.75 / 3)
    assert drop["pooled"]["estimate"] == pytest.approx(0.5)
    assert bt["adjacent"]["0->0.03"]["paired"]["estimate"] == pytest.approx(0.5)
