"""A worker killed mid-audit: the pool restarts, its batch reruns, the rows are unchanged.

A real tiny lift audit (a LeRobot ``crest_mlp`` BC policy, plus 1e-3 noise from torch's
global RNG) runs through ``run_and_record`` on the process and Ray executors while the policy
SIGKILLs worker 0 during its third ``act`` of the second batch. The rows file then holds
exactly the rows of a serial, uninterrupted run: every field, each key once. A stub backend
checks what the rows may not show: the rerun batch's actions are the uninterrupted ones (the
global RNG is put back), and a worker that keeps dying stops after the bound with one line.
"""

import functools
import json
import logging
import os
import signal
import time
from types import SimpleNamespace

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

from crest_train.audit.auditor import AuditPlan, audit_jobs, run_and_record
from crest_train.audit.executor import EnvPool, WorkerDied, make_env_pool
from crest_train.audit.rollout import Job, run_jobs
from crest_train.audit.rows import RowWriter, read_rows, row_key
from crest_train.datasets.generate import bc_arrays, generate_demos
from crest_train.envs import ENV_STATE_KEY, STATE_KEY
from crest_train.policies import POLICIES
from crest_train.policies.bc import train_bc
from crest_train.policies.zero import ZeroPolicy
from crest_train.states.candidates import build_candidates
from crest_train.tasks import make_env, make_expert

torch.set_num_threads(1)

N_ENVS, N_WORKERS = 2, 2
MAKE_LIFT = functools.partial(make_env, "lift")
COMMON = {"config_hash": "h", "code_version": "test"}
KILL_AT = (2, 3)  # (reset, act call): the third control step of the second batch


