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


# ---------------------------------------------------------------------- issue 21: Tables V, XV,
# the start slice, the EEF-axis AUC and the radii at several alpha (hand-computed values)


def test_seed_groups_table_v_per_seed_mean_and_spread():
    from crest_train.audit.tables import seed_groups

    # 4 states: s0, s1 at phase 0.5, s2, s3 at phase 0.75; clean all succeed (one seed).
    # sigma 0.03: seed 0 -> s0, s1, s2 (3/4); seed 1 -> s0 (1/4); seed 2 -> s0, s1 (2/4).
    wins = {0: (0, 1, 2), 1: (0,), 2: (0, 1)}
    rows = [_row("A", i, True, sigma=0.0, phase=0.5 if i < 2 else 0.75) for i in range(4)]
    rows += [
        _row("A", i, i in wins[seed], sigma=0.03, seed=seed, phase=0.5 if i < 2 else 0.75)
        for seed in wins
        for i in range(4)
    ]
    rows.append(_row("A", 9, False, sigma=0.03, seed=0, status="error", phase=0.5))
    g = seed_groups(rows)
    assert g["errors"] == 1
    all_ = g["groups"]["all"][0.03]
    assert {s: v["k"] for s, v in all_["per_seed"].items()} == {0: 3, 1: 1, 2: 2}
    # mean (0.75 + 0.25 + 0.5) / 3 = 0.5; sd sqrt((0.0625 + 0.0625 + 0) / 2) = 0.25
    assert all_["mean"] == pytest.approx(0.5) and all_["sd"] == pytest.approx(0.25)
    assert (all_["min"], all_["max"], all_["n_seeds"]) == (0.25, 0.75, 3)
    # phase 0.5: 2/2, 1/2, 2/2 -> mean 5/6, sd sqrt(1/12) = 0.288675
    early = g["groups"]["phase 0.5"][0.03]
    assert early["mean"] == pytest.approx(0.833333, abs=1e-6)
    assert early["sd"] == pytest.approx(0.288675, abs=1e-6)
    # phase 0.75: 1/2, 0/2, 0/2 -> mean 1/6, same sd
    late = g["groups"]["phase 0.75"][0.03]
    assert late["mean"] == pytest.approx(0.166667, abs=1e-6)
    assert late["sd"] == pytest.approx(0.288675, abs=1e-6)
    clean = g["groups"]["all"][0.0]
    assert clean["mean"] == 1.0 and clean["n_seeds"] == 1 and math.isnan(clean["sd"])


def _fid(i, sigma, q=0.0, ctrl=0.0, before=27, after=27, viol=0, margin=0.8, eef=0.0):
    return _row(
        "A",
        i,
        True,
        sigma=sigma,
        qpos_l2=q,
        other_qpos_l2=0.0,
        qvel_l2=0.0,
        ctrl_l2=ctrl,
        contacts_before=before,
        contacts_after=after,
        joint_limit_violations=viol,
        joint_limit_margin=margin,
        eef_shift=eef,
    )


def test_fidelity_table_xv():
    from crest_train.audit.tables import fidelity_table

    rows = [_fid(0, 0.0, margin=0.8), _fid(1, 0.0, margin=0.9)]
    rows += [
        _fid(0, 0.03, q=0.07, before=27, after=29, margin=0.7, eef=0.020),
        _fid(1, 0.03, q=0.08, ctrl=2e-9, before=28, after=28, viol=1, margin=-0.01, eef=0.036),
    ]
    rows.append(_row("A", 5, True, sigma=0.03))  # an old row without the fidelity fields
    rows.append({**rows[0], "status": "error"})
    t = fidelity_table(rows)
    s = t["per_sigma"][0.03]
    assert s["n"] == 2 and s["mean_qpos_l2"] == pytest.approx(0.075)
    assert s["mean_other_qpos_l2"] == 0.0 and s["mean_qvel_l2"] == 0.0
    assert s["mean_eef_shift"] == pytest.approx(0.028)
    # which entries change: both rows move the arm, one moves ctrl by 2e-9 > 1e-9, none else
    assert (s["changed_qpos_l2"], s["changed_ctrl_l2"], s["changed_other_qpos_l2"]) == (2, 1, 0)
    assert (s["contacts_before"], s["contacts_after"]) == (27.5, 28.5)
    assert s["violations"] == 1
    assert s["mean_margin"] == pytest.approx(0.345) and s["min_margin"] == -0.01
    assert t["pre"] == {"n": 2, "inside": 2, "mean_margin": pytest.approx(0.85)}
    assert t["per_sigma"][0.0]["changed_qpos_l2"] == 0
    assert (t["missing"], t["errors"]) == (1, 1)


def test_measured_axis_auc_paper_eef_numbers():
    from crest_train.audit.tables import measured_axis_auc

    # Table IV / §VI-B: R 82/85, 81/85, 63/85 at mean EEF shifts 0, 0.009, 0.028 m:
    # (0.009 * 163/170 + 0.019 * 144/170) / 0.028 = (4.203 / 170) / 0.028 = 0.882983
    pts = {0.0: (0.0, 82 / 85), 0.01: (0.009, 81 / 85), 0.03: (0.028, 63 / 85), 0.1: (0.09, 0.4)}
    r = measured_axis_auc(pts, upper=0.03)
    assert r["auc"] == pytest.approx(0.882983, abs=1e-6)
    assert r["upper_x"] == 0.028 and r["monotone"] and len(r["xs"]) == 3
    # x proportional to sigma gives the sigma AUC: (0.01 * 163 + 0.02 * 144) / 170 / 0.03
    prop = {s: (0.9 * s, v) for s, (_, v) in pts.items()}
    assert measured_axis_auc(prop, 0.03)["auc"] == pytest.approx(0.884314, abs=1e-6)
    with pytest.raises(ValueError, match="contain 0 and"):
        measured_axis_auc({0.0: (0.0, 1.0), 0.01: (0.01, 0.5)}, upper=0.03)


