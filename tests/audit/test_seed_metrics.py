"""Arm-level metrics over training seeds and the clean verdict, against hand-computed values."""

import json

import pytest

from crest_train.audit.metrics import run_metrics
from crest_train.audit.report import build_report
from crest_train.audit.seed_metrics import min_states_for_margin, seed_chains


def _rows(stage, clean, kicked, train_seed=None):
    """Crest rows on states s0..s{n-1}: one clean rollout and one at sigma 0.03 each."""
    out = []
    for sigma, outcomes in ((0.0, clean), (0.03, kicked)):
        for i, ok in enumerate(outcomes):
            r = dict(stage=stage, kind="crest", split="audit", state_id=f"lift/demo_{i}/tau0.5")
            r |= dict(family="robot_joint", sigma=sigma, seed_index=0, policy_id=stage)
            r |= dict(success=bool(ok), status="ok", qpos_l2=2.6 * sigma, eef_shift=sigma)
            if train_seed is not None:
                r["train_seed"] = train_seed
            out.append(r)
    return out


STAGES = ["0_base", "1_dart", "1_dart_twin", "1_dart_s1", "1_dart_twin_s1"]
SEEDS = {"1_dart": 0, "1_dart_twin": 0, "1_dart_s1": 1, "1_dart_twin_s1": 1}


def _run_rows():
    # grid {0, 0.03}: a state's AUC is (R_0 + R_0.03) / 2
    rows = _rows("0_base", [1, 1, 1, 0], [0, 0, 1, 0])  # AUCs .5 .5 1 0; R_0 .75, R_.03 .25
    rows += _rows("1_dart", [1, 1, 1, 1], [1, 0, 1, 0], 0)  # AUCs 1 .5 1 .5
    rows += _rows("1_dart_s1", [1, 1, 1, 0], [1, 1, 1, 0])  # AUCs 1 1 1 0 (no train_seed key)
    rows += _rows("1_dart_twin", [1, 1, 1, 0], [0, 0, 1, 0], 0)  # AUCs .5 .5 1 0
    rows += _rows("1_dart_twin_s1", [1, 1, 1, 0], [1, 0, 1, 0], 1)  # AUCs 1 .5 1 0
    return rows


def test_min_states_for_margin():
    # z^2 / (n + z^2) <= m  <=>  n >= z^2 (1 - m) / m = 2.7055 * 0.95 / 0.05 = 51.4
    assert min_states_for_margin(0.05) == 52
    assert min_states_for_margin(0.1) == 25  # 2.7055 * 9 = 24.35
    with pytest.raises(ValueError, match="margin must be in"):
        min_states_for_margin(0.0)


def test_seed_chains_group_by_seed_zero_name():
    assert seed_chains(STAGES, SEEDS) == {
        "1_dart": {0: "1_dart", 1: "1_dart_s1"},
        "1_dart_twin": {0: "1_dart_twin", 1: "1_dart_twin_s1"},
    }


def test_arm_seed_metrics_hand_computed(tmp_path):
    m = run_metrics(_run_rows(), STAGES, n_boot=500, train_seeds=SEEDS)
    arm = m["arms"]["1_dart"]
    assert arm["stages"] == ["1_dart", "1_dart_s1"] and arm["n_seeds"] == 2
    # vs base: seed 0 gains .5 0 0 .5 -> .25; seed 1 .5 .5 0 0 -> .25
    g = arm["gain_base"]
    assert g["per_seed"] == pytest.approx({"0": 0.25, "1": 0.25})
    assert g["estimate"] == pytest.approx(0.25) and g["design"] == "crossed"
    assert g["low"] <= 0.25 <= g["high"]
    # clean-conditioned: states both solve clean are s0-s2 in each seed -> 1/6 and 1/3
    c = arm["conditioned_base"]
    assert c["per_seed"] == pytest.approx({"0": 1 / 6, "1": 1 / 3})
    assert c["estimate"] == pytest.approx(0.25) and c["design"] == "nested"
    # vs twin, seed by seed: .25 and (0 + .5 + 0 + 0) / 4 = .125; both seeds win
    t = arm["vs_twin"]
    assert arm["twin"] == "1_dart_twin"
    assert t["per_seed"] == pytest.approx({"0": 0.25, "1": 0.125})
    assert t["estimate"] == pytest.approx(0.1875)
    assert (t["wins"]["wins"], t["wins"]["n_seeds"]) == (2, 2)
    assert arm["conditioned_twin"]["estimate"] == pytest.approx(1 / 6)
    # gap closed: base gap .75 - .25 = .5; R_.03 .5 and .75 -> .5 and 1.0
    assert arm["gap_closed"]["per_seed"] == pytest.approx([0.5, 1.0])
    assert arm["gap_closed"]["mean"] == pytest.approx(0.75)
    # seed 0 gained one clean state, seed 1 changed none: both hold (R_0 did not fall)
    assert arm["clean"] == {"held": True, "held_seeds": 2, "n_seeds": 2}
    assert m["arm_ranking"]["held"][0] == "1_dart"

    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _run_rows()))
    info = {"stages": STAGES, "parents": dict.fromkeys(STAGES[1:], "0_base"), "train_seeds": SEEDS}
    (tmp_path / "run_info.json").write_text(json.dumps(info))
    build_report(tmp_path)
    text = (tmp_path / "report.md").read_text()
    section = text.split("## Arms over training seeds")[1]
    assert "| 1 | `1_dart` | 2 | +0.250 [" in section
    assert "(seeds +0.167, +0.333)" in section and "| 2/2 | yes (2/2) |" in section
    assert "75% (50%, 100%)" in section


def test_one_seed_runs_have_no_arm_section(tmp_path):
    rows = [r for r in _run_rows() if r["stage"] in ("0_base", "1_dart")]
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "run_info.json").write_text(json.dumps({"stages": ["0_base", "1_dart"]}))
    m = build_report(tmp_path)
    assert "arms" not in m
    assert "## Arms over training seeds" not in (tmp_path / "report.md").read_text()


def test_an_explicit_twin_is_compared():
    rows = _rows("0_base", [1, 1, 1, 0], [0, 0, 1, 0])
    rows += _rows("1_dart_mixed", [1, 1, 1, 1], [1, 0, 1, 0])  # AUCs 1 .5 1 .5
    rows += _rows("1_dart_twin", [1, 1, 1, 0], [1, 0, 1, 0])  # AUCs 1 .5 1 0
    stages = ["0_base", "1_dart_mixed", "1_dart_twin"]
    m = run_metrics(rows, stages, n_boot=200, twins={"1_dart_mixed": "1_dart_twin"})
    vs = m["per_stage"]["1_dart_mixed"]["vs_twin"]
    assert vs["twin"] == "1_dart_twin" and vs["estimate"] == pytest.approx(0.5 / 4)
    assert "vs_twin" not in run_metrics(rows, stages, n_boot=200)["per_stage"]["1_dart_mixed"]
