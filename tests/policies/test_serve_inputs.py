"""Server input checks at the border (#19 item 6): raw HTTP bodies written to the protocol.

Real uvicorn on 127.0.0.1; bodies are built by hand (json_numpy arrays or plain JSON bytes),
never by our client, in both conventions (ours, ``raw``, and OpenVLA-OFT's, ``libero``).
"""

import json
import logging
from contextlib import nullcontext
from types import SimpleNamespace

import httpx
import json_numpy
import numpy as np
import pytest

from crest_train.policies import POLICIES
from crest_train.policies.remote import RemotePolicy, RemotePolicyError
from crest_train.policies.serve import ERROR_HEADER, start_server

STATE, ENV = "observation.state", "observation.environment_state"


@pytest.fixture(scope="module")
def mlp(bc_data):
    """An untrained crest_mlp reading state (9,) and environment state (10,)."""
    return POLICIES.make("crest_mlp", data=bc_data, hidden_dims=(8,))


def post(url, body):
    content = body if isinstance(body, bytes) else json_numpy.dumps(body)
    return httpx.post(url + "/act", content=content, timeout=10)


def good(**changes):
    body = {STATE: np.zeros(9, np.float32), ENV: np.full(10, 0.3, np.float32)}
    return {**body, **changes}


def with_nan(n, i, value=np.nan, dtype=np.float32):
    x = np.zeros(n, dtype)
    x[i] = value
    return x


EXPECT_STATE = f"{STATE}: expected finite float array of shape (9,), got "
EXPECT_ENV = f"{ENV}: expected finite float array of shape (10,), got "
RAW_CASES = [
    (good(**{STATE: with_nan(9, 3)}), EXPECT_STATE + "1 NaN (first at flat index 3)"),
    (good(**{STATE: with_nan(9, 0, np.inf)}), EXPECT_STATE + "1 inf (first at flat index 0)"),
    (good(**{STATE: with_nan(9, 8, -np.inf, np.float64)}), EXPECT_STATE + "1 inf (first at"),
    (good(**{STATE: with_nan(9, 2, 1e39, np.float64)}), EXPECT_STATE + "1 beyond float32's range"),
    (good(**{STATE: np.zeros(9, bool)}), EXPECT_STATE + "bool"),
    (good(**{STATE: np.zeros(9, np.complex128)}), EXPECT_STATE + "complex128"),
    (good(**{STATE: np.array(["a"] * 9)}), EXPECT_STATE + "<U1"),
    (good(**{STATE: np.zeros(8, np.float32)}), EXPECT_STATE + "shape (8,)"),
    (good(**{STATE: np.zeros((1, 9), np.float32)}), EXPECT_STATE + "shape (1, 9)"),
    (good(**{STATE: 0.0}), EXPECT_STATE + "shape ()"),
    (good(**{ENV: with_nan(10, 9)}), EXPECT_ENV + "1 NaN (first at flat index 9)"),
    (good(**{ENV: np.zeros(9, np.float32)}), EXPECT_ENV + "shape (9,)"),
    # plain JSON, no json_numpy: lists of numbers only
    (good(**{STATE: [0.0] * 8 + [True]}), EXPECT_STATE + "a list holding bool"),
    (good(**{STATE: ["0.1"] * 9}), EXPECT_STATE + "a list holding str"),
    (good(**{STATE: [[0.0] * 3, [0.0]]}), EXPECT_STATE + "a ragged list"),
    (good(**{STATE: {"x": 1}}), EXPECT_STATE + "dict"),
    (good(**{STATE: None}), EXPECT_STATE + "NoneType"),
    (good(**{STATE: "nan"}), EXPECT_STATE + "str"),
    # an observation the policy does not read is still checked (kind and finiteness)
    (good(**{"observation.extra": with_nan(2, 1)}), "observation.extra: expected finite float"),
    (
        good(**{"observation.images.agentview": np.zeros((4, 4, 3), np.float32)}),
        "observation.images.agentview: expected uint8 image of shape (H, W, 3), got float32",
    ),
]


def test_raw_convention_rejects_bad_observations_naming_the_key(mlp):
    assert len(RAW_CASES) == 20
    with start_server(mlp) as server:
        for body, expected in RAW_CASES:
            r = post(server.url, body)
            assert r.status_code == 400, (expected, r.text)
            msg = r.json()["error"]
            assert msg.startswith(expected), msg
            assert "\n" not in msg
        # a literal JSON NaN token (Python's json accepts it) is caught the same way
        raw = json.dumps({STATE: [0.0] * 8 + [float("nan")], ENV: [0.3] * 10}).encode()
        assert b"NaN" in raw
        r = post(server.url, raw)
        assert r.status_code == 400 and r.json()["error"].startswith(EXPECT_STATE + "1 NaN")
        # what passes: float32 / float64 arrays, and plain JSON lists of ints and floats
        for ok in (good(), good(**{STATE: np.zeros(9)}), good(**{STATE: [0] * 9, ENV: [0.3] * 10})):
            r = post(server.url, ok)
            assert r.status_code == 200, r.text
            chunk = json_numpy.loads(r.text)
            assert chunk.shape == (1, 7) and chunk.dtype == np.float32
            assert np.isfinite(chunk).all()
        # our client sees the same one line as a RemotePolicyError
        client = RemotePolicy(server.url)
        bad = {STATE: np.full((1, 9), np.nan, np.float32), ENV: np.zeros((1, 10), np.float32)}
        with pytest.raises(RemotePolicyError, match=r"HTTP 400: observation\.state: expected"):
            client.act(bad)


