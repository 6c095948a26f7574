"""Our server in OpenVLA-OFT's LIBERO convention, driven by the OpenVLA-OFT client.

Real uvicorn on 127.0.0.1, real HTTP and json_numpy; the served policy is a tiny crest_mlp.
"""

from types import SimpleNamespace

import httpx
import json_numpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from crest_train.policies import POLICIES, ZeroPolicy
from crest_train.policies.remote import (
    OpenVLAOFTRemotePolicy,
    RemotePolicyError,
    axisangle2quat,
    env_gripper_to_libero,
    libero_gripper_to_env,
    libero_state,
    quat2axisangle,
    state_from_libero,
)
from crest_train.policies.serve import start_server

B, STEPS, CHUNK = 3, 11, 4
RESETS = {5: [1], 6: [0, 2]}  # step -> envs starting a new episode before acting
BLIND = pytest.mark.filterwarnings("ignore:no observation.images")
"""State-only clients (``blind=True``): black images, said once."""
ACTION_ATOL = 1e-6
"""Client -> libero server -> client vs in-process (batched) ``act``: measured max |diff|
2.4e-7 over 3 policies x 3 observation sequences; the raw protocol measures the same 2.4e-7
(float32 rounding of batched vs per-env matmuls); libero vs raw server <= 2.4e-7 (the float32
quaternion through axis-angle and back); the gripper mapping itself is bit-exact."""


@pytest.fixture(scope="module")
def chunked_mlp(bc_data):
    from crest_train.policies.bc import train_bc

    policy = POLICIES.make(
        "crest_mlp", data=bc_data, chunk_size=CHUNK, n_action_steps=CHUNK, hidden_dims=(64, 64)
    )
    train_bc(policy, bc_data, steps=5, batch_size=64, progress=False)
    return policy


def env_like_obs(bc_data, seed=0):
    """STEPS batches of B observations with float32 unit quaternions, w in [-0.5, 1].

    (The envs' EEF quaternions have |w| ~ 0.01: the gripper points down.)
    """
    rng = np.random.default_rng(seed)
    out = []
    for t in range(STEPS):
        rows = rng.integers(0, len(bc_data["action"]), size=B)
        quat = Rotation.random(B, random_state=seed * 100 + t).as_quat()
        quat[quat[:, 3] < -0.5] *= -1  # w ~ -1 is ill-conditioned in axis-angle (see below)
        quat = quat.astype(np.float32)
        state = bc_data["observation.state"][rows].copy()
        state[:, 3:7] = quat
        state[:, 7:9] = rng.uniform(-0.04, 0.04, size=(B, 2))
        env = bc_data["observation.environment_state"][rows]
        out.append({"observation.state": state, "observation.environment_state": env})
    return out


def drive(policy, obs_seq):
    policy.reset(B)
    out = []
    for t, obs in enumerate(obs_seq):
        if t in RESETS:
            policy.reset_envs(RESETS[t])
        out.append(policy.act(obs))
    return np.stack(out)


# --- pure conventions -------------------------------------------------------------------------


def test_gripper_server_then_client_is_the_identity():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, size=(1000, 7)).astype(np.float32)
    a[:6, -1] = [-1.0, 1.0, 0.0, 2**-29, -3e-8, np.nextafter(np.float32(1), np.float32(0))]
    oft = env_gripper_to_libero(a)
    assert oft.dtype == np.float64 and np.all((oft[:, -1] >= 0) & (oft[:, -1] <= 1))
    assert oft[:2, -1].tolist() == [1.0, 0.0]  # robosuite -1 (open) -> OFT 1; +1 (close) -> 0
    np.testing.assert_array_equal(libero_gripper_to_env(oft, binarize=False), a)  # bit-exact
    hard = libero_gripper_to_env(oft)
    np.testing.assert_array_equal(hard[:, :6], a[:, :6])
    np.testing.assert_array_equal(hard[:, -1], np.sign(a[:, -1]))
    # below 2**-29 the float64 (1 - g) / 2 rounds: off by < 2**-53 (here 1e-30 -> 0)
    tiny = libero_gripper_to_env(env_gripper_to_libero(np.full((1, 7), 1e-30)), binarize=False)
    assert abs(float(tiny[0, -1]) - 1e-30) < 2**-53


