"""The report survives error rows (issue 19 item 4) and flags joint-limit violations (item 3).

Each case builds a two-task, two-training-seed run by hand (rows as ``rollout.run_batch`` and
the auditor write them: every kind, the fidelity fields, ``status`` / ``error``), turns some
rows into error rows, and rebuilds the report: it must not raise, must write ``report.md`` and
a strict-JSON ``metrics.json``, count the errors, and mark what cannot be computed as
undefined (null in JSON, "n/a" in markdown).
"""

from __future__ import annotations

import json

import pytest

from crest_train.audit.report import build_report, main

TASKS = ("lift", "can")
STATES = 3  # per task
SIGMAS = (0.0, 0.01, 0.03, 5.0)
SEEDS = 2  # noise seeds for sigma > 0
STAGES = ["0_base", "1_dart_twin", "1_dart", "1_dart_twin_s1", "1_dart_s1"]
TRAIN_SEEDS = {"1_dart_twin": 0, "1_dart": 0, "1_dart_twin_s1": 1, "1_dart_s1": 1}
PARENTS = {s: "0_base" for s in STAGES[1:]}
START_ERROR = "start: FloatingPointError: MuJoCo instability warning: badqacc at index 3"
STEP_ERROR = "step 4: ValueError: action has non-finite entries (policy output NaN)"


def _fidelity(sigma: float) -> dict:
    """The perturbation's measurements (``states.fidelity.measure_change``): sigma 5 rad pushes
    every arm joint past its range; smaller sigmas stay inside."""
    far = sigma >= 1.0
    return {
        "qpos_l2": 2.6 * sigma,
        "other_qpos_l2": 0.0,
        "qvel_l2": 0.0,
        "ctrl_l2": 0.0,
        "contacts_before": 4,
        "contacts_after": 4 if sigma < 1 else 2,
        "joint_limit_violations": 5 if far else 0,
        "joint_limit_margin": -3.1 if far else 0.9 - 2 * sigma,
        "eef_shift": 0.7 * sigma if not far else 0.9,
    }


def _row(stage, kind, task, sid, sigma, seed, success, family="robot_joint", **extra) -> dict:
    return {
        "code_version": "0.1.0+test",
        "config_hash": "19e9ae92368f",
        "stage": stage,
        "kind": kind,
        "split": "heldout_seeds" if kind == "official_start" else "audit",
        "state_id": sid,
        "task": task,
        "demo": sid.split("/")[1],
        "phase": 0.75,
        "family": family,
        "sigma": sigma,
        "seed_index": seed,
        "noise_seed": 1000 + seed,
        "rollout_seed": 0,
        "policy_id": "expert_suffix" if kind.startswith("oracle") else stage,
        "horizon": 18,
        "horizon_mode": "full" if kind == "full_horizon" else "remaining",
        "steps": 9,
        "success": bool(success),
        "status": "ok",
        "error": "",
        **_fidelity(sigma),
        **extra,
    }


def _wins(stage: str, i: int, sigma: float, seed: int) -> bool:
    """Successes: clean always (bar one state of 1_dart_s1); perturbed by a stage's skill."""
    if sigma == 0.0:
        return not (stage == "1_dart_s1" and i == 0)
    if sigma >= 1.0:
        return False
    skill = {"0_base": 1, "1_dart_twin": 2, "1_dart": 3, "1_dart_twin_s1": 2, "1_dart_s1": 2}
    return (i + seed) < skill[stage] + (sigma < 0.02)


def world() -> list[dict]:
    """All rows of a clean run: crest, official starts (and the start family), both oracles,
    the full-horizon control, for every stage."""
    rows = []
    for task in TASKS:
        for i in range(STATES):
            sid = f"{task}/demo_{i}/tau0.75"
            for sigma in SIGMAS:
                for seed in range(SEEDS if sigma else 1):
                    for s in STAGES:
                        ok = _wins(s, i, sigma, seed)
                        rows.append(_row(s, "crest", task, sid, sigma, seed, ok))
                        if s == "0_base" and sigma in (0.0, 0.03):
                            rows.append(_row(s, "full_horizon", task, sid, sigma, seed, True))
                    for kind in ("oracle_suffix", "oracle_tracking"):
                        rows.append(_row("oracle", kind, task, sid, sigma, seed, sigma < 1))
            start = f"{task}/start/seed{i}"
            for s in STAGES:
                rows.append(_row(s, "official_start", task, start, 0.0, 0, True, family="none"))
                rows.append(_row(s, "official_start", task, start, 0.03, 0, i < 2, "start"))
    return rows


