import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from crest_train.audit.seed_stats import (
    clean_conditioned_gain,
    clean_drop_upper,
    clean_held,
    paired_state_curves,
    seed_state_bootstrap,
    seed_state_gains,
    seed_wins,
)

Z95 = float(scipy_stats.norm.ppf(0.95))  # one-sided 95%: 1.6448536...


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


# ---- 1. two-level bootstrap over training seeds and states ------------------------------------


def test_seed_bootstrap_estimate_is_mean_of_per_seed_gains():
    # seed A: states gain 0.2, 0.4 -> 0.3; seed B: 0.0, -0.2 -> -0.1; mean over seeds 0.1
    r = seed_state_bootstrap(
        [0.2, 0.4, 0.0, -0.2], ["A", "A", "B", "B"], ["s0", "s1", "s0", "s1"], n_boot=500
    )
    assert r["estimate"] == pytest.approx(0.1)
    assert r["per_seed"] == pytest.approx({"A": 0.3, "B": -0.1})
    assert (r["n_seeds"], r["n_states"], r["n"], r["design"]) == (2, 2, 4, "crossed")
    assert r["wins"] == {"wins": 1, "ties": 0, "losses": 1, "n_seeds": 2, "p_win": 0.5, "p_tie": 0}


def test_seed_level_resampling_hand_computed():
    # states are constant within each seed (A: 0.2, B: 0.0), so only the seed draw matters:
    # AA (1/4) -> 0.2, AB or BA (1/2) -> 0.1, BB (1/4) -> 0.0. The 2.5% and 97.5% quantiles
    # sit inside the BB and AA masses: [0.0, 0.2]; P(mean > 0) = 1 - P(BB) = 0.75.
    r = seed_state_bootstrap([0.2, 0.2, 0.0, 0.0], [0, 0, 1, 1], ["s0", "s1"] * 2)
    assert r["estimate"] == pytest.approx(0.1)
    assert r["low"] == pytest.approx(0.0) and r["high"] == pytest.approx(0.2)
    assert r["p_mean_positive"] == pytest.approx(0.75, abs=0.02)  # binomial SE 0.004


def test_crossed_shares_the_state_draw_nested_does_not():
    # both seeds have gains (s0: 0, s1: 1). Crossed: one state draw for both seeds, mean of 2
    # states in {0, .5, 1} w.p. 1/4, 1/2, 1/4 -> P(mean > 0) = 3/4. Nested: each seed slot
    # draws its own states, mean of two independent slot means is 0 only if both are 0:
    # P(mean > 0) = 1 - 1/16 = 15/16.
    args = ([0.0, 1.0, 0.0, 1.0], ["A", "A", "B", "B"], ["s0", "s1", "s0", "s1"])
    crossed = seed_state_bootstrap(*args)
    nested = seed_state_bootstrap(*args, design="nested")
    assert crossed["estimate"] == nested["estimate"] == pytest.approx(0.5)
    assert crossed["p_mean_positive"] == pytest.approx(0.75, abs=0.02)
    assert nested["p_mean_positive"] == pytest.approx(15 / 16, abs=0.01)
    assert (crossed["low"], crossed["high"]) == (0.0, 1.0)


def test_task_stratified_state_draw_keeps_tasks_fixed():
    # one seed; task A's states gain 1, task B's 0. Stratified: each draw keeps 2 A and 2 B
    # states -> always 0.5. Unstratified: 4 draws from {1, 1, 0, 0}: all-0 and all-1 each have
    # probability 1/16 > 2.5% -> [0, 1].
    gains, seeds, states = [1.0, 1.0, 0.0, 0.0], [7] * 4, ["a0", "a1", "b0", "b1"]
    r = seed_state_bootstrap(gains, seeds, states, tasks=["A", "A", "B", "B"])
    assert (r["estimate"], r["low"], r["high"], r["stratified"]) == (0.5, 0.5, 0.5, True)
    r = seed_state_bootstrap(gains, seeds, states)
    assert (r["low"], r["high"], r["stratified"]) == (0.0, 1.0, False)


