"""A stage that selects among its fine-tuning checkpoints, in a real tiny lift run.

``algo.select_checkpoints=2 algo.val_states=1`` on ``runs.TINY``: the stage writes its selection
record (``selection.json``, ``run_info.json``, the report's section), the checkpoint it keeps is
the one its audit rows carry, the validation states are neither audit states nor resets (nor
are their demos' initial states), validation rows stay out of ``rows.jsonl``, and a rerun in
the same directory redoes no rollout and keeps the record.
"""

import json

import pytest

from tests import runs

SELECT = ["demos.n_train=4", "algo.select_checkpoints=2", "algo.val_states=1"]


@pytest.mark.slow
@pytest.mark.long
def test_a_selecting_stage_records_its_choice_and_audits_the_kept_checkpoint(tmp_path):
    run = tmp_path / "run"
    runs.run_crest(*runs.TINY, *SELECT, f"hydra.run.dir={run}")
    record = json.loads((run / "selection.json").read_text())
    rec = record["stages"]["1_dart"]["lift"]
    assert [c["name"] for c in rec["candidates"]] == ["step10", "step20"]  # finetune_steps=20
    assert rec["kept"] in ("step10", "step20") and isinstance(rec["fallback"], bool)
    assert len({c["policy_id"] for c in rec["candidates"]}) == 2
    assert rec["base"]["policy_id"] != rec["kept_policy_id"]

    rows = runs.read_rows(run / "rows.jsonl")
    stage = [r for r in rows if r["stage"] == "1_dart"]
    assert stage and {r["policy_id"] for r in stage} == {rec["kept_policy_id"]}  # kept = audited
    assert not [r for r in rows if r["kind"] == "validation"]

    split = record["validation"]["lift"]
    val = set(split["state_ids"])
    assert val and len(val) == rec["val_states"] == split["states"]
    assert not val & {r["state_id"] for r in rows if r["kind"] == "crest"}  # never audited
    budget = json.loads((run / "checkpoints" / "1_dart.budget.json").read_text())
    resets = {r["state_id"] for r in budget["info"]["resets"]}
    assert resets and not val & resets  # never a reset
    assert not {s.split("/")[1] for s in resets} & set(split["demos"])

    vrows = runs.read_rows(run / "validation_rows.jsonl")
    assert {r["kind"] for r in vrows} == {"validation"} and {r["split"] for r in vrows} == {
        "train_val"
    }
    assert {r["state_id"] for r in vrows} == val
    per_policy = {c["policy_id"] for c in rec["candidates"]} | {rec["base"]["policy_id"]}
    assert {r["policy_id"] for r in vrows} == per_policy
    n_grid = 1 + 1 * 1  # sigma 0, and 0.03 x 1 seed (smoke's audit)
    assert len(vrows) == 3 * n_grid * len(val) and rec["rollouts"] == 2 * n_grid * len(val)

    info = json.loads((run / "run_info.json").read_text())
    assert info["selection"]["1_dart"]["lift"] == rec
    report = (run / "report.md").read_text()
    assert "## Checkpoint selection (validation split)" in report and "**kept**" in report

    runs.run_crest(*runs.TINY, *SELECT, f"hydra.run.dir={run}")  # resumes: nothing redone
    assert len(runs.read_rows(run / "validation_rows.jsonl")) == len(vrows)
    assert len(runs.read_rows(run / "rows.jsonl")) == len(rows)
    assert json.loads((run / "selection.json").read_text()) == record


def test_the_report_section_lists_the_candidates_and_the_fallback():
    from crest_train.audit.report import selection_section

    assert selection_section({}) == [] and selection_section({"selection": {}}) == []
    cand = {"name": "step10", "step": 10, "r0": 0.9, "auc": 0.7, "drop": 0.1, "upper": 0.2}
    rec = {
        "base": {"r0": 1.0, "auc": None},
        "candidates": [{**cand, "non_inferior": False}, {**cand, "name": "step20", "upper": None}],
        "kept": "step20",
        "fallback": True,
        "reason": "none of the 2 candidates has a validation R_0 non-inferior to the base's",
        "val_states": 12,
        "sigmas": [0.0, 0.03],
        "n_seeds": 2,
        "rule": "the rule",
    }
    rec["candidates"][1]["non_inferior"] = False
    lines = selection_section({"selection": {"1_dart": {"lift": rec}}})
    assert lines[2] == "| `1_dart` | lift | base | 100.0% | n/a | — | — | |"
    assert lines[3] == "| `1_dart` | lift | step10 | 90.0% | 0.700 | +0.100 (0.200) | no |  |"
    assert lines[4] == "| `1_dart` | lift | step20 | 90.0% | 0.700 | — | no | **kept** |"
    assert "- `1_dart` lift: fallback: none of the 2 candidates" in "\n".join(lines)
    assert "12 train-side verified states" in lines[-1] and "sigma 0, 0.03 x 2" in lines[-1]
