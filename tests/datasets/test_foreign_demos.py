"""Demo files recorded elsewhere (robosuite's and robomimic's formats) replay as stock robosuite.

The files are recorded here (``foreign_files``): Lift with a non-default OSC_POSE config, table
friction and cube placement, through robosuite's own ``DataCollectionWrapper`` and in
robomimic's ``env_args`` layout. Our replay (the file's env, ``start_demo``'s stock start, our
fast stepping) is compared with robosuite's playback script on a raw env built from the file.
"""

import functools
import json
import pickle

import h5py
import numpy as np
import pytest

from crest_train.config import DemoConfig
from crest_train.datasets.prepare import (
    REPLAY_REPORT,
    check_file_env,
    file_env_args,
    make_file_env,
    prepare_demos,
)
from crest_train.datasets.replay import main as replay_main
from crest_train.datasets.robomimic_hdf5 import read_demos
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.errors import InputError
from crest_train.states.replay import start_demo
from tests.datasets import foreign_files as ff


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("foreign")
    (root / "robosuite").mkdir()
    return {
        "robosuite": ff.record_robosuite_file(root / "robosuite", 3, seed=0),
        "robomimic": ff.record_robomimic_file(root / "robomimic.hdf5", 3, seed=1),
    }


def _copy_with(src, dst, edit):
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        edit(f)
    return dst


def _our_replay(env, demo) -> tuple[np.ndarray, bool]:
    """(the state before each action, success after any action) through ``start_demo``."""
    start_demo(env, demo)
    states, success = [], False
    for action in demo.actions:
        states.append(env.flat_state())
        env.step(action)
        success = success or env.success()
    return np.array(states), success


@pytest.mark.parametrize("fmt", ["robosuite", "robomimic"])
def test_replay_is_stock_robosuite_playback(files, fmt):
    path = files[fmt]
    env = make_file_env(path)
    raw = ff.raw_env(ff.file_config(path))
    lines = []
    for demo in read_demos(path):
        ours, ok = _our_replay(env, demo)
        stock_dev, stock_ok, stock = ff.stock_playback(path, demo.name, raw)
        dev = float(np.max(np.abs(ours - demo.states)))
        lines.append(f"{fmt} {demo.name}: ours {dev:.3e} stock {stock_dev:.3e} success {ok}")
        assert dev <= stock_dev + 1e-9 and ok == stock_ok and ok
        np.testing.assert_array_equal(ours, stock)  # bitwise the stock playback
    raw.close()
    env.close()
    print("\n" + "\n".join(lines))


def test_the_env_is_the_files(files):
    for path in files.values():
        env = pickle.loads(pickle.dumps(functools.partial(make_file_env, path, horizon=40)))()
        controller = env.robot.controller
        assert env.horizon == 40
        np.testing.assert_allclose(controller.kp, 120.0)
        np.testing.assert_allclose(controller.output_max, ff.CONTROLLER["output_max"])
        assert env.env_args()["env_kwargs"]["table_friction"] == ff.CONFIG["table_friction"]
        env.close()
    args = file_env_args(files["robosuite"])
    assert args["env_name"] == "Lift" and args["env_kwargs"]["controller_configs"]["kp"] == 120


def test_prepare_excludes_a_demo_whose_replay_fails(files, tmp_path):
    def corrupt(f):  # demo_2 never closes the gripper: its replay cannot lift the cube
        actions = f["data/demo_2/actions"][()]
        actions[:, 6] = -1.0
        f["data/demo_2/actions"][...] = actions

    path = _copy_with(files["robosuite"], tmp_path / "corrupt.hdf5", corrupt)
    summary: dict = {}
    d = DemoConfig(n_train=1, n_audit=1, path=str(path))
    train, audit = prepare_demos(
        d, "lift", functools.partial(make_file_env, path), tmp_path, progress=False, replay=summary
    )
    assert [x.name for x in train + audit] == ["demo_1", "demo_3"]
    record = json.loads((tmp_path / REPLAY_REPORT).read_text())
    assert record == summary
    assert (record["demos"], record["succeeded"], record["excluded"]) == (3, 2, 1)
    excluded = {r["name"]: r["excluded"] for r in record["per_demo"]}
    assert excluded == {"demo_1": False, "demo_2": True, "demo_3": False}
    for demo in train + audit:  # our observations, from the replay
        assert demo.obs[STATE_KEY].shape == (demo.length, 9) and ENV_STATE_KEY in demo.obs
    d = DemoConfig(n_train=2, n_audit=1, path=str(path))
    with pytest.raises(InputError, match=r"has 2 demos \(1 of 3 excluded: replay fails\)"):
        prepare_demos(d, "lift", functools.partial(make_file_env, path), tmp_path, progress=False)


def _one_line(exc_info, *parts):
    msg = str(exc_info.value)
    assert "\n" not in msg
    for part in parts:
        assert part in msg, msg


