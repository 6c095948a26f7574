"""The thin audit on the real simulator: candidates, validity, perturbation, rows."""

import numpy as np
import pytest

from crest_train.audit.auditor import AuditPlan, audit_jobs, run_and_record
from crest_train.audit.rollout import run_jobs
from crest_train.audit.rows import RowWriter, read_rows
from crest_train.datasets.generate import generate_demos
from crest_train.policies.scripted import ScriptedPolicy
from crest_train.policies.zero import ZeroPolicy
from crest_train.states.candidates import build_candidates, subset_hash, verify
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.tasks import make_env, make_expert


@pytest.fixture(scope="module")
def setup():
    demos = generate_demos(lambda: make_env("lift"), make_expert("lift"), 2, seed=3, progress=False)
    envs = [make_env("lift") for _ in range(3)]
    cands = build_candidates(envs[0], demos, [0.25, 0.5, 0.75])
    verdicts = verify(envs[0], cands, demos)
    return demos, envs, cands, verdicts


def test_candidates_are_prefix_replays(setup):
    demos, envs, cands, _ = setup
    assert len(cands) == 6
    c = cands[1]  # demo_0 at tau 0.5
    assert c.k == int(0.5 * demos[0].length) and c.remaining == demos[0].length - c.k
    # the snapshot equals the recorded state after k actions
    assert np.array_equal(c.state.flat, demos[0].states[c.k])


def test_expert_suffix_validates_own_demos(setup):
    _, _, _, verdicts = setup
    assert all(v.valid for v in verdicts)  # the expert's own suffix solves its own states
    assert not any(v.zero_terminal for v in verdicts)


def test_robot_joint_touches_only_arm_qpos(setup):
    _, envs, cands, _ = setup
    env = envs[0]
    env.restore(cands[2].state)
    q0, v0 = env.qpos(), env.sim.data.qvel.copy()
    m = PERTURBATIONS.get("robot_joint")(env, 0.03, np.random.default_rng(0))
    dq = env.qpos() - q0
    arm = np.asarray(env.arm_qpos_indices)
    other = np.setdiff1d(np.arange(dq.size), arm)
    assert np.all(dq[arm] != 0) and np.all(dq[other] == 0)
    assert np.array_equal(env.sim.data.qvel, v0)
    z = np.random.default_rng(0).standard_normal(7)
    assert m["qpos_l2"] == pytest.approx(np.linalg.norm(0.03 * z))
    assert 0 < m["eef_shift"] < 0.2


def _plan(cands, verdicts):
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    return AuditPlan(kept, "robot_joint", [0.03], 1, 20, 0, subset_hash([c.state_id for c in kept]))


def test_rows_are_deterministic_and_resumable(setup, tmp_path):
    _, envs, cands, verdicts = setup
    plan = _plan(cands, verdicts)
    jobs = audit_jobs(plan, "s", "scripted")
    policy = ScriptedPolicy(lambda: make_expert("lift"), envs)
    w = RowWriter(tmp_path / "a.jsonl")
    assert run_and_record(envs, policy, jobs, w, {}, "t", progress=False) == len(jobs)
    assert run_and_record(envs, policy, jobs, w, {}, "t", progress=False) == 0  # resume
    w2 = RowWriter(tmp_path / "b.jsonl")
    run_and_record(envs, policy, jobs, w2, {}, "t", progress=False)
    assert read_rows(tmp_path / "a.jsonl") == read_rows(tmp_path / "b.jsonl")
    rows = read_rows(tmp_path / "a.jsonl")
    clean = [r for r in rows if r["sigma"] == 0.0]
    assert all(r["success"] and r["status"] == "ok" for r in clean)  # closed-loop expert
    assert {r["subset_hash"] for r in rows} == {plan.subset_hash}


def test_zero_policy_fails_from_verified_states(setup):
    _, envs, cands, verdicts = setup
    plan = _plan(cands, verdicts)
    jobs = [j for j in audit_jobs(plan, "z", "zero") if j.sigma == 0.0]
    outs = list(run_jobs(envs, ZeroPolicy(), jobs, progress=False))
    assert not any(o["success"] for o in outs)  # sanity: states are not trivially terminal
    assert all(o["steps"] == j.horizon for o, j in zip(outs, jobs, strict=True))


def test_full_horizon_mode_gives_the_task_horizon(setup):
    _, envs, cands, verdicts = setup
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    plan = AuditPlan(
        kept,
        "robot_joint",
        [0.03],
        1,
        20,
        0,
        "h",
        horizon_mode="full",
        task_horizon=envs[0].horizon,
    )
    jobs = audit_jobs(plan, "s", "p")
    assert {j.horizon for j in jobs} == {envs[0].horizon}
    assert {j.meta["horizon_mode"] for j in jobs} == {"full"}
    short = audit_jobs(_plan(cands, verdicts), "s", "p")
    assert [j.horizon for j in short] == [c.remaining + 20 for c in kept for _ in range(2)]


