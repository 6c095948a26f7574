"""`task=suite_default`: every task of the suite in one run, pooled in one report."""

import json
import os
import subprocess
import sys

import pytest

from tests import runs

TASKS = ("lift", "stack", "pick_place_can", "door")
TINY = [*runs.TINY, "task=suite_default"]


@pytest.mark.slow
@pytest.mark.long
def test_suite_runs_every_task_and_pools_them(tmp_path):
    run_dir = tmp_path / "run"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "crest_train", *TINY, f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(x) for x in (run_dir / "rows.jsonl").read_text().splitlines()]
    for task in TASKS:
        assert (run_dir / "tasks" / task / "demos.hdf5").exists(), task
        assert (run_dir / "tasks" / task / "checkpoints" / "1_dart").is_dir(), task
        mine = [r for r in rows if r["state_id"].startswith(f"{task}/")]
        assert {(r["stage"], r["kind"]) for r in mine} >= {
            ("0_base", "crest"),
            ("0_base", "official_start"),
            ("1_dart", "crest"),
            ("oracle", "oracle_suffix"),
        }, task
    assert len({r["subset_hash"] for r in rows if r["kind"] == "crest"}) == 1
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["tasks"] == list(TASKS)
    assert info["candidates"] == sum(info["per_task"][t]["candidates"] for t in TASKS)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(metrics["per_task_stages"]) == set(TASKS)
    gain = metrics["per_stage"]["1_dart"]["auc_gain_ci"]
    assert gain["n"] == metrics["per_stage"]["0_base"]["states"] == info["verified"]
    assert "task_clustered" in gain
    report = (run_dir / "report.md").read_text()
    assert "## Per task" in report and "task-clustered 95% CI" in report
    assert len(info["budgets"]["1_dart"]["per_task"]) == 4
