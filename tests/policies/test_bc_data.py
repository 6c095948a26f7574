import numpy as np
import pytest

from crest_train.policies.bc import episode_bounds, make_windowed_data, window_index
from crest_train.policies.stats import compute_stats


def test_window_index_clamps_to_episode_and_flags_pads():
    # two episodes: rows 0-2 and 3-4
    data = {"action": np.zeros((5, 1), np.float32), "episode_index": np.array([0, 0, 0, 1, 1])}
    start, end = episode_bounds(data)
    assert start.tolist() == [0, 0, 0, 3, 3] and end.tolist() == [2, 2, 2, 4, 4]
    index, pad = window_index(start, end, [0, 1, 2])
    assert index.tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]
    assert pad.tolist() == [
        [False, False, False],
        [False, False, True],
        [False, True, True],
        [False, False, True],
        [False, True, True],
    ]
    index, pad = window_index(start, end, [-1, 0])
    assert index.tolist() == [[0, 0], [0, 1], [1, 2], [3, 3], [3, 4]]
    assert pad[:, 0].tolist() == [True, False, False, True, False]


def test_windowed_batch_shapes():
    n = 6
    data = {
        "observation.state": np.arange(n, dtype=np.float32)[:, None],
        "action": np.arange(n, dtype=np.float32)[:, None] * 10,
        "episode_index": np.array([0, 0, 0, 1, 1, 1]),
    }
    w = make_windowed_data(data, ["observation.state"], [-1, 0], [0, 1, 2])
    import torch

    batch = w.sample(torch.tensor([2, 3]))
    assert batch["observation.state"][:, :, 0].tolist() == [[1, 2], [3, 3]]
    assert batch["action"][:, :, 0].tolist() == [[20, 20, 20], [30, 40, 50]]
    assert batch["action_is_pad"].tolist() == [[False, True, True], [False, False, False]]


def test_unordered_frames_rejected():
    data = {
        "action": np.zeros((3, 1), np.float32),
        "episode_index": np.array([0, 0, 0]),
        "frame_index": np.array([0, 2, 1]),
    }
    with pytest.raises(ValueError, match="frame_index"):
        episode_bounds(data)
    with pytest.raises(ValueError, match="contiguous"):
        episode_bounds({"action": np.zeros((3, 1)), "episode_index": np.array([0, 1, 0])})


def test_compute_stats_values_and_floor():
    x = np.array([[0.0, 5.0], [2.0, 5.0]], np.float32)
    stats = compute_stats({"observation.state": x, "action": x}, min_std=1e-3)
    s = stats["observation.state"]
    np.testing.assert_allclose(s["mean"], [1.0, 5.0])
    np.testing.assert_allclose(s["std"], [1.0, 1e-3])  # constant column floored
    np.testing.assert_allclose(s["min"], [0.0, 5.0 - 1e-3])
    np.testing.assert_allclose(s["max"], [2.0, 5.0 + 1e-3])
    assert s["count"].tolist() == [2] and set(stats) == {"observation.state", "action"}
