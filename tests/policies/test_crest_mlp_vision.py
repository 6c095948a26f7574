"""``crest_mlp`` with camera images: encoder, augmentation, ``needs_images``, presets."""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import crest_train
from crest_train.policies import POLICIES
from crest_train.policies.bc import train_bc

CAMS = ("observation.images.agentview", "observation.images.wrist")
STATE = "observation.state"
CONF = Path(crest_train.__file__).parent / "conf" / "policy"
TINY = {
    "hidden_dims": (64, 64),
    "image_channels": (8, 16),
    "image_strides": (2, 1),
    "image_keypoints": 8,
    "image_feature_dim": 16,
}
"""A crest_mlp image encoder small enough for unit tests (~10 ms per step at 24 px)."""


def square_data(n_episodes=20, ep_len=20, size=24, seed=0):
    """BC data whose actions depend on the images only.

    A bright 4x4 square sits at a random place of camera 0 (camera 1 is noise); action[0:2] is
    the square's (column, row) centre in [-1, 1], the other action dims are 0; the state is
    noise.
    """
    rng = np.random.default_rng(seed)
    n = n_episodes * ep_len
    images = rng.integers(0, 60, (n, size, size, 3), dtype=np.uint8)
    rows, cols = rng.integers(0, size - 4, n), rng.integers(0, size - 4, n)
    for i in range(n):
        images[i, rows[i] : rows[i] + 4, cols[i] : cols[i] + 4] = 255
    action = np.zeros((n, 7), np.float32)
    action[:, 0] = (cols + 2) / size * 2 - 1
    action[:, 1] = (rows + 2) / size * 2 - 1
    return {
        STATE: rng.normal(size=(n, 9)).astype(np.float32),
        CAMS[0]: images,
        CAMS[1]: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        "action": action,
        "episode_index": np.repeat(np.arange(n_episodes), ep_len).astype(np.int64),
        "frame_index": np.tile(np.arange(ep_len), n_episodes).astype(np.int64),
    }


@pytest.fixture(scope="module")
def data():
    return square_data()


def obs(data, rows):
    return {k: data[k][rows] for k in (STATE, *CAMS)}


def test_state_only_weights_are_the_plain_mlp(bc_data):
    from crest_train.policies.crest_mlp.modeling_crest_mlp import build_mlp

    policy = POLICIES.make("crest_mlp", data=bc_data, seed=7, chunk_size=3, n_action_steps=2)
    state = policy.model.state_dict()
    assert all(k.startswith("net.") for k in state)  # no image encoder, no extra buffer
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(7)
        net = build_mlp(19, 3 * 7, policy.config)  # what the state-only model always drew
    for key, value in net.state_dict().items():
        torch.testing.assert_close(state[f"net.{key}"], value, rtol=0, atol=0)
    assert policy.needs_images().tolist() == [False]


def test_vision_policy_learns_from_the_image(data):
    policy = POLICIES.make("crest_mlp", data=data, **TINY)
    assert sorted(policy.model.image_encoders) == ["0", "1"]  # one encoder per camera
    losses = train_bc(policy, data, steps=200, batch_size=32, lr=3e-3, progress=False)
    held_out = square_data(n_episodes=4, seed=1)
    policy.reset(80)
    pred = policy.act(obs(held_out, slice(0, 80)))
    target = held_out["action"][:80]
    err = ((pred[:, :2] - target[:, :2]) ** 2).mean()
    # predicting the mean scores var ~0.28; the state (noise) cannot do better than that
    assert err < 0.25 * target[:, :2].var(), (err, losses[-5:])


def test_image_features_do_not_couple_batch_rows(data):
    policy = POLICIES.make("crest_mlp", data=data, **TINY)
    policy.model.train()  # no BatchNorm: even in train mode rows are independent
    raw = {k: torch.as_tensor(data[k][:4]).permute(0, 3, 1, 2) / 255.0 for k in CAMS}
    batch = policy.preprocessor({STATE: torch.as_tensor(data[STATE][:4]), **raw})
    batch = {k: batch[k] for k in (STATE, *CAMS)}
    full = policy.model._predict(batch)
    other = {k: v.clone() for k, v in batch.items()}
    for k in CAMS:
        other[k][1:] = 0.0
    torch.testing.assert_close(policy.model._predict(other)[0], full[0], rtol=0, atol=0)


