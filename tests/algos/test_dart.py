"""DART collection from CREST resets on the real simulator."""

import numpy as np
import pytest

from crest_train.algos import make_algo
from crest_train.algos.base import StageContext
from crest_train.app import verified_set
from crest_train.config import AlgoConfig
from crest_train.datasets.generate import bc_arrays, generate_demos
from crest_train.envs import ENV_STATE_KEY, STATE_KEY, make_env
from crest_train.envs.experts import make_expert


@pytest.fixture(scope="module")
def demos():
    return generate_demos(lambda: make_env("lift"), make_expert("lift"), 2, seed=11, progress=False)


@pytest.fixture(scope="module")
def ctx(demos):
    env = make_env("lift")
    _, _, resets = verified_set(env, demos, [0.5, 0.75], 10)
    return StageContext(
        policy=None,
        resets=resets,
        make_env=lambda: make_env("lift"),
        expert=make_expert("lift"),
        demo_data=bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY)),
        seed=5,
        progress=False,
    )


def test_unknown_algo_lists_known():
    with pytest.raises(
        ValueError, match="unknown algo 'foo'; known: bc, dagger, dart, filtered_bc, residual_rl"
    ):
        make_algo("foo", AlgoConfig())


def test_dart_collects_clean_labels_from_resets(ctx):
    cfg = AlgoConfig(n_episodes=4, reset_sigmas=[0.03], action_noise=0.2, buffer_steps=10)
    data, budget = make_algo("dart", cfg).collect(ctx)
    n = data["action"].shape[0]
    assert budget["env_steps"] == n == budget["expert_labels"] and n > 0
    assert data[STATE_KEY].shape == (n, 9) and data[ENV_STATE_KEY].shape == (n, 10)
    assert sorted(set(data["episode_index"].tolist())) == [0, 1, 2, 3]
    # Labels are the expert's clean actions: re-labelling the first state of episode 0 gives it.
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    from crest_train.states.perturbations import make_perturbation
    from crest_train.states.seeds import stable_seed

    make_perturbation("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(5, 0, "reset")))
    expert = make_expert("lift")
    expert.reset()
    assert np.allclose(data["action"][0], expert.action(env), atol=1e-6)
    np.testing.assert_array_equal(data[STATE_KEY][0], env.observation()[STATE_KEY])


def test_dart_collection_is_deterministic(ctx):
    cfg = AlgoConfig(n_episodes=2, reset_sigmas=[0.01, 0.03], action_noise=0.1, buffer_steps=5)
    a, _ = make_algo("dart", cfg).collect(ctx)
    b, _ = make_algo("dart", cfg).collect(ctx)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_label_budget_matches_data_across_algos(ctx):
    budget = 57
    cfg = AlgoConfig(
        n_episodes=50, reset_sigmas=[0.03], action_noise=0.1, buffer_steps=5, label_budget=budget
    )
    dart, d_budget = make_algo("dart", cfg).collect(ctx)
    bc, b_budget = make_algo("bc", cfg).collect(ctx)
    assert dart["action"].shape[0] == bc["action"].shape[0] == budget
    assert d_budget["expert_labels"] == b_budget["expert_labels"] == budget
    assert set(dart) == set(bc)


def test_dart_with_the_corrective_labeller_tracks_each_states_demo(ctx, demos):
    from dataclasses import replace

    from crest_train.states.corrective import CorrectiveLabeller

    labeller = CorrectiveLabeller(demos)
    cctx = replace(ctx, expert=labeller)
    cfg = AlgoConfig(n_episodes=2, reset_sigmas=[0.03], action_noise=0.05, buffer_steps=20)
    data, budget = make_algo("dart", cfg).collect(cctx)
    assert budget["expert_labels"] == data["action"].shape[0] > 0
    assert budget["successes"] >= 1  # the servo label completes lift from a perturbed state
    # The first label is the servo toward the reset state's own demo at its index.
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    from crest_train.states.perturbations import make_perturbation
    from crest_train.states.seeds import stable_seed

    make_perturbation("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(5, 0, "reset")))
    fresh = CorrectiveLabeller(demos)
    fresh.start(ctx.resets[0])
    np.testing.assert_allclose(data["action"][0], fresh.action(env), atol=1e-6)
    assert fresh.expert.demo.name == ctx.resets[0].demo
    dart, _ = make_algo("dart", cfg).collect(ctx)  # the scripted expert labels differently
    assert not np.allclose(dart["action"][0], data["action"][0])