def test_full_horizon_control_jobs_rerun_clean_and_upper_sigma(setup):
    from crest_train.audit.auditor import full_horizon_jobs

    _, envs, cands, verdicts = setup
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    plan = AuditPlan(kept, "robot_joint", [0.01, 0.03], 2, 20, 0, "h", task_horizon=150)
    jobs = full_horizon_jobs(plan, "s", "p", upper=0.03)
    assert {j.key["kind"] for j in jobs} == {"full_horizon"}
    assert {j.sigma for j in jobs} == {0.0, 0.03} and {j.horizon for j in jobs} == {150}
    assert len(jobs) == len(kept) * (1 + 2)
    main = {
        (j.key["state_id"], j.sigma, j.key["seed_index"]): j for j in audit_jobs(plan, "s", "p")
    }
    for j in jobs:  # same perturbation noise as the default-horizon job it controls
        assert main[(j.key["state_id"], j.sigma, j.key["seed_index"])].noise_seed == j.noise_seed


def test_perturbed_official_starts_change_only_the_start(setup):
    from crest_train.audit.auditor import official_start_jobs
    from crest_train.states.verified import official_starts

    _, envs, _, _ = setup
    starts = official_starts(envs[0], 2, 100_000)
    jobs = official_start_jobs(starts, "lift", 150, "s", "p", start_sigmas=[0.03], base_seed=0)
    assert [(j.family, j.sigma) for j in jobs] == [("none", 0.0), ("start", 0.03)] * 2
    outs = list(run_jobs(envs[:1], ZeroPolicy(), [jobs[0], jobs[1]], progress=False))
    assert outs[0]["qpos_l2"] == 0.0 and 0.0 < outs[1]["qpos_l2"] < 0.3
    assert outs[1]["family"] == "start" and outs[1]["noise_seed"] == jobs[1].noise_seed != 0


def test_tracking_oracle_rows_join_policy_rows(setup, tmp_path):
    from crest_train.audit.auditor import oracle_jobs, run_oracle

    demos, envs, cands, verdicts = setup
    plan = _plan(cands, verdicts)
    w = RowWriter(tmp_path / "o.jsonl")
    by_name = {d.name: d for d in demos}
    n = run_oracle(envs[0], plan, by_name, w, {}, "oracle_tracking", progress=False)
    assert n == len(oracle_jobs(plan, "oracle_tracking")) == 2 * len(plan.states)
    rows = read_rows(tmp_path / "o.jsonl")
    assert {r["kind"] for r in rows} == {"oracle_tracking"}
    assert {r["policy_id"] for r in rows} == {"eef_tracking"}
    clean = [r for r in rows if r["sigma"] == 0.0]
    assert all(r["success"] for r in clean)  # on the demo itself it replays the suffix
    assert run_oracle(envs[0], plan, by_name, w, {}, "oracle_tracking", progress=False) == 0
    policy_keys = {
        (j.key["state_id"], j.sigma, j.key["seed_index"]) for j in audit_jobs(plan, "s", "p")
    }
    assert {(r["state_id"], r["sigma"], r["seed_index"]) for r in rows} == policy_keys


def _switches(batches) -> int:
    """Model changes summed over env slots (slot i runs job i of every batch)."""
    n = 0
    for i in range(max(map(len, batches))):
        models = [b[i].start.model_xml for b in batches if i < len(b)]
        n += sum(a != b for a, b in zip(models, models[1:], strict=False))
    return n


def test_model_lanes_keep_each_env_on_one_model():
    from types import SimpleNamespace

    from crest_train.audit.rollout import model_lanes

    # 3 demos (models a, b, c) x 4 jobs each, state-major as audit_jobs makes them
    jobs = [
        SimpleNamespace(start=SimpleNamespace(model_xml=m), id=f"{m}{k}")
        for m in "abc"
        for k in range(4)
    ]
    batches = model_lanes(jobs, 4)
    assert [len(b) for b in batches] == [4, 4, 4]
    assert sorted(j.id for b in batches for j in b) == sorted(j.id for j in jobs)
    plain = [jobs[i : i + 4] for i in range(0, 12, 4)]  # every slot sees a, b, c
    assert (_switches(plain), _switches(batches)) == (8, 2)  # lanes: a a a | a b b | b b c | c c c
    assert [len(b) for b in model_lanes(jobs[:5], 3)] == [3, 2]  # only trailing lanes short


def test_model_lanes_give_the_same_rows(setup, tmp_path):
    """A per-env policy (the closed-loop expert): lanes change batch make-up, not outcomes."""
    import json

    _, envs, cands, verdicts = setup
    plan = _plan(cands, verdicts)
    jobs = audit_jobs(plan, "s", "scripted")
    policy = ScriptedPolicy(lambda: make_expert("lift"), envs)
    rows = {}
    for lanes in (False, True):
        outs = list(run_jobs(envs, policy, jobs, progress=False, lanes=lanes))
        rows[lanes] = sorted(json.dumps(o, sort_keys=True) for o in outs)
    assert rows[True] == rows[False] and len(rows[True]) == len(jobs)
