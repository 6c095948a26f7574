"""Env pools: worker processes (and Ray actors) give the serial path's rows, bitwise.

The policy is a LeRobot ``crest_mlp`` (BC on two scripted lift demos), called once per control
step on the whole batch in this process; the envs run in workers. Broken jobs (a perturbation
that raises, a NaN injection, a state MuJoCo flags as unstable) become error rows without
touching their batch-mates or the pool.
"""

import functools
import json
import os
import signal
from dataclasses import replace
from types import SimpleNamespace

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

from crest_train.audit.auditor import AuditPlan, audit_jobs
from crest_train.audit.executor import (
    EXECUTORS,
    EnvPool,
    SerialEnvPool,
    WorkerDied,
    WorkerError,
    make_env_pool,
)
from crest_train.audit.rollout import Job, run_jobs
from crest_train.datasets.generate import bc_arrays, generate_demos
from crest_train.envs import ENV_STATE_KEY, STATE_KEY
from crest_train.policies import POLICIES
from crest_train.policies.bc import train_bc
from crest_train.states.candidates import build_candidates
from crest_train.tasks import make_env, make_expert

torch.set_num_threads(1)

N_ENVS, N_WORKERS = 3, 2
MAKE_LIFT = functools.partial(make_env, "lift")


def _same(a: list[dict], b: list[dict]) -> bool:
    """Equal as written to rows.jsonl (JSON, so NaN measurements compare equal)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _bad(job: Job, name: str, **kw) -> Job:
    return replace(job, key={**job.key, "state_id": f"{job.key['state_id']}/{name}"}, **kw)


@pytest.fixture(scope="module", autouse=True)
def _cwd(tmp_path_factory):
    """MuJoCo logs its instability warnings to ./MUJOCO_LOG.TXT: keep that out of the repo."""
    old = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(old)


@pytest.fixture(scope="module")
def setup():
    demos = generate_demos(MAKE_LIFT, make_expert("lift"), 2, seed=3, progress=False)
    envs = [make_env("lift") for _ in range(N_ENVS)]
    cands = build_candidates(envs[0], demos, [0.6, 0.8], progress=False)
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=200, batch_size=64, progress=False)
    plan = AuditPlan(cands, "robot_joint", [0.05], 1, 5, 0, "h")
    good = audit_jobs(plan, "s", policy.policy_id)
    # a state MuJoCo calls unstable at the first step (huge qvel: BADQVEL, then auto-reset)
    env = envs[0]
    env.restore(cands[0].state)
    env.sim.data.qvel[0] = 1e11
    hot = env.snapshot()
    bad = [
        _bad(good[1], "nofamily", family="no_such_family"),
        _bad(good[3], "nan", sigma=float("nan")),
        _bad(good[0], "unstable", start=hot),
    ]
    jobs = [bad[0], good[0], bad[1], good[1], bad[2], *good[2:]]
    return envs, policy, jobs


@pytest.fixture(scope="module")
def serial_rows(setup):
    envs, policy, jobs = setup
    return list(run_jobs(envs, policy, jobs, progress=False))


@pytest.fixture(scope="module")
def process_rows(setup):
    _, policy, jobs = setup
    with EnvPool(MAKE_LIFT, N_ENVS, N_WORKERS) as pool:
        assert len(pool) == N_ENVS and pool.layout == [[0, 2], [1]]
        return list(run_jobs(pool, policy, jobs, progress=False))


def test_process_pool_gives_the_serial_rows(serial_rows, process_rows):
    assert _same(process_rows, serial_rows)  # every field, floats to the last bit
    ok = [r for r in serial_rows if r["status"] == "ok"]
    assert len(ok) == len(serial_rows) - 3 and all(r["error"] == "" for r in ok)
    assert len({r["steps"] for r in ok}) > 1  # real rollouts, not all cut at the same step


def test_broken_jobs_are_error_rows_with_reasons(process_rows):
    by_id = {r["state_id"]: r for r in process_rows}
    errors = {sid.rsplit("/", 1)[1]: r for sid, r in by_id.items() if r["status"] == "error"}
    assert set(errors) == {"nofamily", "nan", "unstable"}
    assert errors["nofamily"]["error"].startswith(
        "start: ValueError: unknown perturbation family 'no_such_family'"
    )
    assert errors["nan"]["error"] == "start: FloatingPointError: non-finite qpos"
    assert errors["unstable"]["error"].startswith(
        "step 0: FloatingPointError: MuJoCo instability warning: badqvel"
    )
    assert errors["unstable"]["steps"] == 1
    assert not any(r["success"] for r in errors.values())


@pytest.mark.slow
def test_ray_gives_the_process_pool_rows(setup, process_rows):
    ray = pytest.importorskip("ray")
    _, policy, jobs = setup
    ray.init(num_cpus=N_WORKERS, include_dashboard=False, object_store_memory=80 * 2**20)
    try:
        with make_env_pool("ray", MAKE_LIFT, N_ENVS, N_WORKERS) as pool:
            rows = list(run_jobs(pool, policy, jobs, progress=False))
    finally:
        ray.shutdown()
    assert _same(rows, process_rows)


# --------------------------------------------------------------------- pool mechanics, no sim


# Picklable stand-ins that need no simulator (and make the worker import nothing heavy):
# an "env" with close(), whose restore(state) is os._exit(state), and an env factory that raises.
_FakeEnv = functools.partial(SimpleNamespace, close=int, restore=os._exit)
_failing_env = functools.partial(int, "no simulator here")


def _fake_job(exit_code: int = 3) -> Job:
    return Job({}, exit_code, "none", 0.0, 0, 1)


def test_killed_worker_raises_clear_error():
    pool = EnvPool(_FakeEnv, 2, 2)
    os.kill(pool.pids[1], signal.SIGKILL)
    with pytest.raises(WorkerDied, match=r"env worker 1 \(pid \d+, envs \[1\]\) died .*signal 9"):
        pool.step([0, 1], [np.zeros(7), np.zeros(7)], 0)
    assert pool.closed
    with pytest.raises(RuntimeError, match="is closed"):
        pool.start([_fake_job()])


def test_worker_dying_mid_call_raises_clear_error():
    pool = EnvPool(_FakeEnv, 1, 1)
    with pytest.raises(WorkerDied, match=r"died during 'start': exit code 3"):
        pool.start([_fake_job()])
    assert pool.closed


def test_worker_that_cannot_build_its_envs_reports_why():
    with pytest.raises(WorkerError, match="(?s)failed in startup.*ValueError: invalid literal"):
        EnvPool(_failing_env, 1, 1)


def test_make_env_pool_names():
    assert EXECUTORS.known() == ["auto", "process", "ray", "serial"]
    pool = make_env_pool("serial", _FakeEnv, 2, 4)
    assert isinstance(pool, SerialEnvPool) and len(pool) == 2
    pool.close()
    with pytest.raises(ValueError, match="unknown executor 'dask'; known: auto, process, ray"):
        make_env_pool("dask", _FakeEnv, 2)


def test_auto_is_a_process_pool_per_core_or_serial_on_one_core(monkeypatch):
    from crest_train.audit import executor

    monkeypatch.setattr(executor, "machine_cores", lambda: 4)
    assert executor.resolve_executor("auto", 0, 8) == ("process", 4)
    assert executor.resolve_executor("auto", 0, 3) == ("process", 3)  # never more than envs
    assert executor.resolve_executor("auto", 2, 8) == ("process", 2)
    assert executor.resolve_executor("ray", 0, 8) == ("ray", 4)
    assert executor.resolve_executor("serial", 4, 8) == ("serial", 1)
    monkeypatch.setattr(executor, "machine_cores", lambda: 1)
    assert executor.resolve_executor("auto", 0, 8) == ("serial", 1)
    pool = make_env_pool("auto", _FakeEnv, 2)
    assert isinstance(pool, SerialEnvPool)
    pool.close()


def test_stock_stepping_gives_the_fast_rows(setup, serial_rows):
    """``task.fast_step=false`` (robosuite's own substep loop) writes the default's rows."""
    from crest_train.taskrun import make_task_env

    envs, policy, jobs = setup
    assert envs[0].fast_step  # the default
    stock = [make_task_env("lift", 0, fast_step=False) for _ in range(N_ENVS)]
    assert not stock[0].fast_step
    assert _same(list(run_jobs(stock, policy, jobs, progress=False)), serial_rows)