def test_an_env_this_install_cannot_build_stops_with_one_line(files, tmp_path):
    src = files["robosuite"]

    def env_info(edit):
        def apply(f):
            info = json.loads(f["data"].attrs["env_info"])
            edit(info)
            f["data"].attrs["env_info"] = json.dumps(info)

        return apply

    def ctrl(i):
        i["controller_configs"]["type"] = "OSC_FANCY"

    def robots(i):
        i["robots"] = ["Spot"]

    def newer(i):
        i["lite_physics"] = True

    def juggle(f):
        f["data"].attrs["env"] = "Juggle"

    cases = {
        "juggle": (juggle, "data.attrs['env']", "'Juggle'"),
        "ctrl": (env_info(ctrl), "data.attrs['env_info'].controller_configs.type", "OSC_FANCY"),
        "robots": (env_info(robots), "data.attrs['env_info'].robots", "'Spot'"),
    }
    for name, (edit, field, what) in cases.items():
        path = _copy_with(src, tmp_path / f"{name}.hdf5", edit)
        with pytest.raises(InputError) as exc:
            check_file_env(path)
        _one_line(exc, f"{name}.hdf5", field, what)
        with pytest.raises(InputError) as exc:  # before any env is built
            prepare_demos(DemoConfig(1, 1, path=str(path)), "lift", None, tmp_path)
        _one_line(exc, f"{name}.hdf5", field)
    path = _copy_with(src, tmp_path / "newer.hdf5", env_info(newer))
    with pytest.raises(InputError) as exc:
        make_file_env(path)
    _one_line(exc, "newer.hdf5", "data.attrs['env_info']", "lite_physics")

    rm = files["robomimic"]

    def rm_juggle(f):
        args = json.loads(f["data"].attrs["env_args"])
        f["data"].attrs["env_args"] = json.dumps({**args, "env_name": "Juggle"})

    path = _copy_with(rm, tmp_path / "rm_juggle.hdf5", rm_juggle)
    with pytest.raises(InputError) as exc:
        check_file_env(path)
    _one_line(exc, "rm_juggle.hdf5", "data.attrs['env_args'].env_name", "Juggle")
    with pytest.raises(InputError) as exc:
        prepare_demos(DemoConfig(1, 1, path=str(rm)), "stack", None, tmp_path)
    _one_line(exc, "robomimic.hdf5", "demos of task 'lift', but task.name is 'stack'")


def test_a_model_file_that_does_not_load_names_the_demo(files, tmp_path):
    def bad_xml(f):  # a mesh asset this install does not have, as another version's XML
        xml = f["data/demo_3"].attrs["model_file"]
        start = xml.index('file="') + len('file="')
        end = xml.index('"', start)
        missing = "/elsewhere/robosuite/models/assets/robots/panda/meshes/link9.stl"
        f["data/demo_3"].attrs["model_file"] = xml[:start] + missing + xml[end:]

    path = _copy_with(files["robosuite"], tmp_path / "bad_xml.hdf5", bad_xml)
    d = DemoConfig(n_train=1, n_audit=1, path=str(path))
    with pytest.raises(InputError) as exc:
        prepare_demos(d, "lift", functools.partial(make_file_env, path), tmp_path, progress=False)
    _one_line(exc, "bad_xml.hdf5", "data/demo_3.attrs['model_file']")
    assert not (tmp_path / REPLAY_REPORT).exists()


def test_replay_cli_prints_ours_and_stock(files, capsys):
    assert replay_main([str(files["robomimic"]), "--stock"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("stock_max_state_deviation\tstock_success")
    rows = [line.split("\t") for line in out[1:-1]]
    assert [r[0] for r in rows] == ["demo_0", "demo_1", "demo_2"]
    for r in rows:
        assert float(r[2]) <= float(r[5]) + 1e-9 and r[3] == r[6] == "True"
    assert out[-1] == "3/3 demos succeed on replay"


def _libero_file(path, **attrs):
    """A LIBERO-layout file (``problem_info``, one demo of zeros) with ``attrs`` on ``data``."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "x", "language_instruction": ""})
        for key, value in attrs.items():
            data.attrs[key] = value
        data.create_dataset("demo_0/actions", data=np.zeros((3, 7)))
    return path


def test_a_libero_file_names_its_env_or_the_field(tmp_path):
    pytest.importorskip("libero", reason="LIBERO is not installed (uv sync --extra libero)")
    from crest_train.envs.libero_env import load_suite

    path = _libero_file(tmp_path / "unknown_bddl.hdf5", bddl_file_name="/x/libero_10/nope.bddl")
    with pytest.raises(InputError) as exc:
        check_file_env(path)
    _one_line(exc, "unknown_bddl.hdf5", "data.attrs['bddl_file_name']", "nope.bddl")
    path = _libero_file(tmp_path / "nothing.hdf5")
    with pytest.raises(InputError) as exc:
        check_file_env(path)
    _one_line(exc, "nothing.hdf5", "problem_info", "bddl_file_name")

    task = load_suite("libero_object").get_task(0)
    by_bddl = _libero_file(tmp_path / "bddl.hdf5", bddl_file_name=f"/a/b/{task.bddl_file}")
    info = json.dumps({"problem_name": "x", "language_instruction": task.language})
    by_language = _libero_file(tmp_path / "language.hdf5", problem_info=info)
    for path in (by_bddl, by_language):
        assert file_env_args(path)["libero"]["task"] == "libero_object/0"
    env = make_file_env(by_bddl, horizon=20)
    assert env.task == "libero_object/0" and env.horizon == 20
    env.close()
