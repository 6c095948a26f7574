"""A LeRobot policy trained LeRobot's way on a ``lerobot_libero`` export, audited as it is (#16).

Scripted demos of ``libero_object/0`` are recorded with both cameras at 64 px, exported as a
LeRobotDataset in the ``lerobot_libero`` convention (LeRobot's LIBERO keys, 180-degree turned
images, 8-D state), and a tiny ACT (a real LeRobot class, no pretrained backbone) is trained
for a few steps with LeRobot's own data loading (``LeRobotDataset`` + torch ``DataLoader`` +
``make_pre_post_processors`` on the dataset's stats + ``policy.forward``), then saved as
LeRobot's train script saves it (``<out>/checkpoints/<step>/pretrained_model``: the policy and
both processors). ``python -m crest_train +experiment=audit task=libero_object/0
policy.checkpoint=<dir>`` with no mapping flag must detect the convention, render its cameras
at the checkpoint's size and write rows.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests import runs

TASK = "libero_object/0"
SIZE = 64
REPO = "crest_train/libero_object_0_lerobot_libero"
LEROBOT_KEYS = ("observation.images.image", "observation.images.image2", "observation.state")

AUDIT = [*runs.TINY_AUDIT, f"task={TASK}"]
"""Tiny-budget audit overrides (as ``test_oft_cli``); no camera or convention flag."""


def _record_demos(n: int = 2):
    from crest_train.datasets.generate import generate_demos
    from crest_train.tasks import make_env, make_expert

    def env():
        return make_env(TASK, cameras=("agentview", "wrist"), camera_size=SIZE)

    return generate_demos(env, make_expert(TASK), n, seed=0, progress=False)


def _train_act(root, out, steps: int = 3):
    """LeRobot's training loop, cut to ``steps`` steps; saves as ``lerobot_train`` does."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.act.configuration_act import ACTConfig

    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata(REPO, root=root)
    cfg = ACTConfig(
        device="cpu",
        push_to_hub=False,
        pretrained_backbone_weights=None,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        chunk_size=4,
        n_action_steps=4,
    )
    policy = make_policy(cfg=cfg, ds_meta=meta)
    dataset = LeRobotDataset(
        REPO,
        root=root,
        delta_timestamps=resolve_delta_timestamps(cfg, meta),
        video_backend="pyav",
    )
    pre, post = make_pre_post_processors(policy_cfg=cfg, dataset_stats=dataset.meta.stats)
    loader = torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=True, num_workers=0)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    policy.train()
    for _, batch in zip(range(steps), loader, strict=False):
        loss, _ = policy.forward(pre(batch))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    ckpt = out / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    return ckpt


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    pytest.importorskip("libero", reason="LIBERO is not installed (uv sync --extra libero)")
    from crest_train.envs import cameras

    if (error := cameras.offscreen_gl_error()) is not None:
        pytest.skip(f"no offscreen GL backend: {error}")
    from crest_train.datasets.export_lerobot import export_lerobot, open_lerobot

    tmp = tmp_path_factory.mktemp("lerobot_libero")
    demos = _record_demos()
    root = export_lerobot(demos, tmp / "ds", REPO, convention="lerobot_libero", image_size=SIZE)
    ds = open_lerobot(root, REPO)
    item = ds[0]
    assert {k: tuple(item[k].shape) for k in LEROBOT_KEYS} == {
        "observation.images.image": (3, SIZE, SIZE),
        "observation.images.image2": (3, SIZE, SIZE),
        "observation.state": (8,),
    }
    assert "observation.environment_state" not in item
    # the exported image is our recorded image mirrored left to right (LeRobot's turn)
    want = demos[0].obs["observation.images.agentview"][0][:, ::-1]
    got = (item["observation.images.image"].numpy().transpose(1, 2, 0) * 255).round()
    np.testing.assert_array_equal(got.astype(np.uint8), want)
    return _train_act(root, tmp / "train")


@pytest.mark.slow
def test_lerobot_checkpoint_is_detected(checkpoint):
    from crest_train.policies import conventions

    features = conventions.checkpoint_input_features(checkpoint)
    assert set(features) == set(LEROBOT_KEYS)
    assert conventions.detect(features, checkpoint) == "lerobot_libero"
    assert conventions.cameras_and_size("lerobot_libero", features) == (
        ("agentview", "wrist"),
        SIZE,
    )


@pytest.mark.slow
def test_our_adapter_acts_through_the_convention(checkpoint):
    """``LeRobotPolicy`` on the saved directory, wrapped in ``ConventionPolicy``, acts on our
    observations (needs the adapter to take image features: HWC uint8 -> CHW float)."""
    from crest_train.policies import load_policy
    from crest_train.policies.conventions import ConventionPolicy
    from crest_train.tasks import make_env

    env = make_env(TASK, cameras=("agentview", "wrist"), camera_size=SIZE)
    obs = env.reset(0)
    env.close()
    policy = ConventionPolicy(load_policy(str(checkpoint)), "lerobot_libero", "pick it up")
    policy.reset(2)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    actions = policy.act(batch)
    assert actions.shape == (2, 7) and np.all(np.abs(actions) <= 1)


@pytest.mark.slow
@pytest.mark.long
def test_cli_audits_the_checkpoint_as_it_is(checkpoint, tmp_path):
    run_dir = tmp_path / "run"
    env = {**runs.ENV, "CREST_TRAIN_CACHE": str(tmp_path / "cache")}
    cmd = [
        sys.executable,
        "-m",
        "crest_train",
        *AUDIT,
        f"policy.checkpoint={checkpoint}",
        f"hydra.run.dir={run_dir}",
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env=env, timeout=1500, cwd=os.getcwd()
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((run_dir / "run_info.json").read_text())
    view = info["views"][TASK]
    assert view["convention"] == "lerobot_libero" and view["detected"] is True
    assert tuple(view["cameras"]) == ("agentview", "wrist") and view["image_size"] == SIZE
    assert view["horizon"] == 280  # LeRobot's libero_object limit
    rows = runs.read_rows(run_dir / "rows.jsonl")
    assert rows and all(r["status"] == "ok" for r in rows)
    assert {r["stage"] for r in rows} == {"0_base"}
