"""DART collection from CREST resets on the real simulator."""

import numpy as np
import pytest

from crest_train.algos import ALGOS
from crest_train.algos.bc import BCConfig
from crest_train.algos.dart import DartConfig
from crest_train.envs import ENV_STATE_KEY, STATE_KEY
from crest_train.tasks import make_expert


@pytest.fixture(scope="module")
def ctx(lift_context):
    return lift_context(2, 11, 5)[0]


@pytest.fixture(scope="module")
def demos(lift_context):
    return lift_context(2, 11, 5)[1]


def test_unknown_algo_lists_known():
    with pytest.raises(
        ValueError, match="unknown algo 'foo'; known: bc, dagger, dart, filtered_bc, residual_rl"
    ):
        ALGOS.make("foo", DartConfig())


def test_dart_collects_clean_labels_from_resets(ctx):
    cfg = DartConfig(n_episodes=4, reset_sigmas=[0.03], action_noise=0.2, buffer_steps=10)
    data, budget = ALGOS.make("dart", cfg).collect(ctx)
    n = data["action"].shape[0]
    assert budget["env_steps"] == n == budget["expert_labels"] and n > 0
    assert data[STATE_KEY].shape == (n, 9) and data[ENV_STATE_KEY].shape == (n, 10)
    assert sorted(set(data["episode_index"].tolist())) == [0, 1, 2, 3]
    # Labels are the expert's clean actions: re-labelling the first state of episode 0 gives it.
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    from crest_train.states.perturbations import PERTURBATIONS
    from crest_train.states.seeds import stable_seed

    PERTURBATIONS.get("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(5, 0, "reset")))
    expert = make_expert("lift")
    expert.reset()
    assert np.allclose(data["action"][0], expert.action(env), atol=1e-6)
    np.testing.assert_array_equal(data[STATE_KEY][0], env.observation()[STATE_KEY])


def test_dart_collection_is_deterministic(ctx):
    cfg = DartConfig(n_episodes=2, reset_sigmas=[0.01, 0.03], action_noise=0.1, buffer_steps=5)
    a, _ = ALGOS.make("dart", cfg).collect(ctx)
    b, _ = ALGOS.make("dart", cfg).collect(ctx)
    assert {"action", STATE_KEY, "episode_index"} <= set(a) and set(a) == set(b)
    assert a["action"].shape[0] > 0 and sorted(set(a["episode_index"].tolist())) == [0, 1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_label_budget_matches_data_across_algos(ctx):
    budget = 57
    shared = {"n_episodes": 50, "reset_sigmas": [0.03], "buffer_steps": 5, "label_budget": budget}
    dart, d_budget = ALGOS.make("dart", DartConfig(**shared, action_noise=0.1)).collect(ctx)
    bc, b_budget = ALGOS.make("bc", BCConfig(**shared)).collect(ctx)
    assert dart["action"].shape[0] == bc["action"].shape[0] == budget
    assert d_budget["expert_labels"] == b_budget["expert_labels"] == budget
    assert set(dart) == set(bc)


def test_dart_with_the_corrective_labeller_tracks_each_states_demo(ctx, demos):
    from dataclasses import replace

    from crest_train.states.corrective import CorrectiveLabeller

    labeller = CorrectiveLabeller(demos)
    cctx = replace(ctx, expert=labeller)
    cfg = DartConfig(n_episodes=2, reset_sigmas=[0.03], action_noise=0.05, buffer_steps=20)
    data, budget = ALGOS.make("dart", cfg).collect(cctx)
    assert budget["expert_labels"] == data["action"].shape[0] > 0
    assert budget["successes"] >= 1  # the servo label completes lift from a perturbed state
    # The first label is the servo toward the reset state's own demo at its index.
    env = ctx.make_env()
    env.restore(ctx.resets[0].state)
    from crest_train.states.perturbations import PERTURBATIONS
    from crest_train.states.seeds import stable_seed

    PERTURBATIONS.get("robot_joint")(env, 0.03, np.random.default_rng(stable_seed(5, 0, "reset")))
    fresh = CorrectiveLabeller(demos)
    fresh.start(ctx.resets[0])
    np.testing.assert_allclose(data["action"][0], fresh.action(env), atol=1e-6)
    assert fresh.expert.demo.name == ctx.resets[0].demo
    dart, _ = ALGOS.make("dart", cfg).collect(ctx)  # the scripted expert labels differently
    assert not np.allclose(dart["action"][0], data["action"][0])
