"""Residual RL (torchrl PPO over the frozen policy) from CREST resets on the real simulator."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from crest_train.algos import ALGOS
from crest_train.algos.residual_ppo import (
    SigmaCurriculum,
    build_actor,
    initial_policy,
    make_collector,
    make_residual_env,
)
from crest_train.algos.residual_rl import ResidualRLConfig
from crest_train.policies import load_policy
from crest_train.policies.residual import ResidualPolicy

torch.set_num_threads(1)

CFG = ResidualRLConfig(
    reset_sigmas=[0.03, 0.0, 0.01],  # levels are sorted: 0, 0.01, 0.03
    buffer_steps=5,
    rl_frames=240,
    rl_frames_per_batch=80,  # 3 batches; each ends >= 3 episodes (horizons <= 23 steps)
    ppo_epochs=2,
    ppo_minibatch=30,  # 80 frames -> 3 minibatches (the last one 20)
    curriculum_threshold=0.0,  # any finished episode at the current level advances
)


@pytest.fixture(scope="module")
def ctx(lift_context):
    return lift_context(2, 21, 3, bc_steps=50, expert=False)[0]  # the reward is the predicate


@pytest.fixture(scope="module")
def result(ctx):
    return ALGOS.make("residual_rl", CFG).train(ctx)


def test_config_validates_rl_fields():
    with pytest.raises(ValueError, match="algo.ppo_minibatch"):
        ResidualRLConfig(ppo_minibatch=0)
    with pytest.raises(ValueError, match="algo.curriculum_threshold"):
        ResidualRLConfig(curriculum_threshold=1.5)


def test_first_action_is_the_frozen_policy(ctx):
    policy = initial_policy(CFG, ctx)
    env = make_residual_env(CFG, ctx, policy, SigmaCurriculum(CFG.reset_sigmas, 0.0))
    check_env_specs(env)  # a reset and 3 random steps against the declared specs
    env.reset()
    obs = {k: np.asarray(v, np.float32)[None] for k, v in env.sim.observation().items()}
    ctx.policy.reset(1)
    base = ctx.policy.act(obs)
    policy.reset(1)
    np.testing.assert_array_equal(policy.act(obs), base)
    # the collector's Gaussian is centred on a zero residual everywhere in the first batch
    collector = make_collector(
        replace(CFG, rl_frames=20, rl_frames_per_batch=20),
        env,
        build_actor(policy.net, env.action_spec),
    )
    batch = next(iter(collector))
    assert torch.equal(batch["loc"], torch.zeros(20, 7))
    assert torch.allclose(batch["scale"], torch.full((20, 7), 0.5))
    collector.shutdown()


def test_budget_counts_and_loss_changes(result, ctx):
    n_batches = math.ceil(CFG.rl_frames / CFG.rl_frames_per_batch)
    per_epoch = math.ceil(CFG.rl_frames_per_batch / CFG.ppo_minibatch)
    b = result.budget
    assert b["env_steps"] == n_batches * CFG.rl_frames_per_batch == 240
    assert b["grad_steps"] == n_batches * CFG.ppo_epochs * per_epoch == 18
    assert b["expert_labels"] == 0 and 0 <= b["successes"] <= b["episodes"]
    assert b["episodes"] >= n_batches * 3
    losses = result.info["losses"]
    assert len(losses) == n_batches and all(np.isfinite(losses))
    assert len(set(losses)) == n_batches and result.info["final_loss"] == losses[-1]
    policy = result.policy
    assert isinstance(policy, ResidualPolicy) and policy.base is ctx.policy
    assert policy.net.loc.weight.abs().max() > 0  # PPO moved the zero-initialised mean
    assert policy.policy_id.startswith(ctx.policy.policy_id + "+res-")
    assert policy.policy_id != initial_policy(CFG, ctx).policy_id


def test_curriculum_advances_at_threshold_zero(result):
    trace = result.info["curriculum"]
    assert [t["sigma"] for t in trace] == [0.0, 0.01, 0.03]
    assert [t["advanced"] for t in trace] == [True, True, False]  # the last level stays
    assert all(t["episodes"] >= 1 for t in trace)


def test_curriculum_stays_at_first_level_above_one(ctx):
    cfg = replace(CFG, rl_frames=160)
    cfg.curriculum_threshold = 1.01  # past the config's [0, 1] check: no rate reaches it
    trace = ALGOS.make("residual_rl", cfg).train(ctx).info["curriculum"]
    assert [t["sigma"] for t in trace] == [0.0, 0.0]
    assert not any(t["advanced"] for t in trace)


@pytest.mark.slow
def test_same_seed_is_bitwise_identical(result, ctx):
    again = ALGOS.make("residual_rl", CFG).train(ctx)
    a, b = result.policy.net.state_dict(), again.policy.net.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert again.info["curriculum"] == result.info["curriculum"]
    assert again.info["losses"] == result.info["losses"]
    assert again.budget == result.budget


def test_save_load_round_trip_and_second_stage_continues(result, ctx, tmp_path):
    result.policy.save(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "base" / "config.json").exists()
    loaded = load_policy(str(tmp_path / "ckpt"))
    assert isinstance(loaded, ResidualPolicy) and loaded.policy_id == result.policy.policy_id
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    result.policy.reset(1)
    loaded.reset(1)
    for _ in range(5):
        obs = {k: np.asarray(v, np.float32)[None] for k, v in env.observation().items()}
        a = result.policy.act(obs)
        np.testing.assert_array_equal(loaded.act(obs), a)
        env.step(a[0].astype(np.float64))
    # a second residual stage keeps training the same residual on the same base (no nesting)
    second = ALGOS.make("residual_rl", replace(CFG, rl_frames=80)).train(
        replace(ctx, policy=loaded)
    )
    assert second.policy is loaded and not isinstance(second.policy.base, ResidualPolicy)
    assert second.policy.policy_id != result.policy.policy_id


class _QueuedBase:
    """A base that reads images only where its queue is empty (as a chunked LeRobotPolicy)."""

    def __init__(self, need):
        self.need = np.asarray(need, dtype=bool)

    def needs_images(self):
        return self.need


def test_residual_reads_images_where_its_base_does():
    base = _QueuedBase([True, False, True])
    policy = ResidualPolicy(base, net=None, scale=1.0)
    policy.n_envs = 3
    np.testing.assert_array_equal(policy.needs_images(), [True, False, True])
    # a base that cannot say reads every step; a residual reading images does too
    np.testing.assert_array_equal(ResidualPolicy(object(), None, 1.0).needs_images(), [True])
    seeing = ResidualPolicy(base, None, 1.0, obs_keys=("observation.images.agentview",))
    seeing.n_envs = 3
    np.testing.assert_array_equal(seeing.needs_images(), [True, True, True])
