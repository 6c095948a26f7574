"""Renderer settings (``render={"reflections", "shadows", "skybox"}``) at env level, real renders.

Reflections off changes lift's agentview image (the reflective table) and not the physics; the
same settings give the same image bitwise; the settings reach ``env_args`` only when they can
matter (cameras on, not robosuite's look); an unknown key or a non-bool is an error. No
timing here (speed is ``benchmarks/image_audit.py``'s).

Skipped when no offscreen GL context can be made (MUJOCO_GL=egl with a GPU, or libosmesa6).
"""

import numpy as np
import pytest

from crest_train.envs import cameras
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.tasks import make_env

AGENT = cameras.image_key("agentview")
SIZE = 48
DEFAULT = {"reflections": True, "shadows": True, "skybox": True}
NO_REFLECTIONS = {"reflections": False, "shadows": True, "skybox": True}


pytestmark = pytest.mark.usefixtures("offscreen_gl")


@pytest.fixture(scope="module")
def envs():
    built = {
        "default": make_env("lift", cameras=("agentview",), camera_size=SIZE),
        "no_reflections": make_env(
            "lift", cameras=("agentview",), camera_size=SIZE, render={"reflections": False}
        ),
        # the same settings spelled out in full: the same images
        "no_reflections_again": make_env(
            "lift", cameras=("agentview",), camera_size=SIZE, render=NO_REFLECTIONS
        ),
    }
    yield built
    for env in built.values():
        env.close()


@pytest.fixture(scope="module")
def observations(envs):
    """Each env reset to seed 4, then two steps of one action: {name: [obs x 3]}."""
    action = np.array([0.3, -0.2, -0.4, 0.0, 0.0, 0.1, 1.0])
    out = {}
    for name, env in envs.items():
        obs = [env.reset(4)]
        obs += [env.step(action) for _ in range(2)]
        out[name] = obs
    return out


def test_settings_are_complete_and_checked(envs):
    assert envs["default"].render_settings == DEFAULT
    assert envs["no_reflections"].render_settings == NO_REFLECTIONS
    assert cameras.render_settings(None) == DEFAULT
    assert cameras.render_settings({"shadows": False, "skybox": False}) == {
        "reflections": True,
        "shadows": False,
        "skybox": False,
    }
    with pytest.raises(ValueError, match=r"unknown render setting\(s\) \['reflection'\]"):
        make_env("lift", render={"reflection": False})
    with pytest.raises(ValueError, match="known: reflections, shadows, skybox"):
        cameras.render_settings({"fog": True})
    with pytest.raises(ValueError, match="'shadows' must be a bool, got 'no'"):
        cameras.render_settings({"shadows": "no"})


def test_reflections_off_changes_the_image_not_the_physics(observations):
    default, off = observations["default"], observations["no_reflections"]
    assert len(default) == len(off) == 3
    for a, b in zip(default, off, strict=True):
        assert a[AGENT].shape == b[AGENT].shape == (SIZE, SIZE, 3)
        assert b[AGENT].std() > 5  # a scene, not a blank buffer
        changed = np.any(a[AGENT] != b[AGENT], axis=-1).mean()
        assert changed > 0.01  # the table's reflection is gone: a visible share of pixels
        assert np.array_equal(a[STATE_KEY], b[STATE_KEY])
        assert np.array_equal(a[ENV_STATE_KEY], b[ENV_STATE_KEY])


def test_same_settings_same_image_bitwise(envs, observations):
    off, again = observations["no_reflections"], observations["no_reflections_again"]
    for a, b in zip(off, again, strict=True):
        assert np.array_equal(a[AGENT], b[AGENT])
    # and one env renders the same image again (the flags are re-applied, not drifting)
    env = envs["no_reflections"]
    assert np.array_equal(env.observation()[AGENT], off[-1][AGENT])
    assert np.array_equal(envs["default"].observation()[AGENT], observations["default"][-1][AGENT])


def test_env_args_record_settings_only_when_they_matter(envs):
    assert "render" not in envs["default"].env_args()["env_kwargs"]  # old args unchanged
    args = envs["no_reflections"].env_args()
    assert args["env_kwargs"]["render"] == NO_REFLECTIONS
    state_only = make_env("lift", render={"reflections": False})  # no cameras: nothing to record
    assert state_only.render_settings == NO_REFLECTIONS
    assert "render" not in state_only.env_args()["env_kwargs"]
    state_only.close()
    from crest_train.tasks import env_from_env_args

    rebuilt = env_from_env_args(args, cameras=("agentview",), camera_size=SIZE)
    try:
        assert rebuilt.render_settings == NO_REFLECTIONS
        assert rebuilt.env_args() == args
    finally:
        rebuilt.close()


def test_libero_env_takes_the_settings_and_renders_only_what_is_read():
    """LiberoEnv (its own ``__init__``, ``observation``): settings, env_args, no settle renders."""
    pytest.importorskip("libero", reason="needs the libero extra (uv sync --extra libero)")
    env = make_env(
        "libero_goal/0", cameras=("agentview",), camera_size=SIZE, render={"reflections": False}
    )
    try:
        assert env.render_settings == NO_REFLECTIONS
        assert env.env_args()["env_kwargs"]["render"] == NO_REFLECTIONS
        obs = env.reset(3)  # a fresh start: OFT's settle steps, then one observation
        assert env.renders == 1  # the settle steps render nothing (nobody reads them)
        assert obs[AGENT].shape == (SIZE, SIZE, 3) and obs[AGENT].std() > 5
        n_env_state = obs[ENV_STATE_KEY].shape
        plain = env.step(np.zeros(7), images=False)
        assert list(plain) == [STATE_KEY, ENV_STATE_KEY] and env.renders == 1
        assert plain[ENV_STATE_KEY].shape == n_env_state  # the articulations still appended
        with env.without_images():
            assert AGENT not in env.observation()
        assert AGENT in env.observation() and env.renders == 2
    finally:
        env.close()
