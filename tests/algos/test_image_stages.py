"""Stages with an image policy on the real simulator: DART / DAgger data carry uint8 images.

A real ``crest_mlp`` LeRobot policy reading the proprio state and two 32 px cameras, trained on
lift demos recorded state-only and given their images afterwards (``datasets.demo_images``);
a DART stage collects from perturbed CREST resets in a camera env, fine-tunes, its data is
saved as the app saves it (``np.savez``) and exported to a LeRobotDataset with the images.

Skipped when no offscreen GL context can be made (set MUJOCO_GL=egl with a GPU, or install
libosmesa6 for MUJOCO_GL=osmesa).
"""

import os
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_CACHE", tempfile.mkdtemp(prefix="crest_train_hf_datasets_"))
os.environ.setdefault("HF_LEROBOT_HOME", tempfile.mkdtemp(prefix="crest_train_lerobot_home_"))

import json  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from crest_train.algos import ALGOS  # noqa: E402
from crest_train.algos.base import demo_keys, previous_data  # noqa: E402
from crest_train.algos.dagger import DaggerConfig  # noqa: E402
from crest_train.algos.dart import DartConfig  # noqa: E402
from crest_train.datasets.demo_images import with_images  # noqa: E402
from crest_train.datasets.generate import bc_arrays, concat_bc  # noqa: E402
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY  # noqa: E402
from crest_train.policies.lerobot_policy import LeRobotPolicy  # noqa: E402
from crest_train.policies.render_record import write_render_record  # noqa: E402
from crest_train.states.perturbations import PERTURBATIONS  # noqa: E402
from crest_train.states.seeds import stable_seed  # noqa: E402
from crest_train.tasks import make_env  # noqa: E402

SIZE = 32
CAMS = ("agentview", "wrist")
AGENT, WRIST = "observation.images.agentview", "observation.images.wrist"
SEED = 5
CFG = DartConfig(
    n_episodes=2,
    reset_sigmas=[0.03],
    action_noise=0.1,
    buffer_steps=2,
    finetune_steps=2,
    batch_size=8,
)


pytestmark = pytest.mark.usefixtures("offscreen_gl")


def cam_env():
    return make_env("lift", cameras=CAMS, camera_size=SIZE)


@pytest.fixture(scope="module")
def image_ctx(lift_context):
    """The shared lift context with an image policy, its demo data and a camera env."""
    ctx, demos = lift_context(2, 11, SEED)
    image_demos = with_images(demos, cam_env, progress=False)
    bc = bc_arrays(image_demos, (STATE_KEY, AGENT, WRIST))
    policy = LeRobotPolicy.from_config("crest_mlp", bc, seed=0, hidden_dims=(32,))
    assert demo_keys(policy) == (STATE_KEY, AGENT, WRIST, ENV_STATE_KEY)
    demo_data = bc_arrays(image_demos, demo_keys(policy))  # what stage_context builds
    return replace(ctx, policy=policy, make_env=cam_env, demo_data=demo_data)


@pytest.fixture(scope="module")
def dart_result(image_ctx):
    before = image_ctx.policy.policy_id
    result = ALGOS.make("dart", CFG).train(image_ctx)
    return result, before