def test_one_seed_notes_no_seed_variance():
    r = seed_state_bootstrap([0.1, 0.3], ["only", "only"], ["s0", "s1"], n_boot=500)
    assert r["n_seeds"] == 1 and "one training seed" in r["note"]
    assert r["estimate"] == pytest.approx(0.2) and r["low"] <= 0.2 <= r["high"]
    assert r["wins"]["wins"] == 1


def test_all_ties_give_zero_and_no_wins():
    r = seed_state_bootstrap(np.zeros(6), [0, 0, 1, 1, 2, 2], ["s0", "s1"] * 3, n_boot=500)
    assert (r["estimate"], r["low"], r["high"], r["p_mean_positive"]) == (0.0, 0.0, 0.0, 0.0)
    assert r["wins"] == {
        "wins": 0,
        "ties": 3,
        "losses": 0,
        "n_seeds": 3,
        "p_win": 0.0,
        "p_tie": 1.0,
    }


def test_nested_allows_uneven_states():
    # seed A: s0, s1 (0.2, 0.4 -> 0.3); seed B: s0 only (0.0): estimate (0.3 + 0.0) / 2
    r = seed_state_bootstrap([0.2, 0.4, 0.0], ["A", "A", "B"], ["s0", "s1", "s0"], design="nested")
    assert r["estimate"] == pytest.approx(0.15) and r["n"] == 3 and r["n_states"] == 2
    assert 0.0 <= r["low"] <= r["high"] <= 0.4


def test_seed_bootstrap_deterministic():
    rng = np.random.default_rng(0)
    gains = rng.normal(0.05, 0.1, 4 * 20)
    seeds, states = np.repeat(np.arange(4), 20), np.tile(np.arange(20), 4)
    tasks = np.tile(np.arange(20) % 3, 4)
    for design in ("crossed", "nested"):
        r1 = seed_state_bootstrap(gains, seeds, states, tasks, n_boot=1000, seed=5, design=design)
        r2 = seed_state_bootstrap(gains, seeds, states, tasks, n_boot=1000, seed=5, design=design)
        assert r1 == r2  # bitwise: every float equal
        r3 = seed_state_bootstrap(gains, seeds, states, tasks, n_boot=1000, seed=6, design=design)
        assert (r1["low"], r1["high"]) != (r3["low"], r3["high"])


def test_seed_bootstrap_errors_name_the_argument():
    ok = ([0.1, 0.2], [0, 1], ["s", "s"])
    cases = [
        (([], [], []), {}, "gains is empty"),
        (([0.1, 0.2], [0], ["s", "s"]), {}, "mismatched lengths"),
        (([0.1, 0.2], [0, 0], ["s", "s"]), {}, "pairs must be unique"),
        (([0.1, 0.2, 0.3], [0, 0, 1], ["s", "t", "s"]), {}, "design='crossed'"),
        (ok, {"design": "pooled"}, "unknown design 'pooled'"),
        (ok, {"tasks": ["A", "B"]}, "tasks must be the same"),
        (([0.1, float("nan")], [0, 1], ["s", "s"]), {}, "gains must be finite"),
        ((["x", "y"], [0, 1], ["s", "s"]), {}, "gains must be numbers"),
        (ok, {"n_boot": 0}, "n_boot"),
    ]
    for args, kw, match in cases:
        with pytest.raises(ValueError, match=match) as e:
            seed_state_bootstrap(*args, **kw)
        assert _one_line(e).startswith("seed_state_bootstrap: ")


def test_seed_wins_counts_ties_separately():
    w = seed_wins([0.1, 0.0, -0.2, 0.3])
    assert w == {"wins": 2, "ties": 1, "losses": 1, "n_seeds": 4, "p_win": 0.5, "p_tie": 0.25}
    with pytest.raises(ValueError, match="per_seed_gains is empty"):
        seed_wins([])
    with pytest.raises(ValueError, match="tol must be >= 0"):
        seed_wins([0.1], tol=-1)


def _row(state, sigma, success, train_seed=None, seed=0, status="ok"):
    r = dict(state_id=state, sigma=sigma, seed_index=seed, success=success, status=status)
    return r | ({} if train_seed is None else {"train_seed": train_seed})


def _curve(state, outcomes, train_seed=None):
    """Rows of one state: outcomes maps sigma -> list of successes over noise seeds."""
    return [
        _row(state, sig, s, train_seed, seed=i)
        for sig, succ in outcomes.items()
        for i, s in enumerate(succ)
    ]


