"""Branching arms from one base, resume of a multi-stage run, and multirun collection."""

import json
import shutil
import subprocess
import sys

import pytest

from tests import runs

ENV = runs.ENV
TINY = [
    *runs.TINY,
    "audit=thin",
    "demos.n_train=4",
    "demos.n_audit=2",
    "audit.sigmas=[0.03]",
    "policy.bc_steps=60",
]
TWINS = "arms=[{algo:dart},{algo:dart,resets:initial_states}]"


def _run(args, timeout=900, flags=()):
    proc = subprocess.run(
        [sys.executable, "-m", "crest_train", *flags, *TINY, *args],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _rows(path):
    return sorted(json.dumps(json.loads(x), sort_keys=True) for x in path.read_text().splitlines())


@pytest.mark.slow
@pytest.mark.long
def test_arms_branch_from_one_base_and_resume(tmp_path):
    run_dir = tmp_path / "run"
    _run([TWINS, "stages=2", f"hydra.run.dir={run_dir}"])
    info = json.loads((run_dir / "run_info.json").read_text())
    arms = ["dart", "dart_twin"]
    assert info["stages"] == ["0_base"] + [f"{i}_{a}" for a in arms for i in (1, 2)]
    for a in arms:  # every chain starts at the base, round 2 at its own round 1
        assert info["parents"][f"1_{a}"] == "0_base"
        assert info["parents"][f"2_{a}"] == f"1_{a}"
    ckpts = run_dir / "checkpoints"
    pids = {}
    for r in map(json.loads, (run_dir / "rows.jsonl").read_text().splitlines()):
        pids.setdefault(r["stage"], set()).add(r["policy_id"])
    assert all(len(v) == 1 for k, v in pids.items() if k != "oracle")
    assert len({next(iter(v)) for v in pids.values()}) == len(pids)  # every stage its policy
    # The twin trained from the demos' initial states, the CREST arm from verified states.
    budgets = info["budgets"]
    assert budgets["1_dart"]["budget"]["grad_steps"] == 20
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["per_stage"]["1_dart"]["parent"] == "0_base"
    assert metrics["per_stage"]["2_dart"]["parent"] == "1_dart"
    assert metrics["per_stage"]["1_dart"]["vs_twin"]["twin"] == "1_dart_twin"
    held, not_held = metrics["ranking"]["held"], metrics["ranking"]["not_held"]
    assert sorted(held + not_held) == sorted(info["stages"][1:])
    gains = [metrics["per_stage"][s]["auc_gain_base"] for s in held]
    assert gains == sorted(gains, reverse=True)
    report = (run_dir / "report.md").read_text()
    assert "## Interventions, ranked at a fixed clean rate" in report
    # Interrupted after round 1 of the twin: its round-2 checkpoint and rows are gone.
    before = _rows(run_dir / "rows.jsonl")
    mtime = (ckpts / "1_dart_twin").stat().st_mtime_ns
    shutil.rmtree(ckpts / "2_dart_twin")
    for f in ckpts.glob("2_dart_twin.*"):
        f.unlink()
    kept = [x for x in before if json.loads(x)["stage"] != "2_dart_twin"]
    (run_dir / "rows.jsonl").write_text("\n".join(kept) + "\n")
    _run([TWINS, "stages=2", f"hydra.run.dir={run_dir}"])
    assert _rows(run_dir / "rows.jsonl") == before  # round 2 redone bitwise
    assert (ckpts / "1_dart_twin").stat().st_mtime_ns == mtime  # round 1 reloaded, not retrained


@pytest.mark.long  # out of CI since the #19 fault suite (run with -m long)
def test_multirun_collects_the_runs(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run(["algo=dart,bc", f"hydra.sweep.dir={sweep}"], timeout=1200, flags=["-m"])
    assert "comparison:" in proc.stdout
    info = json.loads((sweep / "compare" / "run_info.json").read_text())
    assert info["stages"] == ["0_base", "1_dart", "1_bc"]
    metrics = json.loads((sweep / "compare" / "metrics.json").read_text())
    ranked = metrics["ranking"]["held"] + metrics["ranking"]["not_held"]
    assert sorted(ranked) == ["1_bc", "1_dart"]
    rows = (sweep / "compare" / "rows.jsonl").read_text().splitlines()
    base = [r for r in map(json.loads, rows) if r["stage"] == "0_base"]
    one = [
        r
        for r in map(json.loads, (sweep / "0" / "rows.jsonl").read_text().splitlines())
        if r["stage"] == "0_base"
    ]
    assert len(base) == len(one)  # the shared base rows once, not twice


def test_compare_cli_errors_are_one_line(tmp_path, capsys):
    from crest_train.compare import main

    assert main([str(tmp_path)]) == 2
    assert "no run directories" in capsys.readouterr().err
    run = tmp_path / "r"
    run.mkdir()
    (run / "rows.jsonl").write_text("")
    (run / "run_info.json").write_text("{}")
    assert main([str(run), "--clean-tol", "5"]) == 2
    assert "--clean-tol is a fraction" in capsys.readouterr().err