def _err(row: dict, at_start: bool = False) -> dict:
    """An error row as the rollout writes it: no success, the reason; a failed start has no
    perturbation measurements."""
    out = {**row, "status": "error", "success": False, "steps": 0 if at_start else 4}
    out["error"] = START_ERROR if at_start else STEP_ERROR
    if at_start:
        for k in _fidelity(0.0):
            out.pop(k, None)
    return out


def _crest(stage=None, sigma=None, task=None):
    def pick(r):
        return (
            r["kind"] == "crest"
            and (stage is None or r["stage"] in stage)
            and (sigma is None or r["sigma"] == sigma)
            and (task is None or r["task"] == task)
        )

    return pick


CASES = {
    # name: (which rows become errors, (stage, sigma key) that must be undefined)
    "sigma_only_errors_everywhere": (_crest(sigma=0.03), [("0_base", "0.03"), ("1_dart", "0.03")]),
    "sigma_only_errors_one_stage": (_crest(stage=["1_dart"], sigma=0.03), [("1_dart", "0.03")]),
    "sigma_5_only_errors": (_crest(sigma=5.0), [("0_base", "5")]),
    "stage_clean_only_errors": (_crest(stage=["1_dart"], sigma=0.0), [("1_dart", "0")]),
    "base_clean_only_errors": (_crest(stage=["0_base"], sigma=0.0), [("0_base", "0")]),
    "stage_no_ok_row": (lambda r: r["stage"] == "1_dart", [("1_dart", "0"), ("1_dart", "0.03")]),
    "base_only_errors": (lambda r: r["stage"] == "0_base", [("0_base", "0"), ("0_base", "0.01")]),
    "task_only_errors": (lambda r: r["task"] == "can", []),
    "task_only_errors_in_base": (lambda r: r["task"] == "can" and r["stage"] == "0_base", []),
    "official_starts_all_errors": (lambda r: r["kind"] == "official_start", []),
    "oracles_all_errors": (lambda r: r["kind"].startswith("oracle"), []),
    "full_horizon_all_errors": (lambda r: r["kind"] == "full_horizon", []),
    "seed_chain_all_errors": (
        lambda r: r["stage"] in ("1_dart_s1", "1_dart_twin_s1"),
        [("1_dart_s1", "0"), ("1_dart_twin_s1", "0.01")],
    ),
    "seed_chain_clean_errors": (_crest(stage=["1_dart_s1"], sigma=0.0), [("1_dart_s1", "0")]),
    "one_error_per_state": (lambda r: r["kind"] == "crest" and r["seed_index"] == 1, []),
    "every_row_errors": (lambda r: True, [(s, "0") for s in STAGES]),
}


def _run_dir(tmp_path, rows, info_extra=None):
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    info = {
        "stages": STAGES,
        "parents": PARENTS,
        "train_seeds": TRAIN_SEEDS,
        "twins": {"1_dart": "1_dart_twin", "1_dart_s1": "1_dart_twin_s1"},
        "candidates": len(TASKS) * STATES,
        "valid": len(TASKS) * STATES,
        "zero_terminal": 0,
        "per_task": {t: {"candidates": STATES, "valid": STATES} for t in TASKS},
        "audit": {"auc_upper": 0.03, "clean_tol": 0.02, "clean_margin": 0.05},
        **(info_extra or {}),
    }
    (tmp_path / "run_info.json").write_text(json.dumps(info))
    return tmp_path


def _strict_json(path):
    def refuse(name):
        raise AssertionError(f"{path.name} holds {name}: undefined values must be null")

    return json.loads(path.read_text(), parse_constant=refuse)


AUC_RANGE = ("0", "0.01", "0.03")  # the grid points of AUC[0, 0.03]


