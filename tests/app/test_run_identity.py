"""Run identity: a run dir belongs to one config; a rerun of another one refuses, or runs apart.

The app cases are real tiny runs in a fresh interpreter (``python -m crest_train``), each a
second run in the directory of one first run (issue 19's measured cases): a rerun that changes
``audit.sigmas``, ``policy.bc_steps``, ``audit.seed audit.buffer_steps demos.seed`` or
re-audits a stage checkpoint with ``stages=0`` stops with exit 2 and one line naming the fields,
leaving the directory as it was; ``resume=new`` runs it in a directory of its own; an identical
rerun resumes with no rollout and no training redone. The unit cases check the comparison, the
records and the row selection against hand-written values.
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from crest_train.audit.rollout import Job
from crest_train.audit.rows import (
    RowWriter,
    identity_rows,
    job_row_key,
    read_rows,
    rollout_key,
    row_key,
    run_config_hash,
    write_atomic,
)
from crest_train.config import AuditConfig, Config, DemoConfig, PolicyConfig, TaskConfig
from crest_train.errors import InputError
from crest_train.provenance import (
    artefact_problem,
    changed_fields,
    claim_run_dir,
    code_family,
    config_hash,
    new_identity_dir,
    resolve_run_dir,
    save_config,
    write_artefact_record,
)
from tests import runs

# ------------------------------------------------------------------------------ unit cases


def test_changed_fields_are_dotted_paths_old_to_new():
    old = {"audit": {"sigmas": [0.01, 0.03], "seed": 0}, "policy": {"overrides": {}}, "stages": 1}
    new = {"audit": {"sigmas": [0.03], "seed": 0}, "policy": {"overrides": {"k": 2}}, "stages": 0}
    assert changed_fields(old, new) == [
        "audit.sigmas [0.01, 0.03] -> [0.03]",
        "policy.overrides {} -> (unset)",
        "policy.overrides.k (unset) -> 2",
        "stages 1 -> 0",
    ]
    assert changed_fields(old, old) == []


def test_config_hash_leaves_out_only_row_neutral_fields():
    base = Config()
    neutral = [
        replace(base, progress=False),
        replace(base, resume="force"),
        replace(base, train_seeds=3),
        replace(base, audit=replace(base.audit, executor="process", n_workers=4)),
        replace(base, audit=replace(base.audit, executor="ray", ray_address="ray://h:1")),
        replace(base, task=replace(base.task, fast_step=False)),
        replace(base, wandb=replace(base.wandb, mode="disabled")),
        replace(base, policy=replace(base.policy, max_in_flight=1)),
    ]
    assert {config_hash(c) for c in neutral} == {config_hash(base)}
    changing = [
        replace(base, audit=replace(base.audit, n_envs=4)),  # the policy's batch width
        replace(base, audit=replace(base.audit, sigmas=[0.03], auc_upper=0.03)),
        replace(base, policy=replace(base.policy, bc_steps=50)),
        replace(base, demos=replace(base.demos, seed=3)),
        replace(base, stages=0),
    ]
    assert len({config_hash(c) for c in [base, *changing]}) == 1 + len(changing)


def test_resume_value_is_checked():
    with pytest.raises(ValueError, match="config error: resume: must be check, new or force"):
        Config(resume="again")


def _cfg(**audit) -> Config:
    return Config(audit=AuditConfig(**audit), task=TaskConfig(), demos=DemoConfig())


def test_a_rerun_of_another_config_refuses_goes_apart_or_is_forced(tmp_path):
    first, other = _cfg(), _cfg(seed=7, buffer_steps=5)
    assert resolve_run_dir(first, tmp_path) == tmp_path  # an empty dir is anyone's
    identity, changes = claim_run_dir(first, tmp_path)
    assert changes == [] and identity["config_hash"] == config_hash(first)
    (tmp_path / "rows.jsonl").write_text("")
    assert resolve_run_dir(first, tmp_path) == tmp_path
    with pytest.raises(InputError) as err:
        resolve_run_dir(other, tmp_path)
    msg = str(err.value)
    assert "\n" not in msg
    assert "audit.buffer_steps 40 -> 5; audit.seed 0 -> 7" in msg and "resume=new" in msg
    new = resolve_run_dir(replace(other, resume="new"), tmp_path)
    expected = tmp_path / "identities" / f"{config_hash(other)}_v{code_family()}"
    assert new == new_identity_dir(tmp_path, other) == expected
    forced = replace(other, resume="force")
    assert resolve_run_dir(forced, tmp_path) == tmp_path
    identity, changes = claim_run_dir(forced, tmp_path)
    assert identity["config_hash"] == config_hash(first)  # rows keep the directory's hash
    assert changes == ["audit.buffer_steps 40 -> 5", "audit.seed 0 -> 7"]
    record = json.loads((tmp_path / "identity.json").read_text())
    assert [f["changed"] for f in record["forced"]] == [changes]
    assert record["config_hash"] == config_hash(first) == run_config_hash(tmp_path)


def test_a_directory_from_before_identities_is_read_off_its_config_json(tmp_path):
    first = _cfg()
    save_config(first, tmp_path / "config.json")
    (tmp_path / "rows.jsonl").write_text(json.dumps({"code_version": "0.1.0+abc"}) + "\n")
    assert resolve_run_dir(first, tmp_path) == tmp_path
    with pytest.raises(InputError, match=r"audit.sigmas \[0.01, 0.03, 0.1\] -> \[0.03\]"):
        resolve_run_dir(_cfg(sigmas=[0.03]), tmp_path)


def test_more_than_four_changes_are_counted(tmp_path):
    claim_run_dir(_cfg(), tmp_path)
    (tmp_path / "rows.jsonl").write_text("")
    other = _cfg(seed=1, buffer_steps=1, n_seeds=1, zero_steps=1, official_starts=1, n_envs=1)
    with pytest.raises(InputError, match=r"\(\+2 more\)"):
        resolve_run_dir(other, tmp_path)


def test_artefact_records_name_the_changed_fields(tmp_path):
    ckpt = tmp_path / "checkpoints" / "0_base"
    fields = {"policy": {"bc_steps": 50, "overrides": {}}, "view": {"cameras": ["agentview"]}}
    assert artefact_problem(ckpt, fields) is None  # absent: it will be made
    write_artefact_record(ckpt, fields)
    ckpt.mkdir()
    assert artefact_problem(ckpt, fields) is None
    other = {**fields, "policy": {"bc_steps": 60, "overrides": {}}}
    problem = artefact_problem(ckpt, other)
    assert problem.startswith(f"{ckpt}: made by another config: policy.bc_steps 50 -> 60;")
    (tmp_path / "checkpoints" / "0_base.provenance.json").unlink()
    assert "no provenance record" in artefact_problem(ckpt, fields)
    assert artefact_problem(tmp_path / "x", fields, present=False) is None


def test_row_keys_carry_config_noise_seed_and_horizon():
    row = {
        "stage": "0_base",
        "kind": "crest",
        "split": "audit",
        "state_id": "s",
        "family": "robot_joint",
        "sigma": 0.03,
        "seed_index": 0,
        "policy_id": "p",
        "noise_seed": 11,
        "horizon": 40,
        "config_hash": "h1",
    }
    for field, value in (("config_hash", "h2"), ("noise_seed", 12), ("horizon", 41)):
        assert row_key({**row, field: value}) != row_key(row), field
    assert rollout_key({**row, "config_hash": "h2"}) == rollout_key(row)
    job_key = {k: row[k] for k in ("stage", "kind", "split", "state_id", "family", "sigma")}
    job = Job({**job_key, "seed_index": 0, "policy_id": "p"}, None, "robot_joint", 0.03, 11, 40)
    assert job_row_key(job, {"config_hash": "h1", "code_version": "x"}) == row_key(row)
    assert job_row_key(job, {"config_hash": "h1"}, horizon=9) == row_key({**row, "horizon": 9})


def test_identity_rows_keep_one_config_and_one_policy_per_stage():
    def r(stage, pid, h="h1", kind="crest", task="lift"):
        return {"stage": stage, "policy_id": pid, "config_hash": h, "kind": kind, "task": task}

    rows = [
        r("0_base", "bc"),
        r("0_base", "old", h="h0"),  # a run of another config, before identities
        r("oracle", "expert_suffix", kind="oracle_suffix"),
        r("oracle", "eef_tracking", kind="oracle_tracking"),
        r("0_base", "dart"),  # the same stage, another policy written later
        r("0_base", "bc", task="can"),
    ]
    out = identity_rows(rows, "h1")
    assert [(x["stage"], x["policy_id"]) for x in out] == [
        ("0_base@bc", "bc"),
        ("oracle", "expert_suffix"),
        ("oracle", "eef_tracking"),
        ("0_base", "dart"),
        ("0_base", "bc"),
    ]
    assert len(identity_rows(rows, None)) == len(rows)


def test_write_atomic_keeps_the_old_file_when_a_write_fails(tmp_path, monkeypatch):
    path = tmp_path / "verified.json"
    write_atomic(path, "[1]")

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(path, "[2]")
    assert path.read_text() == "[1]" and sorted(p.name for p in tmp_path.iterdir()) == [
        "verified.json"
    ]


def test_rows_written_under_one_hash_are_found_by_the_job_key(tmp_path):
    w = RowWriter(tmp_path / "rows.jsonl")
    job = Job({"stage": "s", "kind": "crest", "policy_id": "p"}, None, "none", 0.0, 5, 9)
    w.append([{**job.key, "noise_seed": 5, "horizon": 9, "config_hash": "h"}])
    assert w.has(job_row_key(job, {"config_hash": "h"}))
    assert not w.has(job_row_key(job, {"config_hash": "other"}))
    assert not w.has(job_row_key(replace(job, noise_seed=6), {"config_hash": "h"}))


# ------------------------------------------------------------------------------- app cases

FIRST = [
    *runs.TINY,
    "audit=thin",
    "audit.sigmas=[0.01,0.03]",
    "audit.n_seeds=1",
    "audit.buffer_steps=15",
]
"""The first run of every case: lift, BC base, one DART stage, sigmas 0.01 and 0.03."""

_COUNTING = """
import atexit, json, sys
import crest_train.audit.auditor as auditor
import crest_train.audit.rollout as rollout
import crest_train.policies.bc as bc

