"""Normalisation statistics of a BC dataset, in LeRobot's ``dataset_stats`` format.

Shared by the LeRobot adapter (a fresh policy's normalisers) and the BC trainer
(``update_stats``); a BC dataset is a dict of numpy arrays, one row per frame (see
``crest_train.policies.bc``). Image keys (``observation.images.<camera>``, uint8 (N, H, W, 3))
get per-channel stats in [0, 1] units, shaped (3, 1, 1), as LeRobot's ``compute_stats`` gives
them for a LeRobotDataset's images.
"""

from __future__ import annotations

import numpy as np

ACTION = "action"
"""The action key of a BC dataset and of a LeRobot batch."""

IMAGE_PREFIX = "observation.images."
"""The key prefix of camera images in BC datasets and observations."""


def feature_keys(data: dict[str, np.ndarray]) -> list[str]:
    """The ``observation.*`` and ``action`` keys of a BC dataset (2-D float arrays)."""
    return sorted(
        k for k, v in data.items() if (k.startswith("observation.") or k == ACTION) and v.ndim == 2
    )


def image_keys(data: dict[str, np.ndarray]) -> list[str]:
    """The ``observation.images.*`` keys of a BC dataset, sorted.

    Raises:
        ValueError: an image array is not uint8 (N, H, W, 3) (names the key, shape and dtype).
    """
    keys = sorted(k for k in data if k.startswith(IMAGE_PREFIX))
    for key in keys:
        arr = data[key]
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise ValueError(
                f"{key}: BC images must be uint8 (N, H, W, 3), got {arr.shape} {arr.dtype}"
            )
    return keys


def compute_stats(
    data: dict[str, np.ndarray], min_std: float = 1e-3
) -> dict[str, dict[str, np.ndarray]]:
    """Per-feature statistics in LeRobot's ``dataset_stats`` format.

    Args:
        data: BC dataset; every ``observation.*`` / ``action`` array (N, D) gets stats, and
            every image array ``observation.images.*`` uint8 (N, H, W, 3) per-channel ones.
        min_std: Floor on ``std`` and on half the ``max - min`` range (feature units, e.g.
            metres), so a feature that never moves in the demos (a cube that never rotates) does
            not get a 1e8 normalisation gain. Images are not floored (LeRobot's image stats
            are not either; its normaliser adds its own epsilon).

    Returns:
        key -> {"mean", "std", "min", "max", "q01", "q99": float32 (D,) or, for images,
        (3, 1, 1) in [0, 1] units, "count": int64 (1,)}; an image's count is its frames N.
    """
    stats = {
        key: _feature_stats(np.asarray(data[key], np.float64), min_std)
        for key in feature_keys(data)
    }
    stats.update({key: image_stats(data[key]) for key in image_keys(data)})
    return stats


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


def image_stats(images: np.ndarray, chunk: int = 256) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 images over all frames and pixels, in [0, 1] units.

    Computed exactly from per-channel histograms of the 256 pixel values, ``chunk`` frames at a
    time, so no float copy of the images is ever made. Quantiles are numpy's default (linear)
    quantiles of all the pixel values of a channel.

    Args:
        images: uint8 (N, H, W, 3).
        chunk: Frames per histogram pass.

    Returns:
        {"mean", "std", "min", "max", "q01", "q99": float32 (3, 1, 1), "count": int64 (1,)}.
    """
    counts = np.zeros((3, 256), np.int64)
    for i in range(0, len(images), chunk):
        block = images[i : i + chunk].reshape(-1, 3)
        for c in range(3):
            counts[c] += np.bincount(block[:, c], minlength=256)
    values = np.arange(256, dtype=np.float64) / 255.0
    total = counts.sum(1)
    mean = counts @ values / total
    var = counts @ values**2 / total - mean**2
    present = counts > 0
    stats = {
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
        "min": np.array([values[p].min() for p in present]),
        "max": np.array([values[p].max() for p in present]),
        "q01": np.array([_hist_quantile(h, values, 0.01) for h in counts]),
        "q99": np.array([_hist_quantile(h, values, 0.99) for h in counts]),
    }
    out = {k: v.reshape(3, 1, 1).astype(np.float32) for k, v in stats.items()}
    out["count"] = np.array([len(images)], dtype=np.int64)
    return out


def _hist_quantile(counts: np.ndarray, values: np.ndarray, q: float) -> float:
    """The linear (numpy default) quantile ``q`` of the sample that histogram ``counts`` holds."""
    position = q * (counts.sum() - 1)
    cumulative = np.cumsum(counts)
    lo, frac = int(np.floor(position)), position - np.floor(position)
    below = values[np.searchsorted(cumulative, lo, side="right")]
    above = values[np.searchsorted(cumulative, lo + 1, side="right")] if frac > 0 else below
    return float(below + frac * (above - below))
