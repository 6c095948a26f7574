"""The reset source: sigma distributions, specs, fragility weights, apply, DART."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from crest_train.algos import ALGOS
from crest_train.algos.dart import DartConfig
from crest_train.config import AlgoConfig
from crest_train.states.candidates import Candidate
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.reset_source import (
    SIGMA_DISTS,
    ResetSource,
    fragility_from_rows,
    fragility_key,
    fragility_weights,
    sigma_dist_from_cfg,
    source_from_cfg,
)
from crest_train.states.seeds import stable_seed

torch.set_num_threads(1)


def fake(task: str, demo: str, phase: float, state=None) -> Candidate:
    """A candidate without a simulator state (enough for everything but ``apply``)."""
    return Candidate(f"{task}/{demo}/tau{phase:g}", task, demo, phase, 10, 20, state)


RESETS = [fake("lift", "d0", 0.5), fake("lift", "d1", 0.5), fake("lift", "d0", 0.75)]
CHOICE = SIGMA_DISTS.make("choice", values=[0.0, 0.01, 0.03])


# -- sigma distributions ----------------------------------------------------------------------


def test_unknown_sigma_dist_lists_known():
    assert {"choice", "log_uniform", "uniform"} <= set(SIGMA_DISTS.known())
    with pytest.raises(ValueError) as err:
        SIGMA_DISTS.make("foo")
    assert str(err.value) == f"unknown sigma distribution 'foo'; known: {', '.join(SIGMA_DISTS)}"


@pytest.mark.parametrize("name", SIGMA_DISTS.known())
def test_every_sigma_dist_draws_in_bounds_and_rebuilds_from_params(name):
    params = {"values": [0.0, 0.01, 0.03]} if name == "choice" else {"low": 0.01, "high": 0.05}
    dist = SIGMA_DISTS.make(name, **params)
    xs = [dist.sample(np.random.default_rng(i)) for i in range(50)]
    assert all(dist.low <= x <= dist.high for x in xs) and len(set(xs)) > 1
    assert xs == [dist.sample(np.random.default_rng(i)) for i in range(50)]  # seeded
    assert SIGMA_DISTS.make(name, **dist.params()) == dist  # the recorded params rebuild it


def test_choice_reproduces_rng_choice_stream():
    values = [0.0, 0.01, 0.03, 0.1]
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    dist = SIGMA_DISTS.make("choice", values=values)
    got = [dist.sample(a) for _ in range(50)]
    assert got == [float(b.choice(values)) for _ in range(50)]
    assert set(got) <= set(values) and a.random() == b.random()  # same stream position after


def test_uniform_and_log_uniform_supports_and_seeds():
    uni = SIGMA_DISTS.make("uniform", low=0.02, high=0.05)
    xs = np.array([uni.sample(np.random.default_rng(i)) for i in range(500)])
    assert ((xs >= 0.02) & (xs < 0.05)).all() and xs.std() > 0.005
    assert uni.sample(np.random.default_rng(3)) == uni.sample(np.random.default_rng(3))
    assert SIGMA_DISTS.make("uniform", low=0.04, high=0.04).sample(np.random.default_rng(0)) == 0.04

    log = SIGMA_DISTS.make("log_uniform", low=1e-3, high=1e-1, p_zero=0.25)
    rng = np.random.default_rng(0)
    ys = np.array([log.sample(rng) for _ in range(4000)])
    pos = ys[ys > 0]
    assert ((pos >= 1e-3) & (pos <= 1e-1)).all()
    assert abs((ys == 0).mean() - 0.25) < 0.03  # p_zero
    assert abs(np.median(np.log10(pos)) - (-2.0)) < 0.1  # log-uniform: median at the log-midpoint
    never = SIGMA_DISTS.make("log_uniform", low=1e-3, high=1e-1)
    assert all(never.sample(np.random.default_rng(i)) > 0 for i in range(100))
    always = SIGMA_DISTS.make("log_uniform", low=1e-3, high=1e-1, p_zero=1.0)
    assert all(always.sample(np.random.default_rng(i)) == 0.0 for i in range(100))


@pytest.mark.parametrize(
    "name, params",
    [
        ("choice", {"values": []}),
        ("choice", {"values": [-0.1]}),
        ("uniform", {"low": 0.2, "high": 0.1}),
        ("uniform", {"low": -0.1, "high": 0.1}),
        ("log_uniform", {"low": 0.0, "high": 0.1}),
        ("log_uniform", {"low": 0.01, "high": 0.1, "p_zero": 1.5}),
    ],
)
def test_sigma_dist_rejects_bad_params(name, params):
    with pytest.raises(ValueError, match=name):
        SIGMA_DISTS.make(name, **params)


def test_sigma_dist_from_cfg():
    assert sigma_dist_from_cfg(AlgoConfig()).params() == {"values": [0.0, 0.01, 0.03, 0.1]}
    cfg = AlgoConfig(reset_sigma_dist="log_uniform", reset_sigma_range=[0.01, 0.2])
    assert sigma_dist_from_cfg(cfg).params() == {"low": 0.01, "high": 0.2, "p_zero": 0.0}


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"reset_sigma_range": [0.2, 0.1]}, "algo.reset_sigma_range"),
        ({"reset_sigma_range": [0.1]}, "algo.reset_sigma_range"),
        ({"reset_sigma_dist": "log_uniform"}, "algo.reset_sigma_range"),  # default low is 0
        ({"fragility_floor": 0.0}, "algo.fragility_floor"),
    ],
)
def test_config_checks(kwargs, field):
    with pytest.raises(ValueError, match=f"config error: {field}"):
        AlgoConfig(**kwargs)


# -- specs as a dataset -----------------------------------------------------------------------


def test_specs_cycle_and_are_seeded():
    src = ResetSource(RESETS, "robot_joint", CHOICE, seed=4)
    specs = [src.spec(i) for i in range(7)]
    assert [s.candidate for s in specs] == [0, 1, 2, 0, 1, 2, 0]
    assert [s.index for s in specs] == list(range(7))
    assert specs[2].state_id == "lift/d0/tau0.75" and specs[2].phase == 0.75
    assert specs[2].task == "lift"
    assert all(s.seed == stable_seed(4, s.index, "reset") for s in specs)
    for s in specs:  # sigma from the per-index generator
        assert s.sigma == CHOICE.sample(np.random.default_rng(stable_seed(4, s.index, "sigma")))
    # same arguments, same specs bitwise; another seed, other seeds
    again = ResetSource(RESETS, "robot_joint", CHOICE, seed=4)
    assert [again.spec(i) for i in range(7)] == specs
    other = ResetSource(RESETS, "robot_joint", CHOICE, seed=5)
    assert all(s.seed != other.spec(s.index).seed for s in specs)
    with pytest.raises(IndexError):
        src.spec(-1)
    rec = specs[1].record()
    assert json.loads(json.dumps(rec)) == rec
    assert rec == {
        "index": 1,
        "candidate": 1,
        "state_id": "lift/d1/tau0.5",
        "task": "lift",
        "phase": 0.5,
        "sigma": specs[1].sigma,
        "seed": stable_seed(4, 1, "reset"),
    }


def test_passed_rng_draws_the_sigma_only():
    src = ResetSource(RESETS, "robot_joint", CHOICE, seed=4)
    rng, ref = np.random.default_rng(9), np.random.default_rng(9)
    s = src.spec(3, rng)
    assert s.sigma == float(ref.choice([0.0, 0.01, 0.03]))
    assert (s.candidate, s.seed) == (src.spec(3).candidate, src.spec(3).seed)


def test_unknown_family_and_bad_weights_raise():
    with pytest.raises(ValueError, match="unknown perturbation family 'nope'"):
        ResetSource(RESETS, "nope", CHOICE, seed=0)
    with pytest.raises(ValueError, match="weights"):
        ResetSource(RESETS, "robot_joint", CHOICE, seed=0, weights=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="no reset states"):
        ResetSource([], "robot_joint", CHOICE, seed=0)


# -- fragility ----------------------------------------------------------------------------------


def test_fragility_weights_hand_example():
    resets = RESETS + [fake("lift", "d0", 0.25)]  # lift/0.25 is not in the dict
    frag = {"lift/0.5": 0.5, "lift/0.75": 0.1}
    # mean rate 0.3 for the missing cell; floor 0.1: [0.6, 0.6, 0.2, 0.4] / 1.8
    w = fragility_weights(resets, frag, floor=0.1)
    np.testing.assert_allclose(w, [1 / 3, 1 / 3, 1 / 9, 2 / 9], rtol=1e-12)
    np.testing.assert_allclose(fragility_weights(resets, {}, floor=0.1), [0.25] * 4)
    assert fragility_key("lift", 0.5) == "lift/0.5"
    with pytest.raises(ValueError, match="floor"):
        fragility_weights(resets, frag, floor=0.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        fragility_weights(resets, {"lift/0.5": 1.5})


def test_fragility_from_rows_hand_example():
    def row(success, sigma=0.03, stage="0_base", kind="crest", status="ok", sid="lift/d9/tau0.5"):
        phase = float(sid.rsplit("tau", 1)[1])
        return dict(
            kind=kind, stage=stage, sigma=sigma, success=success, status=status,
            state_id=sid, phase=phase,
        )  # fmt: skip

    rows = [
        row(False),
        row(True),
        row(False, sigma=0.1),  # lift/0.5: 2 failures of 3
        row(True, sid="lift/d9/tau0.75"),
        row(True, sigma=0.1, sid="lift/d9/tau0.75"),  # lift/0.75: 0 of 2
        row(False, sigma=0.0),  # clean: ignored
        row(False, stage="1_dart"),  # another stage
        row(False, kind="official_start"),  # not a CREST row
        row(False, kind="oracle_suffix"),
        row(False, status="error"),  # error rows are not counted
        {**row(False, sid="can/d1/tau0.5"), "task": "can"},  # the task field wins
    ]
    got = fragility_from_rows(rows, "0_base")
    assert got == {"lift/0.5": pytest.approx(2 / 3), "lift/0.75": 0.0, "can/0.5": 1.0}
    assert fragility_from_rows(rows, "nope") == {}


def test_weighted_specs_follow_the_weights():
    w = np.array([0.6, 0.1, 0.3])
    src = ResetSource(RESETS, "robot_joint", CHOICE, seed=2, weights=w * 10)  # normalised
    np.testing.assert_allclose(src.weights, w)
    specs = [src.spec(i) for i in range(3000)]
    freq = np.bincount([s.candidate for s in specs], minlength=3) / 3000
    assert np.abs(freq - w).max() < 0.03
    same = ResetSource(RESETS, "robot_joint", CHOICE, seed=2, weights=w)
    assert [same.spec(i) for i in range(50)] == specs[:50]
    # sigma and seed do not depend on the state draw
    plain = [ResetSource(RESETS, "robot_joint", CHOICE, seed=2).spec(i) for i in range(50)]
    assert [(s.sigma, s.seed) for s in plain] == [(s.sigma, s.seed) for s in specs[:50]]


def test_source_from_cfg_weights_need_fragility():
    cfg = AlgoConfig(fragility_weighted=True, fragility_floor=0.1)
    with pytest.raises(ValueError, match="fragility"):
        source_from_cfg(cfg, RESETS, 0, None)
    src = source_from_cfg(cfg, RESETS, 0, {"lift/0.5": 0.5, "lift/0.75": 0.1})
    np.testing.assert_allclose(src.weights, [0.6, 0.6, 0.2] / np.float64(1.4))
    assert source_from_cfg(AlgoConfig(), RESETS, 0, {"lift/0.5": 1.0}).weights is None


# -- apply on the real simulator ------------------------------------------------------------------


@pytest.fixture(scope="module")
def lift():
    from crest_train.tasks import make_env

    env = make_env("lift")
    cands = []
    for seed in (0, 1):
        env.reset(seed=seed)
        cands.append(
            Candidate(f"lift/s{seed}/tau0", "lift", f"s{seed}", 0.0, 0, 50, env.snapshot())
        )
    yield env, cands
    env.close()


def test_apply_restores_and_perturbs_deterministically(lift):
    env, cands = lift
    src = ResetSource(cands, "robot_joint", SIGMA_DISTS.make("choice", values=[0.05]), seed=3)
    spec = src.spec(1)
    assert spec.candidate == 1 and spec.sigma == 0.05
    env.restore(cands[1].state)
    clean = env.qpos().copy()
    src.apply(env, spec)
    q1 = env.qpos().copy()
    env.reset(seed=5)  # anywhere else
    src.apply(env, spec)
    np.testing.assert_array_equal(env.qpos(), q1)
    idx = np.asarray(env.arm_qpos_indices)
    assert np.abs(q1[idx] - clean[idx]).max() > 1e-3
    # exactly the family with the recorded seed
    env.restore(cands[1].state)
    PERTURBATIONS.get("robot_joint")(env, 0.05, np.random.default_rng(stable_seed(3, 1, "reset")))
    np.testing.assert_array_equal(env.qpos(), q1)
    # sigma 0: the state itself, bitwise
    assert src.apply(env, replace(spec, sigma=0.0)) == {}
    np.testing.assert_array_equal(env.qpos(), clean)


# -- the stages draw from the source --------------------------------------------------------------


@pytest.fixture(scope="module")
def ctx(lift_context):
    return lift_context(2, 11, 5)[0]


def test_train_puts_resets_in_info(ctx, monkeypatch):
    import crest_train.policies.bc as bc

    monkeypatch.setattr(bc, "train_bc", lambda *a, **k: [0.0])
    cfg = DartConfig(n_episodes=2, reset_sigmas=[0.03], action_noise=0.0, buffer_steps=2)
    result = ALGOS.make("dart", cfg).train(ctx)
    assert [r["index"] for r in result.info["resets"]] == [0, 1]
    assert all(isinstance(v, int | float) for v in result.budget.values())
    json.dumps(result.info)


def test_dart_with_range_and_fragility_weights(ctx):
    frag = {fragility_key("lift", 0.5): 1.0, fragility_key("lift", 0.75): 0.0}
    cfg = DartConfig(
        n_episodes=3,
        reset_sigma_dist="uniform",
        reset_sigma_range=[0.01, 0.02],
        fragility_weighted=True,
        fragility_floor=0.1,
        action_noise=0.0,
        buffer_steps=2,
    )
    with pytest.raises(ValueError, match="fragility"):
        ALGOS.make("dart", cfg).collect(ctx)
    wctx = replace(ctx, fragility=frag)
    algo = ALGOS.make("dart", cfg)
    algo.collect(wctx)
    src = source_from_cfg(cfg, ctx.resets, ctx.seed, frag)
    assert [r["candidate"] for r in algo.last_resets] == [src.candidate_index(i) for i in range(3)]
    assert all(0.01 <= r["sigma"] < 0.02 for r in algo.last_resets)
    w = fragility_weights(ctx.resets, frag, 0.1)
    phases = np.array([c.phase for c in ctx.resets])
    expected = np.where(phases == 0.5, 1.1, 0.1)  # floor + failure rate
    np.testing.assert_allclose(w, expected / expected.sum())
