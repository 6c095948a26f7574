"""Exports: LeRobotDataset v3 (loaded offline, one ACT training step) and LIBERO HDF5 (replayed)."""

import os
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_CACHE", tempfile.mkdtemp(prefix="crest_train_hf_datasets_"))
os.environ.setdefault("HF_LEROBOT_HOME", tempfile.mkdtemp(prefix="crest_train_lerobot_home_"))

import dataclasses  # noqa: E402
import json  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from crest_train.datasets.export import main as export_main  # noqa: E402
from crest_train.datasets.export_lerobot import export_lerobot, open_lerobot  # noqa: E402
from crest_train.datasets.export_libero import export_libero, libero_file_name  # noqa: E402
from crest_train.datasets.generate import bc_arrays, generate_demos  # noqa: E402
from crest_train.datasets.robomimic_hdf5 import read_demos, write_demos  # noqa: E402
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY  # noqa: E402
from crest_train.states.replay import replay_demo  # noqa: E402
from crest_train.tasks import (
    make_env,  # noqa: E402
    make_expert,  # noqa: E402
)

REPO = "crest_train/test_lift"
IMG = "observation.images.agentview"


@pytest.fixture(scope="module")
def demos():
    return generate_demos(lambda: make_env("lift"), make_expert("lift"), 2, 0, progress=False)


@pytest.fixture(scope="module")
def env_args():
    env = make_env("lift")
    args = env.env_args()
    env.close()
    return args


@pytest.fixture(autouse=True)
def no_hub(monkeypatch):
    """Any attempt of LeRobot to reach the Hugging Face Hub fails the test."""
    import lerobot.datasets.dataset_metadata as dm
    import lerobot.datasets.lerobot_dataset as ld

    def hub(*args, **kwargs):
        raise AssertionError("LeRobot tried to reach the Hub")

    for mod in (dm, ld):
        for name in ("snapshot_download", "get_safe_version"):
            if hasattr(mod, name):
                monkeypatch.setattr(mod, name, hub)


def _column(ds, key) -> np.ndarray:
    return np.stack([ds[i][key].numpy() for i in range(len(ds))])


def test_lerobot_export_loads_offline_and_trains_act_one_step(demos, tmp_path):
    from lerobot.configs import FeatureType, NormalizationMode
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.sampler import EpisodeAwareSampler
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    root = export_lerobot(demos, tmp_path / "lift_ds", REPO, fps=20)
    with pytest.raises(FileExistsError, match="lift_ds: exists; refusing to overwrite"):
        export_lerobot(demos, root, REPO)
    assert not list(tmp_path.glob(".lift_ds.partial*"))

    ds = open_lerobot(root, REPO)
    n = sum(d.length for d in demos)
    assert (len(ds), ds.num_episodes, ds.fps) == (n, 2, 20)
    assert ds.meta.info.codebase_version == "v3.0"
    for key, src in ((STATE_KEY, "obs"), (ENV_STATE_KEY, "obs"), ("action", None)):
        want = np.concatenate([d.obs[key] if src else d.actions for d in demos]).astype(np.float32)
        assert np.array_equal(_column(ds, key), want), key
    assert np.array_equal(
        _column(ds, "episode_index"), np.repeat([0, 1], [d.length for d in demos])
    )
    assert ds[0]["task"] == "lift the cube"
    assert np.array_equal(_column(ds, "next.reward"), np.concatenate([d.rewards for d in demos]))

    # One LeRobot ACT training step on it, built from the dataset's own features and stats.
    features = dataset_to_policy_features(ds.meta.features)
    cfg = ACTConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        dim_model=64,
        n_heads=2,
        dim_feedforward=128,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        chunk_size=10,
        n_action_steps=10,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )
    cfg.normalization_mapping["ENV"] = NormalizationMode.MEAN_STD
    train_ds = open_lerobot(root, REPO, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
    sampler = EpisodeAwareSampler(
        train_ds.meta.episodes["dataset_from_index"],
        train_ds.meta.episodes["dataset_to_index"],
        shuffle=True,
        seed=0,
    )
    loader = torch.utils.data.DataLoader(train_ds, batch_size=8, sampler=sampler, num_workers=0)
    batch = next(iter(loader))
    assert batch["action"].shape == (8, 10, 7) and batch["action_is_pad"].shape == (8, 10)
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=train_ds.meta.stats)
    before = [p.detach().clone() for p in policy.parameters()]
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    policy.train()
    loss, _ = policy.forward(pre(batch))
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss)
    changed = sum(not torch.equal(a, b) for a, b in zip(before, policy.parameters(), strict=True))
    assert changed > 0


