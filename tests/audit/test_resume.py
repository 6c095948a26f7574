"""Resume: a run killed with SIGKILL and rerun gives the uninterrupted run's rows and metrics.

``rows.jsonl`` is append-only, one write + fsync per batch; a kill mid-write leaves at most a
torn last line, which the next ``RowWriter`` cuts (keeping its bytes in ``rows.jsonl.torn``)
before the rerun skips every finished row.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from crest_train.audit.rollout import Job, run_jobs
from crest_train.audit.rows import RowWriter, read_rows, row_key
from crest_train.policies.zero import ZeroPolicy
from tests import runs

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def _row(i: int, pad: int = 200) -> dict:
    return {
        "stage": "s",
        "kind": "crest",
        "split": "audit",
        "state_id": f"s{i}",
        "family": "robot_joint",
        "sigma": 0.01,
        "seed_index": 0,
        "policy_id": "p",
        "success": i % 3 == 0,
        "pad": "x" * pad,
    }


def _keys_unique(rows: list[dict]) -> bool:
    return len({row_key(r) for r in rows}) == len(rows)


def test_torn_batch_is_cut_and_rewritten_once(tmp_path):
    first, second = [_row(i) for i in range(3)], [_row(i) for i in range(3, 6)]
    blob = "".join(json.dumps(r, sort_keys=True) + "\n" for r in second).encode()
    line = blob.index(b"\n") + 1
    for cut in (1, line - 1, line, line + 1, 2 * line + 5, len(blob) - 1):
        path = tmp_path / f"cut{cut}" / "rows.jsonl"
        RowWriter(path).append(first)
        with path.open("ab") as f:  # a kill -9 that cut the second batch after `cut` bytes
            f.write(blob[:cut])
        w = RowWriter(path)  # the resumed run
        assert w.append(first + second) == len(second) - blob[:cut].count(b"\n")
        assert read_rows(path) == first + second
        torn = path.with_suffix(".jsonl.torn")
        tail = blob[:cut].rsplit(b"\n", 1)[-1]
        assert (torn.read_bytes() == tail + b"\n") if tail else not torn.exists()


_WRITER = """
import json, sys
from crest_train.audit.rows import RowWriter
w, base = RowWriter(sys.argv[1]), json.loads(sys.argv[2])
for b in range(10_000):
    w.append([{**base, "state_id": f"s{8 * b + j}"} for j in range(8)])
"""


def test_writer_killed_mid_stream_resumes_without_loss_or_duplicates(tmp_path):
    path, base = tmp_path / "rows.jsonl", _row(0, pad=4000)
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), json.dumps(base)], env=ENV)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and (not path.exists() or path.stat().st_size < 2_000_000):
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    w = RowWriter(path)
    rows = read_rows(path)
    n = len(rows)
    assert n > 0 and _keys_unique(rows)
    assert [r["state_id"] for r in rows] == [f"s{i}" for i in range(n)]  # no gap, no loss
    full = [{**base, "state_id": f"s{i}"} for i in range(n + 20)]
    assert w.append(full) == 20
    assert read_rows(path) == full


class _StubEnvs:
    """An in-process EnvBackend that records which jobs each batch started (no simulator)."""

    def __init__(self, n: int):
        self.n, self.batches = n, []

    def __len__(self) -> int:
        return self.n

    def start(self, jobs):
        self.batches.append([j.key["i"] for j in jobs])
        return [({"x": np.zeros(1, np.float32)}, {"success": False}) for _ in jobs]

    def step(self, indices, actions, t):
        return [({"x": np.zeros(1, np.float32)}, True, "") for _ in indices]

    def close(self):
        pass


def test_run_jobs_with_done_keeps_the_uninterrupted_batches():
    jobs = [Job({"i": i}, None, "none", 0.0, 0, 2) for i in range(7)]
    envs = _StubEnvs(3)
    outs = list(
        run_jobs(
            envs, ZeroPolicy(), jobs, progress=False, done=lambda j: j.key["i"] in {0, 1, 2, 4}
        )
    )
    assert envs.batches == [[3, 4, 5], [6]]  # the finished batch skipped, a partial one run whole
    assert [o["i"] for o in outs] == [3, 4, 5, 6] and all(o["success"] for o in outs)


# ------------------------------------------------------------------- the app, killed and resumed

SMALL = ["+experiment=audit", *runs.SMALL_AUDIT]


def _cmd(run_dir, *extra) -> list[str]:
    return [sys.executable, "-m", "crest_train", f"hydra.run.dir={run_dir}", *SMALL, *extra]


def _run(run_dir, *extra) -> None:
    proc = subprocess.run(
        _cmd(run_dir, *extra), capture_output=True, text=True, env=ENV, timeout=900
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


def _metrics(run_dir) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    m.pop("wall_time_s")
    return m


def _policy_rows(path) -> list[dict]:
    return [r for r in read_rows(path) if not r["kind"].startswith("oracle_")]


@pytest.mark.slow
@pytest.mark.long
def test_killed_audit_resumes_to_the_uninterrupted_metrics(tmp_path):
    """Killed + resumed (serial) equals never interrupted (process pool): rows and metrics."""
    killed = tmp_path / "killed"
    rows_path = killed / "rows.jsonl"
    proc = subprocess.Popen(
        _cmd(killed), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.time() + 600
        while time.time() < deadline and proc.poll() is None:
            if rows_path.exists() and _policy_rows(rows_path):  # some audit rows, not all
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (killed / "metrics.json").exists()
    n_at_kill = len(_policy_rows(rows_path))

    _run(killed)  # the same command, same directory: resumes
    fresh = tmp_path / "fresh"
    _run(fresh, "audit.executor=process")  # never interrupted, on 2 worker processes

    resumed_rows, fresh_rows = read_rows(rows_path), read_rows(fresh / "rows.jsonl")
    assert _keys_unique(resumed_rows)
    assert 0 < n_at_kill < len(_policy_rows(rows_path))
    by_key = {row_key(r): r for r in fresh_rows}
    assert {row_key(r): r for r in resumed_rows} == by_key
    assert _metrics(killed) == _metrics(fresh)