def test_state_from_libero_inverts_libero_state():
    from robosuite.utils.transform_utils import axisangle2quat as rs_axisangle2quat

    quat = Rotation.random(200, random_state=0).as_quat()  # xyzw, half of them with w < 0
    vec = quat2axisangle(quat)
    np.testing.assert_allclose(axisangle2quat(vec), quat, atol=1e-12)  # the sign of w is kept
    np.testing.assert_allclose(axisangle2quat(vec[7]), rs_axisangle2quat(vec[7]), atol=1e-15)
    assert axisangle2quat(np.zeros(3)).tolist() == [0.0, 0.0, 0.0, 1.0]
    rng = np.random.default_rng(1)
    state = np.concatenate(
        [rng.normal(size=(200, 3)), quat, rng.uniform(0, 0.04, (200, 2))], 1
    ).astype(np.float32)  # float32 quaternions are unit only up to rounding
    back = state_from_libero(libero_state(state))
    assert back.shape == (200, 9) and back.dtype == np.float32
    np.testing.assert_array_equal(back[:, :3], state[:, :3])
    np.testing.assert_array_equal(back[:, 7:], state[:, 7:])
    # axis-angle drops the norm of the float32 quaternion: ~1 ulp where w >= -0.5, but the
    # defect grows like 1 / sqrt(1 - w**2) towards w = -1 (angle -> 2 pi): 200k random
    # rotations gave 9e-8 for w >= -0.5, 4e-7 for w >= -0.9, 5e-4 for w < -0.999
    err = np.abs(back[:, 3:7] - state[:, 3:7]).max(1)
    w = state[:, 6]
    assert err[w >= -0.5].max() <= 1.2e-7 and err[w >= -0.9].max() <= 1e-6
    with pytest.raises(ValueError, match="8 values"):
        state_from_libero(np.zeros(9))


# --- round trips ------------------------------------------------------------------------------


@BLIND
def test_libero_round_trip_equals_in_process_inference(chunked_mlp, bc_data):
    obs_seq = env_like_obs(bc_data)
    local = drive(chunked_mlp, obs_seq)
    with start_server(chunked_mlp, convention="libero") as server:
        soft = OpenVLAOFTRemotePolicy(server.url, send_obs=True, binarize_gripper=False, blind=True)
        remote = drive(soft, obs_seq)
        assert soft.sessions and server.service.n_sessions == B  # send_obs: sessions on
        assert soft.health()["convention"] == "libero"
        hard = OpenVLAOFTRemotePolicy(server.url, send_obs=True, blind=True)  # binarised
        binarised = drive(hard, obs_seq)
    assert soft.requests == 12  # chunk 4, 11 steps with resets (as the raw round trip)
    np.testing.assert_allclose(remote, local, rtol=0, atol=ACTION_ATOL)
    np.testing.assert_array_equal(binarised[..., :6], remote[..., :6])
    np.testing.assert_array_equal(binarised[..., -1], np.sign(local[..., -1]))
    assert set(np.unique(binarised[..., -1])) <= {-1.0, 0.0, 1.0}


