"""Policy-reached held-out states on the real simulator."""

import math

import numpy as np
import pytest

from crest_train.audit.policy_states import harvest, rollout_snapshots, verify_reached
from crest_train.policies.scripted import ScriptedPolicy
from crest_train.policies.zero import ZeroPolicy
from crest_train.states.verified import official_starts
from crest_train.tasks import make_env, make_expert


@pytest.fixture(scope="module")
def envs():
    es = [make_env("lift") for _ in range(2)]
    yield es
    for e in es:
        e.close()


def test_harvest_cuts_successful_rollouts_at_their_phases(envs):
    starts = official_starts(envs[0], 3, 100_000)
    policy = ScriptedPolicy(lambda: make_expert("lift"), envs)
    rolled = rollout_snapshots(envs, policy, [s for _, s in starts], envs[0].horizon)
    assert all(t > 0 for t, _ in rolled) and all(len(s) == t for t, s in rolled)
    cands = harvest(envs, policy, starts, [0.0, 0.5], envs[0].horizon)
    assert len(cands) == 6
    t_star = rolled[1][0]
    c = cands[3]  # start 1, tau 0.5
    assert c.state_id == f"lift/policy_seed{starts[1][0]}/tau0.5"
    assert c.k == math.floor(0.5 * t_star) and c.remaining == t_star - c.k
    assert np.array_equal(cands[2].state.flat, starts[1][1].flat)  # tau 0 is the start itself
    verdicts = verify_reached(envs, policy, cands, buffer_steps=20)
    assert len(verdicts) == len(cands)
    assert all(v.valid and not v.zero_terminal and v.verified for v in verdicts)
    assert [v.state_id for v in verdicts] == [c.state_id for c in cands]


def test_a_policy_that_never_succeeds_yields_no_states(envs):
    starts = official_starts(envs[0], 2, 100_000)
    assert harvest(envs, ZeroPolicy(), starts, [0.5], 30) == []