def test_dart_stage_collects_uint8_images_and_trains(image_ctx, dart_result):
    result, before = dart_result
    data = result.data
    n = data["action"].shape[0]
    keys = {STATE_KEY, ENV_STATE_KEY, AGENT, WRIST, "action", "episode_index", "frame_index"}
    assert n > 0 and set(data) == keys
    for key in (AGENT, WRIST):
        assert data[key].dtype == np.uint8 and data[key].shape == (n, SIZE, SIZE, 3)
        assert data[key].std() > 5  # a scene, not a blank buffer
    assert data[STATE_KEY].dtype == np.float32 and data[STATE_KEY].shape == (n, 9)
    # the first row's images are the camera env's render of the perturbed reset, bitwise
    env = cam_env()
    env.restore(image_ctx.resets[0].state)
    rng = np.random.default_rng(stable_seed(SEED, 0, "reset"))
    PERTURBATIONS.get("robot_joint")(env, 0.03, rng)
    obs = env.observation()
    env.close()
    np.testing.assert_array_equal(data[STATE_KEY][0], obs[STATE_KEY])
    for key in (AGENT, WRIST):
        np.testing.assert_array_equal(data[key][0], obs[key])
    # trained on demos + new rows, the images included
    assert result.info["train_samples"] == image_ctx.demo_data["action"].shape[0] + n
    assert result.budget["grad_steps"] == 2 and np.isfinite(result.info["final_loss"])
    assert result.policy.policy_id != before


def test_stage_data_survives_savez_and_exports_with_images(dart_result, tmp_path):
    from crest_train.datasets.export import main as export_main
    from crest_train.datasets.export_lerobot import open_lerobot

    data = dart_result[0].data
    ckpt = tmp_path / "checkpoints"
    (ckpt / "1_dart").mkdir(parents=True)
    npz = ckpt / "1_dart.data.npz"
    np.savez(npz, **data)  # as app.Runner saves a stage's data
    back = previous_data(ckpt, 2, "dart")
    for key in (AGENT, WRIST):
        assert back[key].dtype == np.uint8
        np.testing.assert_array_equal(back[key], data[key])
    write_render_record(ckpt / "1_dart", list(CAMS), SIZE, {"shadows": False})
    out = tmp_path / "lerobot"
    argv = [str(npz), "--format", "lerobot", "--out", str(out), "--task-description", "lift"]
    assert export_main(argv) == 0
    record = json.loads((out / "meta" / "render.json").read_text())
    assert record == {"cameras": list(CAMS), "image_size": SIZE, "render": {"shadows": False}}
    ds = open_lerobot(out)
    assert ds.num_frames == data["action"].shape[0]
    assert ds.num_episodes == len(set(data["episode_index"].tolist()))
    for key in (AGENT, WRIST):
        assert ds.meta.features[key]["dtype"] == "image"
        assert tuple(ds.meta.features[key]["shape"]) == (SIZE, SIZE, 3)
    for i in (0, len(ds) - 1):
        frame = ds[i]
        for key in (AGENT, WRIST):
            image = (frame[key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            np.testing.assert_array_equal(image, data[key][i])  # PNG frames are lossless


def test_dagger_learner_acts_on_images(image_ctx):
    cfg = DaggerConfig(n_episodes=1, reset_sigmas=[0.03], beta=0.0, buffer_steps=2)
    data, budget = ALGOS.make("dagger", cfg).collect(image_ctx)
    n = data["action"].shape[0]
    assert n == budget["expert_labels"] > 0
    assert data[WRIST].dtype == np.uint8 and data[WRIST].shape == (n, SIZE, SIZE, 3)
    assert concat_bc(image_ctx.demo_data, data)[AGENT].dtype == np.uint8


def test_state_policy_in_a_camera_env_renders_nothing(lift_context):
    ctx, _ = lift_context(2, 11, SEED)
    built = []

    def counted():
        built.append(cam_env())
        return built[-1]

    cfg = replace(CFG, n_episodes=1)
    data, _ = ALGOS.make("dart", cfg).collect(replace(ctx, make_env=counted))
    assert set(data) == {STATE_KEY, ENV_STATE_KEY, "action", "episode_index", "frame_index"}
    assert built[0].renders == 0 and data["action"].shape[0] > 0


def test_image_demo_data_needs_the_cameras(image_ctx):
    stage = ALGOS.make("dart", replace(CFG, n_episodes=1))
    with pytest.raises(ValueError, match=r"dart: the stage env observes no .*agentview"):
        stage.collect(replace(image_ctx, make_env=lambda: make_env("lift")))
