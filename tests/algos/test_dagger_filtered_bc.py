"""DAgger and filtered BC from CREST resets on the real simulator, with a real LeRobot policy."""

from dataclasses import replace

import numpy as np
import pytest

from crest_train.algos import make_algo
from crest_train.algos.base import StageContext
from crest_train.algos.dagger import beta_schedule
from crest_train.app import verified_set
from crest_train.config import AlgoConfig
from crest_train.datasets.generate import bc_arrays, generate_demos
from crest_train.envs import ENV_STATE_KEY, STATE_KEY, make_env
from crest_train.envs.experts import make_expert
from crest_train.policies import make_policy
from crest_train.policies.bc import train_bc
from crest_train.states.perturbations import make_perturbation
from crest_train.states.seeds import stable_seed


@pytest.fixture(scope="module")
def ctx():
    demos = generate_demos(
        lambda: make_env("lift"), make_expert("lift"), 3, seed=21, progress=False
    )
    env = make_env("lift")
    _, _, resets = verified_set(env, demos, [0.5, 0.75], 10, progress=False)
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = make_policy("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=300, batch_size=64, seed=0, progress=False)
    return StageContext(
        policy=policy,
        resets=resets,
        make_env=lambda: make_env("lift"),
        expert=make_expert("lift"),
        demo_data=data,
        seed=7,
        progress=False,
    )


CFG = AlgoConfig(n_episodes=3, reset_sigmas=[0.03], action_noise=0.0, buffer_steps=10)


def test_beta_schedule_decays():
    s = beta_schedule(1.0, 0.5)
    assert [s(i) for i in (1, 2, 3)] == [1.0, 0.5, 0.25]


def test_dagger_round_one_with_beta_one_is_the_noise_free_expert(ctx):
    dagger, budget = make_algo("dagger", replace(CFG, name="dagger", beta=1.0)).collect(ctx)
    dart, _ = make_algo("dart", CFG).collect(ctx)
    for k in dart:
        np.testing.assert_array_equal(dagger[k], dart[k])
    assert budget["expert_labels"] == dagger["action"].shape[0]


def test_dagger_learner_visits_its_own_states_with_expert_labels(ctx):
    cfg = replace(CFG, name="dagger", beta=0.0)
    data, _ = make_algo("dagger", cfg).collect(ctx)
    expert_only, _ = make_algo("dagger", replace(cfg, beta=1.0)).collect(ctx)
    n = min(len(data["action"]), len(expert_only["action"]))
    assert not np.array_equal(data[STATE_KEY][:n], expert_only[STATE_KEY][:n])
    # every label is the expert's action at the visited state: re-label the first one
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    make_perturbation("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(7, 0, "reset")))
    expert = make_expert("lift")
    expert.reset()
    assert np.allclose(data["action"][0], expert.action(env), atol=1e-6)


def test_dagger_aggregates_earlier_rounds(ctx):
    algo = make_algo("dagger", replace(CFG, name="dagger", n_episodes=1, finetune_steps=2))
    prev = {k: v[:5] for k, v in ctx.demo_data.items()}
    res = algo.train(replace(ctx, round=2, previous=prev))
    n_demo = ctx.demo_data["action"].shape[0]
    assert res.info["train_samples"] == n_demo + 5 + res.info["new_samples"]
    dart = make_algo("dart", replace(CFG, n_episodes=1, finetune_steps=2)).train(
        replace(ctx, previous=prev)
    )
    assert dart.info["train_samples"] == n_demo + dart.info["new_samples"]  # no aggregation


def test_filtered_bc_keeps_only_successes_and_they_replay(ctx):
    cfg = replace(CFG, name="filtered_bc", n_episodes=4, action_noise=0.05)
    data, budget = make_algo("filtered_bc", cfg).collect(ctx)
    assert budget["expert_labels"] == 0 and budget["kept_episodes"] == budget["successes"]
    if not data:
        pytest.skip("the tiny policy succeeded from no reset (nothing to check)")
    ep = int(data["episode_index"][0])
    cand = ctx.resets[ep % len(ctx.resets)]
    env = ctx.make_env()
    env.restore(cand.state)
    make_perturbation("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(7, ep, "reset")))
    for a in data["action"][data["episode_index"] == ep]:
        env.step(a.astype(np.float64))
    assert env.success()  # the kept labels are the executed actions of a successful episode


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bc", "dart", "dagger", "filtered_bc"])
def test_each_bc_type_algo_makes_progress_and_reproduces(ctx, name):
    """A tiny stage: the data grow as specified, the loss falls, a seed gives the same policy."""
    cfg = replace(CFG, name=name, n_episodes=3, action_noise=0.05, finetune_steps=60, batch_size=64)

    def run():
        data = ctx.demo_data
        policy = make_policy("crest_mlp", data=data, seed=0)
        train_bc(policy, data, steps=30, batch_size=64, seed=0, progress=False)
        return make_algo(name, cfg).train(replace(ctx, policy=policy))

    a, b = run(), run()
    n_demo = ctx.demo_data["action"].shape[0]
    assert a.info["train_samples"] == n_demo + a.info["new_samples"]
    assert a.info["new_samples"] == (a.data["action"].shape[0] if a.data else 0)
    if name != "filtered_bc":  # filtered BC may keep no episode of a weak policy
        assert a.info["new_samples"] > 0
    assert a.info["loss_last"] < a.info["loss_first"]
    assert a.budget["grad_steps"] == 60
    assert a.policy.policy_id == b.policy.policy_id  # same seed, same weights
    assert a.budget == b.budget
