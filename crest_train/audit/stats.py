"""Audit statistics: pure functions over counts, rates and rows.

All rates are fractions in [0, 1]; sigmas are in the perturbation family's unit (radians for
``robot_joint``, metres for ``object_xy``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as _scipy_stats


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

    Args:
        sigmas: grid including 0.
        rates: R_sigma, fractions.
        alpha: fraction of the clean rate that still counts as recovered.

    Returns:
        The largest qualifying sigma (0.0 if only the clean point qualifies).
    """
    s, r = _sorted_curve(sigmas, rates)
    if not np.any(s == 0.0):
        raise ValueError(f"recovery_radius: the sigma grid {s.tolist()} must contain 0")
    r0 = float(r[s == 0.0][0])
    ok = s[r >= alpha * r0 - 1e-12]
    return float(ok.max())
