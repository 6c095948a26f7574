"""``algo.finetune=external``: the stage collects, exports LIBERO HDF5 + LeRobotDataset, stops.

Our own server (``crest_train.policies.serve``, in a thread) stands in for OpenVLA-OFT: DAgger's
learner is a remote client of it. Budgets are tiny; lift renders 32 px cameras where images are
checked.
"""

from dataclasses import replace

import h5py
import numpy as np
import pytest

from crest_train.algos import ALGOS
from crest_train.algos.dagger import DaggerConfig
from crest_train.algos.dart import DartConfig

SIZE = 32
COMMAND = (
    "python -m crest_train task=lift policy=remote policy.url=http://127.0.0.1:9 algo=dagger "
    "algo.finetune=external demos.n_train=2 audit.seed=3 hydra.run.dir=/runs/base"
)


def camera_env():
    from crest_train.tasks import make_env

    return make_env("lift", cameras=("agentview", "wrist"), camera_size=SIZE)


def external_ctx(ctx, demos, out_dir, **fields):
    ctx = replace(ctx, **fields)
    ctx.out_dir = out_dir  # what the app sets on the stage context (see algos.external)
    ctx.train_demos = demos
    ctx.instruction = "lift the cube"
    ctx.command = COMMAND
    ctx.run_dir = out_dir.parent
    return ctx


def check_exports(result, n_demos, image_keys=()):
    from crest_train.datasets.export_lerobot import open_lerobot

    assert result.policy is None
    ext = result.info["external"]
    libero, lerobot = ext["exports"]["libero_hdf5"], ext["exports"]["lerobot"]
    assert libero.endswith("lift_the_cube_demo.hdf5")
    assert any(libero.rsplit("/", 1)[0] in c for c in ext["next"])  # RLDS glob
    assert any("finetune.py" in c for c in ext["next"])
    reaudit = [c for c in ext["next"] if c.startswith("python -m crest_train ")]
    assert len(reaudit) == 1 and "audit.seed=3" in reaudit[0] and "demos.n_train=2" in reaudit[0]
    assert "stages=0" in reaudit[0] and "algo=" not in reaudit[0]
    assert "policy.url=http://127.0.0.1:8778" in reaudit[0]
    assert any(c.startswith("python -m crest_train.compare ") for c in ext["next"])
    n_new = result.info["export_episodes"]["new"]
    assert result.info["export_episodes"]["demos"] == n_demos and n_new >= 1

    with h5py.File(libero) as f:  # LIBERO's layout, read with h5py
        data = f["data"]
        assert data.attrs["num_demos"] == n_demos + n_new
        assert "language_instruction" in data.attrs["problem_info"]
        total = 0
        for i in range(n_demos + n_new):
            g = data[f"demo_{i}"]
            t = g["actions"].shape[0]
            total += t
            assert g["actions"].shape == (t, 7) and g["executed_actions"].shape == (t, 7)
            assert g["states"].shape[0] == t and g["obs/ee_states"].shape == (t, 6)
            assert g["obs/gripper_states"].shape == (t, 2) and g["dones"][-1] == 1
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                if image_keys:
                    img = g[f"obs/{key}"]
                    assert img.shape == (t, SIZE, SIZE, 3) and img.dtype == np.uint8
                    assert img[0].any()
                else:
                    assert f"obs/{key}" not in g
        assert data.attrs["total"] == total

    ds = open_lerobot(lerobot)  # LeRobot's own LeRobotDataset class
    assert ds.num_episodes == n_demos + n_new and ds.num_frames == total
    frame = ds[ds.num_frames - 1]
    assert frame["action"].shape == (7,) and frame["task"] == "lift the cube"
    for key in image_keys:
        assert frame[key].shape == (3, SIZE, SIZE)  # LeRobot's CHW float image
    return libero


def test_dart_external_exports_images_and_stops(tmp_path, lift_context):
    from crest_train.datasets.libero_hdf5 import is_libero_file

    ctx, demos = lift_context(2, 0, 7)
    cfg = DartConfig(n_episodes=2, buffer_steps=2, reset_sigmas=[0.01], finetune="external")
    ctx = external_ctx(ctx, demos[:1], tmp_path / "1_dart", make_env=camera_env)
    result = ALGOS.make("dart", cfg).train(ctx)
    keys = ("observation.images.agentview", "observation.images.wrist")
    libero = check_exports(result, 1, keys)
    assert result.budget["grad_steps"] == 0 and result.budget["expert_labels"] > 0
    assert result.data["action"].shape[0] == result.info["new_samples"]
    assert (tmp_path / "1_dart" / "external.json").exists()
    assert is_libero_file(libero)
    with h5py.File(libero) as f:
        # the demo was replayed to render its images: its first frame is its start's render
        env = camera_env()
        try:
            first = env.restore(demos[0].init_snapshot)["observation.images.agentview"]
        finally:
            env.close()
        np.testing.assert_array_equal(f["data/demo_0/obs/agentview_rgb"][0], first[::-1])
        # DART executes noisy actions, labels clean ones: both kept
        new = f["data/demo_1"]
        assert not np.array_equal(new["actions"][:], new["executed_actions"][:])


def test_dagger_external_with_a_remote_learner(tmp_path, lift_context):
    """The learner is a client of our server (standing in for OFT); state only (no cameras)."""
    from crest_train.policies import ZeroPolicy
    from crest_train.policies.remote import RemotePolicy
    from crest_train.policies.serve import start_server

    ctx, demos = lift_context(2, 0, 7)
    cfg = DaggerConfig(
        n_episodes=2, buffer_steps=2, reset_sigmas=[0.0], beta=0.5, finetune="external"
    )
    with start_server(ZeroPolicy()) as server:
        client = RemotePolicy(server.url, instruction="lift the cube")
        ctx = external_ctx(ctx, demos, tmp_path / "1_dagger", policy=client)
        result = ALGOS.make("dagger", cfg).train(ctx)
        assert client.requests > 0  # the remote learner acted
    check_exports(result, 2)
    with h5py.File(result.info["external"]["exports"]["libero_hdf5"]) as f:
        new = f["data/demo_2"]
        executed = new["executed_actions"][:]
        assert (np.abs(executed).sum(1) == 0).any()  # some steps were the zero learner's
        assert not np.array_equal(new["actions"][:], executed)  # labels are the expert's


def test_external_needs_an_out_dir(lift_context):
    ctx, _ = lift_context(2, 0, 7)
    cfg = DartConfig(n_episodes=1, buffer_steps=1, finetune="external")
    with pytest.raises(ValueError, match="out_dir"):
        ALGOS.make("dart", cfg).train(replace(ctx))
