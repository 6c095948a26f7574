"""OpenVLA-OFT client: LIBERO conventions, open-loop chunks, retries and one-line errors.

Servers are real (uvicorn on 127.0.0.1, real HTTP, real json_numpy); the OpenVLA-OFT stand-in
below answers like ``vla-scripts/deploy.py`` (a list of K action arrays, or ``"error"``).
"""

import re
import socket
import time

import json_numpy
import numpy as np
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from scipy.spatial.transform import Rotation

from crest_train.policies import POLICIES
from crest_train.policies.remote import (
    OpenVLAOFTRemotePolicy,
    RemotePolicy,
    RemotePolicyError,
    libero_gripper_to_env,
    libero_state,
    oft_image,
    quat2axisangle,
)
from crest_train.policies.serve import start_app

K = 5


def oft_stub(chunk, fail_first=0):
    """An app answering like OpenVLA-OFT's server; records bodies; 503s the first calls."""
    app = FastAPI()
    app.state.bodies = []
    app.state.calls = 0

    @app.post("/act")
    async def act(request: Request):
        app.state.calls += 1
        if app.state.calls <= fail_first:
            return JSONResponse({"detail": "warming up"}, status_code=503)
        body = json_numpy.loads((await request.body()).decode())
        app.state.bodies.append(body)
        if body.get("instruction") == "fail":
            return "error"
        return Response(json_numpy.dumps([a for a in chunk]), media_type="application/json")

    return app


@pytest.fixture()
def chunk():
    rng = np.random.default_rng(0)
    c = rng.uniform(-1, 1, size=(K, 7)).astype(np.float32)
    c[:, -1] = [0.0, 1.0, 0.9, 0.2, 0.5]  # OFT gripper in [0, 1], 0 = close
    return c


def state_obs(b, rng):
    quat = Rotation.random(b, random_state=1).as_quat().astype(np.float32)  # xyzw
    pos = rng.normal(size=(b, 3)).astype(np.float32)
    grip = rng.uniform(0, 0.04, size=(b, 2)).astype(np.float32)
    return {
        "observation.state": np.concatenate([pos, quat, grip], 1),
        "observation.environment_state": rng.normal(size=(b, 10)).astype(np.float32),
    }


# --- pure conventions -------------------------------------------------------------------------


def test_oft_image_is_libero_raw_frame_turned_180_degrees():
    """OFT feeds raw[::-1, ::-1] (raw: OpenGL, bottom row first); ours is raw[::-1]."""
    raw = np.arange(4 * 3 * 3, dtype=np.uint8).reshape(4, 3, 3)
    ours = raw[::-1]
    out = oft_image(ours)
    assert out.shape == raw.shape and out.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(out, np.rot90(raw, 2))
    np.testing.assert_array_equal(oft_image(out), ours)  # its own inverse


def test_gripper_normalise_then_invert():
    a = np.zeros((5, 7), np.float32)
    a[:, -1] = [0.0, 1.0, 0.9, 0.2, 0.5]
    a[:, 0] = 0.3
    out = libero_gripper_to_env(a)
    # [0, 1] -> [-1, 1], sign, then flipped: OFT 0 (close) -> +1 close, 1 (open) -> -1 open
    assert out[:, -1].tolist() == [1.0, -1.0, -1.0, 1.0, 0.0]
    assert np.all(out[:, 0] == np.float32(0.3)) and np.all(
        a[:, -1] == np.float32([0.0, 1.0, 0.9, 0.2, 0.5])
    )
    soft = libero_gripper_to_env(a, binarize=False)
    np.testing.assert_allclose(soft[:, -1], [1.0, -1.0, -0.8, 0.6, 0.0], atol=1e-6)


def test_quat_to_axis_angle_matches_scipy_and_robosuite():
    from robosuite.utils.transform_utils import quat2axisangle as rs_quat2axisangle

    quats = Rotation.random(50, random_state=0).as_quat()  # xyzw
    quats[quats[:, 3] < 0] *= -1  # robosuite gives angles in [0, 2 pi]; scipy in [0, pi]
    np.testing.assert_allclose(
        quat2axisangle(quats), Rotation.from_quat(quats).as_rotvec(), atol=1e-9
    )
    q = Rotation.random(1, random_state=3).as_quat()[0] * -1
    np.testing.assert_allclose(quat2axisangle(q), rs_quat2axisangle(q.copy()), atol=1e-12)
    assert quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0])).tolist() == [0.0, 0.0, 0.0]


