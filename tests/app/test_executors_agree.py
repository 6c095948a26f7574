"""Every phase through the executor (#20 items 1-2): serial and worker processes agree.

The tiny loop (``runs.TINY``: demos, verification of both splits, official starts, both
oracles, base BC, the policy-reached harvest, the audit, one DART stage and its re-audit) run
with ``audit.executor=serial`` and with ``audit.executor=process`` (two workers) in two fresh
interpreters side by side: the same rows in every field, the same verified sets, the same
policy-reached states and the same DART stage data. ``policy=expert`` (the scripted expert
beside its env in the worker) likewise.
"""

import json
import subprocess

import numpy as np
import pytest

from crest_train.audit.rows import row_key
from tests import runs

TIMEOUT_S = 1500


def _launch(run_dir, *overrides) -> subprocess.Popen:
    cmd = runs.crest_command(*overrides, f"hydra.run.dir={run_dir}")
    with open(run_dir.parent / f"{run_dir.name}.stderr", "w") as err:  # the child keeps its copy
        return subprocess.Popen(
            cmd, env=runs.ENV, cwd=run_dir.parent, stdout=subprocess.DEVNULL, stderr=err
        )


def _both(tmp_path, *overrides) -> tuple:
    """Run ``overrides`` serial and on two worker processes, side by side; their run dirs."""
    dirs = tmp_path / "serial", tmp_path / "process"
    procs = [
        _launch(dirs[0], *overrides, "audit.executor=serial"),
        _launch(dirs[1], *overrides, "audit.executor=process", "audit.n_workers=2"),
    ]
    try:
        for d, p in zip(dirs, procs, strict=True):
            rc = p.wait(timeout=TIMEOUT_S)
            assert rc == 0, (d.parent / f"{d.name}.stderr").read_text()[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return dirs


def _by_key(rows: list[dict]) -> dict:
    return {json.dumps(row_key(r), sort_keys=True): r for r in rows}


def _same_rows(a, b) -> list[dict]:
    rows_a, rows_b = (runs.read_rows(d / "rows.jsonl") for d in (a, b))
    assert len(_by_key(rows_a)) == len(rows_a) and rows_a
    assert _by_key(rows_a) == _by_key(rows_b)
    return rows_a


def test_every_phase_gives_the_serial_results_on_worker_processes(tmp_path):
    dirs = serial, process = _both(tmp_path, *runs.TINY, "audit.policy_reached=true")
    rows = _same_rows(serial, process)
    kinds = {r["kind"] for r in rows}
    assert {"oracle_suffix", "oracle_tracking", "official_start"} <= kinds, kinds
    assert {r["stage"] for r in rows} >= {"0_base", "1_dart"}
    assert len({r["steps"] for r in rows}) > 1  # real rollouts
    for name in ("verified.json", "policy_reached.json"):
        assert json.loads((serial / name).read_text()) == json.loads((process / name).read_text())
    info = [json.loads((d / "run_info.json").read_text()) for d in (serial, process)]
    for key in ("candidates", "verified", "train_verified", "per_task", "policy_reached"):
        assert info[0][key] == info[1][key], key
    a, b = (np.load(d / "checkpoints" / "1_dart.data.npz") for d in (serial, process))
    assert sorted(a.files) == sorted(b.files) and a.files
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k
    budgets = [json.loads((d / "checkpoints" / "1_dart.budget.json").read_text()) for d in dirs]
    assert budgets[0]["budget"] == budgets[1]["budget"]


@pytest.mark.long
def test_the_scripted_expert_acts_beside_its_env_in_the_workers(tmp_path):
    serial, process = _both(tmp_path, *runs.TINY_AUDIT, "policy=expert", "audit.n_envs=3")
    rows = _same_rows(serial, process)
    policy = [r for r in rows if r["stage"] == "0_base"]
    assert policy and all(r["policy_id"].startswith("expert-") for r in policy)
    assert any(r["success"] for r in policy)
