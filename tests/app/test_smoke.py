"""The whole `+experiment=smoke` path in a fresh interpreter, as a user runs it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.wandb_offline import check_run_logged


@pytest.mark.slow
def test_smoke_experiment(tmp_path):
    run_dir = tmp_path / "run"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    # the console command a fresh install puts beside the interpreter (`crest-train`); wandb
    # logs offline by default (smoke.yaml leaves wandb.mode alone)
    crest_train = str(Path(sys.executable).with_name("crest-train"))
    cmd = [crest_train, "+experiment=smoke", f"hydra.run.dir={run_dir}", "progress=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("report.md", "metrics.json", "rows.jsonl", "r_sigma.png", "demos.hdf5"):
        assert (run_dir / name).exists(), name
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["stages"] == ["0_base", "1_dart"]
    rows = [json.loads(line) for line in (run_dir / "rows.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in rows} == {"0_base", "1_dart", "oracle"}
    n_rows = len(rows)
    # The report rebuilt from rows alone equals the one the run wrote.
    written = {n: (run_dir / n).read_text() for n in ("report.md", "metrics.json")}
    rebuilt = subprocess.run(
        [sys.executable, "-m", "crest_train.audit.report", str(run_dir)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert rebuilt.returncode == 0, rebuilt.stderr[-2000:]
    for name, text in written.items():
        assert (run_dir / name).read_text() == text, name
    for name in ("stages.png", "per_task_auc.png"):
        assert (run_dir / name).stat().st_size > 1000, name
    # wandb (offline): the curves, tables, config and artifacts, read back from its run files.
    logged = check_run_logged(run_dir)
    assert sorted(logged) == ["smoke/base", "smoke/dart"]
    assert {r.job_type for r in logged.values()} == {"base", "dart"}
    # Rerunning in the same directory resumes: no rollout is redone or duplicated.
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len((run_dir / "rows.jsonl").read_text().splitlines()) == n_rows


def test_bad_override_is_one_line_error(tmp_path):
    cmd = [sys.executable, "-m", "crest_train", "algo.name=foo", f"hydra.run.dir={tmp_path}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "unknown algo 'foo'; known: bc, dagger, dart, filtered_bc, residual_rl" in proc.stderr
