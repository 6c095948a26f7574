"""Bad inputs stop a run with one line naming the file or field; nothing is half written."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from crest_train.datasets.generate import generate_demos
from crest_train.datasets.prepare import read_checked_demos
from crest_train.datasets.robomimic_hdf5 import write_demos
from crest_train.errors import InputError
from crest_train.tasks import make_env, make_expert


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    env = make_env("lift")
    demos = generate_demos(lambda: make_env("lift"), make_expert("lift"), 1, 0, progress=False)
    path = write_demos(tmp_path_factory.mktemp("d") / "demos.hdf5", env.env_args(), demos)
    env.close()
    return path


def _copy_with(src, dst, edit):
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        edit(f)
    return dst


def test_good_file_reads(demo_file):
    assert len(read_checked_demos(demo_file, "lift", 7)) == 1


def test_not_hdf5_names_the_file(tmp_path):
    bad = tmp_path / "corrupt.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    with pytest.raises(InputError, match=r"corrupt.hdf5: .*(signature|Unable)"):
        read_checked_demos(bad, "lift", 7)


def test_unknown_env_name(demo_file, tmp_path):
    def edit(f):
        f["data"].attrs["env_args"] = '{"env_name": "Juggle", "type": 1, "env_kwargs": {}}'

    path = _copy_with(demo_file, tmp_path / "juggle.hdf5", edit)
    with pytest.raises(InputError, match=r"juggle.hdf5: unsupported robosuite env_name 'Juggle'"):
        read_checked_demos(path, "lift", 7)


def test_action_dimension_mismatch_and_empty_demo(demo_file, tmp_path):
    def wide(f):
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = np.zeros((5, 8))

    def empty(f):
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = np.zeros((0, 7))

    path = _copy_with(demo_file, tmp_path / "wide.hdf5", wide)
    with pytest.raises(InputError, match=r"wide.hdf5: data/demo_0/actions has shape \(5, 8\)"):
        read_checked_demos(path, "lift", 7)
    path = _copy_with(demo_file, tmp_path / "empty.hdf5", empty)
    with pytest.raises(InputError, match=r"empty.hdf5: data/demo_0 is empty"):
        read_checked_demos(path, "lift", 7)


def test_cli_prints_one_line_and_writes_no_rows(tmp_path):
    bad = tmp_path / "corrupt.hdf5"
    bad.write_bytes(b"garbage")
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "crest_train",
        "+experiment=audit",
        f"demos.path={bad}",
        "wandb.mode=disabled",
        f"hydra.run.dir={run_dir}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("crest_train: ") and "corrupt.hdf5" in last
    assert "Traceback" not in proc.stderr
    assert not (run_dir / "rows.jsonl").exists()
    assert bad.read_bytes() == b"garbage"  # the user's file is untouched
