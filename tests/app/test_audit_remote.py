"""Audit-only runs: a saved checkpoint in-process vs the same checkpoint behind our server."""

import json
import os
import subprocess
import sys

import pytest

SMALL = [
    "demos.n_train=4",
    "demos.n_audit=2",
    "policy.bc_steps=100",
    "audit.phases=[0.5,0.75]",
    "audit.sigmas=[0.03]",
    "audit.n_seeds=1",
    "audit.buffer_steps=15",
    "audit.official_starts=3",
    "audit.n_envs=3",
    "wandb.mode=disabled",
    "progress=false",
]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def _run(run_dir, *overrides):
    cmd = [sys.executable, "-m", "crest_train", f"hydra.run.dir={run_dir}", *SMALL, *overrides]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [json.loads(x) for x in (run_dir / "rows.jsonl").read_text().splitlines()]


def _outcomes(rows):
    keep = ("kind", "state_id", "sigma", "seed_index", "noise_seed", "success", "steps", "status")
    return sorted(tuple(r[k] for k in keep) for r in rows if r["kind"] != "oracle_suffix")


@pytest.mark.slow
def test_served_checkpoint_audits_like_in_process(tmp_path):
    from crest_train.policies.serve import start_server

    trained = _run(tmp_path / "train", "+experiment=audit")  # BC base policy, audit only
    ckpt = tmp_path / "train" / "checkpoints" / "0_base"
    local = _run(tmp_path / "local", "+experiment=audit", f"policy.checkpoint={ckpt}")
    assert _outcomes(local) == _outcomes(trained)
    with start_server(str(ckpt)) as server:
        remote = _run(
            tmp_path / "remote", "+experiment=audit", "policy=remote", f"policy.url={server.url}"
        )
    assert _outcomes(remote) == _outcomes(local)
    policies = {r["policy_id"] for r in remote if r["kind"] != "oracle_suffix"}
    assert policies == {f"remote@{server.url}"}


def test_untrainable_policy_with_stages_is_refused(tmp_path):
    cmd = [sys.executable, "-m", "crest_train", "policy=zero", f"hydra.run.dir={tmp_path}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 2
    assert "policy 'zero' cannot be trained; use stages=0" in proc.stderr
