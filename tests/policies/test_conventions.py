"""Observation conventions: quat -> axis-angle by hand, detection, and the real simulator.

The simulator tests build LIBERO's own ``OffScreenRenderEnv`` (robosuite's camera observables
on, as LeRobot's and OpenVLA-OFT's LIBERO evals do) beside our ``LiberoEnv`` at the same model
and state, and compare each convention's images with that env's camera observable turned the
way LeRobot's own code turns it (``preprocess_observation`` + ``LiberoProcessorStep``) or OFT's
(``raw[::-1, ::-1]``) or ours (``raw[::-1]``), and each 8-D state with LeRobot's pipeline and
with the env's EEF pose. Skipped without an offscreen GL backend.
"""

import json
import math

import numpy as np
import pytest
import torch

from crest_train.errors import InputError
from crest_train.policies import conventions as cv

LIBERO_TASK = "libero_object/0"
SIZE = (24, 32)  # (H, W), non-square to catch a transpose
AGENT, WRIST = "observation.images.agentview", "observation.images.wrist"
R_SITE_IN_HAND = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""The grip site's frame in the hand body's frame (Panda: -90 degrees about z)."""


# ---------------------------------------------------------------------------------------------
# quat -> axis-angle, by hand

S = math.sqrt(0.5)
HAND = [  # (quat xyzw, axis * angle)
    ((0, 0, 0, 1), (0, 0, 0)),  # identity
    ((0, 0, 0, -1), (0, 0, 0)),  # identity, other sign: den = 0 -> zeros (no 2 pi)
    ((0, 0, S, S), (0, 0, math.pi / 2)),  # +90 degrees about z
    ((1, 0, 0, 0), (math.pi, 0, 0)),  # 180 degrees about x
    ((0, S, 0, -S), (0, 3 * math.pi / 2, 0)),  # w < 0: angle 3 pi / 2, not canonicalised
    ((0.5, 0.5, 0.5, 0.5), (2 * math.pi / 3 / math.sqrt(3),) * 3),  # 120 degrees about (1,1,1)
    ((1e-6, 0, 0, 1), (0, 0, 0)),  # float32 w = 1: den = 0 -> zeros
]


@pytest.mark.parametrize("use_torch", [True, False])
def test_quat2axisangle_by_hand(use_torch):
    quat = np.array([q for q, _ in HAND], dtype=np.float32)
    want = np.array([a for _, a in HAND], dtype=np.float32)
    got = cv.lerobot_quat2axisangle(quat, use_torch=use_torch)
    assert got.dtype == np.float32 and got.shape == (len(HAND), 3)
    np.testing.assert_allclose(got, want, atol=2e-6)
    # a small rotation just above the threshold keeps its axis-angle (0.002 rad about z)
    small = np.array([0.0, 0.0, math.sin(1e-3), math.cos(1e-3)], np.float32)
    np.testing.assert_allclose(cv.lerobot_quat2axisangle(small, use_torch), [0, 0, 2e-3], 2e-3)
    assert cv.lerobot_quat2axisangle(quat[0], use_torch).shape == (3,)  # unbatched


def test_quat2axisangle_is_lerobots_bitwise():
    from lerobot.processor.env_processor import LiberoProcessorStep

    rng = np.random.default_rng(0)
    quat = rng.normal(size=(4000, 4))
    quat = (quat / np.linalg.norm(quat, axis=1, keepdims=True)).astype(np.float32)
    quat[:3] = [[0, 0, 0, 1], [0, 0, 0, -1], [0, 0, 1e-3, 1]]
    ref = LiberoProcessorStep()._quat2axisangle(torch.from_numpy(quat)).numpy()
    assert np.array_equal(cv.lerobot_quat2axisangle(quat), ref)
    np.testing.assert_allclose(cv.lerobot_quat2axisangle(quat, use_torch=False), ref, atol=3e-6)
    # and robosuite's float64 quat2axisangle (OFT's) up to float32 rounding
    from robosuite.utils.transform_utils import quat2axisangle

    rs = np.array([quat2axisangle(q.astype(np.float64)) for q in quat[3:200]])
    np.testing.assert_allclose(ref[3:200], rs, atol=3e-6)


def test_state_layout():
    state = np.array([[0.1, -0.2, 0.9, 0, 0, S, S, 0.03, -0.03]], np.float64)
    out = cv.lerobot_state(state)
    assert out.shape == (1, 8) and out.dtype == np.float32
    np.testing.assert_array_equal(out[0, :3], state[0, :3].astype(np.float32))
    np.testing.assert_allclose(out[0, 3:6], [0, 0, math.pi / 2], atol=1e-6)
    np.testing.assert_array_equal(out[0, 6:], state[0, 7:].astype(np.float32))
    with pytest.raises(ValueError, match="observation.state"):
        cv.lerobot_state(np.zeros((2, 8)))


def test_turned_mirrors_width_only():
    img = np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3)
    out = cv.turned(img)
    assert out.shape == img.shape and out.flags.c_contiguous
    np.testing.assert_array_equal(out, img[:, :, ::-1])  # batch: W mirrored, H kept
    np.testing.assert_array_equal(cv.turned(img[0]), img[0][:, ::-1])  # one image
    np.testing.assert_array_equal(cv.turned(out), img)  # its own inverse
    vis = cv.lerobot_visual(img)
    assert vis.shape == (2, 3, 3, 4) and vis.dtype == np.float32
    np.testing.assert_array_equal(vis[1, 2, 0], img[1, 0, :, 2] / np.float32(255))


def test_registry_and_limits():
    assert cv.CONVENTIONS.known() == ["crest", "lerobot_libero", "openvla_oft"]
    le, oft, crest = (cv.CONVENTIONS.get(n) for n in ("lerobot_libero", "openvla_oft", "crest"))
    assert le.image_size == 256 and le.cameras == ("agentview", "wrist") and le.state_dim == 8
    assert le.settle_steps == oft.settle_steps == 10 and crest.settle_steps == 0
    assert le.settle_action == oft.settle_action == (0, 0, 0, 0, 0, 0, -1)
    limits = {s: le.step_limit(f"{s}/0") for s in ("libero_spatial", "libero_object")}
    assert limits == {"libero_spatial": 280, "libero_object": 280}
    assert (le.step_limit("libero_goal/3"), le.step_limit("libero_10/7")) == (300, 520)
    assert le.step_limit("libero_newsuite/1") == 500  # LeRobot's default_steps
    assert oft.step_limit("libero_spatial/0") == 220 and oft.step_limit("libero_10/0") == 520
    assert le.step_limit("lift") == oft.step_limit("lift") == crest.step_limit("libero_10/0") == 0
    assert le.carries_language and le.language_key == "task"
    assert oft.carries_language and not crest.carries_language
    assert le.wraps and not oft.wraps and not crest.wraps
    with pytest.raises(InputError, match="policy.obs_convention: unknown observation"):
        cv.get("lerobot")


def test_lerobot_keys_match_lerobots_env_config():
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.envs.libero import TASK_SUITE_MAX_STEPS, get_libero_dummy_action

    le = cv.CONVENTIONS.get("lerobot_libero")
    fmap = LiberoEnvConfig().features_map
    assert fmap["pixels/agentview_image"] == le.image_keys["agentview"]
    assert fmap["pixels/robot0_eye_in_hand_image"] == le.image_keys["wrist"]
    assert le.step_limits == TASK_SUITE_MAX_STEPS
    assert list(le.settle_action) == get_libero_dummy_action()


# ---------------------------------------------------------------------------------------------
# detection


def _feat(kind, *shape):
    return {"type": kind, "shape": shape}


LEROBOT_FEATURES = {
    "observation.images.image": _feat("VISUAL", 3, 64, 64),
    "observation.images.image2": _feat("VISUAL", 3, 64, 64),
    "observation.state": _feat("STATE", 8),
}
CREST_FEATURES = {
    "observation.state": _feat("STATE", 9),
    "observation.environment_state": _feat("ENV", 10),
}


def test_detect():
    assert cv.detect(LEROBOT_FEATURES) == "lerobot_libero"
    assert cv.detect({"observation.images.image": _feat("VISUAL", 3, 64, 64)}) == "lerobot_libero"
    assert cv.detect({"observation.state": _feat("STATE", 8)}) == "lerobot_libero"
    assert cv.detect(CREST_FEATURES) == "crest"
    assert cv.detect({**CREST_FEATURES, AGENT: _feat("VISUAL", 3, 48, 48)}) == "crest"
    assert cv.detect({"full_image": _feat("VISUAL", 224, 224, 3)}) == "openvla_oft"
    # ambiguous: nothing tells the conventions apart
    assert cv.detect({}) is None
    assert cv.detect({"observation.state": {"type": None, "shape": None}}) is None


@pytest.mark.parametrize(
    ("features", "named"),
    [
        ({"observation.state": _feat("STATE", 7)}, "'observation.state' (shape [7])"),
        (
            {**LEROBOT_FEATURES, "observation.environment_state": _feat("ENV", 10)},
            "'observation.environment_state' (shape [10])",
        ),
        ({"observation.velocity": _feat("STATE", 3)}, "'observation.velocity'"),
        ({"observation.images.image": _feat("VISUAL", 64, 64)}, "'observation.images.image'"),
    ],
)
def test_detect_unmatched_is_one_line(features, named):
    with pytest.raises(InputError) as err:
        cv.detect(features, "/ckpt")
    text = str(err.value)
    assert "\n" not in text and text.startswith("/ckpt: input feature " + named)
    assert "matches no observation convention" in text


def test_checkpoint_input_features(tmp_path):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig

    cfg = ACTConfig(
        input_features={
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        pretrained_backbone_weights=None,
    )
    (tmp_path / "ckpt").mkdir()
    cfg._save_pretrained(tmp_path / "ckpt")
    got = cv.checkpoint_input_features(tmp_path / "ckpt")
    assert got == {
        "observation.images.image": {"type": "VISUAL", "shape": (3, 64, 64)},
        "observation.state": {"type": "STATE", "shape": (8,)},
    }
    assert cv.detect(got) == "lerobot_libero"
    assert cv.cameras_and_size("lerobot_libero", got) == (("agentview",), 64)
    # LeRobot's training layout: <out>/checkpoints/<step>/pretrained_model
    (tmp_path / "run" / "pretrained_model").mkdir(parents=True)
    (tmp_path / "ckpt" / "config.json").rename(tmp_path / "run/pretrained_model/config.json")
    assert cv.checkpoint_input_features(tmp_path / "run") == got
    # our residual: its base's features plus its own obs keys
    (tmp_path / "res" / "base").mkdir(parents=True)
    (tmp_path / "res" / "base" / "config.json").write_text(
        json.dumps({"input_features": {"observation.state": {"type": "STATE", "shape": [9]}}})
    )
    marker = {"base": "base", "obs_keys": ["observation.state", "observation.environment_state"]}
    (tmp_path / "res" / "residual.json").write_text(json.dumps(marker))
    res = cv.checkpoint_input_features(tmp_path / "res")
    assert list(res) == ["observation.state", "observation.environment_state"]
    assert cv.detect(res) == "crest"
    with pytest.raises(InputError, match=r"config.json: no such file"):
        cv.checkpoint_input_features(tmp_path / "nothing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{}")
    with pytest.raises(InputError, match="no 'input_features'"):
        cv.checkpoint_input_features(tmp_path / "bad")


def test_cameras_and_size():
    assert cv.cameras_and_size("lerobot_libero", LEROBOT_FEATURES) == (("agentview", "wrist"), 64)
    assert cv.cameras_and_size("lerobot_libero", None) == (("agentview", "wrist"), 256)
    assert cv.cameras_and_size("openvla_oft", None) == (("agentview", "wrist"), 256)
    assert cv.cameras_and_size("crest", None) == ((), None)
    assert cv.cameras_and_size("crest", CREST_FEATURES) == ((), None)
    with_img = {**CREST_FEATURES, WRIST: _feat("VISUAL", 3, 48, 48)}
    assert cv.cameras_and_size("crest", with_img) == (("wrist",), 48)
    with pytest.raises(InputError, match="48x64"):
        cv.cameras_and_size("crest", {AGENT: _feat("VISUAL", 3, 48, 64)})
    with pytest.raises(InputError, match="different sizes"):
        cv.cameras_and_size("crest", {**with_img, AGENT: _feat("VISUAL", 3, 32, 32)})


class _Recorder:
    policy_id = "rec-1"
    n_action_steps = 5

    def reset(self, n_envs=1):
        self.n = n_envs

    def act(self, obs):
        self.seen = obs
        return np.zeros((len(obs["observation.state"]), 7), np.float32)


def test_convention_policy_maps_and_passes_through():
    inner = _Recorder()
    pol = cv.ConventionPolicy(inner, "lerobot_libero", instruction="pick it")
    assert pol.policy_id == "rec-1" and pol.n_action_steps == 5
    pol.reset(2)
    assert inner.n == 2
    obs = {
        "observation.state": np.tile(np.array([0.1, 0.2, 0.3, 0, 0, 0, 1, 0.04, -0.04]), (2, 1)),
        "observation.environment_state": np.zeros((2, 10), np.float32),
        AGENT: np.zeros((2, 8, 8, 3), np.uint8),
        WRIST: np.ones((2, 8, 8, 3), np.uint8),
    }
    actions = pol.act(obs)
    assert actions.shape == (2, 7)
    seen = inner.seen
    assert set(seen) == {"observation.images.image", "observation.images.image2",
                         "observation.state", "task"}  # fmt: skip
    assert seen["observation.state"].shape == (2, 8) and list(seen["task"]) == ["pick it"] * 2
    assert seen["observation.images.image2"].min() == 1
    assert cv.wrap(inner, "crest") is inner and cv.wrap(inner, "openvla_oft") is inner
    assert isinstance(cv.wrap(inner, "lerobot_libero"), cv.ConventionPolicy)


# ---------------------------------------------------------------------------------------------
# the real simulator


@pytest.fixture(scope="module")
def sims():
    """Our LiberoEnv with cameras and LIBERO's own OffScreenRenderEnv, same model and state."""
    from crest_train.envs import cameras

    error = cameras.offscreen_gl_error()
    if error is not None:
        pytest.skip(f"no offscreen GL backend: {error}")
    from crest_train.envs.libero_env import prepare_libero_import
    from crest_train.tasks import make_env

    ours = make_env(LIBERO_TASK, cameras=("agentview", "wrist"), camera_size=SIZE)
    prepare_libero_import()
    from libero.libero.envs import OffScreenRenderEnv

    raw = OffScreenRenderEnv(
        bddl_file_name=ours.bddl_file, camera_heights=SIZE[0], camera_widths=SIZE[1]
    )
    raw.reset()
    yield ours, raw
    raw.close()
    ours.close()


