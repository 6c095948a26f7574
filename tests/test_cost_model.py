"""The cost model's arithmetic (``benchmarks/cost_model.py``) against hand-computed values.

Nothing here runs a simulator or times anything: small workloads whose seconds are worked out
by hand, and job counts derived from composed configs against counts worked out from the
YAML files.
"""

import importlib.util
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from hydra import compose, initialize_config_dir

import crest_train
from crest_train.plugins import arm_algos, register_configs
from crest_train.plugins import validated as to_config

ROOT = Path(__file__).resolve().parents[1]
CONF = Path(crest_train.__file__).parent / "conf"
register_configs()


def _load():
    spec = importlib.util.spec_from_file_location("cost_model", ROOT / "benchmarks/cost_model.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["cost_model"] = mod  # dataclasses resolve their module by name
    spec.loader.exec_module(mod)
    return mod


cm = _load()


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return to_config(compose(config_name="config", overrides=overrides))


def _costs(**kw):
    base = dict(
        step_s={"robosuite": 0.004, "libero": 0.005},
        expert_s={"robosuite": 0.002, "libero": 0.003},
        reset_s={"robosuite": 0.3, "libero": 1.0},
        build_s={"robosuite": 0.25, "libero": 1.0},
        first_build_s={"robosuite": 5.0, "libero": 3.0},
        restore_s={"robosuite": 0.001, "libero": 0.002},
        switch_s=0.2,
        render_s={"a@1": 0.05, "w@1": 0.03},
        act_a_s=0.001,
        act_b_s=0.0005,
        grad_step_s=0.03,
        pool_start_s=6.0,
    )
    return cm.UnitCosts(**(base | kw))


def test_the_module_imports_no_simulator():
    assert "robosuite" not in {m.split(".")[0] for m in vars(cm)}


def test_mean_costs_averages_every_field():
    m = cm.mean_costs(_costs(), _costs(switch_s=0.4, step_s={"robosuite": 0.006, "libero": 0.007}))
    assert m.switch_s == pytest.approx(0.3)
    assert m.step_s == pytest.approx({"robosuite": 0.005, "libero": 0.006})
    assert m.grad_step_s == pytest.approx(0.03) and m.verify_step_s is None
    warm = cm.mean_costs(_costs(), _costs(first_build_s={"robosuite": 0.2, "libero": 0.2}))
    assert warm.first_build_s == {"robosuite": 5.0, "libero": 3.0}  # a process's first: a's


def test_speedup_and_concurrency():
    s = cm.Scale(workers=3, efficiency=0.85)
    assert s.speedup(1) == 1.0
    assert s.speedup(3) == pytest.approx(2.7)  # 1 + 2 x 0.85
    assert cm.Serving(servers=4, server_concurrency=2).concurrency() == 8
    assert cm.Serving(servers=4, client_inflight=1).concurrency() == 1  # today's client
    assert cm.family("libero_10/3") == "libero" and cm.family("lift") == "robosuite"


def test_serial_phase_seconds_by_hand():
    w = cm.Work(env_steps=100, expert_steps=50, resets=2, restores=10, switches=1, builds=1, jobs=4)
    s = cm.phase_seconds(w, _costs(), cm.Serving(), cm.Scale(1), "verification", "lift")
    # 100 x 4 ms + 50 x 2 ms + 2 x 0.3 s + 10 x 1 ms + 1 x 0.2 s + 1 x 0.25 s = 1.56 s
    assert s["env"] == pytest.approx(1.56)
    assert s["policy"] == 0.0 and s["grad"] == 0.0 and s["total"] == pytest.approx(1.56)


def test_parallel_fraction_and_pool_start():
    w = cm.Work(env_steps=100, expert_steps=50, resets=2, restores=10, switches=1, builds=1, jobs=4)
    w.pool_starts = 1
    half = cm.Scale(3, 0.5, {"verification": 0.5})
    # S(3) = 2; 1.56 x (0.5 + 0.5 / 2) = 1.17, plus one 6 s pool start (N > 1)
    s = cm.phase_seconds(w, _costs(), cm.Serving(), half, "verification", "lift")
    assert s["env"] == pytest.approx(1.17 + 6.0)
    # a phase with p = 0 runs on one worker: no pool start, no speed-up
    s0 = cm.phase_seconds(w, _costs(), cm.Serving(), half, "demos", "lift")
    assert s0["env"] == pytest.approx(1.56)
    # never more workers than parallel units (4 jobs): N = 16 gives S(4) = 1 + 3 x 0.5
    many = cm.Scale(16, 0.5, {"verification": 1.0})
    w.pool_starts = 0
    s16 = cm.phase_seconds(w, _costs(), cm.Serving(), many, "verification", "lift")
    assert s16["env"] == pytest.approx(1.56 / 2.5)


def _grid_work():
    return cm.Work(env_steps=800, acting_steps=800, acting_jobs=8, jobs=8, lockstep=True, batch=8)


def test_lockstep_grid_in_process_by_hand():
    w = _grid_work()
    s = cm.phase_seconds(w, _costs(), cm.Serving(), cm.Scale(1), "audit_base", "lift", 1.25)
    # serial: 800 steps x 4 ms; acts: g x 800 / 8 = 125 lockstep steps x act(8) = 5 ms
    assert s["env"] == pytest.approx(3.2)
    assert s["policy"] == pytest.approx(125 * 0.005)
    par = cm.Scale(4, 1.0, {"audit_base": 1.0})
    s4 = cm.phase_seconds(w, _costs(), cm.Serving(), par, "audit_base", "lift", 1.25)
    # 4 workers, e = 1: 3.2 x g / 4 = 1.0 (the straggler factor applies across workers)
    assert s4["env"] == pytest.approx(1.0)
    assert s4["policy"] == pytest.approx(125 * 0.005)  # the policy stays in the parent


def test_lockstep_grid_remote_by_hand():
    w = _grid_work()
    oft = cm.Serving(remote=True, chunk=8, cameras=("a@1",), latency_s=0.1, servers=2)
    s = cm.phase_seconds(w, _costs(), oft, cm.Scale(1), "audit_base", "lift", 1.25)
    # requests = 800 / 8 + 8 x 7 / 16 = 103.5; renders 103.5 x 50 ms on top of 3.2 s steps
    assert s["env"] == pytest.approx(3.2 + 103.5 * 0.05)
    # refill rounds = 1.25 x 800 / 8 / 8 = 15.625, each ceil((8 / 1.25) / 2) = 4 latencies
    assert s["policy"] == pytest.approx(15.625 * 4 * 0.1)


def test_training_remote_and_in_process_by_hand():
    w = cm.Work(env_steps=80, acting_steps=80, acting_jobs=4, jobs=4)
    remote = cm.Serving(remote=True, latency_s=0.1, servers=2)
    s = cm.phase_seconds(w, _costs(), remote, cm.Scale(1), "collection", "lift")
    assert s["policy"] == pytest.approx(80 * 0.1)  # one request per step, one at a time
    pooled = cm.Scale(4, 1.0, {"collection": 1.0})
    sp = cm.phase_seconds(w, _costs(), remote, pooled, "collection", "lift")
    assert sp["policy"] == pytest.approx(80 * 0.1 / 2)  # two servers answer at once
    local = cm.phase_seconds(w, _costs(), cm.Serving(), cm.Scale(1), "collection", "lift")
    assert local["policy"] == pytest.approx(80 * 0.0015)  # act(1) = 1 + 0.5 ms


def test_grad_steps_and_policy_builds():
    w = cm.Work(grad_steps=100, ppo_steps=10, bc_calls=3, policy_builds=2)
    costs = _costs(policy_build_s=0.5, bc_call_s=0.25)
    s = cm.phase_seconds(w, costs, cm.Serving(), cm.Scale(64), "finetune", "lift")
    # PPO minibatches cost a grad step unless ppo_step_s is set; never parallel
    assert s["grad"] == pytest.approx(100 * 0.03 + 10 * 0.03 + 3 * 0.25 + 2 * 0.5)
    remote = cm.phase_seconds(w, costs, cm.Serving(remote=True), cm.Scale(1), "finetune", "lift")
    assert remote["grad"] == 0.0  # a served policy is fine-tuned elsewhere


AUDIT = SimpleNamespace(
    sigmas=[0.01, 0.03],
    n_seeds=2,
    official_starts=10,
    start_sigmas=[0.03],
    full_horizon=True,
    oracles=["oracle_suffix", "oracle_tracking"],
    phases=[0.5, 0.75],
    buffer_steps=40,
    horizon_mode="remaining",
    zero_steps=10,
    n_envs=8,
)


def test_audit_job_counts_by_hand():
    assert cm.grid_size(AUDIT) == 5  # clean + 2 sigmas x 2 seeds
    base = cm.audit_job_counts(AUDIT, 16, base=True, reached=3)
    assert base == {"official": 20, "crest": 80, "reached": 15, "full_horizon": 48}
    assert cm.audit_job_counts(AUDIT, 16, base=False)["full_horizon"] == 0
    assert cm.oracle_job_count(AUDIT, 16) == 2 * 16 * 5


def test_rollout_lengths_by_hand():
    cfg = SimpleNamespace(audit=AUDIT)
    shape = cm.TaskShape("lift", demo_len=40, horizon=150, model_per_demo=True)
    rates = cm.Rates(policy_success=0.5, start_success=1.0, stretch=1.0, straggler=1.0)
    w = cm.audit_work(cfg, shape, rates, states=2, base=False, batch=4)
    # remaining = 40 x (0.5 + 0.25) / 2 = 15; crest: 0.5 x 15 + 0.5 x (15 + 40) = 35 per job
    # official: success at L = 40 steps; jobs 20 x 40 + 10 x 35
    assert w.jobs == 20 + 10
    assert w.env_steps == pytest.approx(20 * 40 + 10 * 35)
    # models: 2 states + 20 starts, each its own; switches = models + B
    assert w.switches == 22 + 4 and w.restores == 30 - 26


def test_verification_work_by_hand():
    cfg = SimpleNamespace(audit=AUDIT, demos=SimpleNamespace(n_audit=2, n_train=6), stages=1)
    shape = cm.TaskShape("lift", demo_len=36, horizon=150, model_per_demo=True)
    w = cm.verification_work(cfg, shape)
    # 8 demos: replay 0.75 x 36 = 27, suffixes 18 + 9; 16 candidates x 10 zero steps
    assert w.verify_steps == pytest.approx(8 * 54 + 16 * 10) and w.env_steps == 0
    assert w.jobs == 16 and w.switches == 8 and w.restores == 8 + 32 - 8
    costs = _costs(verify_step_s={"robosuite": 0.005, "libero": 0.006})
    s = cm.phase_seconds(w, costs, cm.Serving(), cm.Scale(1), "verification", "lift")
    # 592 steps x 5 ms + 32 restores x 1 ms + 8 compiles x 0.2 s
    assert s["total"] == pytest.approx(592 * 0.005 + 32 * 0.001 + 8 * 0.2)


def _algo(**kw):
    base = dict(
        name="dart",
        n_episodes=100,
        label_budget=3000,
        reset_phases=[],
        resets="crest",
        mixed_initial_fraction=0.5,
        buffer_steps=40,
        finetune_steps=1000,
    )
    return SimpleNamespace(**(base | kw))


def test_collection_work_by_hand():
    shape = cm.TaskShape("lift", demo_len=36, horizon=150)
    rates = cm.Rates(collect_stretch=1.0)
    phases = [0.5, 0.75]
    dart = cm.collection_work(_algo(), shape, rates, phases)
    # remaining 36 x (0.5 + 0.25) / 2 = 13.5 per episode; the budget (223 episodes) is not hit
    assert dart.jobs == 100 and dart.env_steps == pytest.approx(1350)
    assert dart.expert_steps == dart.env_steps and dart.acting_steps == 0
    small = cm.collection_work(_algo(label_budget=270), shape, rates, phases)
    assert small.jobs == 20  # ceil(270 / 13.5)
    twin = cm.collection_work(_algo(resets="initial_states"), shape, rates, phases)
    assert twin.jobs == 84 and twin.env_steps == pytest.approx(84 * 36)  # 36 per episode: budget
    bc = cm.collection_work(_algo(name="bc"), shape, rates, phases)
    assert bc.jobs == 84 and bc.env_steps == 84 * 36  # ceil(3000 / 36) fresh demos
    rl = _algo(
        name="residual_rl", rl_frames=3000, rl_frames_per_batch=400, ppo_epochs=4, ppo_minibatch=100
    )
    w = cm.collection_work(rl, shape, rates, phases)
    assert w.env_steps == 3200 and w.ppo_steps == 8 * 4 * 4  # 8 whole batches
    assert cm.finetune_work(rl).grad_steps == 0 and cm.finetune_work(_algo()).grad_steps == 1000


def test_compare_interventions_counts_from_the_config():
    cfg = _compose(["+experiment=compare_interventions"])
    arms = arm_algos(cfg)
    assert len(arms) == 9
    # 1 stage x 9 arms x 3 training seeds re-audits, plus the base audit
    assert cm.study_counts(cfg, len(arms)) == {"audits": 28, "trainings": 27}
    assert cm.candidate_counts(cfg) == {"audit": 8 * 2, "train": 40 * 2}
    # thin audit, overridden: sigmas {.01, .03} x 2 seeds + clean; 10 starts, no start sigma
    counts = cm.audit_job_counts(cfg.audit, 16, base=True)
    assert counts == {"official": 10, "crest": 16 * 5, "reached": 0, "full_horizon": 0}
    assert cm.oracle_job_count(cfg.audit, 16) == 1 * 16 * 5  # the suffix oracle only
    shapes = {t: cm.TaskShape(t, 36, 150) for t in ("lift", "stack", "pick_place_can", "door")}
    works = cm.counted(cm.run_work(cfg, shapes, cm.Rates(), arms))
    assert works["audit_base"].jobs == 4 * 90
    assert works["audit_stages"].jobs == 4 * 27 * 90
    assert works["base_bc"].grad_steps == 4 * 3000
    # 7 BC-type arms fine-tune 1000 steps, x 3 seeds x 4 tasks; residual RL: PPO instead
    assert works["finetune"].grad_steps == 7 * 1000 * 3 * 4
    assert works["collection"].ppo_steps == 2 * 3 * 4 * 8 * 4 * 4
    assert works["finetune"].policy_builds == 4 * (27 - 1)  # later chains reload the base


def test_smoke_counts_from_the_config():
    cfg = _compose(["+experiment=smoke"])
    arms = arm_algos(cfg)
    assert cm.study_counts(cfg, len(arms)) == {"audits": 2, "trainings": 1}
    assert cm.candidate_counts(cfg) == {"audit": 2 * 2, "train": 6 * 2}
    # crest audit, smoke sizes: sigma .03 x 1 seed + clean; 4 starts x (clean + sigma .03)
    base = cm.audit_job_counts(cfg.audit, 4, base=True)
    assert base == {"official": 8, "crest": 8, "reached": 0, "full_horizon": 8}
    assert sum(cm.audit_job_counts(cfg.audit, 4, base=False).values()) == 16
    assert cm.oracle_job_count(cfg.audit, 4) == 2 * 4 * 2


def test_paper_grid_from_the_config():
    cfg = _compose(
        ["task=libero_10", "audit=paper", "stages=0", "demos.n_audit=6", "audit.official_starts=5"]
    )
    assert cm.grid_size(cfg.audit) == 13  # clean + 4 sigmas x 3 seeds, the paper's
    assert cm.candidate_counts(cfg) == {"audit": 12, "train": 0}
    counts = cm.audit_job_counts(cfg.audit, 9, base=True, reached=5)
    # 5 starts x sigma {0, .01, .03}; 9 states x 13; 5 reached x 13; 9 x (1 + 3) full horizon
    assert counts == {"official": 15, "crest": 117, "reached": 65, "full_horizon": 36}
    study = cm.paper_study(cfg)
    assert len(study.shapes) == 40
    states = sum(cm.verified_states(12, s.verified_frac) for s in study.shapes.values())
    assert states == 40 * 9  # 351 / 480 of 12 rounds to 9 per task
    assert math.isclose(next(iter(study.shapes.values())).verified_frac, 351 / 480)


def test_predict_sums_phases_and_charges_first_builds():
    cfg = SimpleNamespace(
        audit=AUDIT,
        demos=SimpleNamespace(n_audit=2, n_train=6),
        stages=0,
        train_seeds=1,
        policy=SimpleNamespace(bc_steps=10),
    )
    cfg.audit.policy_reached = False
    shapes = {"lift": cm.TaskShape("lift", 36, 150, 1.0, True)}
    works = cm.run_work(cfg, shapes, cm.Rates(demo_cached=True), {})
    costs = _costs(policy_first_s=7.0, policy_build_s=0.5)
    out = cm.predict(works, costs, cm.Serving(), cm.Scale(1), cm.Rates())
    assert out["setup"]["total"] == 5.0  # lift's first env
    assert out["base_bc"]["total"] == pytest.approx(10 * 0.03 + 0.5 + 7.0)  # + first LeRobot
    assert out["demos"]["total"] == 0.0  # cached demos
    assert out["all"]["total"] == pytest.approx(sum(out[p]["total"] for p in cm.PHASES))


def test_fmt_s():
    assert [cm.fmt_s(s) for s in (45, 720, 3.4 * 3600, 2.1 * 86400)] == [
        "45 s",
        "12 min",
        "3.4 h",
        "2.1 d",
    ]