def test_seed_state_gains_from_rows_hand_computed():
    s0, s1, s2 = "lift/demo_0/tau0.5", "lift/demo_1/tau0.5", "lift/demo_2/tau0.5"
    full = {0.0: [1], 0.01: [1, 1], 0.03: [1, 1]}
    # base (one run, no train_seed): s0 R = 1, 1, 0 -> AUC (0.01 * 2/2 + 0.02 * 1/2) / 0.03 = 2/3;
    # s1 flat 1 -> 1
    base = _curve(s0, {0.0: [1], 0.01: [1, 1], 0.03: [0, 0]}) + _curve(s1, full)
    base += _curve(s2, full)
    # arm seed 0: flat 1 on s0, s1 -> gains 1/3, 0
    arm = _curve(s0, full, 0) + _curve(s1, full, 0) + _curve(s2, full, 0)
    # arm seed 1: s0 R = 1, 0.5, 0 -> AUC (0.01 * 1.5/2 + 0.02 * 0.5/2) / 0.03 = 5/12 -> gain
    # 5/12 - 2/3 = -1/4; s1 flat -> 0; s2 has an error row -> left out of every seed
    arm += _curve(s0, {0.0: [1], 0.01: [1, 0], 0.03: [0, 0]}, 1) + _curve(s1, full, 1)
    arm += [_row(s2, 0.0, True, 1), _row(s2, 0.03, False, 1, status="error")]
    g = seed_state_gains(arm, base)
    assert g["gains"] == pytest.approx([1 / 3, 0.0, -1 / 4, 0.0])
    assert g["train_seeds"].tolist() == [0, 0, 1, 1]
    assert g["states"].tolist() == [s0, s1, s0, s1] and g["tasks"].tolist() == ["lift"] * 4
    assert (g["left_out_states"], g["unpaired_seeds"]) == (1, 0)
    r = seed_state_bootstrap(g["gains"], g["train_seeds"], g["states"], g["tasks"])
    # per seed: (1/3 + 0) / 2 = 1/6 and (-1/4 + 0) / 2 = -1/8; mean (1/6 - 1/8) / 2 = 1/48
    assert r["per_seed"] == pytest.approx({0: 1 / 6, 1: -1 / 8})
    assert r["estimate"] == pytest.approx(1 / 48)


def test_seed_state_gains_pairs_twin_seeds():
    full, half = {0.0: [1], 0.03: [1]}, {0.0: [1], 0.03: [0]}
    arm = _curve("s", full, 0) + _curve("s", full, 1)
    twin = _curve("s", half, 0) + _curve("s", full, 1) + _curve("s", half, 2)
    g = seed_state_gains(arm, twin)
    # AUC over {0, 0.03}: full 1, half (1 + 0) / 2 = 0.5. Seed 0: 1 - 0.5; seed 1: 1 - 1;
    # twin seed 2 has no arm seed -> unpaired
    assert g["gains"] == pytest.approx([0.5, 0.0]) and g["unpaired_seeds"] == 1
    with pytest.raises(ValueError, match="no train_seed of rows_arm"):
        seed_state_gains(_curve("s", full, 5), twin)
    with pytest.raises(ValueError, match="rows_other is empty"):
        seed_state_gains(arm, [])
    with pytest.raises(ValueError, match="must be distinct and contain 0 and upper=0.1"):
        seed_state_gains(arm, twin, upper=0.1)
    with pytest.raises(ValueError, match="no state has a full ok grid"):
        seed_state_gains(_curve("s", full, 0), _curve("t", full, 0))


