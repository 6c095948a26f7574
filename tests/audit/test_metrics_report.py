import json

import pytest

from crest_train.audit.metrics import run_metrics, stage_metrics
from crest_train.audit.report import audit_bounds, build_report
from crest_train.config import AuditConfig


def _rows(stage, counts, n, official=(9, 10)):
    """counts: sigma -> successes out of n (one seed)."""
    rows = []
    for sigma, k in counts.items():
        for i in range(n):
            rows.append(
                dict(
                    stage=stage,
                    kind="crest",
                    split="audit",
                    state_id=f"s{i}",
                    family="robot_joint",
                    sigma=sigma,
                    seed_index=0,
                    policy_id=stage,
                    success=i < k,
                    status="ok",
                    qpos_l2=sigma * 2.6,
                    eef_shift=sigma,
                )
            )
    for i in range(official[1]):
        rows.append(
            dict(
                stage=stage,
                kind="official_start",
                split="heldout_seeds",
                state_id=f"start{i}",
                family="none",
                sigma=0.0,
                seed_index=0,
                policy_id=stage,
                success=i < official[0],
                status="ok",
            )
        )
    return rows


def test_stage_metrics_paper_counts_and_error_exclusion():
    rows = _rows("a", {0.0: 82, 0.01: 81, 0.03: 63}, 85)
    rows.append(
        dict(
            stage="a",
            kind="crest",
            split="audit",
            state_id="s99",
            family="robot_joint",
            sigma=0.03,
            seed_index=0,
            policy_id="a",
            success=False,
            status="error",
        )
    )
    m = stage_metrics(rows)
    assert m["r_sigma"]["0.03"]["n"] == 85 and m["r_sigma"]["0.03"]["errors"] == 1
    assert round(m["auc"], 3) == 0.884
    assert m["gap"] == pytest.approx((82 - 63) / 85)
    assert m["official_start"]["k"] == 9
    assert m["states"] == 86  # the error row's state is counted, not hidden


def test_run_metrics_gain_and_clean_rule():
    rows = _rows("0_base", {0.0: 18, 0.01: 15, 0.03: 10}, 20)
    rows += _rows("1_dart", {0.0: 18, 0.01: 17, 0.03: 15}, 20)
    rows += _rows("2_dart", {0.0: 15, 0.01: 15, 0.03: 15}, 20)
    m = run_metrics(rows, ["0_base", "1_dart", "2_dart"])
    base, d1, d2 = (m["per_stage"][s] for s in m["stages"])
    # hand: base (0.01*(0.9+0.75)/2 + 0.02*(0.75+0.5)/2)/0.03 = 0.69167
    assert base["auc"] == pytest.approx((0.01 * 1.65 / 2 + 0.02 * 1.25 / 2) / 0.03)
    assert d1["auc_gain_base"] == pytest.approx(d1["auc"] - base["auc"])
    assert d1["clean_held"] is True
    assert d2["clean_held"] is False  # 0.75 vs 0.90: 15 points
    assert d2["auc_gain_prev"] == pytest.approx(d2["auc"] - d1["auc"])