def _build(tmp_path, case):
    pick, _ = CASES[case]
    rows = [_err(r, at_start=i % 2 == 0) if pick(r) else r for i, r in enumerate(world())]
    run = _run_dir(tmp_path, rows)
    build_report(run, n_boot=200)
    return rows, run


@pytest.mark.parametrize("case", list(CASES))
def test_report_survives_error_rows(tmp_path, case):
    rows, run = _build(tmp_path, case)
    _, undefined = CASES[case]
    saved = _strict_json(run / "metrics.json")
    md = (run / "report.md").read_text()
    assert md.startswith("# crest_train report") and "## Stage `1_dart_s1`" in md
    # every error is counted: per stage, in the run's summary and in the Errors table
    n_err = {s: sum(r["stage"] == s and r["status"] == "error" for r in rows) for s in STAGES}
    assert [saved["per_stage"][s]["errors"] for s in STAGES] == [n_err[s] for s in STAGES]
    total = sum(r["status"] == "error" for r in rows)
    assert total and saved["error_rows"]["n"] == total
    assert f"{total} of {len(rows)} rows are errors" in md
    for g in saved["error_rows"]["groups"]:
        assert f"| {g['stage']} | {g['kind']} | {g['sigma']} | {g['errors']}/{g['rows']} |" in md
    # what the errors leave without data is null in JSON and n/a (all N rows errored) in md
    assert len(undefined) == len(CASES[case][1])
    for s, sig in undefined:
        m = saved["per_stage"][s]
        r = m["r_sigma"][sig]
        assert (r["k"], r["n"], r["rate"], r["wilson"]) == (0, 0, None, [None, None])
        assert r["errors"] > 0 and m["undefined"][f"R_{sig}"] == f"all {r['errors']} rows errored"
        assert f"n/a (all {r['errors']} rows errored)" in md
        if sig in AUC_RANGE:
            assert m["auc"] is None and "auc" in m["undefined"]
            assert m.get("auc_gain_base") is None
        if sig == "0":
            assert m["radius"] is None and m["gap"] is None
    assert (run / "r_sigma.png").stat().st_size > 1000


def test_undefined_clean_rate_is_not_a_verdict(tmp_path):
    _, run = _build(tmp_path, "base_clean_only_errors")
    saved = _strict_json(run / "metrics.json")
    for s in STAGES[1:]:
        m = saved["per_stage"][s]
        assert m["clean_held"] is None and m["clean_within_tol"] is None
        assert (
            m["clean_verdict"]["reason"] == "the base's R_0 is undefined (every clean row errored)"
        )
    assert saved["ranking"] == {"held": [], "not_held": STAGES[1:]}
    assert (
        "n/a (the base's R_0 is undefined (every clean row errored))"
        in (run / "report.md").read_text()
    )


def test_an_errored_sigma_above_the_auc_range_keeps_the_paired_statistics(tmp_path):
    # sigma 5 (above AUC[0, 0.03]) errors everywhere: the AUC, its paired gain CI and the
    # clean evidence are unchanged, as if sigma 5 had never been run
    _, run = _build(tmp_path, "sigma_5_only_errors")
    errored = _strict_json(run / "metrics.json")["per_stage"]["1_dart"]
    rows = [r for r in world() if r["sigma"] != 5.0]
    (tmp_path / "clean").mkdir()
    clean = build_report(_run_dir(tmp_path / "clean", rows), n_boot=200)["per_stage"]["1_dart"]
    assert errored["auc"] == pytest.approx(clean["auc"])
    assert errored["auc_gain_ci"]["n"] == clean["auc_gain_ci"]["n"] == len(TASKS) * STATES
    assert errored["auc_gain_ci"]["low"] == pytest.approx(clean["auc_gain_ci"]["low"])
    assert errored["clean_evidence"]["n"] == clean["clean_evidence"]["n"]