def test_lerobot_export_of_bc_dict_with_images(demos, tmp_path):
    """Aggregated stage data (BC dict, sparse episode ids as DART writes them) + images."""
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    data["episode_index"] = data["episode_index"] * 5 + 3
    rng = np.random.default_rng(0)
    data[IMG] = rng.integers(0, 256, (len(data["action"]), 8, 6, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="task_description is required"):
        export_lerobot(data, tmp_path / "no_task", REPO)
    root = export_lerobot(data, tmp_path / "bc_ds", REPO, task_description="lift the cube")
    ds = open_lerobot(root, REPO)
    assert (len(ds), ds.num_episodes) == (len(data["action"]), 2)
    assert ds.meta.features[IMG]["dtype"] == "image"
    assert np.array_equal(_column(ds, "action"), data["action"])
    assert np.array_equal(_column(ds, "episode_index"), data["episode_index"] // 5)
    assert np.array_equal(_column(ds, "frame_index"), data["frame_index"])
    img = ds[7][IMG]  # CHW float in [0, 1], lossless (PNG)
    assert np.array_equal(
        (img.numpy() * 255).round().astype(np.uint8), data[IMG][7].transpose(2, 0, 1)
    )


def test_libero_export_layout_and_replay(demos, env_args, tmp_path):
    from robosuite.utils.transform_utils import quat2axisangle

    t0 = demos[0].length
    img = np.random.default_rng(1).integers(0, 256, (t0, 5, 4, 3)).astype(np.float32)  # as stored
    imaged = dataclasses.replace(demos[0], obs={**demos[0].obs, IMG: img})
    path = export_libero([imaged, demos[1]], tmp_path / "lift_demo.hdf5", env_args)
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        export_libero(demos, path, env_args)
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == "lift the cube"
        assert "bddl_file_name" not in data.attrs  # unknown for robosuite tasks
        assert data.attrs["num_demos"] == 2 and data.attrs["total"] == sum(d.length for d in demos)
        for i, d in enumerate(demos):
            g, t = data[f"demo_{i}"], d.length
            shapes = {
                "actions": (t, 7),
                "states": d.states.shape,
                "robot_states": (t, 9),
                "rewards": (t,),
                "dones": (t,),
                "obs/ee_states": (t, 6),
                "obs/gripper_states": (t, 2),
                "obs/joint_states": (t, 7),
            }
            assert {k: g[k].shape for k in shapes} == shapes
            assert ("obs/agentview_rgb" in g) == (i == 0) and "obs/eye_in_hand_rgb" not in g
            if i == 0:  # LIBERO's raw OpenGL frames: bottom row first
                assert data.attrs["macros_image_convention"] == "opengl"
                rgb = g["obs/agentview_rgb"][()]
                assert rgb.dtype == np.uint8 and np.array_equal(rgb, img[:, ::-1])  # rows, not time
            s = d.obs[STATE_KEY].astype(np.float64)
            assert np.array_equal(g["states"][()], d.states)
            assert np.array_equal(g["robot_states"][()], np.c_[s[:, 7:9], s[:, :3], s[:, 3:7]])
            assert np.allclose(g["obs/ee_states"][:, 3:], [quat2axisangle(q) for q in s[:, 3:7]])
            assert np.array_equal(g["obs/joint_states"][()], d.states[:, 1:8])
            assert g["dones"][-1] == 1 and g["dones"].dtype == np.uint8
            assert np.array_equal(g.attrs["init_state"], d.states[0])

    # Replay from the LIBERO file: bitwise from our snapshot, and robomimic-style from states[0].
    env = make_env("lift")
    for d, back in zip(demos, read_demos(path), strict=True):
        exact = replay_demo(env, back)
        assert exact.success and exact.max_deviation == 0.0
        from_states = replay_demo(env, dataclasses.replace(back, init_snapshot=None))
        assert from_states.success and from_states.success_step == d.length
    env.close()


def test_cli_exports_run_dirs_and_stage_data(demos, env_args, tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    write_demos(run / "demos.hdf5", env_args, demos)
    np.savez(run / "checkpoints" / "1_dart.data.npz", **bc_arrays(demos, (STATE_KEY,)))
    suite = tmp_path / "suite"
    (suite / "tasks" / "lift").mkdir(parents=True)
    write_demos(suite / "tasks" / "lift" / "demos.hdf5", env_args, demos[:1])

    assert export_main([str(run), "--format", "libero", "--out", str(tmp_path / "a.hdf5")]) == 0
    assert export_main([str(suite), "--format", "libero", "--out", str(tmp_path / "s")]) == 0
    assert (tmp_path / "s" / libero_file_name("lift the cube")).is_file()
    npz = run / "checkpoints" / "1_dart.data.npz"
    assert export_main([str(npz), "--format", "lerobot", "--out", str(tmp_path / "st")]) == 0
    assert open_lerobot(tmp_path / "st", REPO)[0]["task"] == "lift the cube"  # from demos.hdf5
    capsys.readouterr()
    assert export_main([str(npz), "--format", "libero", "--out", str(tmp_path / "x.hdf5")]) == 2
    assert export_main([str(run), "--format", "libero", "--out", str(tmp_path / "a.hdf5")]) == 2
    assert export_main([str(tmp_path / "nope"), "--format", "lerobot", "--out", "o"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)
    assert "only --format lerobot" in err[0] and "refusing to overwrite" in err[1]
