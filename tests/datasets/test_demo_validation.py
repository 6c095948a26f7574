"""Bad demo files are stopped at the door: one line naming file, demo, dataset and first bad index.

Every bad file is a real one corrupted with h5py: our scripted lift demos (generated once with
the package's generator), a robomimic file recorded the way robomimic records
(``foreign_files.record_robomimic_file``, replayed when read) and a file in LIBERO's own layout
(``foreign_files.record_libero_layout_file``). Each is checked in-process and, for the cases
the issue names, through the real CLI (exit code 2, one ``crest_train:`` line, no rows).
"""

import importlib.util
import re
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from crest_train.config import DemoConfig
from crest_train.datasets.generate import generate_demos
from crest_train.datasets.prepare import check_demo_arrays, prepare_demos, read_checked_demos
from crest_train.datasets.robomimic_hdf5 import write_demos
from crest_train.errors import InputError
from crest_train.tasks import make_env, make_expert
from tests.datasets.foreign_files import (
    LIBERO_TASK,
    record_libero_layout_file,
    record_robomimic_file,
)
from tests.runs import ENV, TINY_AUDIT, crest_command

STATE, ENV_STATE = "observation.state", "observation.environment_state"


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    """Three scripted lift demos in our robomimic file (demo_0, demo_1: train; demo_2: audit)."""
    env = make_env("lift")
    demos = generate_demos(lambda: make_env("lift"), make_expert("lift"), 3, 0, progress=False)
    path = write_demos(tmp_path_factory.mktemp("good") / "demos.hdf5", env.env_args(), demos)
    env.close()
    assert [d.length for d in demos] == [36, 36, 35]  # the indices below are inside them
    return path


def corrupt(src, dst, edit):
    """A copy of ``src`` at ``dst`` with ``edit(h5py.File)`` applied."""
    shutil.copyfile(src, dst)
    with h5py.File(dst, "a") as f:
        edit(f)
    return dst


def _set(key, index, value):
    def edit(f):
        f[key][index] = value

    return edit


def _delete(key):
    def edit(f):
        del f[key]

    return edit


def _replace(key, make):
    def edit(f):
        old = f[key][()]
        del f[key]
        f[key] = make(old)

    return edit


OURS = {
    "audit_action_nan": (
        _set("data/demo_2/actions", (17, 2), np.nan),
        r"data/demo_2/actions\[17, 2\] is nan$",
    ),
    "train_action_nan": (
        _set("data/demo_0/actions", (5, 0), np.nan),
        r"data/demo_0/actions\[5, 0\] is nan$",
    ),
    "train_obs_nan": (
        _set(f"data/demo_1/obs/{STATE}", (4, 1), np.nan),
        rf"data/demo_1/obs/{STATE}\[4, 1\] is nan$",
    ),
    "env_obs_neg_inf": (
        _set(f"data/demo_0/obs/{ENV_STATE}", (30, 9), -np.inf),
        rf"data/demo_0/obs/{ENV_STATE}\[30, 9\] is -inf$",
    ),
    "state_inf": (
        _set("data/demo_1/states", (3, 5), np.inf),
        r"data/demo_1/states\[3, 5\] is inf$",
    ),
    "snapshot_nan": (
        _set("data/demo_0/init_snapshot/flat", 2, np.nan),
        r"data/demo_0/init_snapshot/flat\[2\] is nan$",
    ),
    "no_obs_group": (
        _delete("data/demo_0/obs"),
        r"data/demo_0 has no 'obs' group \(a demo with an init_snapshot is not replayed",
    ),
    "no_env_state_obs": (
        _delete(f"data/demo_2/obs/{ENV_STATE}"),
        rf"data/demo_2/obs/{ENV_STATE} is missing$",
    ),
    "no_actions": (_delete("data/demo_1/actions"), r"data/demo_1 has no 'actions' dataset$"),
    "no_states": (_delete("data/demo_0/states"), r"data/demo_0 has no 'states' dataset$"),
    "wrong_action_dim": (
        _replace("data/demo_1/actions", lambda a: np.concatenate([a, a[:, :1]], axis=1)),
        r"data/demo_1/actions has shape \(36, 8\), the task's actions are \(7,\)$",
    ),
    "short_states": (
        _replace("data/demo_0/states", lambda s: s[:-1]),
        r"data/demo_0/states has 35 rows, its demo has 36 actions$",
    ),
    "complex_actions": (
        _replace("data/demo_0/actions", lambda a: a + 1j),
        r"data/demo_0/actions has dtype complex128, not real numbers$",
    ),
}


