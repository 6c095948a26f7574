"""Camera observations: shapes, restore reproduces images, physics unchanged, gym spaces.

Skipped when no offscreen GL context can be made (set MUJOCO_GL=egl with a GPU, or install
libosmesa6 for MUJOCO_GL=osmesa).
"""

import gymnasium
import numpy as np
import pytest

import crest_train.tasks.gym_env  # noqa: F401  (registers the gym ids)
from crest_train.envs import cameras
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.tasks import make_env

SIZE = (48, 64)  # (H, W), non-square to catch a swap
AGENT, WRIST = "observation.images.agentview", "observation.images.wrist"


pytestmark = pytest.mark.usefixtures("offscreen_gl")


@pytest.fixture(scope="module")
def cam_gym():
    env = gymnasium.make("crest_train/Lift-v0", cameras=("agentview", "wrist"), camera_size=SIZE)
    yield env
    env.close()


@pytest.fixture(scope="module")
def cam_env(cam_gym):
    return cam_gym.unwrapped.sim_env


def _images(obs):
    return {k: v for k, v in obs.items() if k.startswith("observation.images.")}


def test_helpers():
    assert cameras.image_size(84) == (84, 84)
    assert cameras.image_size((48, 64)) == (48, 64)
    for bad in (0, (48,), (48, -1), (1.5, 2)):
        with pytest.raises(ValueError, match="camera_size"):
            cameras.image_size(bad)
    assert cameras.robosuite_camera("wrist") == "robot0_eye_in_hand"
    assert cameras.robosuite_camera("frontview") == "frontview"
    assert cameras.image_key("wrist") == WRIST


def test_image_keys_shapes_dtypes(cam_env, mixed_actions):
    assert cam_env.image_keys == (AGENT, WRIST)
    obs = cam_env.reset(5)
    assert list(obs) == [STATE_KEY, ENV_STATE_KEY, AGENT, WRIST]
    for key in (AGENT, WRIST):
        image = obs[key]
        assert image.shape == (*SIZE, 3) and image.dtype == np.uint8
        assert image.flags.c_contiguous and image.std() > 5  # a scene, not a blank buffer
    assert not np.array_equal(obs[AGENT], obs[WRIST])
    for action in mixed_actions(2, 3):
        obs = cam_env.step(action)
    again = cam_env.observation()  # step returns exactly observation(), images included
    assert obs.keys() == again.keys()
    assert all(np.array_equal(obs[k], again[k]) for k in obs)


def test_restore_reproduces_images(cam_env, mixed_actions):
    actions = mixed_actions(4, 12)
    cam_env.reset(5)  # cached: restores the first reset's snapshot
    for a in actions[:6]:
        cam_env.step(a)
    snap, ref = cam_env.snapshot(), _images(cam_env.observation())
    for a in actions[6:]:
        moved = cam_env.step(a)
    assert not np.array_equal(moved[WRIST], ref[WRIST])
    got = _images(cam_env.restore(snap))  # same model: same GL context
    assert all(np.array_equal(got[k], ref[k]) for k in ref)
    cam_env.reset(11)  # another cube size: restore recompiles and makes a fresh GL context
    assert cam_env.model_xml() != snap.model_xml
    got = _images(cam_env.restore(snap))
    assert all(np.array_equal(got[k], ref[k]) for k in ref)


def test_physics_identical_with_and_without_cameras(cam_env, lift_env, mixed_actions):
    """Rendering reads the state only: cameras on/off give the same bits, step by step."""
    for env in (cam_env, lift_env):
        env.reset(11)
    assert np.array_equal(cam_env.snapshot().mujoco, lift_env.snapshot().mujoco)
    for t, action in enumerate(mixed_actions(0, 15)):
        on, off = cam_env.step(action), lift_env.step(action)
        assert np.array_equal(cam_env.snapshot().mujoco, lift_env.snapshot().mujoco), t
        for key in (STATE_KEY, ENV_STATE_KEY):
            assert np.array_equal(on[key], off[key]), (t, key)
    snap_on, snap_off = cam_env.snapshot(), lift_env.snapshot()
    assert snap_on.model_xml == snap_off.model_xml
    assert snap_on.extras.keys() == snap_off.extras.keys()
    assert all(np.array_equal(v, snap_off.extras[k]) for k, v in snap_on.extras.items())
    assert lift_env.env_args() == cam_env.env_args()  # cameras are not robosuite env kwargs


def test_freeing_another_envs_context_keeps_images(cam_env):
    """robosuite frees a GL context with whatever context is current; that must not delete the
    other env's framebuffer (it then returned stale images in under a millisecond)."""
    ref = cam_env.reset(5)[AGENT]
    other = make_env("lift", cameras=("agentview",), camera_size=SIZE)
    other.observation()  # other now owns a GL context
    cam_env.observation()  # cam_env's context is current
    other.reset(11)  # hard reset: frees other's context
    assert np.array_equal(cam_env.observation()[AGENT], ref)
    other.close()
    assert np.array_equal(cam_env.observation()[AGENT], ref)


def test_gym_exposes_image_spaces(cam_gym):
    space = cam_gym.observation_space
    for key in (AGENT, WRIST):
        box = space[key]
        assert box.shape == (*SIZE, 3) and box.dtype == np.uint8
        assert box.low.min() == 0 and box.high.max() == 255
    obs, _ = cam_gym.reset(seed=1)
    assert obs in space
    obs, *_ = cam_gym.step(np.zeros(7, dtype=np.float32))
    assert obs in space


def test_no_gl_backend_fails_with_one_clear_line(monkeypatch):
    from robosuite.utils import binding_utils

    class Broken:
        def __init__(self, *args, **kwargs):
            raise RuntimeError("no display\nsecond line")

    with monkeypatch.context() as patch:
        patch.setattr(binding_utils, "GLContext", Broken)
        cameras.offscreen_gl_error.cache_clear()
        try:
            with pytest.raises(RuntimeError, match="MUJOCO_GL=") as info:
                make_env("lift", cameras=("agentview",))
        finally:
            cameras.offscreen_gl_error.cache_clear()
    message = str(info.value)
    assert "\n" not in message and "no display" in message and "osmesa" in message


def test_images_are_robosuites_raw_opengl_frame_flipped_top_row_first(cam_env):
    """Ground truth for every image convention here (LIBERO export, OpenVLA-OFT's rotation):
    our image is robosuite's own camera observable (``IMAGE_CONVENTION = "opengl"``) with its
    rows reversed, not mirrored or rotated."""
    import robosuite
    from robosuite import macros

    assert macros.IMAGE_CONVENTION == "opengl"
    obs = cam_env.reset(0)
    raw_env = robosuite.make(
        "Lift",
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        camera_names="agentview",
        camera_heights=SIZE[0],
        camera_widths=SIZE[1],
    )
    try:
        raw_env.reset()
        raw_env.sim.set_state_from_flattened(cam_env.sim.get_state().flatten())
        raw_env.sim.forward()
        raw = raw_env._get_observations(force_update=True)["agentview_image"]
    finally:
        raw_env.close()
    ours = obs[AGENT].astype(int)
    assert np.abs(ours - raw[::-1]).mean() < 1.0  # the same scene (the cube size may differ)
    assert np.abs(ours - raw).mean() > 10 * np.abs(ours - raw[::-1]).mean()
    assert np.abs(ours - raw[:, ::-1]).mean() > 10 * np.abs(ours - raw[::-1]).mean()
