"""Audit-only runs: a saved checkpoint in-process vs the same checkpoint behind our server.

Our server in both conventions: raw (``policy=remote``) and OpenVLA-OFT's LIBERO body and
gripper (``policy=openvla_oft_remote`` against ``--convention libero``).
"""

import json
import subprocess
import sys

import pytest

from tests import runs

SMALL = [
    *runs.SMALL_AUDIT,
    "audit=thin",  # protocol parity needs no extra oracles / controls (CI time)
    "audit.n_envs=3",
]
ENV = runs.ENV


def _run(run_dir, *overrides, rc=0):
    cmd = [sys.executable, "-m", "crest_train", f"hydra.run.dir={run_dir}", *SMALL, *overrides]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == rc, proc.stderr[-3000:]
    if rc:
        return proc.stderr
    return [json.loads(x) for x in (run_dir / "rows.jsonl").read_text().splitlines()]


def _outcomes(rows):
    keep = ("kind", "state_id", "sigma", "seed_index", "noise_seed", "success", "steps", "status")
    return sorted(tuple(r[k] for k in keep) for r in rows if r["kind"] != "oracle_suffix")


@pytest.fixture(scope="module")
def audited_checkpoint(tmp_path_factory):
    """A BC checkpoint and the rows of its in-process audit."""
    tmp_path = tmp_path_factory.mktemp("audit")
    trained = _run(tmp_path / "train", "+experiment=audit")  # BC base policy, audit only
    ckpt = tmp_path / "train" / "checkpoints" / "0_base"
    local = _run(tmp_path / "local", "+experiment=audit", f"policy.checkpoint={ckpt}")
    assert _outcomes(local) == _outcomes(trained)
    return ckpt, local


@pytest.mark.long  # out of CI since the #19 fault suite (run with -m long)
def test_served_checkpoint_audits_like_in_process(tmp_path, audited_checkpoint):
    from crest_train.policies.serve import start_server

    ckpt, local = audited_checkpoint
    with start_server(str(ckpt)) as server:
        remote = _run(
            tmp_path / "remote", "+experiment=audit", "policy=remote", f"policy.url={server.url}"
        )
    assert _outcomes(remote) == _outcomes(local)
    policies = {r["policy_id"] for r in remote if not r["kind"].startswith("oracle")}
    assert policies == {f"remote@{server.url}"}


@pytest.mark.long
def test_checkpoint_served_in_oft_convention_audits_like_in_process(tmp_path, audited_checkpoint):
    from crest_train.policies.serve import start_server

    ckpt, local = audited_checkpoint
    # the MLP reads no image: render none (the client then sends OFT's black frames)
    oft = ["+experiment=audit", "policy=openvla_oft_remote", "task.cameras=[]"]
    with start_server(str(ckpt), convention="libero") as server:
        url = f"policy.url={server.url}"
        remote = _run(
            tmp_path / "oft", *oft, url, "policy.send_obs=true", "policy.binarize_gripper=false"
        )
        # a real OFT body (send_obs=false) lacks the environment state the MLP reads
        err = _run(tmp_path / "blind", *oft, url, "audit.oracles=[]", rc=2)
    assert _outcomes(remote) == _outcomes(local)
    policies = {r["policy_id"] for r in remote if not r["kind"].startswith("oracle")}
    assert policies == {f"openvla_oft_remote@{server.url}"}
    line = err.strip().splitlines()[-1]  # the probe, before any rollout
    assert line.startswith("crest_train: policy.url: ")
    assert f"server at {server.url} refused /act: HTTP 400: " in line
    assert "needs observation.environment_state" in line and "send_obs=true" in line


def test_untrainable_policy_with_stages_is_refused(tmp_path):
    cmd = [sys.executable, "-m", "crest_train", "policy=zero", f"hydra.run.dir={tmp_path}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 2
    assert "policy 'zero' cannot be trained here; use stages=0 (audit only)" in proc.stderr
    assert "algo.finetune=external" in proc.stderr
