"""Bad inputs a user brings (#16): each stops with one line naming it, before any rollout.

A camera the task lacks, a non-positive image size, a checkpoint whose input features match no
observation convention, an OFT server answering the wrong chunk shape. Where a run directory
already holds rows, the failed run leaves them byte for byte as they were.
"""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from tests import runs

AUDIT = [
    "+experiment=audit",
    "task=lift",
    "policy=zero",
    "audit.oracles=[]",
    "audit.full_horizon=false",
    *runs.SMALL_AUDIT,
]


def one_line_error(proc) -> str:
    """The run's own error line (``crest_train: ...``), asserted to be a single line."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("crest_train: ")]
    assert len(lines) == 1, proc.stderr[-2000:]
    return lines[0]


def checkpoint_dir(tmp_path, images: dict):
    """A checkpoint directory as LeRobot writes its ``config.json``: a 9-D state + ``images``."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    features = {"observation.state": {"type": "STATE", "shape": [9]}}
    features |= {key: {"type": "VISUAL", "shape": shape} for key, shape in images.items()}
    (ckpt / "config.json").write_text(json.dumps({"type": "act", "input_features": features}))
    return ckpt


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """A finished tiny audit: its run dir and the bytes of its rows."""
    run_dir = tmp_path_factory.mktemp("earlier")
    runs.run_crest(*AUDIT, f"hydra.run.dir={run_dir}")
    return run_dir, (run_dir / "rows.jsonl").read_bytes()


def test_unknown_camera_names_the_option_and_writes_nothing(earlier_run):
    run_dir, rows = earlier_run
    proc = runs.run_crest(
        *AUDIT, "task.cameras=[agentview,nosuchcam]", f"hydra.run.dir={run_dir}", rc=2
    )
    line = one_line_error(proc)
    assert "task.cameras" in line and "nosuchcam" in line
    assert (run_dir / "rows.jsonl").read_bytes() == rows


def test_non_positive_image_size_is_a_config_error(tmp_path):
    proc = runs.run_crest(*AUDIT, "task.image_size=0", f"hydra.run.dir={tmp_path}", rc=2)
    assert "task.image_size" in one_line_error(proc)
    assert not (tmp_path / "rows.jsonl").exists()


def test_checkpoint_of_no_convention_names_the_feature(tmp_path):
    ckpt = checkpoint_dir(tmp_path, {"observation.depth": [1, 64, 64]})
    proc = runs.run_crest(
        *AUDIT,
        "policy=crest_mlp",
        f"policy.checkpoint={ckpt}",
        f"hydra.run.dir={tmp_path / 'run'}",
        rc=2,
    )
    line = one_line_error(proc)
    assert "observation.depth" in line and str(ckpt) in line
    assert not (tmp_path / "run" / "rows.jsonl").exists()


class WrongChunk(BaseHTTPRequestHandler):
    """An OFT-protocol server (``/act``, JSON) whose chunks are 5 wide instead of 7."""

    requests = 0

    def do_POST(self):  # noqa: N802 (http.server's name)
        self.rfile.read(int(self.headers["Content-Length"]))
        type(self).requests += 1
        body = json.dumps(np.zeros((8, 5)).tolist()).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def test_oft_server_with_the_wrong_chunk_stops_before_any_rollout(tmp_path):
    run_dir = tmp_path / "run"  # a fresh dir: another config's dir is refused before the probe
    server = ThreadingHTTPServer(("127.0.0.1", 0), WrongChunk)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_port}"
    try:
        proc = runs.run_crest(
            *AUDIT,
            "policy=openvla_oft_remote",
            f"policy.url={url}",
            "task.image_size=32",
            f"hydra.run.dir={run_dir}",
            rc=2,
        )
    finally:
        server.shutdown()
    line = one_line_error(proc)
    assert url in line and "policy.url" in line
    assert WrongChunk.requests == 1  # the probe, and no rollout after it
    assert not (run_dir / "rows.jsonl").exists()


@pytest.mark.slow
def test_a_file_recorded_elsewhere_is_audited_in_its_own_env(tmp_path):
    """robosuite's collection format, non-default controller and placement (``foreign_files``):
    every candidate's expert suffix still succeeds (the code before #16 kept none of them)."""
    from tests.datasets import foreign_files as ff

    path = ff.record_robosuite_file(tmp_path, 4, seed=3)
    run_dir = tmp_path / "run"
    runs.run_crest(
        *AUDIT,
        "policy=expert",
        f"demos.path={path}",
        "demos.n_train=2",
        "demos.n_audit=2",
        f"hydra.run.dir={run_dir}",
    )
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["candidates"] == info["valid"] == 4  # 2 audit demos x 2 phases
    replay = info["demo_replay"]["lift"]
    assert (replay["demos"], replay["succeeded"], replay["excluded"]) == (4, 4, 0)
    assert replay["max_state_deviation"] == 0.0  # stock playback is exact on this format
    assert "## Demo file replay" in (run_dir / "report.md").read_text()


def test_stages_on_an_image_checkpoint_of_another_convention_are_refused(tmp_path):
    """In-process stages train on our keys: a LeRobot-LIBERO image checkpoint is refused up
    front (our own image checkpoints train in-process since #17)."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    features = {"observation.state": {"type": "STATE", "shape": [8]}}
    for key in ("observation.images.image", "observation.images.image2"):
        features[key] = {"type": "VISUAL", "shape": [3, 256, 256]}
    (ckpt / "config.json").write_text(json.dumps({"type": "act", "input_features": features}))
    proc = runs.run_crest(
        "+experiment=smoke",
        "task=libero_object/0",
        f"policy.checkpoint={ckpt}",
        f"hydra.run.dir={tmp_path / 'r'}",
        rc=2,
    )
    line = one_line_error(proc)
    assert "stages" in line and "observation.images.image" in line and "lerobot_libero" in line
    assert not (tmp_path / "r" / "rows.jsonl").exists()