def test_libero_state_layout():
    s = np.array([0.1, 0.2, 0.3, 0.0, 0.0, np.sin(0.25), np.cos(0.25), 0.02, -0.02], np.float32)
    out = libero_state(s)
    assert out.shape == (8,) and out.dtype == np.float64
    np.testing.assert_allclose(out, [0.1, 0.2, 0.3, 0, 0, 0.5, 0.02, -0.02], atol=1e-6)
    with pytest.raises(ValueError, match="needs >= 9"):
        libero_state(np.zeros(7))


# --- against a live OpenVLA-OFT stand-in -------------------------------------------------------


def images(b, rng, size=32):
    return {
        "observation.images.agentview": rng.integers(0, 255, (b, size, size, 3), dtype=np.uint8),
        "observation.images.wrist": rng.integers(0, 255, (b, size, size, 3), dtype=np.uint8),
    }


def test_libero_open_loop_chunk_one_request_per_chunk(chunk):
    app = oft_stub(chunk)
    with start_app(app) as server:
        policy = POLICIES.make("openvla_oft_remote", url=server.url, instruction="lift the cube")
        assert isinstance(policy, OpenVLAOFTRemotePolicy)
        assert policy.policy_id == f"openvla_oft_remote@{server.url}"
        rng = np.random.default_rng(1)
        policy.reset(2)
        cams = images(2, rng, 256)
        got = []
        for t in range(K):
            obs = state_obs(2, rng) | cams
            if t == 0:
                first = obs
            got.append(policy.act(obs))
        assert policy.requests == 2 and len(app.state.bodies) == 2  # one per env for K steps
        expected = libero_gripper_to_env(chunk)
        for t in range(K):
            np.testing.assert_array_equal(got[t], np.stack([expected[t], expected[t]]))
        body = app.state.bodies[1]  # env 1's request, made at t = 0
        assert set(body) == {"full_image", "wrist_image", "state", "instruction"}  # OFT's keys
        assert body["instruction"] == "lift the cube"
        np.testing.assert_array_equal(
            body["full_image"], cams["observation.images.agentview"][1][:, ::-1]
        )
        np.testing.assert_array_equal(
            body["wrist_image"], cams["observation.images.wrist"][1][:, ::-1]
        )
        np.testing.assert_array_equal(body["state"], libero_state(first["observation.state"][1]))
        policy.act(state_obs(2, rng) | cams)  # queue ran dry
        assert policy.requests == 4
        policy.reset_envs([0])
        policy.act(state_obs(2, rng) | cams)
        assert policy.requests == 5  # only env 0 asked again
        policy.close()


def test_missing_images_or_instruction_stop_before_any_request(chunk):
    app = oft_stub(chunk)
    rng = np.random.default_rng(0)
    with start_app(app) as server:
        policy = OpenVLAOFTRemotePolicy(server.url, instruction="lift the cube")
        agent_only = state_obs(1, rng) | {
            "observation.images.agentview": images(1, rng)["observation.images.agentview"]
        }
        with pytest.raises(RemotePolicyError) as err:
            policy.act(agent_only)
        msg = str(err.value)
        assert msg.startswith("task.cameras: the observation lacks observation.images.wrist")
        assert "\n" not in msg
        with pytest.raises(RemotePolicyError, match="^task.cameras: .*agentview, .*wrist"):
            policy.probe(state_obs(1, rng))
        silent = OpenVLAOFTRemotePolicy(server.url)  # instruction "" (never filled)
        with pytest.raises(RemotePolicyError, match="^policy.instruction: empty"):
            silent.act(state_obs(1, rng) | images(1, rng))
        assert app.state.bodies == []  # nothing was sent
        # the explicit state-only opt-out: black 224x224 images, said once
        blind = OpenVLAOFTRemotePolicy(server.url, blind=True)
        with pytest.warns(UserWarning, match="black 224x224"):
            blind.act(state_obs(1, rng))
        body = app.state.bodies[-1]
        assert body["wrist_image"].shape == (224, 224, 3) and not body["wrist_image"].any()
        assert body["instruction"] == ""