def test_eef_auc_from_rows():
    from crest_train.audit.tables import eef_auc

    # clean 4/4 at 0 m; sigma 0.01: 2/4 at mean 0.015 m; sigma 0.03: 1/4 at mean 0.05 m
    rows = [_row("A", i, True, sigma=0.0, eef_shift=0.0) for i in range(4)]
    rows += [_row("A", i, i < 2, sigma=0.01, eef_shift=(0.01, 0.02)[i % 2]) for i in range(4)]
    rows += [
        _row("A", i, i < 1, sigma=0.03, eef_shift=(0.04, 0.06, 0.05, 0.05)[i]) for i in range(4)
    ]
    # (0.015 * (1 + 0.5) / 2 + 0.035 * (0.5 + 0.25) / 2) / 0.05 = 0.024375 / 0.05 = 0.4875
    r = eef_auc(rows, upper=0.03)
    assert r["auc"] == pytest.approx(0.4875) and r["upper_x"] == pytest.approx(0.05)
    # (the AUC over sigma of the same rates is (0.01 * 0.75 + 0.02 * 0.375) / 0.03 = 0.5)


def _start(task, i, success, sigma):
    return dict(
        task=task,
        state_id=f"{task}/start/seed{i}",
        sigma=sigma,
        seed_index=0,
        family="start" if sigma else "none",
        success=success,
        status="ok",
    )


def test_start_auc_paper_slice():
    from crest_train.audit.tables import start_auc

    # §VI-C: 49/50, 47/50, 42/50 at sigma 0, 0.01, 0.03 ->
    # (0.01 * (0.98 + 0.94) / 2 + 0.02 * (0.94 + 0.84) / 2) / 0.03 = 0.0274 / 0.03 = 0.913333
    rows = [
        _start("T", i, i < k, s) for s, k in ((0.0, 49), (0.01, 47), (0.03, 42)) for i in range(50)
    ]
    r = start_auc(rows, upper=0.03)
    assert r["auc"] == pytest.approx(0.913333, abs=1e-6) and r["upper"] == 0.03
    assert (r["rates"][0.01]["k"], r["rates"][0.01]["n"]) == (47, 50)


def test_start_auc_per_task_and_correlation_with_crest():
    from crest_train.audit.tables import ranking_correlation, start_auc

    # tasks A, B, C, two starts each; clean all succeed; sigma 0.03: A 2/2, B 1/2, C 0/2
    rows = [_start(t, i, True, 0.0) for t in "ABC" for i in range(2)]
    rows += [
        _start(t, i, i < k, 0.03) for t, k in zip("ABC", (2, 1, 0), strict=True) for i in range(2)
    ]
    r = start_auc(rows, upper=0.03)
    # per task (1 + R_0.03) / 2: A 1, B 0.75, C 0.5; pooled (1 + 3/6) / 2 = 0.75
    assert r["per_task"] == pytest.approx({"A": 1.0, "B": 0.75, "C": 0.5})
    assert r["auc"] == pytest.approx(0.75)
    # CREST per-task AUC A 0.5, B 0.9, C 0.7: deviations (.25, 0, -.25), (-.2, .2, 0)
    # r = -0.05 / (sqrt(0.125) * sqrt(0.08)) = -0.05 / 0.1 = -0.5
    crest = {"A": 0.5, "B": 0.9, "C": 0.7}
    assert ranking_correlation(r["per_task"], crest)["r"] == pytest.approx(-0.5)
    # a grid without the AUC's upper end: the start grid's largest sigma is used
    short = [{**x, "sigma": 0.02} if x["sigma"] else x for x in rows]
    assert start_auc(short, upper=0.03)["upper"] == 0.02
    none = start_auc([x for x in rows if not x["sigma"]], upper=0.03)
    assert none["auc"] is None and "start_sigmas" in none["reason"]


def test_recovery_radii_paper_curve():
    from crest_train.audit.tables import recovery_radii

    # Table I: 82, 81, 63, 39, 13 of 85 at sigma 0, .01, .03, .1, .2. alpha R_0 in states:
    # 0.4 -> 32.8 (39 >= it: 0.1), 0.5 -> 41 (39 < 41: 0.03), 0.8 -> 65.6 (63 < it: 0.01),
    # 0.99 -> 81.18 (81 < it: only the clean point, 0)
    sig = [0.0, 0.01, 0.03, 0.1, 0.2]
    rates = [k / 85 for k in (82, 81, 63, 39, 13)]
    r = recovery_radii(sig, rates, alphas=(0.4, 0.5, 0.8, 0.99))
    assert r == {0.4: 0.1, 0.5: 0.03, 0.8: 0.01, 0.99: 0.0}
    with pytest.raises(ValueError, match="alphas"):
        recovery_radii(sig, rates, alphas=(0.0,))
