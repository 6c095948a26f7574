"""``policy=diffusion``: LeRobot's Diffusion Policy trained by BC and audited through the app.

Needs the ``diffusion`` extra (``diffusers``). Locally the test skips without it; under CI (the
``CI`` environment variable set), where ``.ci/run`` installs the extra, it fails instead.
"""

import importlib.util
import json
import os

import pytest

from tests import runs


def _require_diffusers() -> None:
    if importlib.util.find_spec("diffusers") is None:
        if os.environ.get("CI"):
            pytest.fail("diffusers missing under CI: .ci/run syncs --extra diffusion")
        pytest.skip("no diffusers: uv sync --extra diffusion")


def test_diffusion_preset_trains_by_bc_and_audits(tmp_path):
    _require_diffusers()
    run_dir = tmp_path / "run"
    runs.run_crest(
        *runs.TINY_AUDIT,
        "policy=diffusion",
        "policy.bc_steps=5",
        "policy.batch_size=8",
        "audit.official_starts=0",
        f"hydra.run.dir={run_dir}",
        timeout=300,
    )
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["stages"] == ["0_base"]
    trained = info["base_training"]["lift"]
    assert trained["bc_steps"] == 5 and trained["batch_size"] == 8 and trained["demos"] == 1
    config = json.loads((run_dir / "checkpoints" / "0_base" / "config.json").read_text())
    assert config["type"] == "diffusion" and config["down_dims"] == [64, 128, 256]
    rows = runs.read_rows(run_dir / "rows.jsonl")
    assert len(rows) == 2  # one audit state: clean and sigma 0.03, one noise seed
    assert {r["sigma"] for r in rows} == {0.0, 0.03}
    assert all(r["policy_id"].startswith("diffusion-") and r["status"] == "ok" for r in rows)
    base = json.loads((run_dir / "metrics.json").read_text())["per_stage"]["0_base"]
    assert base["states"] == 1 and {s: d["n"] for s, d in base["r_sigma"].items()} == {
        "0": 1,
        "0.03": 1,
    }
    assert base["r_sigma"]["0.03"]["k"] == sum(r["success"] for r in rows if r["sigma"] == 0.03)
