"""BC data with camera images: per-channel stats, uint8 storage, batch conversion, features."""

import numpy as np
import pytest
import torch

from crest_train.policies import POLICIES
from crest_train.policies.bc import make_windowed_data, policy_windowed_data, train_bc
from crest_train.policies.stats import compute_stats, image_keys

CAMS = ("observation.images.agentview", "observation.images.wrist")


def image_data(n_episodes=4, ep_len=10, size=8, seed=0):
    """Random BC data: state (N, 9), two uint8 cameras (N, size, size, 3), actions (N, 7)."""
    rng = np.random.default_rng(seed)
    n = n_episodes * ep_len
    data = {
        "observation.state": rng.normal(size=(n, 9)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        "episode_index": np.repeat(np.arange(n_episodes), ep_len).astype(np.int64),
        "frame_index": np.tile(np.arange(ep_len), n_episodes).astype(np.int64),
    }
    for i, key in enumerate(CAMS):
        # channel c of camera i spans [40 c, 40 c + 100 + 50 i): distinct per-channel stats
        low = np.array([0, 40, 80])
        high = low + 100 + 50 * i
        data[key] = rng.integers(low, high, size=(n, size, size, 3)).astype(np.uint8)
    return data


def test_image_stats_per_channel_in_unit_range():
    data = image_data()
    stats = compute_stats(data)
    for key in CAMS:
        x = data[key].astype(np.float64) / 255.0
        want = {
            "mean": x.mean((0, 1, 2)),
            "std": x.std((0, 1, 2)),
            "min": x.min((0, 1, 2)),
            "max": x.max((0, 1, 2)),
            "q01": np.quantile(x.reshape(-1, 3), 0.01, axis=0),
            "q99": np.quantile(x.reshape(-1, 3), 0.99, axis=0),
        }
        for name, value in want.items():
            got = stats[key][name]
            assert got.shape == (3, 1, 1) and got.dtype == np.float32, name
            np.testing.assert_allclose(got.reshape(3), value, rtol=0, atol=1e-6, err_msg=name)
        assert stats[key]["count"].tolist() == [len(x)]
        assert stats[key]["min"].min() >= 0.0 and stats[key]["max"].max() <= 1.0
    # channels differ (the data's ranges differ per channel), so stats are not pooled
    assert len(set(stats[CAMS[0]]["mean"].reshape(3).round(3))) == 3
    # the state stats are what they were: (D,) per feature
    assert stats["observation.state"]["mean"].shape == (9,)


def test_non_uint8_images_are_refused():
    data = image_data()
    data[CAMS[0]] = data[CAMS[0]].astype(np.float32)
    with pytest.raises(ValueError, match="agentview.*uint8"):
        image_keys(data)
    with pytest.raises(ValueError, match="agentview.*uint8"):
        make_windowed_data(data, ["observation.state", CAMS[0]], None, [0, 1])


def test_images_stay_uint8_and_only_the_batch_is_float():
    # 2000 frames x 2 cameras x 64 x 64 x 3: 49 MB as uint8, 197 MB as float32
    n = 2000
    rng = np.random.default_rng(1)
    data = {
        "observation.state": rng.normal(size=(n, 9)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        "episode_index": np.repeat(np.arange(40), 50).astype(np.int64),
        "frame_index": np.tile(np.arange(50), 40).astype(np.int64),
    }
    for key in CAMS:
        data[key] = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
    w = make_windowed_data(data, ["observation.state", *CAMS], None, list(range(8)))
    for key in CAMS:
        assert w.tensors[key].dtype == torch.uint8
        assert np.shares_memory(w.tensors[key].numpy(), data[key])  # no copy at all
    rows = torch.tensor([0, 5, 1999])
    batch = w.sample(rows)
    for key in CAMS:
        img = batch[key]
        assert img.shape == (3, 3, 64, 64) and img.dtype == torch.float32
        want = data[key][rows.numpy()].transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        np.testing.assert_array_equal(img.numpy(), want)
    assert batch["action"].shape == (3, 8, 7)
    assert batch["action_is_pad"][2].tolist() == [False] + [True] * 7  # last frame of episode


def test_image_history_windows():
    data = image_data(n_episodes=2, ep_len=5)
    w = make_windowed_data(data, ["observation.state", CAMS[1]], [-2, -1, 0], [0, 1])
    batch = w.sample(torch.tensor([5, 7]))  # first and third frame of episode 1
    img = batch[CAMS[1]]
    assert img.shape == (2, 3, 3, 8, 8)
    frames = data[CAMS[1]].transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    np.testing.assert_array_equal(img[0].numpy(), frames[[5, 5, 5]])  # padded by the first frame
    np.testing.assert_array_equal(img[1].numpy(), frames[[5, 6, 7]])
    assert batch[f"{CAMS[1]}_is_pad"].tolist() == [[True, True, False], [False, False, False]]


def test_images_become_visual_features_with_channel_stats():
    from lerobot.configs import FeatureType

    data = image_data(size=12)
    policy = POLICIES.make("crest_mlp", data=data, image_channels=(8,), image_strides=(2,))
    feats = policy.config.input_features
    assert {k: (f.type, f.shape) for k, f in feats.items() if k in CAMS} == {
        k: (FeatureType.VISUAL, (3, 12, 12)) for k in CAMS
    }
    assert "observation.environment_state" not in feats  # the data has none
    w = policy_windowed_data(policy, data)
    assert all(w.tensors[k].dtype == torch.uint8 for k in CAMS)
    losses = train_bc(policy, data, steps=3, batch_size=8, progress=False)
    assert len(losses) == 3 and np.isfinite(losses).all()


def test_stats_without_image_shapes_are_refused():
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    data = image_data(size=12)
    stats = compute_stats(data)
    with pytest.raises(ValueError, match="image_shapes"):
        LeRobotPolicy.from_config("crest_mlp", stats)
    shapes = {k: (3, 12, 12) for k in CAMS}
    policy = LeRobotPolicy.from_config(
        "crest_mlp", stats, image_shapes=shapes, image_channels=(8,), image_strides=(2,)
    )
    assert policy.config.input_features[CAMS[0]].shape == (3, 12, 12)


def test_act_normalises_images_with_channel_stats():
    data = image_data(size=32)
    policy = POLICIES.make("act", data=data, chunk_size=4, n_action_steps=4)
    assert policy.config.pretrained_backbone_weights is None
    stats = compute_stats(data)[CAMS[0]]
    raw = torch.as_tensor(data[CAMS[0]][:4]).permute(0, 3, 1, 2).float() / 255.0
    out = policy.preprocessor({CAMS[0]: raw})[CAMS[0]]
    want = (raw - torch.as_tensor(stats["mean"])) / (torch.as_tensor(stats["std"]) + 1e-8)
    torch.testing.assert_close(out, want, atol=1e-5, rtol=1e-5)
    # normalised per channel: roughly zero-mean, unit-std over the whole dataset
    assert out.mean().abs() < 0.2 and abs(float(out.std()) - 1.0) < 0.2
    losses = train_bc(policy, data, steps=2, batch_size=4, progress=False)
    assert np.isfinite(losses).all()