def test_seed_state_gains_clean_only_keeps_per_seed_clean_states():
    full, half = {0.0: [1], 0.03: [1]}, {0.0: [1], 0.03: [0]}
    fail = {0.0: [0], 0.03: [1]}
    base = _curve("a", half) + _curve("b", half) + _curve("c", fail)
    # seed 0: a full (kept, gain 1 - 0.5), b fails clean (dropped), c: base fails clean (dropped)
    arm = _curve("a", full, 0) + _curve("b", fail, 0) + _curve("c", full, 0)
    # seed 1: a half (kept, gain 0), b full (kept, gain 0.5)
    arm += _curve("a", half, 1) + _curve("b", full, 1) + _curve("c", full, 1)
    g = seed_state_gains(arm, base, clean_only=True)
    assert g["train_seeds"].tolist() == [0, 1, 1]
    assert g["states"].tolist() == ["a", "a", "b"]
    assert g["gains"] == pytest.approx([0.5, 0.0, 0.5])
    r = seed_state_bootstrap(g["gains"], g["train_seeds"], g["states"], design="nested")
    # per seed: 0.5 and (0 + 0.5) / 2 = 0.25; mean 0.375
    assert r["per_seed"] == pytest.approx({0: 0.5, 1: 0.25})
    assert r["estimate"] == pytest.approx(0.375)
    with pytest.raises(ValueError, match="solved clean by both sides in any"):
        seed_state_gains(_curve("c", full, 0), _curve("c", fail), clean_only=True)


def test_paired_state_curves_common_grid_and_states():
    a = _curve("s1", {0.0: [1], 0.03: [1, 0], 0.1: [0]}) + _curve("s0", {0.0: [0], 0.03: [1]})
    b = _curve("s0", {0.0: [1], 0.03: [0]}) + _curve("s1", {0.0: [1], 0.03: [1]})
    b += _curve("s9", {0.0: [1], 0.03: [1]})  # only on side b
    c = paired_state_curves(a, b)
    assert c["sigmas"].tolist() == [0.0, 0.03]  # 0.1 ran on side a only
    assert c["states"].tolist() == ["s0", "s1"] and c["left_out"] == 1
    assert c["a"].tolist() == [[0.0, 1.0], [1.0, 0.5]] and c["b"].tolist() == [[1, 0], [1, 1]]


# ---- 2. one-sided non-inferiority of the clean rate ---------------------------------------------


def _pairs(both: int, n_drop: int, n_rise: int, neither: int = 0):
    """(base, stage) clean outcomes with the given 2x2 cells."""
    base = [1] * both + [1] * n_drop + [0] * n_rise + [0] * neither
    stage = [1] * both + [0] * n_drop + [1] * n_rise + [0] * neither
    return np.array(base, dtype=bool), np.array(stage, dtype=bool)


def test_tango_matches_published_interval():
    # Fagerland, Lydersen & Laake (2017) ch. 8, Cavo et al. (2012) table [[59, 6], [16, 80]]:
    # Tango asymptotic score 95% CI (two-sided) -0.0621 (-0.1240 to -0.0054); its upper limit is
    # the one-sided 97.5% bound.
    r = clean_drop_upper(*_pairs(59, 6, 16, 80), confidence=0.975)
    assert r["drop"] == pytest.approx(-10 / 161)
    assert r["upper"] == pytest.approx(-0.0054, abs=5e-5)
    assert (r["n"], r["n_drop"], r["n_rise"], r["method"]) == (161, 6, 16, "tango_score")


