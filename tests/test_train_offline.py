"""Offline training from an exported LeRobotDataset: no simulator imported, checkpoint round trip.

Two short lift demos with 32 px agentview / wrist images are exported to a LeRobotDataset; the
``python -m crest_train.train_offline`` CLI trains an image ``crest_mlp`` for 3 steps on CPU in a
subprocess that never imports robosuite or MuJoCo; the checkpoint is loaded and rolled out in a
lift env with the same cameras through the audit's ``run_batch``.

A dataset LeRobot's own recorder path writes (``LeRobotDataset.create(use_videos=True)``, MP4
frames, several episodes per file) is read back frame by frame and trained from in process.

The exported-demo tests are skipped when no offscreen GL context can be made (set MUJOCO_GL=egl
with a GPU, or install libosmesa6 for MUJOCO_GL=osmesa); the video tests need none.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from crest_train.audit.rollout import Job, run_batch, stack_obs
from crest_train.datasets.demo_images import with_images
from crest_train.datasets.export_lerobot import export_lerobot
from crest_train.datasets.generate import generate_demos
from crest_train.envs.base import STATE_KEY
from crest_train.policies import load_policy
from crest_train.policies.render_record import read_render_record, write_render_record
from crest_train.tasks import make_env, make_expert
from crest_train.train_offline import main, read_lerobot_bc

SIZE = 32
CAMS = ("agentview", "wrist")
AGENT, WRIST = "observation.images.agentview", "observation.images.wrist"
INPUTS = f"{STATE_KEY},{AGENT},{WRIST}"
RENDER = {"reflections": False}
FRAMES = 8
OVERRIDES = {"hidden_dims": [32], "image_channels": [8, 8], "image_strides": [2, 1]}


def cam_env():
    return make_env("lift", cameras=CAMS, camera_size=SIZE)


def _short(demo, n: int):
    return dataclasses.replace(
        demo,
        states=demo.states[:n],
        actions=demo.actions[:n],
        obs={k: v[:n] for k, v in demo.obs.items()},
        rewards=demo.rewards[:n],
        dones=demo.dones[:n],
    )


@pytest.fixture(scope="module")
def demos(offscreen_gl):
    recorded = generate_demos(lambda: make_env("lift"), make_expert("lift"), 2, 0, progress=False)
    return with_images([_short(d, FRAMES) for d in recorded], cam_env, progress=False)


@pytest.fixture(scope="module")
def dataset(demos, tmp_path_factory):
    root = tmp_path_factory.mktemp("offline") / "lerobot"
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    written = export_lerobot(demos, root, task_description="lift the cube")
    write_render_record(written / "meta", list(CAMS), SIZE, RENDER)  # as the export copies it
    return written


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    env.setdefault("HF_LEROBOT_HOME", tempfile.mkdtemp(prefix="crest_train_lerobot_home_"))
    return env


@pytest.fixture(scope="module")
def trained(dataset):
    """The CLI in a subprocess under ``-X importtime``: (checkpoint dir, modules imported)."""
    out = dataset.parent / "ckpt"
    argv = [
        sys.executable,
        "-X",
        "importtime",
        "-m",
        "crest_train.train_offline",
        "--dataset",
        str(dataset),
        "--policy",
        "crest_mlp",
        "--overrides",
        json.dumps(OVERRIDES),
        "--steps",
        "3",
        "--batch-size",
        "4",
        "--device",
        "cpu",
        "--out",
        str(out),
        "--seed",
        "1",
        "--inputs",
        INPUTS,
        "--no-progress",
    ]
    proc = subprocess.run(argv, capture_output=True, text=True, env=_env(), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    imported = {
        line.split("|")[-1].strip()
        for line in proc.stderr.splitlines()
        if line.startswith("import time:") and line.count("|") == 2
    }
    return out, imported, proc.stdout


def test_reads_the_exported_images_exactly(dataset, demos):
    data = read_lerobot_bc(dataset)
    assert data[AGENT].dtype == np.uint8 and data[AGENT].shape == (2 * FRAMES, SIZE, SIZE, 3)
    for key in (AGENT, WRIST, STATE_KEY):
        np.testing.assert_array_equal(data[key], np.concatenate([d.obs[key] for d in demos]))
    np.testing.assert_array_equal(data["episode_index"], np.repeat([0, 1], FRAMES))
    np.testing.assert_array_equal(data["frame_index"], np.tile(np.arange(FRAMES), 2))
    np.testing.assert_array_equal(
        data["action"], np.concatenate([d.actions for d in demos]).astype(np.float32)
    )


def test_cli_imports_no_simulator_and_records_the_run(trained, dataset):
    out, imported, stdout = trained
    assert {"crest_train.policies.bc", "torch", "lerobot"} <= imported  # the log is read
    sims = sorted(m for m in imported if m.split(".")[0] in ("robosuite", "mujoco"))
    assert not sims, sims
    record = json.loads((out / "train_offline.json").read_text())
    assert record["steps"] == 3 and record["batch_size"] == 4 and record["device"] == "cpu"
    assert record["dataset"] == str(dataset.resolve()) and record["seed"] == 1
    assert record["inputs"] == INPUTS.split(",") and record["frames"] == 2 * FRAMES
    assert record["episodes"] == 2 and np.isfinite(record["final_loss"])
    assert record["time_s"] >= record["train_time_s"] > 0
    assert "3 steps on cpu" in stdout
    assert read_render_record(out)["render"] == RENDER  # the dataset's render record, carried


def test_checkpoint_loads_and_rolls_out_with_the_same_cameras(trained):
    out = trained[0]
    policy = load_policy(str(out))
    record = json.loads((out / "train_offline.json").read_text())
    assert policy.policy_id == record["policy_id"]  # the weights and stats round-trip exactly
    features = policy.config.input_features
    assert list(features) == INPUTS.split(",")
    assert tuple(features[AGENT].shape) == (3, SIZE, SIZE)
    env = cam_env()
    obs = env.reset(seed=3)
    job = Job({"state_id": "offline"}, env.snapshot(), "none", 0.0, 0, horizon=5)
    (outcome,) = run_batch([env], policy, [job])
    assert outcome["status"] == "ok" and outcome["steps"] == 5, outcome
    # the policy reads the images: blanking them changes its action
    policy.reset(1)
    action = policy.act(stack_obs([obs]))[0]
    policy.reset(1)
    blank = {**obs, AGENT: np.zeros_like(obs[AGENT]), WRIST: np.zeros_like(obs[WRIST])}
    assert action.shape == (7,) and np.all(np.abs(action) <= 1)
    assert not np.array_equal(policy.act(stack_obs([blank]))[0], action)
    env.close()


def test_bad_input_is_one_line_naming_the_option(dataset, tmp_path, capsys):
    base = ["--dataset", str(dataset), "--steps", "1", "--out", str(tmp_path / "c")]
    assert main([*base, "--overrides", "{not json"]) == 2
    assert main([*base, "--overrides", '{"no_such_field": 1}']) == 2
    assert main([*base, "--inputs", "observation.images.frontview"]) == 2
    assert main(["--dataset", str(tmp_path), "--steps", "1", "--out", str(tmp_path / "c")]) == 2
    (tmp_path / "taken").mkdir()
    assert main(["--dataset", str(dataset), "--steps", "1", "--out", str(tmp_path / "taken")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 5 and all(line.startswith("error: ") for line in err), err
    assert "--overrides: not JSON" in err[0] and "--overrides: crest_mlp rejected" in err[1]
    assert "--inputs: the dataset has no observation.images.frontview" in err[2]
    assert "no LeRobot dataset" in err[3] and "--out" in err[4] and "refusing" in err[4]
    assert not (tmp_path / "c").exists()


def test_a_malformed_render_record_stops_before_training(dataset, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    (copy / "meta" / "render.json").write_text('{"cameras": ["agentview"]}')  # no "render"
    argv = ["--dataset", str(copy), "--inputs", INPUTS, "--steps", "1", "--out"]
    assert main([*argv, str(tmp_path / "c")]) == 2
    (err,) = capsys.readouterr().err.splitlines()
    assert err.startswith("error: ") and "meta/render.json: render:" in err, err
    assert not (tmp_path / "c").exists() and not list(tmp_path.glob(".c.partial-*"))


# ---------------------------------------------------------------------------------------------
# a dataset written by LeRobot itself, frames as MP4 videos

FRONT = "observation.images.front"
VIDEO_EPISODES = (12, 15, 9)  # frames per episode, 36 in all
VIDEO_FPS = 20


def _video_frame(n: int) -> np.ndarray:
    """Frame ``n`` < 36 (uint8 (32, 32, 3)): red / green flat per frame, blue a left-right ramp."""
    image = np.empty((SIZE, SIZE, 3), dtype=np.uint8)
    image[..., 0], image[..., 1] = 7 * n, (53 * n) % 256
    image[..., 2] = 8 * np.arange(SIZE)[None, :]
    return image


def _video_row(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(state float32 (3,), action float32 (7,)) of frame ``n``, distinct per frame."""
    state = np.array([n, n / 10, -n], dtype=np.float32)
    return state, (np.linspace(-1, 1, 7) * n / 40).astype(np.float32)