def test_probe_checks_the_answer_and_leaves_queues_alone(chunk):
    rng = np.random.default_rng(0)
    obs = state_obs(2, rng) | images(2, rng)
    app = oft_stub(chunk)
    with start_app(app) as server:
        policy = OpenVLAOFTRemotePolicy(server.url, instruction="lift the cube", n_envs=2)
        out = policy.probe(obs)
        np.testing.assert_array_equal(out, libero_gripper_to_env(chunk))
        assert len(app.state.bodies) == 1 and policy.requests == 0
        np.testing.assert_array_equal(
            app.state.bodies[0]["full_image"], obs["observation.images.agentview"][0][:, ::-1]
        )
        policy.act(obs)
        assert policy.requests == 2  # the probe's chunk entered no queue
        with pytest.raises(RemotePolicyError, match=r"expected a \(8, 7\) action chunk"):
            OpenVLAOFTRemotePolicy(server.url, instruction="x", chunk=8).probe(obs)
    bad = {
        "wide": (oft_stub(np.zeros((8, 6), np.float32)), r"expected a \(K, 7\) .*\(8, 6\)"),
        "3-D": (oft_stub(np.zeros((2, 8, 7), np.float32)), r"expected a \(K, 7\) .*\(2, 8, 7\)"),
        "nan": (oft_stub(np.full((8, 7), np.nan, np.float32)), "non-finite"),
    }
    for name, (stub, pattern) in bad.items():
        with start_app(stub) as server:
            policy = OpenVLAOFTRemotePolicy(server.url, instruction="lift the cube")
            with pytest.raises(RemotePolicyError) as err:
                policy.probe(obs)
        msg = str(err.value)
        assert msg.startswith(f"policy.url: probe failed: server at {server.url}"), name
        assert re.search(pattern, msg) and "\n" not in msg, (name, msg)
    text = FastAPI()

    @text.post("/act")
    async def act(request: Request):
        return Response("<html>not json</html>", media_type="text/html")

    with start_app(text) as server, pytest.raises(RemotePolicyError) as err:
        OpenVLAOFTRemotePolicy(server.url, instruction="x").probe(obs)
    msg = str(err.value)
    assert msg.startswith(f"policy.url: probe failed: server at {server.url} sent a body that")
    assert "not JSON" in msg and "\n" not in msg


def test_server_error_answer_is_one_line_error(chunk):
    with start_app(oft_stub(chunk)) as server:
        policy = OpenVLAOFTRemotePolicy(server.url, instruction="fail", blind=True)
        with pytest.raises(RemotePolicyError) as err, pytest.warns(UserWarning):
            policy.act(state_obs(1, np.random.default_rng(0)))
    assert str(err.value) == f"server at {server.url} answered 'error' for /act"


def test_5xx_is_retried_with_backoff(chunk):
    app = oft_stub(chunk, fail_first=2)
    with start_app(app) as server:
        policy = RemotePolicy(server.url, convention="libero", tries=3, backoff_s=0.01, blind=True)
        with pytest.warns(UserWarning):
            policy.act(state_obs(1, np.random.default_rng(0)))
        assert app.state.calls == 3 and policy.requests == 1
        app.state.calls = -10  # 503 for 11 more calls
        policy.reset(1)
        with pytest.raises(RemotePolicyError, match=r"unreachable after 3 tries: HTTP 503"):
            policy.act(state_obs(1, np.random.default_rng(0)))


def test_unreachable_port_fails_after_n_tries_quickly():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    policy = RemotePolicy(f"http://127.0.0.1:{port}", tries=3, backoff_s=0.01, timeout_s=0.2)
    start = time.monotonic()
    with pytest.raises(RemotePolicyError) as err:
        policy.act(state_obs(1, np.random.default_rng(0)))
    assert time.monotonic() - start < 3.0
    msg = str(err.value)
    assert msg.startswith(f"server at http://127.0.0.1:{port} unreachable after 3 tries: Connect")
    assert "\n" not in msg


def test_wrong_chunk_width_is_an_error():
    with start_app(oft_stub(np.zeros((2, 8), np.float32))) as server:
        policy = OpenVLAOFTRemotePolicy(server.url, blind=True)
        wrong = pytest.raises(RemotePolicyError, match=r"expected a \(K, 7\) action chunk")
        with wrong, pytest.warns(UserWarning):
            policy.act(state_obs(1, np.random.default_rng(0)))


def test_batch_must_match_n_envs_and_convention_is_checked():
    with pytest.raises(ValueError, match="convention"):
        RemotePolicy("http://127.0.0.1:1", convention="foo")
    policy = RemotePolicy("http://127.0.0.1:1/act/", n_envs=2)
    assert policy.url == "http://127.0.0.1:1" and policy.policy_id == "remote@http://127.0.0.1:1"
    with pytest.raises(ValueError, match="n_envs=2"):
        policy.act(state_obs(3, np.random.default_rng(0)))