@BLIND
def test_body_lacking_a_feature_is_a_one_line_400(chunked_mlp, bc_data):
    obs = env_like_obs(bc_data)[0]
    with start_server(chunked_mlp, convention="libero") as server:
        client = OpenVLAOFTRemotePolicy(server.url, n_envs=B, blind=True)  # OFT's body
        with pytest.raises(RemotePolicyError) as err:
            client.act(obs)
        body = {"state": libero_state(obs["observation.state"][0]), "instruction": ""}
        r = httpx.post(server.url + "/act", content=json_numpy.dumps(body), timeout=10)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg == (
        f"server at {server.url} refused /act: HTTP 400: served policy {chunked_mlp.policy_id} "
        "needs observation.environment_state, absent from the body (an OpenVLA-OFT body "
        "carries only state, full_image and wrist_image; send it too (client send_obs=true, "
        "policy.send_obs=true))"
    )
    assert r.status_code == 400 and "needs observation.environment_state" in r.json()["error"]
    with start_server(chunked_mlp) as server:  # raw convention: the same check
        raw = {"observation.state": obs["observation.state"][0]}
        r = httpx.post(server.url + "/act", content=json_numpy.dumps(raw), timeout=10)
    assert r.status_code == 400 and "needs observation.environment_state" in r.json()["error"]


class Recorder:
    """Declares image inputs like a LeRobot config; records what the server feeds it."""

    policy_id = "recorder"
    config = SimpleNamespace(
        input_features={"observation.state": None, "observation.images.agentview": None}
    )
    seen: list = []

    def reset(self, n_envs=1):
        pass

    def act(self, obs):
        Recorder.seen.append(obs)
        return np.full((1, 7), 0.25, np.float32)


@BLIND
def test_images_are_unrotated_and_extra_observations_pass_through():
    rng = np.random.default_rng(0)
    agent = rng.integers(0, 255, size=(1, 64, 48, 3), dtype=np.uint8)
    state = np.array([[0.1, 0.2, 0.3, 0.0, 0.0, np.sin(0.3), np.cos(0.3), 0.01, -0.01]])
    obs = {
        "observation.state": state.astype(np.float32),
        "observation.images.agentview": agent,
        "observation.environment_state": np.arange(4, dtype=np.float32)[None],
    }
    Recorder.seen.clear()
    with start_server(Recorder(), convention="libero") as server:
        client = OpenVLAOFTRemotePolicy(
            server.url, send_obs=True, binarize_gripper=False, blind=True
        )
        action = client.act(obs)
    seen = Recorder.seen[0]
    assert set(seen) == set(obs)  # no wrist image: the policy does not read one
    np.testing.assert_array_equal(seen["observation.images.agentview"], agent)
    np.testing.assert_array_equal(
        seen["observation.environment_state"], obs["observation.environment_state"]
    )
    np.testing.assert_allclose(seen["observation.state"], obs["observation.state"], atol=1e-7)
    np.testing.assert_array_equal(action, np.full((1, 7), 0.25, np.float32))


def test_malformed_libero_bodies_are_400():
    with start_server(ZeroPolicy(), convention="libero") as server:
        state = np.zeros(8)
        cases = [  # (body, start of the one-line error)
            ({"instruction": "no state"}, "malformed body: "),
            ({"state": np.zeros(9)}, "state: expected finite float array of shape (8,)"),
            ({"state": np.full(8, np.nan)}, "state: expected finite float array of shape (8,)"),
            (
                {"state": state, "full_image": np.zeros((4, 4, 3), np.float32)},
                "full_image: expected uint8 image of shape (H, W, 3), got float32",
            ),
            (
                {"state": state, "wrist_image": np.zeros((4, 4), np.uint8)},
                "wrist_image: expected uint8 image",
            ),
            ({"state": state, "reset": "yes"}, "malformed body: "),
        ]
        for body, expected in cases:
            r = httpx.post(server.url + "/act", content=json_numpy.dumps(body), timeout=10)
            assert r.status_code == 400, body
            msg = r.json()["error"]
            assert msg.startswith(expected) and "\n" not in msg, msg
        ok = {"state": state, "full_image": np.zeros((4, 4, 3), np.uint8)}
        r = httpx.post(server.url + "/act", content=json_numpy.dumps(ok), timeout=10)
        chunk = json_numpy.loads(r.text)  # zero action, gripper 0 -> OFT's 0.5
        assert chunk.dtype == np.float64 and chunk.tolist() == [[0.0] * 6 + [0.5]]
