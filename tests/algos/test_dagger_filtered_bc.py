"""DAgger and filtered BC from CREST resets on the real simulator, with a real LeRobot policy."""

from dataclasses import replace

import numpy as np
import pytest

from crest_train.algos import ALGOS
from crest_train.algos.dagger import beta_schedule
from crest_train.algos.dart import DartConfig
from crest_train.config import ArmConfig
from crest_train.envs import STATE_KEY
from crest_train.plugins import arm_algo
from crest_train.policies import POLICIES
from crest_train.policies.bc import train_bc
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.seeds import stable_seed
from crest_train.tasks import make_expert


@pytest.fixture(scope="module")
def ctx(lift_context):
    return lift_context(3, 21, 7, bc_steps=300)[0]


CFG = DartConfig(n_episodes=3, reset_sigmas=[0.03], action_noise=0.0, buffer_steps=10)


def _as(name: str, cfg=CFG, **fields):
    """``cfg``'s shared fields as the config of algo ``name`` (as an arm of a comparison)."""
    return arm_algo(cfg, ArmConfig(algo=name, overrides=fields))


def test_beta_schedule_decays():
    s = beta_schedule(1.0, 0.5)
    assert [s(i) for i in (1, 2, 3)] == [1.0, 0.5, 0.25]


def test_dagger_round_one_with_beta_one_is_the_noise_free_expert(ctx):
    dagger, budget = ALGOS.make("dagger", _as("dagger", beta=1.0)).collect(ctx)
    dart, _ = ALGOS.make("dart", CFG).collect(ctx)
    for k in dart:
        np.testing.assert_array_equal(dagger[k], dart[k])
    assert budget["expert_labels"] == dagger["action"].shape[0]


def test_dagger_learner_visits_its_own_states_with_expert_labels(ctx):
    cfg = _as("dagger", beta=0.0)
    data, _ = ALGOS.make("dagger", cfg).collect(ctx)
    expert_only, _ = ALGOS.make("dagger", replace(cfg, beta=1.0)).collect(ctx)
    n = min(len(data["action"]), len(expert_only["action"]))
    assert not np.array_equal(data[STATE_KEY][:n], expert_only[STATE_KEY][:n])
    # every label is the expert's action at the visited state: re-label the first one
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    PERTURBATIONS.get("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(7, 0, "reset")))
    expert = make_expert("lift")
    expert.reset()
    assert np.allclose(data["action"][0], expert.action(env), atol=1e-6)


def test_dagger_aggregates_earlier_rounds(ctx):
    algo = ALGOS.make("dagger", _as("dagger", n_episodes=1, finetune_steps=2))
    prev = {k: v[:5] for k, v in ctx.demo_data.items()}
    res = algo.train(replace(ctx, round=2, previous=prev))
    n_demo = ctx.demo_data["action"].shape[0]
    assert res.info["train_samples"] == n_demo + 5 + res.info["new_samples"]
    dart = ALGOS.make("dart", replace(CFG, n_episodes=1, finetune_steps=2)).train(
        replace(ctx, previous=prev)
    )
    assert dart.info["train_samples"] == n_demo + dart.info["new_samples"]  # no aggregation


def test_filtered_bc_keeps_only_successes_and_they_replay(ctx):
    cfg = _as("filtered_bc", n_episodes=4, action_noise=0.05)
    data, budget = ALGOS.make("filtered_bc", cfg).collect(ctx)
    assert budget["expert_labels"] == 0 and budget["kept_episodes"] == budget["successes"]
    kept = sorted(set(data["episode_index"].tolist())) if data else []
    assert len(kept) == budget["successes"] >= 1  # this setting succeeds from some reset
    env = ctx.make_env()
    for ep in kept:  # the kept labels are the executed actions of a successful episode
        env.restore(ctx.resets[ep % len(ctx.resets)].state)
        rng = np.random.default_rng(stable_seed(7, ep, "reset"))
        PERTURBATIONS.get("robot_joint")(env, 0.03, rng)
        for a in data["action"][data["episode_index"] == ep]:
            env.step(a.astype(np.float64))
        assert env.success(), f"kept episode {ep} does not replay to success"
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bc", "dart", "dagger", "filtered_bc"])
def test_each_bc_type_algo_makes_progress_and_reproduces(ctx, name):
    """A tiny stage: the data grow as specified, the loss falls, a seed gives the same policy."""
    noise = {"action_noise": 0.05} if name in ("dart", "filtered_bc") else {}
    cfg = _as(name, n_episodes=3, finetune_steps=60, batch_size=64, **noise)

    def run():
        data = ctx.demo_data
        policy = POLICIES.make("crest_mlp", data=data, seed=0)
        train_bc(policy, data, steps=30, batch_size=64, seed=0, progress=False)
        return ALGOS.make(name, cfg).train(replace(ctx, policy=policy))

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
