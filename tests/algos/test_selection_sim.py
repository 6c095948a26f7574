"""A DART stage selecting on real validation rollouts (lift, in this process, tiny budgets).

The base's validation rows once, then the stage's two fine-tuning checkpoints scored on the
same held-out train states through an env pool: the policy the stage returns is the kept one,
the record's numbers are its rows', and no episode starts from a validation state.
"""

from dataclasses import replace

import pytest

from crest_train.algos import ALGOS
from crest_train.algos.dart import DartConfig
from crest_train.algos.selection import (
    ROWS_FILE,
    Selector,
    validation_plan,
    validation_split,
    without_validation,
)
from crest_train.audit.auditor import AuditPlan
from crest_train.audit.executor import InProcessEnvs
from crest_train.audit.rows import read_rows

COMMON = {"code_version": "test", "config_hash": "h"}


@pytest.mark.slow
def test_dart_keeps_the_checkpoint_its_validation_rollouts_choose(lift_context, tmp_path):
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc
    from crest_train.tasks import make_env

    ctx, demos = lift_context(3, 21, 7)
    split = validation_split(ctx.resets, 1, seed=0, task="lift")
    resets, _ = without_validation(ctx.resets, demos, split)
    audit = AuditPlan(list(ctx.resets), "robot_joint", [0.01, 0.03, 0.1], 1, 10, 0, "")
    plan = validation_plan(audit, split, 0.03)
    assert plan.sigmas == [0.01, 0.03] and plan.kind == "validation" and resets
    policy = POLICIES.make("crest_mlp", data=ctx.demo_data, seed=0)
    train_bc(policy, ctx.demo_data, steps=100, batch_size=64, seed=0, progress=False)
    cfg = DartConfig(
        n_episodes=2, finetune_steps=20, batch_size=64, select_checkpoints=2, val_states=1
    )
    selector = Selector(plan, tmp_path / ROWS_FILE, COMMON, 0.03, 0.05, progress=False)
    pool = InProcessEnvs([make_env("lift") for _ in range(2)], owns=True)
    try:
        base = selector.run_base(pool, policy)
        stage = replace(ctx, policy=policy, resets=resets, selector=selector, pool=pool)
        res = ALGOS.make("dart", cfg).train(replace(stage, stage_name="1_dart"))
    finally:
        pool.close()
    rec = res.info["selection"]
    assert [c["step"] for c in rec["candidates"]] == [10, 20]
    assert res.policy.policy_id == rec["kept_policy_id"] != base["policy_id"]
    rows = read_rows(tmp_path / ROWS_FILE)
    val = {c.state_id for c in split.states}
    assert len(rows) == 3 * 3 * len(val)  # base + 2 candidates x (sigma 0, 0.01, 0.03) x states
    assert {r["state_id"] for r in rows} == val
    assert not val & {r["state_id"] for r in res.info["resets"]}
    kept = next(c for c in rec["candidates"] if c["name"] == rec["kept"])
    clean = [r for r in rows if r["policy_id"] == kept["policy_id"] and r["sigma"] == 0.0]
    assert len(clean) == len(val)
    assert kept["r0"] == sum(r["success"] for r in clean) / len(clean)
    assert rec["rollouts"] == 2 * 3 * len(val) and rec["base"] == base