@pytest.mark.parametrize("case", sorted(OURS))
def test_bad_demo_file_is_named_in_one_line(demo_file, tmp_path, case):
    edit, message = OURS[case]
    bad = corrupt(demo_file, tmp_path / f"{case}.hdf5", edit)
    with pytest.raises(InputError) as err:
        read_checked_demos(bad, "lift", 7)
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{bad}: ")
    assert re.search(message, text), text


def test_the_good_file_passes_every_check(demo_file):
    assert len(read_checked_demos(demo_file, "lift", 7)) == 3
    check_demo_arrays(demo_file, None, 7)


def test_a_bad_user_file_stops_before_any_env_is_built(demo_file, tmp_path):
    bad = corrupt(demo_file, tmp_path / "nan.hdf5", OURS["audit_action_nan"][0])

    def no_env():
        raise AssertionError("an env was built for a file that fails its checks")

    d = DemoConfig(n_train=2, n_audit=1, path=str(bad))
    with pytest.raises(InputError, match=r"nan.hdf5: data/demo_2/actions\[17, 2\] is nan"):
        prepare_demos(d, "lift", no_env, tmp_path / "task", progress=False)


def test_a_robomimic_recorded_file_is_checked_before_its_replay(tmp_path):
    good = record_robomimic_file(tmp_path / "robomimic.hdf5", 2, seed=1, steps=12)
    check_demo_arrays(good, None, 7)  # recorded elsewhere, no obs of ours: replayed later
    bad = corrupt(good, tmp_path / "nan.hdf5", _set("data/demo_1/actions", (11, 6), np.nan))

    def no_env():
        raise AssertionError("the file was replayed")

    d = DemoConfig(n_train=1, n_audit=1, path=str(bad))
    with pytest.raises(InputError, match=r"nan.hdf5: data/demo_1/actions\[11, 6\] is nan$"):
        prepare_demos(d, "lift", no_env, tmp_path / "task", progress=False)
    bad = corrupt(
        good, tmp_path / "eef.hdf5", _set("data/demo_0/obs/robot0_eef_pos", (0, 0), np.inf)
    )
    with pytest.raises(
        InputError, match=r"eef.hdf5: data/demo_0/obs/robot0_eef_pos\[0, 0\] is inf"
    ):
        read_checked_demos(bad, "lift", 7)


LIBERO = {
    "action_nan": (_set("data/demo_1/actions", (4, 0), np.nan), r"actions\[4, 0\] is nan$"),
    "state_inf": (_set("data/demo_0/states", (7, 60), np.inf), r"states\[7, 60\] is inf$"),
    "obs_nan": (
        _set("data/demo_0/obs/joint_states", (2, 3), np.nan),
        r"data/demo_0/obs/joint_states\[2, 3\] is nan$",
    ),
    "no_actions": (_delete("data/demo_1/actions"), r"data/demo_1 has no 'actions' dataset$"),
    "init_state_nan": (
        lambda f: f["data/demo_1"].attrs.__setitem__("init_state", np.full(79, np.nan)),
        r"data/demo_1.attrs\['init_state'\]\[0\] is nan$",
    ),
}


@pytest.fixture(scope="module")
def libero_file(tmp_path_factory):
    pytest.importorskip("libero", reason="LIBERO is not installed (uv sync --extra libero)")
    return record_libero_layout_file(tmp_path_factory.mktemp("libero") / "libero.hdf5")


@pytest.mark.parametrize("case", sorted(LIBERO))
def test_bad_libero_file_is_named_before_its_replay(libero_file, tmp_path, case):
    check_demo_arrays(libero_file, None, 7)  # LIBERO's layout as it is: passes
    edit, message = LIBERO[case]
    bad = corrupt(libero_file, tmp_path / f"{case}.hdf5", edit)
    with pytest.raises(InputError, match=message):
        read_checked_demos(bad, LIBERO_TASK, 7, env=None)  # no env: nothing can be replayed