def test_clean_evidence_hand_computed(tmp_path):
    rows = _rows("0_base", {0.0: 18, 0.01: 15, 0.03: 10}, 20)
    rows += _rows("1_dart", {0.0: 18, 0.01: 17, 0.03: 15}, 20)
    rows += _rows("2_dart", {0.0: 15, 0.01: 15, 0.03: 15}, 20)
    m = run_metrics(rows, ["0_base", "1_dart", "2_dart"], n_boot=200)
    e1, e2 = (m["per_stage"][s]["clean_evidence"] for s in ("1_dart", "2_dart"))
    z2 = 1.6448536269514722**2
    # 1_dart solves clean the same 18 states: no discordant pair, bound z^2 / (n + z^2)
    assert (e1["drop"]["n_drop"], e1["drop"]["n_rise"]) == (0, 0)
    assert e1["drop"]["upper"] == pytest.approx(z2 / (20 + z2))
    # kept s0..s17; per-state AUC (0.01 (r0 + r1) / 2 + 0.02 (r1 + r3) / 2) / 0.03 is 1 for
    # (1, 1, 1), 2/3 for (1, 1, 0), 1/6 for (1, 0, 0); gains dart - base: 0 (s0-9),
    # 1 - 2/3 = 1/3 (s10-14), 2/3 - 1/6 = 1/2 (s15, s16), 0 (s17)
    c = e1["conditioned"]
    assert c["n_kept"] == 18 and c["estimate"] == pytest.approx((5 / 3 + 1) / 18)
    # 2_dart loses s15-s17 clean: 3 drops, no rise -> the one-sided Wilson upper bound of 3/20
    p, n = 3 / 20, 20
    wilson = (p + z2 / (2 * n) + (z2 * (p * (1 - p) / n + z2 / (4 * n * n))) ** 0.5) / (1 + z2 / n)
    assert (e2["drop"]["n_drop"], e2["drop"]["n_rise"]) == (3, 0)
    assert e2["drop"]["upper"] == pytest.approx(wilson)
    assert e2["conditioned"]["n_kept"] == 15
    (tmp_path / "rows.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    build_report(tmp_path)
    report = (tmp_path / "report.md").read_text()
    assert "| 1_dart | 20 | 0 / 0 | +0.119 |" in report
    assert "| 2_dart | 20 | 3 / 0 | " + f"{wilson:+.3f}" + " |" in report


def test_branches_rank_by_gain_among_clean_held_stages(tmp_path):
    # _rows: the first k states succeed, so the paired clean tables are known by hand
    rows = _rows("0_base", {0.0: 18, 0.01: 15, 0.03: 10}, 20)  # R_0 0.90, gap 0.40
    rows += _rows("1_dart", {0.0: 18, 0.01: 17, 0.03: 15}, 20)  # R_0 unchanged
    rows += _rows("1_dart_twin", {0.0: 19, 0.01: 16, 0.03: 11}, 20)  # one state rose
    rows += _rows("1_bc", {0.0: 17, 0.01: 16, 0.03: 12}, 20)  # one state fell
    rows += _rows("1_dagger", {0.0: 20, 0.01: 20, 0.03: 20}, 20)  # two rose, best AUC
    stages = ["0_base", "1_dart", "1_dart_twin", "1_bc", "1_dagger"]
    parents = {s: "0_base" for s in stages[1:]}
    m = run_metrics(rows, stages, clean_tol=0.05, parents=parents, n_boot=200)
    per = m["per_stage"]
    # the one-sided margin rule (0.05): on 20 states no bound reaches 0.05 (z^2 / (20 + z^2) =
    # 0.119), so dart (unchanged), the twin (+1) and dagger (+2) hold because R_0 did not fall;
    # bc (one drop, no rise: Wilson bound of 1/20, 0.19) does not. Rises never fail.
    assert [per[s]["clean_held"] for s in stages[1:]] == [True, True, False, True]
    v = per["1_bc"]["clean_verdict"]
    assert (v["rule"], v["n_drop"], v["n_rise"], v["min_states"]) == ("margin", 1, 0, 52)
    z2 = 1.6448536269514722**2
    p, n = 1 / 20, 20
    wilson = (p + z2 / (2 * n) + (z2 * (p * (1 - p) / n + z2 / (4 * n * n))) ** 0.5) / (1 + z2 / n)
    assert v["upper"] == pytest.approx(wilson)
    # the old two-sided 5-point rule is kept beside it: it failed dagger's +10 point rise
    assert [per[s]["clean_within_tol"] for s in stages[1:]] == [True, True, True, False]
    assert m["ranking"]["not_held"] == ["1_bc"]
    # headline: clean-conditioned gain on the 18 states both solve clean (hand-computed per-state
    # AUCs 1, 2/3, 1/6 for R = (1,1,1), (1,1,0), (1,0,0)): dagger (5/3 + 5/2) / 18,
    # dart (5/3 + 1) / 18, twin (1/3 + 1/2) / 18
    head = {s: per[s]["headline_gain"]["estimate"] for s in ("1_dagger", "1_dart", "1_dart_twin")}
    assert head["1_dagger"] == pytest.approx((5 / 3 + 5 / 2) / 18)
    assert head["1_dart"] == pytest.approx((5 / 3 + 1) / 18)
    assert head["1_dart_twin"] == pytest.approx((1 / 3 + 1 / 2) / 18)
    assert m["ranking"]["held"] == ["1_dagger", "1_dart", "1_dart_twin"]
    # gap closed at 0.03: (0.75 - 0.50) / (0.90 - 0.50) = 0.625
    assert per["1_dart"]["gap_closed"] == pytest.approx(0.625)
    assert per["1_bc"]["gap_closed"] == pytest.approx((0.60 - 0.50) / 0.40)
    # every stage's parent is the base: gain vs parent equals gain vs base
    gains = {s: per[s]["auc_gain_base"] for s in stages[1:]}
    assert per["1_bc"]["auc_gain_prev"] == pytest.approx(gains["1_bc"])
    vs = per["1_dart"]["vs_twin"]
    assert vs["twin"] == "1_dart_twin"
    assert vs["estimate"] == pytest.approx(per["1_dart"]["auc"] - per["1_dart_twin"]["auc"])
    assert "vs_twin" not in per["1_bc"]
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    info = {"stages": stages, "parents": parents, "audit": {"clean_tol": 0.05}}
    (tmp_path / "run_info.json").write_text(json.dumps(info))
    md = tmp_path / "report.md"
    build_report(tmp_path)
    text = md.read_text()
    table = text.split("## Interventions, ranked at a fixed clean rate")[1]
    assert table.index("| 1 | `1_dagger` |") < table.index("| 2 | `1_dart` |")
    assert table.index("| 2 | `1_dart` |") < table.index("| not held | `1_bc` |")
    assert "yes: R_0 unchanged (bound +0.119; n 20 < 52)" in text
    assert "yes: R_0 rose" in text
    assert f"no (bound {wilson:+.3f} > 0.05; 1 fell, 0 rose)" in text
    # a comparison may set another margin: 0.25 makes bc's bound (0.19) hold
    info["audit"]["clean_margin"] = 0.25
    (tmp_path / "run_info.json").write_text(json.dumps(info))
    assert build_report(tmp_path)["per_stage"]["1_bc"]["clean_held"] is True


def test_build_report_from_rows_alone(tmp_path):
    rows = _rows("0_base", {0.0: 18, 0.01: 15, 0.03: 10, 0.1: 3}, 20)
    rows += _rows("1_dart", {0.0: 19, 0.01: 17, 0.03: 15, 0.1: 6}, 20)
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "run_info.json").write_text(
        json.dumps({"stages": ["0_base", "1_dart"], "wall_time_s": 61.0})
    )
    m = build_report(tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "| 1_dart |" in md and "Wall time: 61 s" in md
    assert f"{m['per_stage']['1_dart']['auc']:.3f}" in md
    assert json.loads((tmp_path / "metrics.json").read_text())["stages"] == ["0_base", "1_dart"]
    assert (tmp_path / "r_sigma.png").stat().st_size > 1000


def test_audit_bounds_config_json_then_run_info_then_defaults(tmp_path):
    assert audit_bounds(tmp_path, {}) == (AuditConfig.auc_upper, AuditConfig.clean_tol)
    old = {"audit": {"auc_upper": 0.1, "clean_tol": 0.05}}  # an older record's run_info.json
    assert audit_bounds(tmp_path, old) == (0.1, 0.05)
    saved = {"audit": {"auc_upper": 0.01, "clean_tol": 0.04, "sigmas": [0.01]}, "seed": 0}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert audit_bounds(tmp_path, old) == (0.01, 0.04)
    (tmp_path / "config.json").write_text(json.dumps({"audit": {"clean_tol": 0.04}}))
    assert audit_bounds(tmp_path, old) == (0.1, 0.04)


def test_build_report_reads_bounds_from_config_json(tmp_path):
    rows = _rows("0_base", {0.0: 18, 0.01: 15, 0.1: 3}, 20)
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "run_info.json").write_text(json.dumps({"audit": {"auc_upper": 0.03}}))
    (tmp_path / "config.json").write_text(json.dumps({"audit": {"auc_upper": 0.1}}))
    m = build_report(tmp_path)
    assert m["auc_upper"] == 0.1 and "auc" in m["per_stage"]["0_base"]  # no 0.03 row needed
    assert "AUC[0,0.1]" in (tmp_path / "report.md").read_text()


