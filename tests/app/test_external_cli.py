"""``algo.finetune=external`` through the CLI, and the re-audit joining the same comparison.

Run 1 hardens a remote policy we cannot train here (our server standing in for OpenVLA-OFT):
DAgger collects with the remote learner acting, exports the data and stops with the next
commands. The re-audit command it prints is then run as printed against a second server (the
"fine-tuned" one), and ``crest_train.compare`` of the two runs must put the re-audit beside the
base as stage ``1_dagger``: the same matched states, at the same noise seeds.
"""

import json
import shlex
import subprocess
import sys

import pytest

from tests import runs

OVERRIDES = [
    "task=lift",
    "policy=remote",
    "algo=dagger",
    "algo.finetune=external",
    "stages=1",
    "algo.n_episodes=2",
    "algo.buffer_steps=2",
    "algo.reset_sigmas=[0.0]",
    "audit.oracles=[]",
    "audit.full_horizon=false",
    *runs.SMALL_AUDIT,
]


def _as_here(command: str) -> list[str]:
    """A printed ``python -m ...`` command as this interpreter runs it."""
    words = shlex.split(command)
    assert words[0] == "python"
    return [sys.executable, *words[1:]]


@pytest.mark.long  # ~3 min: out of CI since the #19 fault suite (run with -m long)
def test_external_stage_then_reaudit_joins_the_comparison(tmp_path):
    from crest_train.policies import ZeroPolicy
    from crest_train.policies.serve import start_server

    base_dir = tmp_path / "base"
    with start_server(ZeroPolicy()) as base, start_server(ZeroPolicy()) as tuned:
        proc = runs.run_crest(*OVERRIDES, f"policy.url={base.url}", f"hydra.run.dir={base_dir}")
        info = json.loads((base_dir / "run_info.json").read_text())
        assert info["stages"] == ["0_base"]  # the external stage is not audited here
        ext = info["external"]["1_dagger"]["lift"]
        assert set(ext["exports"]) == {"libero_hdf5", "lerobot"}
        assert "next:" in proc.stdout and ext["exports"]["lerobot"] in proc.stdout
        reaudit = next(c for c in ext["next"] if c.startswith("python -m crest_train "))
        compare = next(c for c in ext["next"] if c.startswith("python -m crest_train.compare "))
        assert "audit_stage=1_dagger" in reaudit and "stages=0" in reaudit
        reaudit = reaudit.replace("http://127.0.0.1:8778", tuned.url)
        env = runs.ENV
        subprocess.run(_as_here(reaudit), check=True, env=env, capture_output=True, timeout=900)
        subprocess.run(_as_here(compare), check=True, env=env, capture_output=True, timeout=300)

    reaudit_dir = tmp_path / "base.reaudit_1_dagger"
    merged = tmp_path / "base.compare"
    m_info = json.loads((merged / "run_info.json").read_text())
    assert m_info["stages"] == ["0_base", "1_dagger"]
    assert m_info["parents"]["1_dagger"] == "0_base"
    r_info = json.loads((reaudit_dir / "run_info.json").read_text())
    assert r_info["subset_hash"] == info["subset_hash"]
    rows = runs.read_rows(merged / "rows.jsonl")
    cells = {}
    for r in rows:
        if r["kind"] == "crest":
            cells.setdefault(r["stage"], set()).add((r["state_id"], r["sigma"], r["noise_seed"]))
    assert set(cells) == {"0_base", "1_dagger"}
    assert cells["0_base"] == cells["1_dagger"]  # matched states, same noise seeds
    policies = {r["stage"]: r["policy_id"] for r in rows if r["kind"] == "crest"}
    assert policies == {"0_base": f"remote@{base.url}", "1_dagger": f"remote@{tuned.url}"}
    report = (merged / "report.md").read_text()
    assert "1_dagger" in report
