import math
import time

import numpy as np
import pytest

from crest_train.audit.stats import (
    outcome_arrays,
    paired_bootstrap_diff,
    paired_outcome_arrays,
    recovery_radius,
    small_disturbance_auc,
    state_clustered_bootstrap,
    task_clustered_bootstrap,
    task_clustered_paired_diff,
    wilson_interval,
)


def test_auc_on_paper_counts():
    # CREST Table I: 82/85, 81/85, 63/85 at sigma 0, 0.01, 0.03 -> AUC 0.884.
    auc = small_disturbance_auc([0.0, 0.01, 0.03], [82 / 85, 81 / 85, 63 / 85])
    # hand computation: (0.01*(82+81)/2 + 0.02*(81+63)/2) / 85 / 0.03
    expected = (0.01 * (82 + 81) / 2 + 0.02 * (81 + 63) / 2) / 85 / 0.03
    assert auc == pytest.approx(expected, abs=1e-12)
    assert round(auc, 3) == 0.884


def test_auc_ignores_points_above_upper_and_order():
    a = small_disturbance_auc([0.1, 0.03, 0.0, 0.01], [0.1, 0.5, 1.0, 0.9])
    assert a == pytest.approx((0.01 * 1.9 / 2 + 0.02 * 1.4 / 2) / 0.03)


def test_auc_flat_curve_is_its_rate():
    assert small_disturbance_auc([0, 0.01, 0.03], [0.7, 0.7, 0.7]) == pytest.approx(0.7)


def test_auc_requires_clean_point():
    with pytest.raises(ValueError, match="must contain 0"):
        small_disturbance_auc([0.01, 0.03], [0.9, 0.8])


def test_auc_requires_upper():
    with pytest.raises(ValueError, match="upper=0.03"):
        small_disturbance_auc([0.0, 0.01], [0.9, 0.8])


def test_wilson_on_paper_intervals():
    # CREST §VI-B: 81/85 -> [88.5, 98.2]%, 63/85 -> [63.9, 82.2]%.
    lo, hi = wilson_interval(81, 85)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (88.5, 98.2)
    lo, hi = wilson_interval(63, 85)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (63.9, 82.2)


def test_wilson_hand_computed():
    # k=5, n=10, z=1.959964: centre 0.5, half = z*sqrt(0.025 + z^2/400)/(1 + z^2/10)
    z = 1.959963984540054
    half = z * math.sqrt(0.25 / 10 + z * z / 400) / (1 + z * z / 10)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.5 - half, abs=1e-12)
    assert hi == pytest.approx(0.5 + half, abs=1e-12)


def test_wilson_edges_and_errors():
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0 < hi < 0.2
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and 0.8 < lo < 1
    with pytest.raises(ValueError, match="n must be positive"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="0 <= k <= n"):
        wilson_interval(5, 4)


def test_recovery_radius():
    sig = [0.0, 0.01, 0.03, 0.1]
    assert recovery_radius(sig, [0.9, 0.85, 0.75, 0.2]) == 0.03  # 0.75 >= 0.72
    assert recovery_radius(sig, [0.9, 0.70, 0.75, 0.2]) == 0.03  # largest qualifying sigma
    assert recovery_radius(sig, [0.9, 0.5, 0.4, 0.2]) == 0.0


# ---- bootstraps -------------------------------------------------------------------------------


def test_recovery_radius_on_table_iv_curve():
    # Table IV curve 82, 81, 63, 39, 13 of 85 at 0, .01, .03, .1, .2: alpha*R0 = 0.8*82 = 65.6
    # of 85; 81 >= 65.6 but 63 < 65.6 -> sigma*_0.8 = 0.01 rad.
    rates = [k / 85 for k in (82, 81, 63, 39, 13)]
    assert recovery_radius([0.0, 0.01, 0.03, 0.1, 0.2], rates) == 0.01


def test_auc_full_horizon_table_vi():
    # Table VI full horizon: 82, 81, 70 of 85 -> (0.01*(82+81)/2 + 0.02*(81+70)/2)/85/0.03
    auc = small_disturbance_auc([0.0, 0.01, 0.03], [82 / 85, 81 / 85, 70 / 85])
    assert auc == pytest.approx((0.01 * 163 / 2 + 0.02 * 151 / 2) / 85 / 0.03)
    assert round(auc, 3) == 0.912