@pytest.mark.parametrize(
    "field,value",
    [
        ("image_channels", ()),
        ("image_strides", (2,)),
        ("image_strides", (2, 0)),
        ("image_group_norm_groups", 3),
        ("image_pooling", "max"),
        ("image_keypoints", 0),
        ("image_feature_dim", 0),
        ("image_random_shift", -1),
    ],
)
def test_encoder_config_is_validated(field, value):
    from crest_train.policies.crest_mlp import CrestMLPConfig

    fields = {"image_channels": (8, 16), "image_strides": (2, 1), field: value}
    with pytest.raises(ValueError, match=field):
        CrestMLPConfig(**fields)


def test_shared_encoder_needs_one_image_shape(data):
    policy = POLICIES.make("crest_mlp", data=data, image_shared_encoder=True, **TINY)
    assert list(policy.model.image_encoders) == ["shared"]
    odd = dict(data)
    odd[CAMS[1]] = odd[CAMS[1]][:, :16]
    with pytest.raises(ValueError, match="image_shared_encoder"):
        POLICIES.make("crest_mlp", data=odd, image_shared_encoder=True, **TINY)


@pytest.mark.parametrize("pooling", ["spatial_softmax", "avg", "flatten"])
def test_group_norm_and_pooling_variants_train(data, pooling):
    policy = POLICIES.make(
        "crest_mlp", data=data, **{**TINY, "image_group_norm_groups": 4, "image_pooling": pooling}
    )
    norms = [m for m in policy.model.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert len(norms) == 2 * len(TINY["image_channels"])
    losses = train_bc(policy, data, steps=60, batch_size=16, lr=3e-3, progress=False)
    assert np.mean(losses[-10:]) < np.mean(losses[:10])


def test_random_shift_is_a_seeded_crop_of_the_padded_image():
    from crest_train.policies.crest_mlp.modeling_crest_mlp import random_shift

    torch.manual_seed(0)
    images = torch.rand(6, 2, 3, 10, 10)
    torch.manual_seed(5)
    out = random_shift(images, 2)
    torch.manual_seed(5)
    torch.testing.assert_close(random_shift(images, 2), out, rtol=0, atol=0)
    padded = torch.nn.functional.pad(images.flatten(1, 2), (2, 2, 2, 2), mode="replicate")
    shifts = set()
    for i in range(6):
        found = [
            (y, x)
            for y in range(5)
            for x in range(5)
            if torch.equal(out[i].flatten(0, 1), padded[i, :, y : y + 10, x : x + 10])
        ]
        assert found, f"sample {i} is no crop of its padded image (both frames, one shift)"
        shifts.add(found[0])
    assert len(shifts) > 1


def test_shift_trains_deterministically_and_never_in_eval(data):
    def trained():
        policy = POLICIES.make("crest_mlp", data=data, image_random_shift=2, **TINY)
        train_bc(policy, data, steps=5, batch_size=8, seed=3, progress=False)
        return policy

    a, b = trained(), trained()
    assert a.policy_id == b.policy_id
    a.reset(4)
    b.reset(4)
    np.testing.assert_array_equal(a.act(obs(data, slice(0, 4))), b.act(obs(data, slice(0, 4))))


def test_needs_images_follows_the_queues(data, bc_data):
    policy = POLICIES.make("crest_mlp", data=data, chunk_size=4, n_action_steps=3, **TINY)
    policy.reset(2)
    assert policy.needs_images().tolist() == [True, True]
    policy.act(obs(data, [0, 1]))
    assert policy.needs_images().tolist() == [False, False]
    policy.act(obs(data, [0, 1]))
    policy.act(obs(data, [0, 1]))
    assert policy.needs_images().tolist() == [True, True]  # 3 actions executed per chunk
    policy.act(obs(data, [0, 1]))
    policy.reset_envs([0])
    assert policy.needs_images().tolist() == [True, False]
    assert policy.needs_images().dtype == bool

    history = POLICIES.make("crest_mlp", data=data, n_obs_steps=2, chunk_size=4, **TINY)
    history.reset(3)
    history.act(obs(data, [0, 1, 2]))
    assert history.needs_images().tolist() == [True, True, True]  # every frame is history

    state_only = POLICIES.make("crest_mlp", data=bc_data, chunk_size=4, n_action_steps=4)
    state_only.reset(2)
    assert state_only.needs_images().tolist() == [False, False]


def _zeroed(batch, need):
    out = dict(batch)
    for key in CAMS:
        out[key] = np.where(need[:, None, None, None], batch[key], 0).astype(np.uint8)
    return out


@pytest.mark.parametrize("policy_type", ["crest_mlp", "act"])
def test_zero_images_where_not_needed_change_no_action(data, policy_type):
    """Envs given zero images wherever ``needs_images`` is False act exactly as with real ones."""
    kwargs = TINY if policy_type == "crest_mlp" else {"dim_model": 32, "dim_feedforward": 64}
    policy = POLICIES.make(policy_type, data=data, chunk_size=4, n_action_steps=4, **kwargs)
    real, zero = policy, copy.deepcopy(policy)
    real.reset(3)
    zero.reset(3)
    rows = np.arange(3)
    for t in range(10):
        if t == 2:  # env 1 restarts: it takes a chunk while envs 0 and 2 act from their queues
            real.reset_envs([1])
            zero.reset_envs([1])
        need = zero.needs_images()
        np.testing.assert_array_equal(need, real.needs_images())
        if t == 2:
            assert need.tolist() == [False, True, False]
        batch = obs(data, rows + 20 * t)
        np.testing.assert_array_equal(zero.act(_zeroed(batch, need)), real.act(batch))


def test_vision_round_trip(data, tmp_path):
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    policy = POLICIES.make("crest_mlp", data=data, image_random_shift=2, chunk_size=2, **TINY)
    train_bc(policy, data, steps=3, batch_size=8, progress=False)
    policy.save(tmp_path)
    loaded = LeRobotPolicy.from_pretrained(tmp_path)
    assert loaded.config.image_channels == TINY["image_channels"]
    assert loaded.policy_id == policy.policy_id
    policy.reset(5)
    loaded.reset(5)
    np.testing.assert_array_equal(policy.act(obs(data, range(5))), loaded.act(obs(data, range(5))))


def _preset(name):
    cfg = yaml.safe_load((CONF / f"{name}.yaml").read_text())
    cfg.pop("defaults")
    return cfg


@pytest.mark.parametrize("name", ["crest_mlp_vision", "act_vision"])
def test_vision_presets_build_train_and_act(name):
    from crest_train.config import PolicyConfig

    cfg = _preset(name)
    PolicyConfig(**cfg)  # valid policy config fields and values
    data = square_data(n_episodes=3, ep_len=12, size=64)
    policy = POLICIES.make(cfg["type"], data=data, **cfg["overrides"])
    assert policy.needs_images().tolist() == [True]
    assert policy.n_action_steps == cfg["overrides"]["n_action_steps"]
    train_bc(policy, data, steps=2, batch_size=4, progress=False)
    policy.reset(2)
    assert policy.act(obs(data, [0, 1])).shape == (2, 7)


def test_diffusion_vision_preset_or_clear_error():
    cfg = _preset("diffusion_vision")
    data = square_data(n_episodes=2, ep_len=20, size=64)
    try:
        import diffusers  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match=r"lerobot\[diffusion\]") as err:
            POLICIES.make(cfg["type"], data=data, **cfg["overrides"])
        assert "\n" not in str(err.value)
        return
    policy = POLICIES.make(cfg["type"], data=data, **cfg["overrides"])
    train_bc(policy, data, steps=1, batch_size=2, progress=False)
    policy.reset(2)
    assert policy.needs_images().tolist() == [True, True]  # two observation frames
    assert policy.act(obs(data, [0, 1])).shape == (2, 7)