counts = {"batches": 0, "open_loop": 0, "bc": 0}

def counted(name, fn):
    def wrapped(*a, **k):
        counts[name] += 1
        return fn(*a, **k)
    return wrapped

rollout.run_batch = counted("batches", rollout.run_batch)
auditor.run_open_loop = counted("open_loop", auditor.run_open_loop)
bc.train_bc = counted("bc", bc.train_bc)
out = sys.argv[1]
atexit.register(lambda: open(out, "w").write(json.dumps(counts)))
sys.argv = ["crest_train", *sys.argv[2:]]
from crest_train.__main__ import main
main()
"""
"""``python -m crest_train`` that counts what it runs: rollout batches, open-loop oracle
rollouts and BC trainings (written as JSON to the file named first)."""


def _run(run_dir: Path, *extra: str, rc: int = 0, counts: Path | None = None):
    args = [*FIRST, f"hydra.run.dir={run_dir}", *extra]
    cmd = [sys.executable, "-m", "crest_train", *args]
    if counts is not None:
        cmd = [sys.executable, "-c", _COUNTING, str(counts), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=runs.ENV, timeout=900)
    assert proc.returncode == rc, proc.stderr[-3000:]
    return proc


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _state(run_dir: Path) -> dict:
    """What a refused rerun must leave as it was."""
    names = ["rows.jsonl", "identity.json", "config.json", "verified.json", "run_info.json"]
    out = {n: _digest(run_dir / n) for n in names}
    for ckpt in sorted((run_dir / "checkpoints").iterdir()):
        out[ckpt.name] = ckpt.stat().st_mtime_ns
    return out


@pytest.fixture(scope="module")
def first(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("identity") / "run"
    _run(run_dir)
    return run_dir


def _copy(first: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(first, out)
    return out


def _refusal(proc) -> str:
    lines = [x for x in proc.stderr.splitlines() if x.startswith("crest_train:")]
    assert len(lines) == 1, proc.stderr[-3000:]
    return lines[0]


@pytest.mark.slow
def test_identical_rerun_resumes_with_no_rollout_redone(first, tmp_path):
    run_dir = _copy(first, tmp_path)
    before = _state(run_dir)
    counts = tmp_path / "counts.json"
    _run(run_dir, counts=counts)
    assert json.loads(counts.read_text()) == {"batches": 0, "open_loop": 0, "bc": 0}
    after = _state(run_dir)
    assert after.pop("run_info.json") and before.pop("run_info.json")  # its wall time moves
    assert after == before


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra, named",
    [
        (["audit.sigmas=[0.03]"], ["audit.sigmas [0.01, 0.03] -> [0.03]"]),
        (["policy.bc_steps=60"], ["policy.bc_steps 50 -> 60"]),
        (
            ["audit.seed=7", "audit.buffer_steps=5", "demos.seed=3"],
            ["audit.buffer_steps 15 -> 5", "audit.seed 0 -> 7", "demos.seed 0 -> 3"],
        ),
        (
            ["stages=0", "policy.checkpoint=%ckpt%"],
            ['policy.checkpoint null -> "%ckpt%"', "stages 1 -> 0"],
        ),
    ],
    ids=["sigmas", "bc_steps", "seeds_and_buffer", "reaudit_stage_checkpoint"],
)
def test_a_rerun_of_another_config_refuses_naming_the_fields(first, extra, named):
    ckpt = str(first / "checkpoints" / "1_dart")
    before = _state(first)
    proc = _run(first, *[e.replace("%ckpt%", ckpt) for e in extra], rc=2)
    line = _refusal(proc)
    changes = "; ".join(n.replace("%ckpt%", ckpt) for n in named)
    assert f"{first} holds a run of another config: {changes}" in line
    assert "resume=new" in line and "resume=force" in line
    assert _state(first) == before
    assert not (first / "identities").exists()


@pytest.mark.slow
def test_resume_new_runs_other_sigmas_apart_from_the_first_run(first, tmp_path):
    run_dir = _copy(first, tmp_path)
    before = _state(run_dir)
    proc = _run(run_dir, "audit.sigmas=[0.03]", "resume=new")
    (new,) = (run_dir / "identities").iterdir()
    assert f"resume=new: this config runs in {new}" in proc.stdout
    assert _state(run_dir) == before  # the first run's files as they were
    rows = read_rows(new / "rows.jsonl")
    assert rows and {r["sigma"] for r in rows} <= {0.0, 0.03}
    assert {r["config_hash"] for r in rows} == {run_config_hash(new)} != {run_config_hash(run_dir)}
    metrics = json.loads((new / "metrics.json").read_text())
    assert metrics["stages"] == ["0_base", "1_dart"]
    assert "R_0.01" not in (new / "report.md").read_text()
    assert "R_0.01" in (run_dir / "report.md").read_text()


@pytest.mark.slow
def test_resume_new_reaudit_of_a_stage_checkpoint_keeps_the_policies_apart(first, tmp_path):
    run_dir = _copy(first, tmp_path)
    ckpt = run_dir / "checkpoints" / "1_dart"
    before = _state(run_dir)
    _run(run_dir, "stages=0", f"policy.checkpoint={ckpt}", "resume=new")
    assert _state(run_dir) == before
    (new,) = (run_dir / "identities").iterdir()
    old_rows = read_rows(run_dir / "rows.jsonl")
    dart = {r["policy_id"] for r in old_rows if r["stage"] == "1_dart"}
    bc = {r["policy_id"] for r in old_rows if r["stage"] == "0_base"}
    base = [r for r in read_rows(new / "rows.jsonl") if r["stage"] == "0_base"]
    assert base and {r["policy_id"] for r in base} == dart != bc


@pytest.mark.slow
def test_resume_force_reuses_the_directory_and_records_it(first, tmp_path):
    run_dir = _copy(first, tmp_path)
    counts = tmp_path / "counts.json"
    proc = _run(run_dir, "policy.bc_steps=60", "resume=force", counts=counts)
    assert "resume=force: reusing" in proc.stderr and "policy.bc_steps 50 -> 60" in proc.stderr
    assert json.loads(counts.read_text()) == {"batches": 0, "open_loop": 0, "bc": 0}
    assert _digest(run_dir / "rows.jsonl") == _digest(first / "rows.jsonl")
    identity = json.loads((run_dir / "identity.json").read_text())
    assert [f["changed"] for f in identity["forced"]] == [["policy.bc_steps 50 -> 60"]]


@pytest.mark.slow
def test_changed_arm_settings_refuse_at_the_stage_checkpoint(first, tmp_path):
    run_dir = _copy(first, tmp_path)
    before = _state(run_dir)
    proc = _run(run_dir, "arms=[{algo:dart,overrides:{finetune_steps:30}}]", rc=2)
    line = _refusal(proc)
    ckpt = run_dir / "checkpoints" / "1_dart"
    assert f"{ckpt}: made by another config: algo.finetune_steps 20 -> 30" in line
    assert _state(run_dir) == before


@pytest.mark.slow
def test_adding_a_training_seed_keeps_the_run(first, tmp_path):
    run_dir = _copy(first, tmp_path)
    old = (run_dir / "rows.jsonl").read_bytes()
    _run(run_dir, "train_seeds=2")
    new = (run_dir / "rows.jsonl").read_bytes()
    assert new.startswith(old) and len(new) > len(old)
    added = {r["stage"] for r in read_rows(run_dir / "rows.jsonl")[old.count(b"\n") :]}
    assert added == {"1_dart_s1"}
    assert (run_dir / "checkpoints" / "1_dart_s1.provenance.json").exists()


def test_policy_config_fields_a_checkpoint_does_not_need_are_left_out():
    from crest_train.provenance import base_fields

    view = {"convention": "crest", "cameras": [], "image_size": 128, "horizon": 0}
    a = base_fields(Config(), "lift", view)
    b = base_fields(Config(policy=PolicyConfig(instruction="pick")), "lift", view)
    assert a == b and a["policy"]["bc_steps"] == 3000 and "render" not in a["task"]
