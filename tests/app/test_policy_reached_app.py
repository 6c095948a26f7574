"""The policy-reached held-out probe (``audit.policy_reached=true``, CREST §V) through the app.

The scripted expert is the audited policy (no training: the run stays tiny) so its official
starts succeed and there are states to harvest; the verifier is the same scripted expert.
"""

import json

from tests import runs


def test_policy_reached_probe_through_the_app(tmp_path):
    run_dir = tmp_path / "run"
    runs.run_crest(
        *runs.TINY_AUDIT,
        "policy=expert",
        "audit.policy_reached=true",
        "audit.official_starts=2",
        f"hydra.run.dir={run_dir}",
        timeout=300,
    )
    info = json.loads((run_dir / "run_info.json").read_text())
    counts = info["policy_reached"]["lift"]
    # 2 official starts x phase 0.75, both rollouts succeed; kept = valid and not zero-terminal
    assert counts["candidates"] == 2 and counts["verifier"] == "scripted_expert"
    assert 1 <= counts["verified"] <= counts["valid"] <= 2
    rows = [r for r in runs.read_rows(run_dir / "rows.jsonl") if r["kind"] == "policy_reached"]
    assert len(rows) == counts["verified"] * 2  # clean + sigma 0.03 x 1 seed per kept state
    assert all(r["split"] == "policy_reached" and "/policy_seed" in r["state_id"] for r in rows)
    assert {r["sigma"] for r in rows} == {0.0, 0.03}
    reached = json.loads((run_dir / "metrics.json").read_text())["per_stage"]["0_base"]
    pr = reached["policy_reached"]
    assert pr["r_sigma"]["0"]["n"] == counts["verified"] and "auc" in pr
    assert pr["r_sigma"]["0"]["k"] == sum(r["success"] for r in rows if r["sigma"] == 0.0)
    md = (run_dir / "report.md").read_text()
    assert "### Policy-reached held-out states" in md
    assert f"lift {counts['candidates']}/{counts['valid']}/" in md