def _dead(pid: int) -> bool:
    """Gone, or a zombie (killed, not yet reaped by its parent)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


class _KillingPolicy:
    """The policy, plus 1e-3 torch noise on its actions; kills ``pool``'s worker 0 at ``at``.

    ``at`` is (reset count, act count since that reset); a rerun batch is a new reset, so the
    kill happens once.
    """

    def __init__(self, policy, pool=None, at=KILL_AT):
        self.policy, self.pool, self.at = policy, pool, at
        self.policy_id = policy.policy_id
        self.resets = self.acts = self.kills = 0

    def reset(self, n_envs: int = 1) -> None:
        self.resets, self.acts = self.resets + 1, 0
        self.policy.reset(n_envs)

    def act(self, obs):
        self.acts += 1
        if self.pool is not None and (self.resets, self.acts) == self.at:
            pid = self.pool.pids[0]
            os.kill(pid, signal.SIGKILL)
            deadline = time.time() + 10
            while not _dead(pid) and time.time() < deadline:
                time.sleep(0.01)
            self.kills += 1
        actions = self.policy.act(obs)
        return actions + 1e-3 * torch.randn(actions.shape).numpy()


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
    cands = build_candidates(envs[0], demos, [0.8], progress=False)
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=200, batch_size=64, progress=False)
    plan = AuditPlan(cands, "robot_joint", [0.05], 1, 5, 0, "h")
    jobs = audit_jobs(plan, "s", policy.policy_id)
    assert len(jobs) == 2 * N_ENVS  # two batches: the kill falls in the second
    return envs, policy, jobs


def _record(envs, policy, jobs, path) -> list[dict]:
    torch.manual_seed(0)
    writer = RowWriter(path)
    assert run_and_record(envs, policy, jobs, writer, COMMON, "audit", progress=False) == len(jobs)
    return read_rows(path)


def _by_key(rows: list[dict]) -> str:
    return json.dumps(sorted(rows, key=lambda r: json.dumps(row_key(r))), sort_keys=True)


@pytest.fixture(scope="module")
def serial_rows(setup, tmp_path_factory):
    envs, policy, jobs = setup
    wrapped = _KillingPolicy(policy)
    rows = _record(envs, wrapped, jobs, tmp_path_factory.mktemp("serial") / "rows.jsonl")
    assert wrapped.resets == 2 and wrapped.kills == 0
    return rows


def _check_killed_run(rows, serial_rows, wrapped, jobs, caplog, executor, old_pid, new_pid):
    assert wrapped.kills == 1 and wrapped.resets == 3  # two batches, the second run twice
    assert len(rows) == len(jobs) and len({row_key(r) for r in rows}) == len(rows)
    assert _by_key(rows) == _by_key(serial_rows)  # every field, floats to the last bit
    assert len({r["steps"] for r in rows}) > 1  # real rollouts
    lines = [r.getMessage() for r in caplog.records if "restart" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0]
    assert lines[0].startswith(f"{executor} executor: env ")
    assert "restart 1 of 3" in lines[0]
    assert old_pid != new_pid


def test_process_worker_killed_mid_audit_is_retried(setup, serial_rows, tmp_path, caplog):
    _, policy, jobs = setup
    caplog.set_level(logging.WARNING, logger="crest_train.audit.rollout")
    with EnvPool(MAKE_LIFT, N_ENVS, N_WORKERS) as pool:
        old_pid = pool.pids[0]
        wrapped = _KillingPolicy(policy, pool)
        rows = _record(pool, wrapped, jobs, tmp_path / "rows.jsonl")
        new_pid = pool.pids[0]
    _check_killed_run(rows, serial_rows, wrapped, jobs, caplog, "process", old_pid, new_pid)
    assert "died during 'step': killed by signal 9" in caplog.records[0].getMessage()


@pytest.mark.slow
def test_ray_actor_killed_mid_audit_is_retried(setup, serial_rows, tmp_path, caplog):
    ray = pytest.importorskip("ray")
    _, policy, jobs = setup
    caplog.set_level(logging.WARNING, logger="crest_train.audit.rollout")
    ray.init(num_cpus=N_WORKERS, include_dashboard=False, object_store_memory=80 * 2**20)
    try:
        with make_env_pool("ray", MAKE_LIFT, N_ENVS, N_WORKERS) as pool:
            old_pid = pool.pids[0]
            wrapped = _KillingPolicy(policy, pool)
            rows = _record(pool, wrapped, jobs, tmp_path / "rows.jsonl")
            new_pid = pool.pids[0]
    finally:
        ray.shutdown()
    _check_killed_run(rows, serial_rows, wrapped, jobs, caplog, "ray", old_pid, new_pid)


# An "env" (no simulator) whose restore(state) is os._exit(state): every start kills its worker.
_FakeEnv = functools.partial(SimpleNamespace, close=int, restore=os._exit)


def test_worker_that_keeps_dying_stops_after_the_bound(caplog):
    caplog.set_level(logging.WARNING, logger="crest_train.audit.rollout")
    jobs = [Job({"i": i}, 3, "none", 0.0, 0, 1) for i in range(2)]
    pool = EnvPool(_FakeEnv, 1, 1)
    with pytest.raises(WorkerDied) as err:
        list(run_jobs(pool, ZeroPolicy(), jobs, progress=False))
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("process executor: env worker 0 (pid ")
    assert msg.endswith(", envs [0]) died during 'start': exit code 3; gave up after 3 restarts")
    restarts = [r.getMessage() for r in caplog.records]
    assert len(restarts) == 3
    assert [f"restart {i} of 3" in m for i, m in enumerate(restarts, 1)] == [True] * 3
    assert pool.closed


def test_envs_without_restart_let_worker_died_through():
    class _Dies:
        def __len__(self):
            return 1

        def start(self, jobs):
            raise WorkerDied("test executor: env worker 0 died during 'start': gone")

        def step(self, indices, actions, t, images=None):
            raise AssertionError("never stepped")

        def close(self):
            pass

    with pytest.raises(WorkerDied, match="^test executor: env worker 0 died during 'start'"):
        list(run_jobs(_Dies(), ZeroPolicy(), [Job({}, None, "none", 0.0, 0, 1)], progress=False))


class _FlakyEnvs:
    """An EnvBackend stub whose worker "dies" at step 1 of its first batch; records actions."""

    def __init__(self, die: bool = True):
        self.die, self.attempts, self.restarts = die, [], 0

    def __len__(self) -> int:
        return 2

    def start(self, jobs):
        self.attempts.append([])
        return [({"x": np.zeros(1, np.float32)}, {"success": False}) for _ in jobs]

    def step(self, indices, actions, t, images=None):
        self.attempts[-1].append(np.stack(actions))
        if self.die and self.restarts == 0 and t == 1:
            raise WorkerDied("stub executor: env worker 0 died during 'step': test")
        return [({"x": np.zeros(1, np.float32)}, False, "") for _ in indices]

    def restart(self) -> None:
        self.restarts += 1

    def close(self) -> None:
        pass


class _TorchNoise(ZeroPolicy):
    """Actions drawn from torch's global RNG (a sampling policy's noise)."""

    def act(self, obs):
        return torch.rand((len(obs["x"]), 7)).numpy()


def test_rerun_batch_gets_the_rng_back_and_yields_once():
    jobs = [Job({"i": i}, None, "none", 0.0, 0, 3) for i in range(4)]
    runs = {}
    for die in (False, True):
        torch.manual_seed(0)
        envs = _FlakyEnvs(die)
        outs = list(run_jobs(envs, _TorchNoise(), jobs, progress=False))
        assert [o["i"] for o in outs] == [0, 1, 2, 3] and all(o["steps"] == 3 for o in outs)
        runs[die] = envs
    clean, flaky = runs[False], runs[True]
    assert flaky.restarts == 1 and len(flaky.attempts) == 3 and len(clean.attempts) == 2
    killed, *rerun = flaky.attempts
    assert len(killed) == 2 and np.array_equal(np.stack(killed), np.stack(rerun[0][:2]))
    assert np.array_equal(
        np.stack(rerun[0] + rerun[1]), np.stack(clean.attempts[0] + clean.attempts[1])
    )
