"""Normalisation statistics of a BC dataset, in LeRobot's ``dataset_stats`` format.

Shared by the LeRobot adapter (a fresh policy's normalisers) and the BC trainer
(``update_stats``); a BC dataset is a dict of numpy arrays, one row per frame (see
``crest_train.policies.bc``).
"""

from __future__ import annotations

import numpy as np

ACTION = "action"
"""The action key of a BC dataset and of a LeRobot batch."""


def feature_keys(data: dict[str, np.ndarray]) -> list[str]:
    """The ``observation.*`` and ``action`` keys of a BC dataset (2-D float arrays)."""
    return sorted(
        k for k, v in data.items() if (k.startswith("observation.") or k == ACTION) and v.ndim == 2
    )


def compute_stats(
    data: dict[str, np.ndarray], min_std: float = 1e-3
) -> dict[str, dict[str, np.ndarray]]:
    """Per-feature statistics in LeRobot's ``dataset_stats`` format.

    Args:
        data: BC dataset; every ``observation.*`` / ``action`` array (N, D) gets stats.
        min_std: Floor on ``std`` and on half the ``max - min`` range (feature units, e.g.
            metres), so a feature that never moves in the demos (a cube that never rotates) does
            not get a 1e8 normalisation gain.

    Returns:
        key -> {"mean", "std", "min", "max", "q01", "q99": float32 (D,), "count": int64 (1,)}.
    """
    return {
        key: _feature_stats(np.asarray(data[key], np.float64), min_std)
        for key in feature_keys(data)
    }


def _feature_stats(x: np.ndarray, min_std: float) -> dict[str, np.ndarray]:
    lo, hi = x.min(0), x.max(0)
    mid = (lo + hi) / 2
    narrow = hi - lo < 2 * min_std
    lo, hi = np.where(narrow, mid - min_std, lo), np.where(narrow, mid + min_std, hi)
    stats = {
        "mean": x.mean(0),
        "std": np.maximum(x.std(0), min_std),
        "min": lo,
        "max": hi,
        "q01": np.quantile(x, 0.01, axis=0),
        "q99": np.quantile(x, 0.99, axis=0),
    }
    out = {k: v.astype(np.float32) for k, v in stats.items()}
    out["count"] = np.array([len(x)], dtype=np.int64)
    return out
