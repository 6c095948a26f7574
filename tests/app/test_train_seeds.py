"""``train_seeds``: each chain trained once per seed from one base, audited on the same grid."""

import json

import numpy as np
import pytest

from crest_train.app import train_seed_root
from tests import runs


def test_train_seed_roots_keep_seed_zero_and_never_collide():
    assert train_seed_root(7, 0) == 7  # a train_seeds=1 run draws exactly as before
    roots = [train_seed_root(7, k) for k in range(1, 6)]
    assert len(set(roots)) == 5
    rounds = {7 + 1000 * i for i in range(1, 10)}  # the rounds' seeds of training seed 0
    assert not rounds & {r + 1000 * i for r in roots for i in range(1, 10)}
    assert train_seed_root(7, 1) == train_seed_root(7, 1)
    assert train_seed_root(8, 1) != train_seed_root(7, 1)


def test_train_seeds_must_be_positive(tmp_path):
    proc = runs.run_crest(*runs.TINY, "train_seeds=0", f"hydra.run.dir={tmp_path}", rc=2)
    assert "train_seeds" in proc.stderr and "must be >= 1" in proc.stderr


@pytest.mark.slow
def test_two_training_seeds_branch_from_one_base_on_one_grid(tmp_path):
    runs.run_crest(*runs.TINY, "train_seeds=2", "wandb.mode=disabled", f"hydra.run.dir={tmp_path}")
    info = json.loads((tmp_path / "run_info.json").read_text())
    assert info["stages"] == ["0_base", "1_dart", "1_dart_s1"]
    assert info["train_seeds"] == {"1_dart": 0, "1_dart_s1": 1}
    assert info["arms"]["1_dart_s1"] == "dart" and info["parents"]["1_dart_s1"] == "0_base"
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    arm = metrics["arms"]["1_dart"]  # the seed-level comparison of the report
    assert arm["stages"] == ["1_dart", "1_dart_s1"] and arm["n_seeds"] == 2
    assert set(arm["gain_base"]["per_seed"]) == {"0", "1"}
    assert "## Arms over training seeds" in (tmp_path / "report.md").read_text()

    rows = runs.read_rows(tmp_path / "rows.jsonl")
    by_stage: dict[str, list[dict]] = {}
    for r in rows:
        by_stage.setdefault(r["stage"], []).append(r)
    assert all("train_seed" not in r for r in by_stage["0_base"])
    assert {r["train_seed"] for r in by_stage["1_dart"]} == {0}
    assert {r["train_seed"] for r in by_stage["1_dart_s1"]} == {1}

    def grid(stage):
        return sorted(
            (r["kind"], r["state_id"], r["sigma"], r["noise_seed"]) for r in by_stage[stage]
        )

    assert grid("1_dart") == grid("1_dart_s1")  # same matched states, same noise seeds

    # the second seed collected other episodes and trained other weights
    ck = tmp_path / "checkpoints"
    a, b = np.load(ck / "1_dart.data.npz"), np.load(ck / "1_dart_s1.data.npz")
    key = next(k for k in a.files if "action" in k)
    assert a[key].shape[1:] == b[key].shape[1:]
    assert a[key].shape != b[key].shape or not np.array_equal(a[key], b[key])
    wa = (ck / "1_dart" / "model.safetensors").read_bytes()
    wb = (ck / "1_dart_s1" / "model.safetensors").read_bytes()
    assert wa != wb