def test_constant_outcomes_give_zero_width():
    for const in (0, 1):
        y = np.full(40, const)
        r = state_clustered_bootstrap(y, np.arange(40) % 7, n_boot=500)
        assert r["estimate"] == r["low"] == r["high"] == const
        r = task_clustered_bootstrap(y, np.arange(40) % 4, states=np.arange(40), n_boot=500)
        assert r["estimate"] == r["low"] == r["high"] == const


def test_single_cluster_gives_zero_width():
    y = [1, 0, 1, 1]  # one state, four seeds: every draw picks it -> 3/4
    r = state_clustered_bootstrap(y, ["s"] * 4, n_boot=500)
    assert (r["estimate"], r["low"], r["high"]) == (0.75, 0.75, 0.75)
    r = task_clustered_bootstrap(y, ["t"] * 4, n_boot=500)
    assert (r["low"], r["high"]) == (0.75, 0.75) and "note" in r


def test_identical_paired_arms_give_zero():
    a = np.random.default_rng(3).integers(0, 2, 50)
    r = paired_bootstrap_diff(a, a.copy(), n_boot=500)
    assert (r["estimate"], r["low"], r["high"]) == (0.0, 0.0, 0.0)
    r = task_clustered_paired_diff(a, a, np.arange(50) % 5, statistic="task_equal", n_boot=500)
    assert (r["estimate"], r["low"], r["high"]) == (0.0, 0.0, 0.0)


def test_paired_diff_estimate_and_sign():
    # 81/85 vs 63/85 on the same states (§VI-B): estimate 18/85 = 21.2 pp, interval above 0
    a = np.array([1] * 81 + [0] * 4)
    b = np.array([1] * 63 + [0] * 22)
    r = paired_bootstrap_diff(a, b, n_boot=2000)
    assert r["estimate"] == pytest.approx(18 / 85)
    assert 0 < r["low"] < 18 / 85 < r["high"]
    # each failure at sigma=0.03 is a discordant pair: the paired SE is sqrt(p_d - d^2)/sqrt(n)
    se = math.sqrt((18 / 85) - (18 / 85) ** 2) / math.sqrt(85)
    assert r["high"] - r["low"] == pytest.approx(2 * 1.96 * se, rel=0.15)


def test_seed_reproducible_and_changes():
    # per-state rates (fractions) so the percentile endpoints are not tied to a coarse lattice
    y = np.random.default_rng(0).random(120)
    cl = np.arange(120) // 3
    r1 = state_clustered_bootstrap(y, cl, seed=7, n_boot=1000)
    assert r1 == state_clustered_bootstrap(y, cl, seed=7, n_boot=1000)
    r2 = state_clustered_bootstrap(y, cl, seed=8, n_boot=1000)
    assert (r1["low"], r1["high"]) != (r2["low"], r2["high"])
    t1 = task_clustered_bootstrap(y, cl % 10, states=cl, seed=7, n_boot=1000)
    assert t1 == task_clustered_bootstrap(y, cl % 10, states=cl, seed=7, n_boot=1000)


def test_large_n_matches_normal_approximation():
    # n = 1000 independent rollouts, p = 0.3: p +- 1.96 sqrt(p(1-p)/n) = 0.3 +- 0.0284
    n, p = 1000, 0.3
    y = np.array([1] * 300 + [0] * 700)
    r = state_clustered_bootstrap(y, np.arange(n), n_boot=4000)
    half = 1.96 * math.sqrt(p * (1 - p) / n)
    assert r["low"] == pytest.approx(p - half, abs=0.005)
    assert r["high"] == pytest.approx(p + half, abs=0.005)