def test_libero_states_may_be_absent_with_an_init_state(libero_file, tmp_path):
    ok = corrupt(libero_file, tmp_path / "ok.hdf5", _delete("data/demo_0/states"))
    check_demo_arrays(ok, None, 7)

    def no_start(f):
        del f["data/demo_0/states"]
        del f["data/demo_0"].attrs["init_state"]

    bad = corrupt(libero_file, tmp_path / "bad.hdf5", no_start)
    with pytest.raises(InputError, match=r"data/demo_0 has no 'states' dataset$"):
        check_demo_arrays(bad, None, 7)


# ---------------------------------------------------------------------------------- the CLI
CLI = {  # case (its file: OURS[case], or LIBERO[case less 'libero_']) -> extra overrides
    "audit_action_nan": (),
    "train_action_nan": (),
    "train_obs_nan": (),
    "state_inf": (),
    "no_obs_group": (),
    "no_actions": (),
    "wrong_action_dim": (),
    "libero_action_nan": (f"task={LIBERO_TASK}", "demos.n_train=1"),
    "bc_loss_nan": ("policy.lr=1e30", "policy.bc_steps=50"),  # the good file; BC diverges
}
BC_LOSS = r": 0_base BC \(crest_mlp\): step \d+ of 50: non-finite training loss \((nan|inf)\)"


def _source(case: str) -> tuple:
    """(the corruption, the message's pattern) of a CLI case."""
    if case == "bc_loss_nan":
        return None, BC_LOSS
    return LIBERO[case.removeprefix("libero_")] if case.startswith("libero_") else OURS[case]


@pytest.fixture(scope="module")
def cli_runs(demo_file, tmp_path_factory):
    """Every CLI case's (its file, run dir, exit code, stderr), the runs started together."""
    root = tmp_path_factory.mktemp("cli")
    libero_file = None
    started = {}
    for case, extra in CLI.items():
        edit = _source(case)[0]
        if case.startswith("libero_"):
            if importlib.util.find_spec("libero") is None:
                continue
            libero_file = libero_file or record_libero_layout_file(root / "libero.hdf5")
            path = corrupt(libero_file, root / f"{case}.hdf5", edit)
        else:
            path = corrupt(demo_file, root / f"{case}.hdf5", edit or (lambda f: None))
        run_dir = root / f"run_{case}"
        overrides = [
            *TINY_AUDIT,
            "task=lift",
            "demos.n_train=2",
            "demos.n_audit=1",
            "policy.bc_steps=5",
            f"demos.path={path}",
            f"hydra.run.dir={run_dir}",
            *extra,
        ]
        with open(root / f"{case}.stderr", "w") as err:  # a file: no pipe fills while waiting
            proc = subprocess.Popen(
                crest_command(*overrides), stdout=subprocess.DEVNULL, stderr=err, env=ENV
            )
        started[case] = (path, run_dir, proc)
    out = {}
    try:
        for case, (path, run_dir, proc) in started.items():
            proc.wait(timeout=900)
            stderr = (root / f"{case}.stderr").read_text()
            out[case] = (path, run_dir, proc.returncode, stderr)
    finally:
        for _, _, proc in started.values():
            if proc.poll() is None:
                proc.kill()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CLI))
def test_cli_stops_with_one_line_and_writes_no_rows(cli_runs, case):
    if case not in cli_runs:
        pytest.skip("LIBERO is not installed")
    path, run_dir, rc, stderr = cli_runs[case]
    assert rc == 2, stderr[-3000:]
    lines = [line for line in stderr.splitlines() if line.startswith("crest_train: ")]
    assert len(lines) == 1 and stderr.strip().splitlines()[-1] == lines[0], stderr[-3000:]
    assert "Traceback" not in stderr
    if case != "bc_loss_nan":
        assert lines[0].startswith(f"crest_train: {path}: ")
    assert re.search(_source(case)[1], lines[0]), lines[0]
    assert not (run_dir / "rows.jsonl").exists()
    assert not (run_dir / "checkpoints" / "0_base").exists()