def _write_video_dataset(root, video_files_size_in_mb=None):
    """A LeRobotDataset v3 written by LeRobot's writer with its default MP4 (AV1) encoding."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hwc = ["height", "width", "channels"]
    features = {
        STATE_KEY: {"dtype": "float32", "shape": (3,), "names": None},
        FRONT: {"dtype": "video", "shape": (SIZE, SIZE, 3), "names": hwc},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    ds = LeRobotDataset.create(  # its default encoder (libsvtav1); pyav: torchcodec can't load
        repo_id="test/video",
        root=root,
        fps=VIDEO_FPS,
        features=features,
        use_videos=True,
        video_backend="pyav",
        video_files_size_in_mb=video_files_size_in_mb,
    )
    n = 0
    for length in VIDEO_EPISODES:
        for _ in range(length):
            state, action = _video_row(n)
            ds.add_frame({STATE_KEY: state, FRONT: _video_frame(n), "action": action, "task": "t"})
            n += 1
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def video_datasets(tmp_path_factory):
    """{MP4 files of the dataset: its root}: LeRobot's default layout, and a file per episode."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    base = tmp_path_factory.mktemp("video")
    return {
        1: _write_video_dataset(base / "shared"),
        len(VIDEO_EPISODES): _write_video_dataset(base / "split", video_files_size_in_mb=1e-6),
    }


