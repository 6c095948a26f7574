"""The default policy trained by BC on scripted lift demos reaches >= 90% on held-out seeds.

A re-measurement (~130 s: 40 demos, 3000 BC steps, 50 rollouts), marked ``measure`` to keep CI
within its time: ``uv run pytest -m measure tests/policies/test_bc_lift.py``.
"""

import pytest

from crest_train.audit.auditor import official_start_jobs
from crest_train.audit.rollout import run_jobs
from crest_train.datasets.generate import bc_arrays, generate_demos
from crest_train.envs import ENV_STATE_KEY, STATE_KEY
from crest_train.policies import POLICIES
from crest_train.policies.bc import train_bc
from crest_train.tasks import make_env, make_expert


@pytest.mark.measure
def test_crest_mlp_official_start_success_on_50_heldout_seeds():
    demos = generate_demos(
        lambda: make_env("lift"), make_expert("lift"), 40, seed=0, progress=False
    )
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=3000, batch_size=256, seed=0, progress=False)
    envs = [make_env("lift") for _ in range(8)]
    starts = []
    for seed in range(100_000, 100_050):  # disjoint from the demo seeds 0..~40
        envs[0].reset(seed=seed)
        starts.append((seed, envs[0].snapshot()))
    jobs = official_start_jobs(starts, "lift", envs[0].horizon, "t", policy.policy_id)
    outs = list(run_jobs(envs, policy, jobs, progress=False))
    k = sum(o["success"] for o in outs)
    print(f"official-start success: {k}/50")
    assert all(o["status"] == "ok" for o in outs)
    assert k >= 45