def test_report_cli_missing_rows(tmp_path, capsys):
    from crest_train.audit.report import main

    assert main([str(tmp_path)]) == 2
    assert "rows.jsonl: no rows" in capsys.readouterr().err


def test_oracle_metrics_hand_computed():
    from crest_train.audit.metrics import oracle_metrics

    def row(sid, sigma, ok, kind="crest", seed=0):
        return dict(
            stage="s",
            kind=kind,
            split="audit",
            state_id=sid,
            task="lift",
            family="robot_joint",
            sigma=sigma,
            seed_index=seed,
            policy_id="p",
            success=ok,
            status="ok",
        )

    # 4 states, clean all succeed; at 0.03 the policy succeeds on s0, s1; oracle on s0, s2, s3.
    crest = [row(f"s{i}", 0.0, True) for i in range(4)]
    crest += [row(f"s{i}", 0.03, i < 2) for i in range(4)]
    oracle = [row(f"s{i}", 0.03, i in (0, 2, 3), kind="oracle_suffix") for i in range(4)]
    m = oracle_metrics(crest, oracle)
    split = m["split"]["0.03"]
    assert (split["oracle_success"]["k"], split["oracle_success"]["n"]) == (1, 3)  # s0 of s0,s2,s3
    assert (split["oracle_failure"]["k"], split["oracle_failure"]["n"]) == (1, 1)  # s1
    # drop on oracle-recoverable pairs: clean 3/3 - policy 1/3 = 2/3
    assert m["recoverable_drop"]["0.03"]["estimate"] == pytest.approx(2 / 3)
    assert m["oracle_rate"]["0.03"]["k"] == 3