@pytest.fixture(scope="module")
def video_dataset(video_datasets):
    return video_datasets[1]


@pytest.mark.parametrize("n_files", [1, len(VIDEO_EPISODES)])
def test_reads_lerobot_video_frames_at_their_rows(video_datasets, n_files):
    root = video_datasets[n_files]
    assert len(list((root / "videos" / FRONT).glob("chunk-*/file-*.mp4"))) == n_files
    assert not list(root.rglob("*.png"))  # the frames live only in the MP4s
    data = read_lerobot_bc(root)
    total = sum(VIDEO_EPISODES)
    assert list(data) == [STATE_KEY, FRONT, "action", "episode_index", "frame_index"]
    assert data[FRONT].dtype == np.uint8 and data[FRONT].shape == (total, SIZE, SIZE, 3)
    episodes = np.repeat(np.arange(len(VIDEO_EPISODES)), VIDEO_EPISODES)
    np.testing.assert_array_equal(data["episode_index"], episodes)
    frames = np.concatenate([np.arange(length) for length in VIDEO_EPISODES])
    np.testing.assert_array_equal(data["frame_index"], frames)
    states, actions = zip(*(_video_row(n) for n in range(total)), strict=True)
    np.testing.assert_array_equal(data[STATE_KEY], np.stack(states))
    np.testing.assert_array_equal(data["action"], np.stack(actions))
    written = np.stack([_video_frame(n) for n in range(total)]).astype(np.int16)
    error = np.abs(data[FRONT].astype(np.int16) - written)
    print(f"video pixel error: max {error.max()}, mean {error.mean():.3f}")  # AV1: 9, 2.1
    assert error.mean() < 6 and error.max() < 48, (error.mean(), error.max())
    # each row's frame is nearest to the frame written at that row: no off-by-one, no shift
    distance = np.abs(data[FRONT][:, None].astype(np.int16) - written[None]).mean(axis=(2, 3, 4))
    np.testing.assert_array_equal(distance.argmin(axis=1), np.arange(total))


def test_trains_from_a_lerobot_video_dataset(video_dataset, tmp_path, capsys):
    out = tmp_path / "ckpt"
    argv = ["--dataset", str(video_dataset), "--overrides", json.dumps(OVERRIDES), "--steps", "2"]
    status = main([*argv, "--batch-size", "4", "--out", str(out), "--no-progress"])
    assert status == 0, capsys.readouterr().err
    record = json.loads((out / "train_offline.json").read_text())
    assert record["inputs"] == [STATE_KEY, FRONT] and record["steps"] == 2
    assert record["frames"] == sum(VIDEO_EPISODES) and record["episodes"] == len(VIDEO_EPISODES)
    assert (out / "model.safetensors").is_file() and np.isfinite(record["final_loss"])
    assert not (out / "render.json").exists()  # LeRobot writes no render record
    assert tuple(load_policy(str(out)).config.input_features[FRONT].shape) == (3, SIZE, SIZE)


def test_a_video_row_without_a_frame_is_one_line_naming_file_key_and_row(
    video_dataset, tmp_path, capsys
):
    import pyarrow.parquet as pq

    copy = tmp_path / "copy"
    shutil.copytree(video_dataset, copy)
    (episodes,) = (copy / "meta" / "episodes").glob("*/*.parquet")
    table = pq.read_table(episodes)
    column = f"videos/{FRONT}/from_timestamp"
    starts = table[column].to_pylist()
    starts[1] += 0.5 / VIDEO_FPS  # episode 1 is now half a frame off every frame of the file
    table = table.set_column(table.schema.get_field_index(column), column, [starts])
    pq.write_table(table, episodes)
    argv = ["--dataset", str(copy), "--steps", "1", "--out", str(tmp_path / "c")]
    assert main(argv) == 2
    (err,) = capsys.readouterr().err.splitlines()
    first = VIDEO_EPISODES[0]  # the index of episode 1's first row
    assert err.startswith("error: ") and "file-000.mp4" in err and repr(FRONT) in err, err
    assert f"row index {first} (episode 1," in err and "tolerance_s=0.0001" in err, err
    (copy / "videos" / FRONT / "chunk-000" / "file-000.mp4").unlink()
    assert main(argv) == 2
    (err,) = capsys.readouterr().err.splitlines()
    assert "file-000.mp4: no such video file" in err and repr(FRONT) in err, err
    assert not (tmp_path / "c").exists()
