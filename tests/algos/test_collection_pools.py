"""Stage collection through env pools (#20 item 1): the same data on every executor.

DART's episodes run whole in the env's worker, DAgger's and filtered BC's learner acts here on
the pool's batch while the envs step in workers; each episode draws only from its own
generators, so the data do not depend on the executor and (without a learner) on the batch.
"""

import functools
from dataclasses import replace

import numpy as np
import pytest

from crest_train.algos import ALGOS
from crest_train.algos.dagger import DaggerConfig
from crest_train.algos.dart import DartConfig
from crest_train.algos.filtered_bc import FilteredBCConfig
from crest_train.audit.executor import EnvPool, InProcessEnvs
from crest_train.tasks import make_env

MAKE_LIFT = functools.partial(make_env, "lift")
N_ENVS = 3


@pytest.fixture(scope="module")
def ctx(lift_context):
    return lift_context(3, 21, 7, bc_steps=300)[0]


@pytest.fixture(scope="module")
def process_pool():
    with EnvPool(MAKE_LIFT, N_ENVS, 2) as pool:
        yield pool


@pytest.fixture(scope="module")
def local_pool():
    pool = InProcessEnvs([make_env("lift") for _ in range(N_ENVS)], owns=True)
    yield pool
    pool.close()


def _equal(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b) and a
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


CONFIGS = {
    "dart": DartConfig(n_episodes=4, reset_sigmas=[0.0, 0.03], action_noise=0.1, buffer_steps=5),
    "dagger": DaggerConfig(n_episodes=4, reset_sigmas=[0.03], beta=0.5, buffer_steps=5),
    "filtered_bc": FilteredBCConfig(n_episodes=4, reset_sigmas=[0.03], buffer_steps=5),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_worker_processes_give_this_process_data(name, ctx, process_pool, local_pool):
    a, b = ALGOS.make(name, CONFIGS[name]), ALGOS.make(name, CONFIGS[name])
    here, b_here = a.collect(replace(ctx, pool=local_pool))
    there, b_there = b.collect(replace(ctx, pool=process_pool))
    assert b_here == b_there and b_here["episodes"] == 4
    assert a.last_resets == b.last_resets and len(a.last_resets) == 4
    if here or there:  # filtered BC keeps successes only
        _equal(here, there)


def test_dart_data_do_not_depend_on_the_batch(ctx, process_pool):
    cfg = CONFIGS["dart"]
    one, b_one = ALGOS.make("dart", cfg).collect(ctx)  # no pool: one env, one at a time
    pooled, b_pooled = ALGOS.make("dart", cfg).collect(replace(ctx, pool=process_pool))
    assert b_one == b_pooled
    _equal(one, pooled)


def test_label_budget_cuts_a_batch_where_one_at_a_time_stops(ctx, process_pool):
    cfg = replace(CONFIGS["dart"], n_episodes=6, label_budget=60)
    one, b_one = ALGOS.make("dart", cfg).collect(ctx)
    pooled, b_pooled = ALGOS.make("dart", cfg).collect(replace(ctx, pool=process_pool))
    assert b_one == b_pooled and b_one["episodes"] < 6
    assert one["action"].shape[0] == 60
    _equal(one, pooled)


def test_a_learner_error_in_a_worker_is_the_stage_error(ctx, process_pool):
    bad = replace(CONFIGS["dart"], reset_family="no_such_family", reset_sigmas=[0.03])
    with pytest.raises(ValueError, match="no_such_family"):
        ALGOS.make("dart", bad).collect(replace(ctx, pool=process_pool))


@pytest.fixture(scope="module")
def rl_ctx(lift_context):
    return lift_context(2, 21, 3, bc_steps=50, expert=False)[0]


def test_residual_rl_over_the_pool_is_a_batched_torchrl_env(rl_ctx, local_pool):
    from torchrl.envs.utils import check_env_specs

    from crest_train.algos.residual_ppo import (
        PooledResidualEnv,
        SigmaCurriculum,
        initial_policy,
        make_residual_env,
    )
    from crest_train.algos.residual_rl import ResidualRLConfig

    cfg = ResidualRLConfig(reset_sigmas=[0.03], buffer_steps=5)
    policy = initial_policy(cfg, rl_ctx)
    curriculum = SigmaCurriculum([0.03], 0)
    env = make_residual_env(cfg, replace(rl_ctx, pool=local_pool), policy, curriculum)
    assert isinstance(env, PooledResidualEnv) and env.batch_size == (N_ENVS,)
    check_env_specs(env)  # a reset and 3 random steps against the declared specs


def test_residual_rl_on_worker_processes_trains_this_process_policy(
    rl_ctx, local_pool, process_pool
):
    import torch

    from crest_train.algos.residual_rl import ResidualRLConfig

    cfg = ResidualRLConfig(
        reset_sigmas=[0.0, 0.03],
        buffer_steps=5,
        rl_frames=120,
        rl_frames_per_batch=60,
        ppo_epochs=1,
        ppo_minibatch=30,
        curriculum_threshold=0.0,
    )
    here = ALGOS.make("residual_rl", cfg).train(replace(rl_ctx, pool=local_pool))
    there = ALGOS.make("residual_rl", cfg).train(replace(rl_ctx, pool=process_pool))
    assert here.budget == there.budget and here.budget["episodes"] >= N_ENVS
    assert here.info["curriculum"] == there.info["curriculum"]
    assert here.info["losses"] == there.info["losses"]
    a, b = here.policy.net.state_dict(), there.policy.net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
