"""Demo files we write are written whole or not at all; what a killed run left is rebuilt.

The run's scripted ``demos.hdf5`` (copied from the demo cache or generated), ``write_demos``
and the ``demo_images.hdf5`` cache: a temporary leftover, a truncated file and a file missing
a dataset are detected on the next run (a warning names the file) and rebuilt, never read.
"""

import dataclasses
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from crest_train.config import DemoConfig
from crest_train.datasets import prepare, robomimic_hdf5
from crest_train.datasets.demo_images import demo_images_cached, drop_dead_partials
from crest_train.datasets.generate import record_expert_demo
from crest_train.datasets.prepare import prepare_demos
from crest_train.datasets.robomimic_hdf5 import read_demos, write_demos
from crest_train.tasks import make_env, make_expert

DEMOS = DemoConfig(n_train=1, n_audit=1)


def _prepare(task_dir):
    return prepare_demos(DEMOS, "lift", lambda: make_env("lift"), task_dir, progress=False)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """A task dir after one run: its ``demos.hdf5`` (from the demo cache) and its bytes."""
    task_dir = tmp_path_factory.mktemp("task")
    _prepare(task_dir)
    path = task_dir / "demos.hdf5"
    return path, path.read_bytes()


def _no_generate(*args, **kwargs):
    raise AssertionError("a complete demo file was rebuilt")


def test_a_complete_file_is_reused(first, monkeypatch, tmp_path):
    path, good = first
    (tmp_path / "demos.hdf5").write_bytes(good)
    monkeypatch.setattr(prepare, "_generate_into", _no_generate)
    train, audit = _prepare(tmp_path)
    assert [d.name for d in train + audit] == ["demo_0", "demo_1"]


def _truncate(path, good):
    path.write_bytes(good[: len(good) // 2])


def _garbage(path, good):
    path.write_bytes(b"\0" * 64)


def _no_actions(path, good):
    path.write_bytes(good)
    with h5py.File(path, "a") as f:
        del f["data/demo_1/actions"]


def _no_env_args(path, good):
    path.write_bytes(good)
    with h5py.File(path, "a") as f:
        del f["data"].attrs["env_args"]


@pytest.mark.parametrize("damage", [_truncate, _garbage, _no_actions, _no_env_args])
def test_a_partial_file_is_rebuilt_with_a_warning(first, tmp_path, damage):
    _, good = first
    path = tmp_path / "demos.hdf5"
    damage(path, good)
    with pytest.warns(UserWarning, match=r"demos.hdf5: partial or corrupt demo file"):
        train, audit = _prepare(tmp_path)
    assert path.read_bytes() == good  # the same demos, copied from the cache again
    assert len(train) == len(audit) == 1


def test_temporary_leftovers_are_removed_not_read(first, tmp_path, monkeypatch):
    _, good = first
    for name in ("demos.hdf5.partial", "demos.hdf5.tmp"):
        (tmp_path / name).write_bytes(good[:100])  # a copy / a write killed halfway
    _prepare(tmp_path)
    assert (tmp_path / "demos.hdf5").read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5"]


def test_a_write_that_fails_leaves_no_file(first, tmp_path, monkeypatch):
    path, _ = first
    demos = read_demos(path)
    env_args = robomimic_hdf5.read_env_args(path)
    calls = []

    def dies_on_second(g, d):
        calls.append(d.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # a kill between two demos
        return real(g, d)

    real = robomimic_hdf5._write_demo
    monkeypatch.setattr(robomimic_hdf5, "_write_demo", dies_on_second)
    out = tmp_path / "demos.hdf5"
    with pytest.raises(KeyboardInterrupt):
        write_demos(out, env_args, demos)
    assert calls == ["demo_0", "demo_1"] and list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    write_demos(out, env_args, demos)
    assert [d.name for d in read_demos(out)] == ["demo_0", "demo_1"]


# ------------------------------------------------------------------------ demo_images.hdf5
SIZE = 32
CAMS = ("agentview",)
KEY = {"cameras": list(CAMS), "image_size": SIZE, "render": {}}
AGENT = "observation.images.agentview"


def cam_env():
    return make_env("lift", cameras=CAMS, camera_size=SIZE)


def _dead_pid() -> int:
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
    )
    return int(proc.stdout)


@pytest.mark.usefixtures("offscreen_gl")
def test_demo_images_cache_rebuilds_a_cut_file_and_drops_dead_partials(tmp_path):
    env = make_env("lift")
    demo = record_expert_demo(env, make_expert("lift"), 3, "demo_0")
    env.close()
    short = dataclasses.replace(
        demo,
        states=demo.states[:2],
        actions=demo.actions[:2],
        obs={k: v[:2] for k, v in demo.obs.items()},
        rewards=demo.rewards[:2],
        dones=demo.dones[:2],
    )
    path = tmp_path / "demo_images.hdf5"
    first = demo_images_cached([short], cam_env, path, KEY, progress=False)[0]
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])  # a copy cut short: does not open
    dead = tmp_path / f".demo_images.hdf5.partial-{_dead_pid()}"  # a killed writer's
    live = tmp_path / f".demo_images.hdf5.partial-{os.getppid()}"  # a live process's
    for leftover in (dead, live):
        leftover.write_bytes(b"half")
    again = demo_images_cached([short], cam_env, path, KEY, progress=False)[0]
    np.testing.assert_array_equal(again.obs[AGENT], first.obs[AGENT])
    with h5py.File(path) as f:
        assert f["images/0"][AGENT].shape == (2, SIZE, SIZE, 3)
    assert not dead.exists() and live.exists()
    assert drop_dead_partials(path) == []
