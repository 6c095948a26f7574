"""Demo images rendered afterwards from each frame's state: bitwise the live render, cached.

Skipped when no offscreen GL context can be made (set MUJOCO_GL=egl with a GPU, or install
libosmesa6 for MUJOCO_GL=osmesa).
"""

import dataclasses

import h5py
import numpy as np
import pytest

from crest_train.datasets.demo_images import (
    cache_key,
    demo_images_cached,
    with_images,
    write_cached_images,
)
from crest_train.datasets.generate import bc_arrays, concat_bc, record_expert_demo
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.tasks import make_env, make_expert

SIZE = 32
CAMS = ("agentview", "wrist")
AGENT, WRIST = "observation.images.agentview", "observation.images.wrist"
KEY = {"cameras": list(CAMS), "image_size": SIZE, "render": {}}


pytestmark = pytest.mark.usefixtures("offscreen_gl")


def cam_env():
    return make_env("lift", cameras=CAMS, camera_size=SIZE)


def _short(demo, n: int):
    """The demo's first ``n`` frames (a cheap demo for the cache tests)."""
    return dataclasses.replace(
        demo,
        name=f"{demo.name}_short",
        states=demo.states[:n],
        actions=demo.actions[:n],
        obs={k: v[:n] for k, v in demo.obs.items()},
        rewards=demo.rewards[:n],
        dones=demo.dones[:n],
    )


@pytest.fixture(scope="module")
def live():
    """One lift demo recorded with cameras (the images the policy saw live)."""
    env = cam_env()
    demo = record_expert_demo(env, make_expert("lift"), 3, "demo_0")
    env.close()
    assert demo is not None
    return demo


@pytest.fixture(scope="module")
def state_only():
    """The same seed's demo recorded state-only, as ``datasets.prepare`` records a run's."""
    env = make_env("lift")
    demo = record_expert_demo(env, make_expert("lift"), 3, "demo_0")
    env.close()
    return demo


@pytest.fixture(scope="module")
def rendered(state_only):
    return with_images([state_only], cam_env, progress=False)[0]


def test_images_rendered_from_states_equal_the_live_render_bitwise(live, state_only, rendered):
    # The physics does not depend on the cameras: same states and state obs as the live demo.
    np.testing.assert_array_equal(state_only.states, live.states)
    np.testing.assert_array_equal(state_only.obs[STATE_KEY], live.obs[STATE_KEY])
    assert AGENT not in state_only.obs  # the input is untouched (a copy is returned)
    assert set(rendered.obs) == {STATE_KEY, ENV_STATE_KEY, AGENT, WRIST}
    for key in (AGENT, WRIST):
        image = rendered.obs[key]
        assert image.dtype == np.uint8 and image.shape == (live.length, SIZE, SIZE, 3)
        diff = np.abs(image.astype(np.int16) - live.obs[key].astype(np.int16))
        assert int(diff.max()) == 0, f"{key}: max pixel difference {int(diff.max())}"
    # the frames differ over the episode (each frame's own state was rendered)
    assert not np.array_equal(rendered.obs[WRIST][0], rendered.obs[WRIST][-1])
    np.testing.assert_array_equal(rendered.obs[STATE_KEY], state_only.obs[STATE_KEY])
    assert rendered.states is state_only.states and rendered.actions is state_only.actions


def test_with_images_needs_an_env_with_cameras(state_only):
    with pytest.raises(ValueError, match="renders no camera"):
        with_images([state_only], lambda: make_env("lift"), progress=False)


def test_cache_reused_only_for_the_same_key(rendered, state_only, tmp_path):
    demo = _short(state_only, 3)
    path = tmp_path / "demo_images.hdf5"
    first = demo_images_cached([demo], cam_env, path, KEY, progress=False)[0]
    assert path.is_file() and not list(tmp_path.glob(".*partial*"))
    for key in (AGENT, WRIST):
        np.testing.assert_array_equal(first.obs[key], rendered.obs[key][:3])
    with h5py.File(path) as f:
        assert f.attrs["key"] == cache_key([demo], KEY)
        assert f["images/0"][AGENT].dtype == np.uint8

    def no_env():
        raise AssertionError("the cache should have been reused")

    again = demo_images_cached([demo], no_env, path, KEY, progress=False)[0]
    for key in (AGENT, WRIST):
        np.testing.assert_array_equal(again.obs[key], first.obs[key])
    # another key (image size), other demos or lengths: rendered again
    with pytest.raises(AssertionError, match="should have been reused"):
        demo_images_cached([demo], no_env, path, {**KEY, "image_size": 48}, progress=False)
    with pytest.raises(AssertionError, match="should have been reused"):
        demo_images_cached([_short(state_only, 2)], no_env, path, KEY, progress=False)
    moved = dataclasses.replace(demo, states=demo.states + 1e-9)  # same name, other states
    with pytest.raises(AssertionError, match="should have been reused"):
        demo_images_cached([moved], no_env, path, KEY, progress=False)
    # a miss re-renders into the same file, which then carries the new key
    small = demo_images_cached([_short(state_only, 2)], cam_env, path, KEY, progress=False)
    with h5py.File(path) as f:
        assert f.attrs["key"] == cache_key(small, KEY) != cache_key([demo], KEY)
        assert f["images/0"][WRIST].shape == (2, SIZE, SIZE, 3)


def test_cache_write_is_atomic(rendered, tmp_path):
    path = tmp_path / "demo_images.hdf5"
    good = _short(rendered, 3)
    write_cached_images(path, [good], KEY)
    before = path.read_bytes()
    bad = dataclasses.replace(good, name="bad", obs={**good.obs, AGENT: np.full((3,), "x")})
    with pytest.raises(ValueError):
        write_cached_images(path, [good, bad], {**KEY, "other": 1})  # fails after demo 0
    assert path.read_bytes() == before and not list(tmp_path.glob(".*partial*"))
    with pytest.raises(ValueError, match="key is not JSON-serialisable"):
        cache_key([good], {"x": object()})


def test_bc_arrays_keeps_images_uint8_and_names_a_missing_key(rendered, state_only):
    keys = (STATE_KEY, AGENT, WRIST)
    data = bc_arrays([rendered, rendered], keys)
    n = 2 * rendered.length
    assert data[AGENT].dtype == np.uint8 and data[AGENT].shape == (n, SIZE, SIZE, 3)
    assert data[STATE_KEY].dtype == np.float32 and data["action"].dtype == np.float32
    np.testing.assert_array_equal(data[WRIST][rendered.length :], rendered.obs[WRIST])
    as_float = dataclasses.replace(
        rendered, obs={**rendered.obs, AGENT: rendered.obs[AGENT].astype(np.float32)}
    )
    assert bc_arrays([as_float], keys)[AGENT].dtype == np.uint8  # a file's float images
    with pytest.raises(ValueError, match=r"demo 'demo_0' has no observation key '.*agentview'"):
        bc_arrays([rendered, state_only], keys)
    floated = {**data, AGENT: data[AGENT].astype(np.float32)}
    with pytest.raises(ValueError, match="images must all be uint8"):
        concat_bc(data, floated)
    assert concat_bc(data, data)[AGENT].dtype == np.uint8