def test_auc_gain_ci_identical_stages_is_zero_width():
    from crest_train.audit.metrics import auc_gain_ci

    rows = _rows("a", {0.0: 18, 0.01: 15, 0.03: 10}, 20)
    crest = [r for r in rows if r["kind"] == "crest"]
    ci = auc_gain_ci(crest, crest, 0.03)
    assert (ci["estimate"], ci["low"], ci["high"], ci["n"]) == (0.0, 0.0, 0.0, 20)


def test_full_horizon_and_perturbed_starts_metrics_hand_computed():
    rows = _rows("b", {0.0: 8, 0.03: 5}, 10)
    for r in [r for r in rows if r["kind"] == "crest"]:  # full horizon: 9/10 clean, 7/10 at 0.03
        full = {
            **r,
            "kind": "full_horizon",
            "success": int(r["state_id"][1:]) < (9 if r["sigma"] == 0 else 7),
        }
        rows.append(full)
    for i in range(10):  # start family at 0.02: 6/10
        rows.append(
            {
                **rows[-1],
                "kind": "official_start",
                "state_id": f"start{i}",
                "family": "start",
                "sigma": 0.02,
                "success": i < 6,
            }
        )
    m = stage_metrics(rows, n_boot=200)
    assert m["official_start"]["k"] == 9 and m["official_start"]["n"] == 10  # sigma 0 only
    assert m["official_start_perturbed"]["0.02"]["k"] == 6
    fh = m["full_horizon"]
    assert (fh["0"]["remaining"]["k"], fh["0"]["full"]["k"]) == (8, 9)
    assert (fh["0.03"]["remaining"]["k"], fh["0.03"]["full"]["k"]) == (5, 7)
    assert m["r_sigma"]["0"]["k"] == 8  # full-horizon rows stay out of the main curve