def oft(**changes):
    """OpenVLA-OFT's LIBERO body (+ the environment state our mlp also reads)."""
    body = {"state": np.zeros(8), "instruction": "pick", ENV: np.full(10, 0.3, np.float32)}
    return {**body, **changes}


EXPECT_OFT = "state: expected finite float array of shape (8,), got "
LIBERO_CASES = [
    (oft(state=with_nan(8, 1, dtype=np.float64)), EXPECT_OFT + "1 NaN (first at flat index 1)"),
    (oft(state=with_nan(8, 7, np.inf, np.float64)), EXPECT_OFT + "1 inf"),
    (oft(state=np.zeros(8, bool)), EXPECT_OFT + "bool"),
    (oft(state=np.zeros(8, np.complex64)), EXPECT_OFT + "complex64"),
    (oft(state=["0"] * 8), EXPECT_OFT + "a list holding str"),
    (oft(state=np.zeros(9)), EXPECT_OFT + "shape (9,)"),
    (oft(**{ENV: with_nan(10, 0)}), EXPECT_ENV + "1 NaN"),
    (oft(**{STATE: np.zeros(9, np.complex128)}), EXPECT_STATE + "complex128"),
    (oft(full_image=np.zeros((4, 4, 3), np.float32)), "full_image: expected uint8 image"),
    (oft(wrist_image=np.zeros((4, 4), np.uint8)), "wrist_image: expected uint8 image"),
]


class ImagePolicy:
    """Declares state (9,) and an 8x8 agentview image like a LeRobot config."""

    policy_id = "image-policy"
    config = SimpleNamespace(
        input_features={
            STATE: SimpleNamespace(type=SimpleNamespace(name="STATE"), shape=(9,)),
            "observation.images.agentview": SimpleNamespace(
                type=SimpleNamespace(name="VISUAL"), shape=(3, 8, 8)
            ),
        }
    )

    def reset(self, n_envs=1):
        pass

    def act(self, obs):
        return np.zeros((1, 7), np.float32)


def test_libero_convention_rejects_bad_observations_naming_the_key(mlp):
    assert len(LIBERO_CASES) == 10
    with start_server(mlp, convention="libero") as server:
        for body, expected in LIBERO_CASES:
            r = post(server.url, body)
            assert r.status_code == 400, (expected, r.text)
            msg = r.json()["error"]
            assert msg.startswith(expected) and "\n" not in msg, msg
        assert post(server.url, oft()).status_code == 200
    with start_server(ImagePolicy(), convention="libero") as server:
        image = np.zeros((8, 8, 3), np.uint8)
        assert post(server.url, {"state": np.zeros(8), "full_image": image}).status_code == 200
        r = post(server.url, {"state": np.zeros(8), "full_image": np.zeros((16, 16, 3), np.uint8)})
        assert r.status_code == 400
        assert r.json()["error"] == (
            "full_image (as observation.images.agentview): the served policy expects uint8 "
            "image of shape (8, 8, 3), got shape (16, 16, 3)"
        )
    with start_server(ImagePolicy()) as server:  # raw: the image key's own shape
        r = post(server.url, {STATE: np.zeros(9), "observation.images.agentview": image[:4]})
        assert r.status_code == 400 and r.json()["error"] == (
            "observation.images.agentview: expected uint8 image of shape (8, 8, 3), got shape "
            "(4, 8, 3)"
        )


class Raising:
    """A policy whose inference raises a two-line message."""

    policy_id = "raising"

    def reset(self, n_envs=1):
        pass

    def act(self, obs):
        raise RuntimeError("state out of range:\n  joint 3 = 7.2 rad")


def test_error_answer_carries_the_reason_in_log_and_header(caplog):
    reason = "RuntimeError: state out of range: joint 3 = 7.2 rad"
    for convention, body in (("raw", {STATE: np.zeros(9)}), ("libero", {"state": np.zeros(8)})):
        caplog.clear()
        with (
            caplog.at_level(logging.ERROR, logger="crest_train.policies.serve"),
            start_server(Raising(), convention=convention) as server,
        ):
            r = post(server.url, body)
            assert r.status_code == 200 and r.json() == "error"  # OpenVLA-OFT's answer, kept
            assert r.headers[ERROR_HEADER] == reason
            client = RemotePolicy(server.url, convention=convention, blind=True)
            warns = pytest.warns(UserWarning) if convention == "libero" else nullcontext()
            with pytest.raises(RemotePolicyError) as err, warns:  # libero: black images
                client.act({STATE: np.zeros((1, 9), np.float32)})
        assert str(err.value) == f"server at {server.url} answered 'error' for /act: {reason}"
        lines = [r.getMessage() for r in caplog.records if r.name == "crest_train.policies.serve"]
        assert lines == [f"policy raised on /act: {reason}"] * 2, convention