def test_tango_without_rises_is_wilson_upper():
    # n_rise = 0: T(d) = (b - n d) / sqrt(n d (1 - d)) = -z is the Wilson quadratic in d, so the
    # bound is the Wilson upper limit of b/n. n = 20, b = 2: p = 0.1, z^2 = 2.70554,
    # (p + z^2/40 + z sqrt(p(1-p)/20 + z^2/1600)) / (1 + z^2/20)
    # = (0.1 + 0.067639 + 1.644854 * 0.078683) / 1.135277 = 0.26166
    z = Z95
    p, n = 0.1, 20
    wilson = (p + z * z / (2 * n) + z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (
        1 + z * z / n
    )
    r = clean_drop_upper(*_pairs(18, 2, 0))
    assert r["upper"] == pytest.approx(wilson, abs=1e-9) and round(r["upper"], 4) == 0.2617


def test_no_discordant_pairs_bound_is_z2_over_n_plus_z2():
    # b = c = 0: T(d) = -sqrt(n d / (1 - d)) = -z -> d = z^2 / (n + z^2), whatever the
    # concordant split. n = 30: 2.70554 / 32.70554 = 0.0827 (> 0.05: 30 matched states cannot
    # show non-inferiority at a 5-point margin); n = 64: 0.0406 (holds). Needs n >= 52.
    for n, expected, held in [(30, 0.0827, False), (64, 0.0406, True)]:
        for both in (n, n - 10):
            r = clean_drop_upper(*_pairs(both, 0, 0, n - both))
            assert r["drop"] == 0.0
            assert r["upper"] == pytest.approx(Z95**2 / (n + Z95**2), abs=1e-9)
            assert round(r["upper"], 4) == expected and clean_held(r["upper"]) is held
    assert clean_held(clean_drop_upper(*_pairs(52, 0, 0))["upper"])
    assert not clean_held(clean_drop_upper(*_pairs(51, 0, 0))["upper"])


def test_bound_solves_the_score_equation():
    # independent evaluation of Tango's statistic at the returned bound: n = 64, b = 3, c = 8
    n, b, c = 64, 3, 8
    d = clean_drop_upper(*_pairs(n - b - c, b, c))["upper"]
    w = (2 * n - b + c) * d - b - c
    q = (math.sqrt(w * w + 8 * n * c * d * (1 - d)) - w) / (4 * n)
    t = (b - c - n * d) / math.sqrt(n * (2 * q + d * (1 - d)))
    assert t == pytest.approx(-Z95, abs=1e-8)
    assert -5 / 64 < d < 0.05


def test_rises_hold_and_drops_fail():
    up = clean_drop_upper(*_pairs(59, 0, 5))  # R_0 +5/64: bound below 0
    assert up["drop"] == pytest.approx(-5 / 64) and up["drop"] < up["upper"] < 0
    assert clean_held(up["upper"])
    small = clean_drop_upper(*_pairs(29, 0, 1))  # one rise in 30: bound 0.052 > 0.05
    assert not clean_held(small["upper"])
    assert clean_held(small["upper"], drop=small["drop"])  # a rise holds given the estimate
    tie = clean_drop_upper(*_pairs(40, 0, 0))  # nothing changed on 40 states: bound 0.063
    assert round(tie["upper"], 4) == round(Z95**2 / (40 + Z95**2), 4) == 0.0634
    assert not clean_held(tie["upper"]) and clean_held(tie["upper"], drop=tie["drop"])
    one = clean_drop_upper(*_pairs(39, 1, 0))  # one drop in 40: not shown at 0.05
    assert not clean_held(one["upper"], drop=one["drop"])
    down = clean_drop_upper(*_pairs(60, 4, 0))  # 4 drops in 64
    assert down["upper"] > 4 / 64 and not clean_held(down["upper"], drop=down["drop"])
    assert clean_drop_upper(*_pairs(0, 3, 0))["upper"] == 1.0  # every state dropped
    assert clean_held(0.05) and clean_held(0.0, margin=0.0) and not clean_held(0.051)


def test_more_drops_raise_the_bound():
    bounds = [clean_drop_upper(*_pairs(64 - b, b, 0))["upper"] for b in range(5)]
    assert all(x < y for x, y in zip(bounds, bounds[1:], strict=False))


def test_clean_bound_errors_name_the_argument():
    cases = [
        (([1, 0.5], [1, 1]), {}, "base must be 0/1"),
        (([1, 1], [1, 2]), {}, "stage must be 0/1"),
        (([1, 1], [1]), {}, "mismatched lengths"),
        (([], []), {}, "base is empty"),
        (([1], [1]), {"confidence": 0.4}, r"confidence must be in \(0.5, 1\)"),
    ]
    for args, kw, match in cases:
        with pytest.raises(ValueError, match=match) as e:
            clean_drop_upper(*args, **kw)
        assert _one_line(e).startswith("clean_drop_upper: ")
    for kw, match in [
        ({"drop_upper": float("nan")}, "drop_upper must be finite"),
        ({"drop_upper": 0.0, "margin": -0.1}, "margin must be in"),
        ({"drop_upper": 0.0, "drop": float("inf")}, "drop must be finite"),
    ]:
        with pytest.raises(ValueError, match=match) as e:
            clean_held(**kw)
        assert _one_line(e).startswith("clean_held: ")


# ---- 3. clean-conditioned AUC gain ---------------------------------------------------------------

SIG = [0.0, 0.01, 0.03]


def test_clean_conditioned_gain_hand_computed():
    # per-state R_sigma at 0, 0.01, 0.03; AUC = (0.01 (r0 + r1)/2 + 0.02 (r1 + r2)/2) / 0.03
    a = [[1, 1, 1], [1, 1, 0.5], [0, 1, 1], [1, 1, 1]]
    b = [[1, 1, 0], [1, 0.5, 0], [1, 1, 1], [0, 0, 0]]
    # kept: states 0, 1 (state 2 fails clean under a, state 3 under b)
    # state 0: a 1, b (0.01 + 0.01) / 0.03 = 2/3 -> 1/3
    # state 1: a (0.01 + 0.015) / 0.03 = 5/6, b (0.0075 + 0.005) / 0.03 = 5/12 -> 5/12
    # gain (1/3 + 5/12) / 2 = 3/8; a draw of 2 states gives 1/3, 3/8 or 5/12 (1/4, 1/2, 1/4)
    r = clean_conditioned_gain(SIG, a, b)
    assert r["estimate"] == pytest.approx(3 / 8)
    assert r["low"] == pytest.approx(1 / 3) and r["high"] == pytest.approx(5 / 12)
    assert (r["n_kept"], r["n_states"]) == (2, 4)
    assert r["auc_a"] == pytest.approx((1 + 5 / 6) / 2)
    assert r["auc_b"] == pytest.approx((2 / 3 + 5 / 12) / 2)
    # the grid in another order gives the same answer
    perm = [2, 0, 1]
    r2 = clean_conditioned_gain([SIG[i] for i in perm], np.array(a)[:, perm], np.array(b)[:, perm])
    assert (r2["estimate"], r2["low"], r2["high"]) == (r["estimate"], r["low"], r["high"])


def test_clean_conditioned_single_state_and_fractional_clean():
    # state 1's clean rate 0.5 (two clean seeds, one failed) is not kept: only state 0 is
    a = [[1, 0.5, 0.5], [0.5, 1, 1]]
    b = [[1, 0.5, 0.0], [1, 1, 1]]
    r = clean_conditioned_gain(SIG, a, b, n_boot=200)
    # state 0: a (0.0075 + 0.01) / 0.03 = 7/12, b (0.0075 + 0.005) / 0.03 = 5/12 -> 1/6
    assert r["n_kept"] == 1
    assert r["estimate"] == r["low"] == r["high"] == pytest.approx(1 / 6)


def test_clean_conditioned_empty_kept_set_raises():
    with pytest.raises(ValueError, match="no state kept") as e:
        clean_conditioned_gain(SIG, [[0, 1, 1], [1, 1, 1]], [[1, 1, 1], [0, 0, 0]])
    assert _one_line(e).startswith("clean_conditioned_gain: ")


def test_clean_conditioned_deterministic():
    rng = np.random.default_rng(1)
    a, b = rng.random((40, 3)), rng.random((40, 3))
    a[:, 0], b[:, 0] = 1.0, (rng.random(40) < 0.8).astype(float)
    r1 = clean_conditioned_gain(SIG, a, b, n_boot=1000, seed=3)
    assert r1 == clean_conditioned_gain(SIG, a, b, n_boot=1000, seed=3)
    r3 = clean_conditioned_gain(SIG, a, b, n_boot=1000, seed=4)
    assert (r1["low"], r1["high"]) != (r3["low"], r3["high"])


def test_clean_conditioned_errors_name_the_argument():
    ok = [[1, 1, 1]]
    cases = [
        (([0.0, 0.01], ok, ok), {}, "sigmas"),
        (([0.01, 0.03, 0.1], ok, ok), {}, "sigmas"),
        ((SIG, ok, [[1, 1]]), {}, r"rates_b must be \(n_states, 3\)"),
        ((SIG, [[1, 1, 2]], ok), {}, r"rates_a must be rates in \[0, 1\]"),
        ((SIG, ok, [[1, 1, 1]] * 2), {}, "mismatched lengths"),
        ((SIG, ok, ok), {"upper": -1.0}, "upper must be positive"),
        ((SIG, ok, ok), {"n_boot": 0}, "n_boot"),
    ]
    for args, kw, match in cases:
        with pytest.raises(ValueError, match=match) as e:
            clean_conditioned_gain(*args, **kw)
        assert _one_line(e).startswith("clean_conditioned_gain: ")