# ------------------------------------------------------ issue 21: the paper's remaining tables


def _suite_rows(stage="0_base"):
    """3 tasks x 2 states (phase 0.75), clean all succeed; sigma 0.03 x 2 seeds: A 4/4, B 2/4
    (state 0 only), C 0/4; official starts 2 per task, clean all succeed, start sigma 0.03:
    A 0/2, B 1/2, C 2/2. Fidelity fields: arm qpos L2 = 2.5 sigma, EEF shift = sigma (m)."""
    rows = []
    wins = {"A": (0, 1), "B": (0,), "C": ()}
    for t, won in wins.items():
        for i in range(2):
            for sigma, seeds in ((0.0, (0,)), (0.03, (0, 1))):
                for seed in seeds:
                    rows.append(
                        dict(
                            stage=stage,
                            kind="crest",
                            split="audit",
                            state_id=f"{t}/demo_{i}/tau0.75",
                            task=t,
                            phase=0.75,
                            family="robot_joint",
                            sigma=sigma,
                            seed_index=seed,
                            policy_id=stage,
                            success=sigma == 0.0 or i in won,
                            status="ok",
                            qpos_l2=2.5 * sigma,
                            other_qpos_l2=0.0,
                            qvel_l2=0.0,
                            ctrl_l2=0.0,
                            contacts_before=3,
                            contacts_after=4 if sigma else 3,
                            joint_limit_violations=0,
                            joint_limit_margin=0.5,
                            eef_shift=sigma,
                        )
                    )
    start_wins = {"A": 0, "B": 1, "C": 2}
    for t, k in start_wins.items():
        for i in range(2):
            for sigma in (0.0, 0.03):
                rows.append(
                    dict(
                        stage=stage,
                        kind="official_start",
                        split="heldout_seeds",
                        state_id=f"{t}/start/seed{i}",
                        task=t,
                        family="start" if sigma else "none",
                        sigma=sigma,
                        seed_index=0,
                        policy_id=stage,
                        success=sigma == 0.0 or i < k,
                        status="ok",
                    )
                )
    return rows


def test_stage_metrics_new_tables_hand_computed():
    validity = {"A": 2 / 2, "B": 2 / 3, "C": 2 / 4}
    m = stage_metrics(_suite_rows(), n_boot=200, per_task_validity=validity)
    # R_0 = 1, R_0.03 = 6/12: AUC (1 + 0.5) / 2 = 0.75; EEF shift = sigma -> the same AUC
    assert m["auc"] == pytest.approx(0.75) and m["eef_auc"]["auc"] == pytest.approx(0.75)
    assert m["gaps"] == {"0.03": pytest.approx(0.5)}
    assert m["radii"] == {"0.5": 0.03, "0.8": 0.0, "0.9": 0.0} and m["radius"] == 0.0
    # Table V: both seeds give 3/6
    sg = m["seed_groups"]["groups"]["all"]["0.03"]
    assert sg["mean"] == pytest.approx(0.5) and sg["sd"] == 0.0 and sg["n_seeds"] == 2
    # Table X at 0.03: per task 1, 1/2, 0 -> task-equal 0.5; LOTO: without A 2/8, without C 6/8
    ret = m["retention"]["0.03"]
    assert (ret["state_weighted"], ret["task_equal"]) == pytest.approx((0.5, 0.5))
    assert (ret["loto_low"], ret["loto_high"]) == pytest.approx((0.25, 0.75))
    # validity (1, 2/3, 1/2) vs recovery (1, 1/2, 0): x*6 = (6, 4, 3) devs (5/3, -1/3, -4/3),
    # y*2 devs (1, 0, -1): r = 3 / sqrt(42/9 * 2) = 9 / sqrt(84) = 0.981981
    assert ret["validity_r"]["r"] == pytest.approx(0.981981, abs=1e-6)
    assert m["loto"]["0.03"]["per_task"]["B"] == pytest.approx(0.5)
    # Table XV
    fid = m["fidelity"]["per_sigma"]["0.03"]
    assert fid["n"] == 12 and fid["mean_qpos_l2"] == pytest.approx(0.075)
    assert (fid["changed_qpos_l2"], fid["changed_qvel_l2"]) == (12, 0)
    assert (fid["contacts_before"], fid["contacts_after"]) == (3.0, 4.0)
    assert m["fidelity"]["pre"] == {"n": 6, "inside": 6, "mean_margin": 0.5}
    # start slice: pooled (1 + 3/6) / 2 = 0.75; per task A 0.5, B 0.75, C 1.0;
    # CREST per task A 1, B 0.75, C 0.5: exactly opposite -> r = -1
    st = m["start_slice"]
    assert st["auc"] == pytest.approx(0.75) and st["upper"] == 0.03
    assert st["per_task"] == pytest.approx({"A": 0.5, "B": 0.75, "C": 1.0})
    assert st["crest_per_task"] == pytest.approx({"A": 1.0, "B": 0.75, "C": 0.5})
    assert st["correlation"]["r"] == pytest.approx(-1.0)


