"""Demo generation -> robomimic HDF5 -> read -> open-loop replay, on the real simulator."""

import json

import h5py
import numpy as np
import pytest

from crest_train.datasets.generate import bc_arrays, generate_demos
from crest_train.datasets.robomimic_hdf5 import (
    demo_names,
    read_demo,
    read_demos,
    read_env_args,
    write_demos,
)
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.states.replay import replay_demo
from crest_train.tasks import env_from_env_args, make_env, make_expert


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    demos = generate_demos(lambda: make_env("lift"), make_expert("lift"), 3, seed=7, progress=False)
    env = make_env("lift")
    path = write_demos(tmp_path_factory.mktemp("demos") / "demos.hdf5", env.env_args(), demos)
    env.close()
    return path, demos


def test_layout_is_robomimic(demo_file):
    path, demos = demo_file
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        assert data.attrs["total"] == sum(d.length for d in demos)
        g = data["demo_0"]
        for key in ("states", "actions", "rewards", "dones", f"obs/{STATE_KEY}"):
            assert key in g
        assert g.attrs["num_samples"] == g["actions"].shape[0]
        assert "<mujoco" in g.attrs["model_file"]
    assert demo_names(path) == ["demo_0", "demo_1", "demo_2"]


def test_round_trip_is_exact(demo_file):
    path, demos = demo_file
    for d, r in zip(demos, read_demos(path), strict=True):
        assert np.array_equal(d.states, r.states) and np.array_equal(d.actions, r.actions)
        assert np.array_equal(d.obs[ENV_STATE_KEY], r.obs[ENV_STATE_KEY])
        assert d.model_file == r.model_file
        assert np.array_equal(d.init_snapshot.mujoco, r.init_snapshot.mujoco)


def test_generation_is_deterministic(demo_file):
    _, demos = demo_file
    again = generate_demos(lambda: make_env("lift"), make_expert("lift"), 1, seed=7, progress=False)
    assert np.array_equal(again[0].states, demos[0].states)
    assert np.array_equal(again[0].actions, demos[0].actions)


def test_replay_of_own_file_is_bitwise_and_succeeds(demo_file):
    path, _ = demo_file
    env = env_from_env_args(read_env_args(path))
    report = replay_demo(env, read_demo(path, "demo_1"))
    assert report.success
    assert report.max_deviation == 0.0


def test_foreign_file_replays_from_states(demo_file, tmp_path):
    """A file without our snapshot (as recorded by someone else) replays from states[0]."""
    path, demos = demo_file
    foreign = tmp_path / "foreign.hdf5"
    with h5py.File(path, "r") as src, h5py.File(foreign, "w") as dst:
        src.copy("data", dst)
        for name in dst["data"]:
            del dst[f"data/{name}/init_snapshot"]
    d = read_demo(foreign, "demo_0")
    assert d.init_snapshot is None
    env = env_from_env_args(read_env_args(foreign))
    report = replay_demo(env, d)
    assert report.deviation.shape == (d.length,)
    assert report.deviation[0] == 0.0  # the first state is set exactly
    assert np.isfinite(report.max_deviation)
    print(f"foreign replay: max deviation {report.max_deviation:.2e}, success {report.success}")


def test_bc_arrays_shapes(demo_file):
    _, demos = demo_file
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    n = sum(d.length for d in demos)
    assert data["action"].shape == (n, 7) and data[STATE_KEY].shape[0] == n
    assert data["episode_index"].max() == 2


def test_bad_files_give_clear_errors(tmp_path, demo_file):
    path, demos = demo_file
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_demos(path, {}, demos)
    empty = tmp_path / "empty.hdf5"
    h5py.File(empty, "w").close()
    with pytest.raises(ValueError, match="empty.hdf5: not a robomimic demo file"):
        read_env_args(empty)
    with pytest.raises(KeyError, match="no demo 'demo_9'"):
        read_demo(path, "demo_9")


@pytest.mark.parametrize("task", ["stack", "pick_place_can", "door"])
def test_every_task_demo_replays_to_success_from_file(task, tmp_path):
    demos = generate_demos(lambda: make_env(task), make_expert(task), 1, seed=3, progress=False)
    env = make_env(task)
    path = write_demos(tmp_path / f"{task}.hdf5", env.env_args(), demos)
    fresh = env_from_env_args(read_env_args(path))
    report = replay_demo(fresh, read_demo(path, "demo_0"))
    assert report.success and report.success_step == demos[0].length
    assert report.max_deviation == 0.0


def test_seeded_demo_variation_differs_from_default_and_is_reproducible():
    def varied(s):
        return make_expert("lift", rng=np.random.default_rng(s))

    kw = dict(progress=False, expert_for_seed=varied)
    a = generate_demos(lambda: make_env("lift"), make_expert("lift"), 1, seed=5, **kw)
    b = generate_demos(lambda: make_env("lift"), make_expert("lift"), 1, seed=5, **kw)
    plain = generate_demos(lambda: make_env("lift"), make_expert("lift"), 1, seed=5, progress=False)
    assert np.array_equal(a[0].actions, b[0].actions)
    assert not np.array_equal(a[0].actions[:5], plain[0].actions[:5])