def _sync(ours, raw, rebuild: bool):
    """LIBERO's env at our env's model (``rebuild``) and state; its raw observation dict.

    robosuite renders (and frees a context) in whatever GL context is current, and ours is
    current after each of our renders: LIBERO's is made current before it renders or rebuilds.
    """

    def make_current():
        raw.env.sim._render_context_offscreen.gl_ctx.make_current()

    if rebuild:
        make_current()
        raw.env.reset_from_xml_string(ours.model_xml())
    make_current()
    return raw.set_init_state(ours.flat_state())


def _states(ours):
    """Two states: the first official start (after settling), then after some arm motion."""
    yield ours.reset(0)
    for _ in range(8):
        obs = ours.step(np.array([0.6, -0.4, 0.5, 0.3, -0.2, 0.4, 1.0]))
    yield obs


def _lerobot_pipeline(raw_obs):
    """LeRobot's own eval pipeline on LIBERO's raw observation (batch of one)."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.processor.env_processor import LiberoProcessorStep

    b = {k: np.asarray(v)[None] for k, v in raw_obs.items()}
    env_obs = {  # lerobot.envs.libero.LiberoEnv._format_raw_obs, obs_type pixels_agent_pos
        "pixels": {"image": b["agentview_image"], "image2": b["robot0_eye_in_hand_image"]},
        "robot_state": {
            "eef": {"pos": b["robot0_eef_pos"], "quat": b["robot0_eef_quat"]},
            "gripper": {"qpos": b["robot0_gripper_qpos"]},
        },
    }
    return LiberoProcessorStep().observation(preprocess_observation(env_obs))


def test_images_and_state_against_the_simulator(sims):
    ours, raw = sims
    le = cv.CONVENTIONS.get("lerobot_libero")
    oft = cv.CONVENTIONS.get("openvla_oft")
    crest = cv.CONVENTIONS.get("crest")
    for i, obs in enumerate(_states(ours)):
        raw_obs = _sync(ours, raw, rebuild=i == 0)
        raw_agent, raw_wrist = raw_obs["agentview_image"], raw_obs["robot0_eye_in_hand_image"]
        assert raw_agent.shape == (*SIZE, 3) and raw_agent.std() > 5
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}

        # crest: robosuite's raw OpenGL frame, top row first
        got = crest.map(batch)
        assert np.array_equal(got[AGENT][0], raw_agent[::-1])
        assert np.array_equal(got[WRIST][0], raw_wrist[::-1])

        # lerobot_libero: what LeRobot's eval hands its policy, bitwise
        got = le.map(batch, "put it in the basket")
        ref = _lerobot_pipeline(raw_obs)
        for key in ("observation.images.image", "observation.images.image2"):
            assert got[key].shape == (1, *SIZE, 3) and got[key].dtype == np.uint8
            assert torch.equal(torch.from_numpy(cv.lerobot_visual(got[key])), ref[key])
        assert np.array_equal(got["observation.images.image"][0], raw_agent[::-1, ::-1])
        assert got["observation.state"].dtype == np.float32
        assert torch.equal(torch.from_numpy(got["observation.state"]), ref["observation.state"])
        assert list(got["task"]) == ["put it in the basket"]
        assert "observation.environment_state" not in got

        # openvla_oft: OFT's get_libero_image / get_libero_wrist_image and its proprio
        got = oft.map(batch, "put it in the basket")
        assert np.array_equal(got["full_image"][0], raw_agent[::-1, ::-1])
        assert np.array_equal(got["wrist_image"][0], raw_wrist[::-1, ::-1])
        from robosuite.utils.transform_utils import quat2axisangle

        want = np.concatenate(
            [
                raw_obs["robot0_eef_pos"],
                quat2axisangle(raw_obs["robot0_eef_quat"]),
                raw_obs["robot0_gripper_qpos"],
            ]
        )
        assert got["state"].dtype == np.float64
        np.testing.assert_allclose(got["state"][0], want, atol=2e-6)  # ours are float32 rows

        # both 8-D states against the env's EEF pose
        for state in (cv.lerobot_state(batch["observation.state"])[0], got["state"][0]):
            np.testing.assert_allclose(state[:3], ours.eef_pos(), atol=1e-6)
            rot = _axisangle_to_mat(np.asarray(state[3:6], np.float64))
            np.testing.assert_allclose(rot @ R_SITE_IN_HAND, ours.eef_mat(), atol=2e-5)


def _axisangle_to_mat(vec):
    from robosuite.utils.transform_utils import axisangle2quat, quat2mat

    return quat2mat(axisangle2quat(vec))


# ---------------------------------------------------------------------------------------------
# export in a convention (synthetic demos: no simulator)


def _fake_demos(n=2, t=3, size=8, cams=("agentview", "wrist")):
    from crest_train.states.demo import Demo

    rng = np.random.default_rng(0)
    demos = []
    for i in range(n):
        quat = rng.normal(size=(t, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        state = np.concatenate([rng.normal(size=(t, 3)), quat, rng.normal(size=(t, 2))], 1)
        obs = {
            "observation.state": state.astype(np.float32),
            "observation.environment_state": rng.normal(size=(t, 10)).astype(np.float32),
        }
        for cam in cams:
            obs[f"observation.images.{cam}"] = rng.integers(0, 255, (t, size, size, 3), np.uint8)
        demos.append(
            Demo(
                name=f"demo_{i}",
                states=np.zeros((t, 5)),
                actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
                obs=obs,
                model_file="",
                rewards=np.zeros(t),
                dones=np.zeros(t, int),
            )
        )
    return demos


def test_export_in_lerobot_libero_convention(tmp_path):
    from crest_train.datasets.export_lerobot import export_lerobot, open_lerobot

    demos = _fake_demos()
    root = export_lerobot(
        demos, tmp_path / "ds", "t/ds", task_description="pick", convention="lerobot_libero",
        image_size=8,
    )  # fmt: skip
    ds = open_lerobot(root, "t/ds")
    feats = ds.meta.features
    assert "observation.environment_state" not in feats
    assert feats["observation.state"]["shape"] == (8,)
    assert feats["observation.state"]["names"] == cv.LEROBOT_STATE_NAMES
    assert feats["observation.images.image"]["shape"] == (8, 8, 3)
    item = ds[4]  # demo_1, frame 1
    img = (item["observation.images.image2"].numpy().transpose(1, 2, 0) * 255).round()
    want = demos[1].obs["observation.images.wrist"][1][:, ::-1]
    np.testing.assert_array_equal(img.astype(np.uint8), want)
    np.testing.assert_array_equal(
        item["observation.state"].numpy(), cv.lerobot_state(demos[1].obs["observation.state"][1])
    )
    assert item["task"] == "pick"


@pytest.mark.parametrize(
    ("kwargs", "demos", "match"),
    [
        ({"image_size": 16}, _fake_demos(1), r"demo_0: '\S+agentview' was recorded at 8x8, not 16"),
        ({}, _fake_demos(1, cams=("agentview",)), r"demo_0: no '\S+wrist' \(record"),
        ({"cameras": ("frontview",)}, _fake_demos(1), "lerobot_libero has no camera 'frontview'"),
    ],
)  # fmt: skip
def test_export_convention_errors(tmp_path, kwargs, demos, match):
    from crest_train.datasets.export_lerobot import export_lerobot

    with pytest.raises(ValueError, match=match):
        export_lerobot(
            demos, tmp_path / "ds", task_description="x", convention="lerobot_libero", **kwargs
        )
    with pytest.raises(ValueError, match="not 'openvla_oft'.*export_libero"):
        export_lerobot(demos, tmp_path / "ds", task_description="x", convention="openvla_oft")
    assert not (tmp_path / "ds").exists()