def test_seed_chain_with_an_errored_seed_has_no_seed_mean(tmp_path):
    # seed 1 of dart has no ok row: the mean over seeds is undefined, never seed 0's alone
    _, run = _build(tmp_path, "seed_chain_all_errors")
    arm = _strict_json(run / "metrics.json")["arms"]["1_dart"]
    assert arm["n_seeds"] == 2 and "error" in arm["gain_base"]
    assert "error" in arm["conditioned_base"]
    assert arm["gap_closed"]["mean"] is None and arm["gap_closed"]["per_seed"][1] is None
    assert arm["clean"] == {"held": False, "held_seeds": 1, "n_seeds": 2, "undefined_seeds": 1}
    assert "| **no** (1/2, 1 undefined) |" in (run / "report.md").read_text()


def test_rebuild_command_on_an_errored_run(tmp_path, capsys):
    rows = [_err(r) if _crest(sigma=0.03)(r) else r for r in world()]
    run = _run_dir(tmp_path, rows)
    assert main([str(run)]) == 0
    assert "wrote" in capsys.readouterr().out
    saved = _strict_json(run / "metrics.json")
    assert saved["per_stage"]["0_base"]["r_sigma"]["0.03"]["rate"] is None
    assert "| 0.03 | n/a (all 12 rows errored) |" in (run / "report.md").read_text()


def test_joint_limit_flag_hand_made(tmp_path):
    # 20 states x 2 seeds at sigma 5: 40/40 rows past a limit, 10 of them error rows; sigma
    # 0.03: 3/40 (rows of states 0-2, seed 0); sigma 0: none (checked against the pre-state)
    rows = []
    for i in range(20):
        sid = f"lift/demo_{i}/tau0.75"
        rows.append(_row("0_base", "crest", "lift", sid, 0.0, 0, True))
        for seed in range(2):
            r = _row("0_base", "crest", "lift", sid, 0.03, seed, True)
            if i < 3 and seed == 0:
                r |= {"joint_limit_violations": 1, "joint_limit_margin": -0.01}
            rows.append(r)
            r = _row("0_base", "crest", "lift", sid, 5.0, seed, False)
            rows.append(_err(r) if i < 5 else r)
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    m = build_report(tmp_path, n_boot=200)
    jl = m["per_stage"]["0_base"]["joint_limits"]
    assert jl["5"] == {"n": 40, "violations": 40, "fraction": 1.0, "errors": 10, "min_margin": -3.1}
    assert (jl["0.03"]["violations"], jl["0.03"]["fraction"]) == (3, 3 / 40)
    assert jl["0"]["violations"] == 0
    assert m["joint_limits"] == {
        "0.03": {"n": 40, "violations": 3, "errors": 0, "stages": ["0_base"], "fraction": 0.075},
        "5": {"n": 40, "violations": 40, "errors": 10, "stages": ["0_base"], "fraction": 1.0},
    }
    md = (tmp_path / "report.md").read_text()
    stages = md.split("## Stages", 1)[1].split("| stage |", 1)[0]
    assert (
        "sigma 5: 40/40 rows pushed an arm joint past its limit (10 of them errored); its "
        "R_sigma measures an infeasible state" in stages
    )
    assert "sigma 0.03: 3/40 rows pushed an arm joint past its limit; its R_sigma" in stages
    assert "sigma 0:" not in stages
    assert "sigma 0.03: 3/40 (8%); sigma 5: 40/40 (100%, 10 errored)." in md


def test_no_warning_without_violations(tmp_path):
    rows = [r for r in world() if r["sigma"] != 5.0]
    m = build_report(_run_dir(tmp_path, rows), n_boot=200)
    assert m["joint_limits"] == {}
    assert "past its limit" not in (tmp_path / "report.md").read_text()


def test_writes_are_atomic(tmp_path, monkeypatch):
    from crest_train.audit import rows as rows_module

    rows = world()
    run = _run_dir(tmp_path, rows)
    build_report(run, n_boot=200)
    before = {n: (run / n).read_bytes() for n in ("metrics.json", "report.md")}

    def killed(*a, **k):
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(rows_module.os, "replace", killed)  # the rename never happens
    with pytest.raises(KeyboardInterrupt):
        build_report(run, n_boot=200)
    assert {n: (run / n).read_bytes() for n in before} == before
    assert sorted(p.name for p in run.iterdir() if ".partial-" in p.name) == []
