import numpy as np
import pytest
import torch

from crest_train.policies import POLICIES, Policy
from crest_train.policies.bc import train_bc
from crest_train.policies.stats import compute_stats

KEYS = ("observation.state", "observation.environment_state")


def obs_rows(data, rows):
    return {k: data[k][rows] for k in KEYS}


def test_training_fits_the_function(trained_mlp, bc_data):
    policy, losses = trained_mlp
    assert isinstance(policy, Policy)
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:5])
    policy.reset(len(bc_data["action"]))
    pred = policy.act(obs_rows(bc_data, slice(None)))
    target = bc_data["action"]
    assert pred.shape == target.shape and pred.dtype == np.float32
    assert np.abs(pred).max() <= 1.0
    # a constant predictor scores ~var(target) ~0.5; the fitted MLP gets far below it
    assert ((pred - target) ** 2).mean() < 0.1 * target.var()


def test_env_state_is_normalised(trained_mlp, bc_data):
    policy, _ = trained_mlp
    assert "ENV" in policy.config.normalization_mapping
    raw = {k: torch.as_tensor(bc_data[k]) for k in KEYS}
    out = policy.preprocessor(raw)
    env = out["observation.environment_state"].numpy()
    np.testing.assert_allclose(env.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(env.std(0), 1.0, atol=1e-3)
    # raw env state is ~0.3 +- 0.05: unnormalised it would have mean 0.3
    assert abs(bc_data["observation.environment_state"].mean() - 0.3) < 0.01


def test_act_preset_normalises_env_too(small_act, bc_data):
    assert "ENV" in small_act.config.normalization_mapping
    out = small_act.preprocessor({k: torch.as_tensor(bc_data[k]) for k in KEYS})
    np.testing.assert_allclose(out["observation.environment_state"].numpy().mean(0), 0, atol=1e-4)


def test_save_load_round_trip_bit_identical(trained_mlp, bc_data, tmp_path):
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    policy, _ = trained_mlp
    policy.save(tmp_path)
    loaded = LeRobotPolicy.from_pretrained(tmp_path)
    obs = obs_rows(bc_data, slice(0, 64))
    policy.reset(64)
    loaded.reset(64)
    np.testing.assert_array_equal(policy.act(obs), loaded.act(obs))
    assert loaded.policy_id == policy.policy_id and policy.policy_id.startswith("crest_mlp-")


def test_plain_lerobot_load(trained_mlp, bc_data, tmp_path):
    """The saved dir loads with LeRobot's own APIs once our config module is imported."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from crest_train.policies.crest_mlp.modeling_crest_mlp import CrestMLPPolicy

    policy, _ = trained_mlp
    policy.save(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(tmp_path)
    assert cfg.type == "crest_mlp" and get_policy_class("crest_mlp") is CrestMLPPolicy
    model = CrestMLPPolicy.from_pretrained(tmp_path)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))
    obs = obs_rows(bc_data, slice(0, 16))
    with torch.no_grad():
        lerobot_actions = post(
            model.select_action(pre({k: torch.as_tensor(v) for k, v in obs.items()}))
        )
    policy.reset(16)
    ours = policy.act(obs)
    np.testing.assert_array_equal(np.clip(lerobot_actions.numpy(), -1, 1), ours)


def test_training_is_deterministic(bc_data):
    def run(seed):
        policy = POLICIES.make("crest_mlp", data=bc_data, hidden_dims=(32, 32), dropout=0.1)
        train_bc(policy, bc_data, steps=20, batch_size=64, seed=seed, progress=False)
        return policy.model.state_dict(), policy.policy_id

    (a, id_a), (b, id_b), (_, id_c) = run(0), run(0), run(1)
    assert all(torch.equal(a[k], b[k]) for k in a) and id_a == id_b
    assert id_a != id_c


def test_finetune_keeps_stats_unless_asked(bc_data):
    policy = POLICIES.make("crest_mlp", data=bc_data, hidden_dims=(16,))
    shifted = {**bc_data, "observation.state": bc_data["observation.state"] + 5.0}
    zeros = {
        "observation.state": torch.zeros(1, 9),
        "observation.environment_state": torch.zeros(1, 10),
    }

    def normalised_zero_state():
        return policy.preprocessor(zeros)["observation.state"][0].numpy()

    before = normalised_zero_state()
    train_bc(policy, shifted, steps=2, batch_size=8, progress=False)
    np.testing.assert_array_equal(normalised_zero_state(), before)
    train_bc(policy, shifted, steps=2, batch_size=8, progress=False, update_stats=True)
    stats = compute_stats(shifted)["observation.state"]
    np.testing.assert_allclose(normalised_zero_state(), -stats["mean"] / stats["std"], rtol=1e-5)
    assert normalised_zero_state().mean() < before.mean() - 3


def test_crest_mlp_chunked_with_history(bc_data):
    policy = POLICIES.make(
        "crest_mlp", data=bc_data, hidden_dims=(32,), chunk_size=4, n_action_steps=2, n_obs_steps=2
    )
    losses = train_bc(policy, bc_data, steps=30, batch_size=32, progress=False)
    assert losses[-1] < losses[0]
    policy.reset(2)
    calls = []
    inner = policy.model.predict_action_chunk
    policy.model.predict_action_chunk = lambda b: calls.append(b) or inner(b)
    for t in range(4):
        policy.act(obs_rows(bc_data, [t, 100 + t]))
    assert len(calls) == 2  # a new chunk every n_action_steps
    assert calls[0]["observation.state"].shape == (2, 2, 9)
    assert torch.equal(calls[0]["observation.state"][:, 0], calls[0]["observation.state"][:, 1])


def run_envs(policy, data, steps, reset_at=None):
    policy.reset(2)
    out = []
    for t in range(steps):
        if reset_at is not None and t == reset_at:
            policy.reset_envs([1])
        out.append(policy.act(obs_rows(data, [t, 500 + t])))
    return np.stack(out)


def test_act_per_env_queues(small_act, bc_data):
    assert small_act.n_action_steps == 20
    plain = run_envs(small_act, bc_data, 45)
    reset = run_envs(small_act, bc_data, 45, reset_at=7)
    np.testing.assert_array_equal(plain[:, 0], reset[:, 0])
    np.testing.assert_array_equal(plain[:7, 1], reset[:7, 1])
    assert not np.array_equal(plain[7:, 1], reset[7:, 1])


def test_act_round_trip(small_act, bc_data, tmp_path):
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    small_act.save(tmp_path)
    loaded = LeRobotPolicy.from_pretrained(tmp_path)
    assert loaded.config.pretrained_backbone_weights is None
    np.testing.assert_array_equal(run_envs(small_act, bc_data, 25), run_envs(loaded, bc_data, 25))


def test_diffusion_offline_or_clear_error(bc_data):
    try:
        import diffusers  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="diffusers"):
            POLICIES.make("diffusion", data=bc_data)
        return
    policy = POLICIES.make("diffusion", data=bc_data)
    train_bc(policy, bc_data, steps=2, batch_size=8, progress=False)
    policy.reset(2)
    assert policy.act(obs_rows(bc_data, [0, 1])).shape == (2, 7)