def test_build_report_new_sections(tmp_path):
    rows = _suite_rows("0_base") + _suite_rows("1_dart")
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    counts = {"A": (2, 2), "B": (2, 3), "C": (2, 4)}
    info = {
        "stages": ["0_base", "1_dart"],
        "per_task": {t: {"valid": v, "candidates": c} for t, (v, c) in counts.items()},
    }
    (tmp_path / "run_info.json").write_text(json.dumps(info))
    m = build_report(tmp_path)
    md = (tmp_path / "report.md").read_text()
    for heading in (
        "Recovery-margin scalars (§III-B",
        "## Start-perturbation slice (§VI-C",
        "## Perturbation fidelity audit (Table XV",
        "### Per-seed recovery groups (Table V)",
        "### Retention sensitivity (Table X)",
    ):
        assert heading in md
    assert "| 0.03 | 50.0% | 50.0% | 25.0-75.0% | +0.98 |" in md  # Table X row
    assert "| 0_base | 0.750 | 0.750 over [0, 0.0300] | 0.03 | 0 | 0 | +0.500 |" in md
    assert "0.750 [0, 0.03] | 0.750 | 3 | -1.00 |" in md  # start-AUC, CREST AUC, r
    assert "Across stages: 2 stage(s), a correlation needs >= 3." in md
    assert "| rows changing qvel | 0/6 | 0/12 |" in md
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["per_stage"]["0_base"]["radii"]["0.5"] == 0.03
    assert m["start_vs_crest_stages"]["n"] == 2


def test_report_sections_without_data_say_so(tmp_path):
    # one task, no start-family rows, rows from before the fidelity fields
    rows = _rows("0_base", {0.0: 18, 0.01: 15, 0.03: 10}, 20)
    rows = [{**r, "state_id": f"lift/{r['state_id']}/tau0.5"} for r in rows]
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    build_report(tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "One task only (1): task-equal = state-weighted" in md
    assert "No start-perturbation rows: no perturbed official starts" in md
    assert "No rows carry the fidelity fields (60 rows without them)." in md
    # an audit without sigma = auc_upper: no scalars, one line
    rows = _rows("0_base", {0.0: 18, 0.01: 15}, 20)
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    build_report(tmp_path)
    assert "No stage has a grid with 0 and 0.03" in (tmp_path / "report.md").read_text()


def test_per_task_validity_from_run_info():
    from crest_train.audit.report import per_task_validity

    info = {"per_task": {"A": {"valid": 3, "candidates": 4}, "B": {"valid": 0, "candidates": 0}}}
    assert per_task_validity(info) == {"A": 0.75}
    assert per_task_validity({}) is None
