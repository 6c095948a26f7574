import math

import pytest

from crest_train.audit.stats import recovery_radius, small_disturbance_auc, wilson_interval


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
