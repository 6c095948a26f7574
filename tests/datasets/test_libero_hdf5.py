"""LIBERO-format demo files read back into the audit: write (``export_libero``) -> read
(``read_libero_demos``, replayed from ``init_state`` or our exact snapshot) -> the same demos."""

import h5py
import numpy as np
import pytest

from crest_train.datasets.prepare import read_checked_demos
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.errors import InputError

pytest.importorskip("libero", reason="LIBERO is not installed (uv sync --extra libero)")

TASK = "libero_object/0"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from crest_train.datasets.export_libero import export_libero
    from crest_train.datasets.generate import generate_demos
    from crest_train.tasks import make_env, make_expert

    demos = generate_demos(lambda: make_env(TASK), make_expert(TASK), 2, 0, progress=False)
    env = make_env(TASK)
    out = tmp_path_factory.mktemp("libero")
    args = env.env_args()
    files = {
        "init_state": export_libero(demos, out / "plain.hdf5", args, with_snapshots=False),
        "snapshot": export_libero(demos, out / "exact.hdf5", args),
    }
    yield env, demos, files
    env.close()


def test_file_is_libero_layout_and_names_its_task(recorded):
    from crest_train.datasets.libero_hdf5 import is_libero_file, libero_file_task

    env, demos, files = recorded
    with h5py.File(files["init_state"], "r") as f:
        assert f["data"].attrs["bddl_file_name"] == env.bddl_file
        assert "init_snapshot" not in f["data/demo_0"]
        assert np.array_equal(f["data/demo_0"].attrs["init_state"], demos[0].states[0])
    assert is_libero_file(files["init_state"]) and libero_file_task(files["snapshot"]) == TASK


def test_round_trip_from_init_state_keeps_actions_and_succeeds(recorded):
    env, demos, files = recorded
    back = read_checked_demos(files["init_state"], TASK, 7, env)
    assert [d.name for d in back] == ["demo_0", "demo_1"]
    for ours, read in zip(demos, back, strict=True):
        assert np.array_equal(read.actions, ours.actions)
        assert read.attrs["replay_success"], read.name  # LIBERO-style start, not bitwise
        assert np.array_equal(read.states[0], ours.states[0])
        assert read.obs[STATE_KEY].shape == ours.obs[STATE_KEY].shape
        assert read.obs[ENV_STATE_KEY].dtype == np.float32
        assert read.init_snapshot is not None and read.init_snapshot.task == TASK


def test_round_trip_from_snapshot_is_bitwise(recorded):
    env, demos, files = recorded
    back = read_checked_demos(files["snapshot"], TASK, 7, env)
    for ours, read in zip(demos, back, strict=True):
        assert np.array_equal(read.actions, ours.actions)
        assert np.array_equal(read.states, ours.states)
        for key in (STATE_KEY, ENV_STATE_KEY):
            assert np.array_equal(read.obs[key], ours.obs[key])
        assert read.attrs["replay_success_step"] == ours.length  # ours end at first success


def test_other_task_is_refused(recorded):
    env, _, files = recorded
    with pytest.raises(InputError, match="demos of task 'libero_object/0', but task.name is"):
        read_checked_demos(files["init_state"], "libero_object/1", 7, env)


def test_libero_own_dataset_reader_reads_our_file(recorded, capsys):
    """LIBERO's ``dataset_utils.get_dataset_info`` (its robomimic-style stats reader) parses
    the file: demo keys, actions, ``problem_info`` language, ``env_args``."""
    from libero.libero.utils.dataset_utils import get_dataset_info

    env, demos, files = recorded
    get_dataset_info(str(files["init_state"]), verbose=False)
    out = capsys.readouterr().out
    assert f"total trajectories: {len(demos)}" in out
    assert f"total transitions: {sum(d.length for d in demos)}" in out
    assert f"language instruction: {env.language}" in out