def test_clustering_widens_interval():
    # the same 0/1 vector, but each state's three seeds identical: effective n is 1/3
    y = np.repeat(np.array([1] * 21 + [0] * 9), 3)
    iid = state_clustered_bootstrap(y, np.arange(90), n_boot=2000)
    clus = state_clustered_bootstrap(y, np.arange(90) // 3, n_boot=2000)
    assert clus["high"] - clus["low"] > 1.4 * (iid["high"] - iid["low"])


def test_task_equal_estimate_and_hierarchy():
    # task A 3/4, task B 1/2: pooled 4/6, task-equal (3/4 + 1/2) / 2 = 0.625
    y = [1, 1, 1, 0, 1, 0]
    t = ["A"] * 4 + ["B"] * 2
    assert task_clustered_bootstrap(y, t, n_boot=200)["estimate"] == pytest.approx(4 / 6)
    r = task_clustered_bootstrap(y, t, n_boot=2000, statistic="task_equal")
    assert r["estimate"] == pytest.approx(0.625)
    # tasks only: a draw is AA, AB/BA or BB -> task-equal in {0.75, 0.625, 0.5}
    assert r["low"] == 0.5 and r["high"] == 0.75


def test_task_paired_diff_task_equal():
    # drop 1 -> 0 on both states of task A (drop 1.0), none on task B (drop 0): task-equal 0.5
    a, b = [1, 1, 1, 1], [0, 0, 1, 1]
    r = task_clustered_paired_diff(a, b, ["A", "A", "B", "B"], statistic="task_equal")
    assert r["estimate"] == pytest.approx(0.5)
    assert (r["low"], r["high"]) == (0.0, 1.0)  # BB and AA draws both occur in 10k draws


def test_bootstraps_fast():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, 300)
    st = np.arange(300) // 3
    t0 = time.perf_counter()
    state_clustered_bootstrap(y, st)
    paired_bootstrap_diff(y, y[::-1], clusters=st)
    task_clustered_bootstrap(y, st % 10, states=st, statistic="task_equal")
    assert time.perf_counter() - t0 < 1.5


def test_bootstrap_errors_name_the_argument():
    with pytest.raises(ValueError, match="successes is empty"):
        state_clustered_bootstrap([], [])
    with pytest.raises(ValueError, match="mismatched lengths"):
        state_clustered_bootstrap([1, 0], [1])
    with pytest.raises(ValueError, match="b is empty"):
        paired_bootstrap_diff([1], [])
    with pytest.raises(ValueError, match="clusters"):
        paired_bootstrap_diff([1, 0], [1, 0], clusters=[1, 2, 3])
    with pytest.raises(ValueError, match="tasks is empty"):
        task_clustered_bootstrap([1], [])
    with pytest.raises(ValueError, match="unknown statistic 'mean'"):
        task_clustered_bootstrap([1], ["t"], statistic="mean")
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        state_clustered_bootstrap([2, 0], [0, 1])
    with pytest.raises(ValueError, match="n_boot"):
        state_clustered_bootstrap([1, 0], [0, 1], n_boot=0)


def _row(state, sigma, seed, success, status="ok", task="lift"):
    return dict(
        state_id=state, sigma=sigma, seed_index=seed, success=success, status=status, task=task
    )


def test_arrays_from_rows_exclude_errors():
    rows = [
        _row("s0", 0.03, 0, True),
        _row("s0", 0.03, 1, False),
        _row("s1", 0.03, 0, False, status="error"),
        _row("s1", 0.0, 0, True),
    ]
    arr = outcome_arrays(rows, sigma=0.03)
    assert arr["successes"].tolist() == [1, 0] and arr["errors"] == 1
    assert arr["states"].tolist() == ["s0", "s0"]
    p = paired_outcome_arrays(rows + [_row("s0", 0.0, 0, True)], 0.0, 0.03)
    # s0: clean 1 vs mean(1, 0) = 0.5; s1 has only an error row at 0.03 -> unpaired
    assert p["a"].tolist() == [1.0] and p["b"].tolist() == [0.5]
    assert p["unpaired"] == 1 and p["errors"] == 1
    q = paired_outcome_arrays(rows + [_row("s0", 0.0, 0, True)], 0.0, 0.03, by="state_seed")
    assert q["b"].tolist() == [1.0] and q["unpaired"] == 2  # (s1,0) clean, (s0,1) perturbed
