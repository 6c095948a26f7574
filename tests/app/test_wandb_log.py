"""wandb logging: the offline run files read back, on hand-made values and on a real run dir."""

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import crest_train
from crest_train.logging_wandb import (
    chain_of,
    curve_rows,
    per_task_rows,
    stage_scalars,
    start_wandb,
)
from crest_train.plugins import register_configs, validated
from tests import runs
from tests.wandb_offline import check_run_logged, offline_runs

TWINS = "arms=[{algo:dart},{algo:dart,resets:initial_states}]"

STAGE = {  # one later stage's metrics.json entry, cut to the fields the logger reads
    "states": 4,
    "official_start": {"k": 3, "n": 4, "rate": 0.75},
    "r_sigma": {
        "0.03": {"k": 1, "n": 4, "rate": 0.25, "wilson": [0.05, 0.7]},
        "0": {"k": 2, "n": 4, "rate": 0.5, "wilson": [0.15, 0.85]},
    },
    "bootstrap": {"per_sigma": {"0": {"state_clustered": {"low": 0.0, "high": 1.0}}}},
    "auc": 0.375,
    "auc_gain_prev": -0.25,
    "auc_gain_base": -0.25,
    "auc_gain_ci": {"low": -0.5, "high": 0.0, "n": 4},
    "clean_held": False,
    "clean_evidence": {
        "drop": {"upper": 0.8},
        "conditioned": {"estimate": 0.1, "low": -0.2, "high": float("nan")},
    },
    "radius": 0.0,
    "gap": 0.25,
    "gap_closed": None,
    "per_task": {"per_task": {"lift": {"auc": 0.375, "rates": {"0": 0.5, "0.03": 0.25}}}},
}


def test_chain_names():
    assert [chain_of(s) for s in ("0_base", "1_dart", "2_dart", "1_dart_s1", "1_dart_twin")] == [
        "base",
        "dart",
        "dart",
        "dart_s1",
        "dart_twin",
    ]


def test_stage_scalars_curve_and_per_task_rows_by_hand():
    assert stage_scalars(STAGE) == {  # NaN and None left out, the verdict as 1/0
        "states": 4,
        "official_start": 0.75,
        "r0": 0.5,
        "auc": 0.375,
        "auc_gain_prev": -0.25,
        "auc_gain_base": -0.25,
        "auc_gain_base_low": -0.5,
        "auc_gain_base_high": 0.0,
        "clean_held": 0,
        "r0_drop_upper": 0.8,
        "clean_cond_gain": 0.1,
        "clean_cond_gain_low": -0.2,
        "radius": 0.0,
        "gap": 0.25,
    }
    assert curve_rows("1_dart", STAGE) == [  # sigma ascending, bootstrap where it exists
        ["1_dart", 0.0, 0.5, 0.15, 0.85, 0.0, 1.0, 2, 4],
        ["1_dart", 0.03, 0.25, 0.05, 0.7, None, None, 1, 4],
    ]
    assert per_task_rows(["1_dart"], {"1_dart": STAGE}) == (
        ["stage", "task", "auc", "R_0", "R_0.03"],
        [["1_dart", "lift", 0.375, 0.5, 0.25]],
    )


def test_reader_reads_what_wandb_core_wrote(tmp_path):
    """The reader against a run wandb itself wrote (no crest code in between)."""
    import wandb

    (tmp_path / "note.md").write_text("hello")
    run = wandb.init(
        project="p",
        mode="offline",
        dir=str(tmp_path),
        name="n",
        group="g",
        job_type="j",
        config={"a": {"b": 1}},
        reinit="create_new",
    )
    table = wandb.Table(columns=["x", "y"], data=[[0.0, 1.0], [0.5, None]], allow_mixed_types=True)
    run.log({"t": table, "v": 2.5}, step=3)
    art = wandb.Artifact("note", type="report")
    art.add_file(str(tmp_path / "note.md"), policy="immutable")
    run.log_artifact(art)
    run.finish()
    wandb.teardown()  # finish() can return before wandb-core has flushed the run file
    (got,) = offline_runs(tmp_path).values()
    assert (got.name, got.group, got.job_type, got.exit_code) == ("n", "g", "j", 0)
    assert got.config["a"] == {"b": 1}
    assert got.rows("t") == [{"x": 0.0, "y": 1.0}, {"x": 0.5, "y": None}]
    assert [h["v"] for h in got.history if "v" in h] == [2.5] and got.summary["_step"] == 3
    assert got.artifact("report")["files"] == {"note.md": str(tmp_path / "note.md")}


@pytest.fixture(scope="module")
def twins_run(tmp_path_factory) -> tuple[Path, list[str]]:
    """A real run dir with three chains (base, dart, dart_twin), written without wandb."""
    run_dir = tmp_path_factory.mktemp("twins")
    overrides = [*runs.TINY, TWINS]
    runs.run_crest(*overrides, "wandb.mode=disabled", f"hydra.run.dir={run_dir}")
    assert not (run_dir / "wandb").exists()
    return run_dir, overrides


@pytest.mark.slow
def test_logger_on_a_real_run_dir(twins_run, monkeypatch):
    run_dir, overrides = twins_run
    monkeypatch.delenv("WANDB_DATA_DIR", raising=False)  # restored after the test
    register_configs()
    conf = Path(crest_train.__file__).parent / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = validated(compose("config", overrides=[*overrides, "wandb.mode=offline"]))
    assert cfg.wandb.mode == "offline"
    log = start_wandb(cfg, run_dir, overrides=overrides)
    log.log_run()
    log.wandb.teardown()  # finish() can return before wandb-core has flushed the run files
    got = check_run_logged(run_dir)
    assert sorted(got) == ["smoke/base", "smoke/dart", "smoke/dart_twin"]
    assert {r.group for r in got.values()} == {f"smoke:{run_dir.parent.name}/{run_dir.name}"}
    assert got["smoke/dart"].config["hydra_overrides"] == overrides
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert [r["stage"] for r in got["smoke/base"].rows("stages")] == metrics["stages"]
