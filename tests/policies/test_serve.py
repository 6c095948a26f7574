"""Our /act server: client <-> server round trips, sessions, auth, limits, CLI, expert policy.

Real uvicorn on 127.0.0.1 and real HTTP throughout; nothing binds a public address.
"""

import socket
import subprocess
import sys
import time

import httpx
import json_numpy
import numpy as np
import pytest

from crest_train.policies import POLICIES, ZeroPolicy
from crest_train.policies.remote import RemotePolicy, RemotePolicyError
from crest_train.policies.serve import (
    ServeError,
    check_bind,
    is_loopback,
    resolve_policy,
    start_server,
)

B, STEPS, CHUNK = 3, 11, 4


@pytest.fixture(scope="module")
def chunked_mlp(bc_data):
    from crest_train.policies.bc import train_bc

    policy = POLICIES.make(
        "crest_mlp", data=bc_data, chunk_size=CHUNK, n_action_steps=CHUNK, hidden_dims=(64, 64)
    )
    train_bc(policy, bc_data, steps=5, batch_size=64, progress=False)
    return policy


def rollout_obs(bc_data, seed=0):
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(bc_data["action"]), size=(STEPS, B))
    keys = ("observation.state", "observation.environment_state")
    return [{k: bc_data[k][r] for k in keys} for r in rows]


RESETS = {5: [1], 6: [0, 2]}  # step -> envs starting a new episode before acting


def drive(policy, obs_seq):
    policy.reset(B)
    out = []
    for t, obs in enumerate(obs_seq):
        if t in RESETS:
            policy.reset_envs(RESETS[t])
        out.append(policy.act(obs))
    return np.stack(out)


def test_round_trip_equals_in_process_inference(chunked_mlp, bc_data, tmp_path):
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    chunked_mlp.save(tmp_path / "ckpt")
    obs_seq = rollout_obs(bc_data)
    with start_server(str(tmp_path / "ckpt")) as server:  # a checkpoint dir, loaded
        client = POLICIES.make("remote", url=server.url)
        remote = drive(client, obs_seq)
        assert server.service.chunk == CHUNK and server.service.n_sessions == B
        assert client.health()["policy_id"] == chunked_mlp.policy_id
    # queries (chunk 4, 11 steps): env 0 at t=0,4,6,10; env 1 at 0,4,5,9; env 2 at 0,4,6,10
    assert client.requests == 12
    # in process, one env per batch (what the server computes): bit-identical
    for i in range(B):
        own = LeRobotPolicy(chunked_mlp.model, chunked_mlp.preprocessor, chunked_mlp.postprocessor)
        own.reset(1)
        for t, obs in enumerate(obs_seq):
            if i in RESETS.get(t, []):
                own.reset_envs([0])
            a = own.act({k: v[i : i + 1] for k, v in obs.items()})
            np.testing.assert_array_equal(remote[t, i], a[0])
    # in process over the batch of 3: equal up to float32 rounding of batched matmuls
    np.testing.assert_allclose(remote, drive(chunked_mlp, obs_seq), rtol=0, atol=1e-6)


def test_round_trip_zero_policy(bc_data):
    obs_seq = rollout_obs(bc_data)
    with start_server("zero") as server, RemotePolicy(server.url, max_workers=3) as client:
        remote = drive(client, obs_seq)
    np.testing.assert_array_equal(remote, drive(ZeroPolicy(), obs_seq))
    assert client.requests == STEPS * B  # unchunked: one request per env and step


def post(url, body, **kw):
    return httpx.post(url + "/act", content=json_numpy.dumps(body), timeout=10, **kw)


def obs_body(v, **extra):
    return {"observation.state": np.full(9, v, np.float32), **extra}


class Counter:
    """Stateful chunked test policy: chunk k of an episode is [k*10 + j + state[0]]."""

    policy_id = "counter"
    n_action_steps = 3

    def reset(self, n_envs=1):
        self.t = 0

    def act(self, obs):
        x = obs["observation.state"][:, :1]
        if x[0, 0] < 0:
            raise RuntimeError("negative state")
        out = np.repeat(self.t + x, 7, axis=1).astype(np.float32)
        self.t += 1
        return out


def test_sessions_resets_stateless_and_lru():
    with start_server(Counter(), max_sessions=2) as server:
        a = json_numpy.loads(post(server.url, obs_body(0.5, session="a")).text)
        assert a.shape == (3, 7) and a[:, 0].tolist() == [0.5, 1.5, 2.5]
        b = json_numpy.loads(post(server.url, obs_body(0.0, session="b")).text)
        assert b[:, 0].tolist() == [0, 1, 2]  # its own state
        a2 = json_numpy.loads(post(server.url, obs_body(0.0, session="a")).text)
        assert a2[:, 0].tolist() == [3, 4, 5]  # continues
        a3 = json_numpy.loads(post(server.url, obs_body(0.0, session="a", reset=True)).text)
        assert a3[:, 0].tolist() == [0, 1, 2]
        for _ in range(2):  # no session: a fresh state every time
            anon = json_numpy.loads(post(server.url, obs_body(0.0)).text)
            assert anon[:, 0].tolist() == [0, 1, 2]
        post(server.url, obs_body(0.0, session=7))  # "b" is least recently used -> dropped
        assert server.service.n_sessions == 2
        b2 = json_numpy.loads(post(server.url, obs_body(0.0, session="b")).text)
        assert b2[:, 0].tolist() == [0, 1, 2]
        # OpenVLA-OFT's double encoding is answered double-encoded
        enc = post(server.url, {"encoded": json_numpy.dumps(obs_body(1.0))})
        np.testing.assert_array_equal(json_numpy.loads(enc.json())[:, 0], [1, 2, 3])


def test_policy_exception_answers_error_and_client_raises():
    with start_server(Counter()) as server:
        r = post(server.url, obs_body(-1.0))
        assert r.status_code == 200 and r.json() == "error"  # as OpenVLA-OFT's deploy.py
        client = RemotePolicy(server.url)
        with pytest.raises(RemotePolicyError) as err:
            client.act({"observation.state": np.full((1, 9), -1.0, np.float32)})
    reason = "RuntimeError: negative state"  # our server says why (X-Crest-Error)
    assert str(err.value) == f"server at {server.url} answered 'error' for /act: {reason}"


def test_malformed_bodies_are_400_one_line():
    with start_server(ZeroPolicy()) as server:
        url = server.url + "/act"
        cases = [
            b"{not json",
            b'["a", "list"]',
            b'{"instruction": "no observation"}',
            b'{"observation.state": {"__numpy__": "!!", "dtype": "<f4", "shape": [2]}}',
            b'{"observation.state": {"__numpy__": "AAAA", "dtype": "|O", "shape": [1]}}',
            b'{"observation.state": [1, 2], "reset": "yes"}',
            b'{"encoded": 3}',
        ]
        for raw in cases:
            r = httpx.post(url, content=raw, timeout=10)
            assert r.status_code == 400, raw
            msg = r.json()["error"]
            assert msg.startswith("malformed body: ") and "\n" not in msg
        # a bad observation value: one line starting with its key (test_serve_inputs.py)
        r = httpx.post(url, content=b'{"observation.state": ["a", "b"]}', timeout=10)
        assert r.status_code == 400
        assert r.json()["error"] == (
            "observation.state: expected finite float array, got a list holding str"
        )


def test_body_limit_is_413():
    with start_server(ZeroPolicy(), max_body_bytes=2000) as server:
        assert post(server.url, obs_body(0.0)).status_code == 200
        big = {"observation.state": np.zeros(5000, np.float32)}
        r = post(server.url, big)
        assert r.status_code == 413 and "limit of 2000" in r.json()["error"]

        def chunks():  # no Content-Length: the streamed size is checked
            yield b'{"observation.state": ['
            for _ in range(500):
                yield b"0.0, " * 10
            yield b"0.0]}"

        r = httpx.post(server.url + "/act", content=chunks(), timeout=10)
        assert r.status_code == 413


def test_token_required_and_checked():
    with start_server(ZeroPolicy(), token="s3cret") as server:
        assert post(server.url, obs_body(0.0)).status_code == 401
        bad = {"Authorization": "Bearer nope"}
        assert post(server.url, obs_body(0.0), headers=bad).status_code == 401
        assert httpx.get(server.url + "/health").status_code == 401
        ok = {"Authorization": "Bearer s3cret"}
        assert post(server.url, obs_body(0.0), headers=ok).status_code == 200
        state = {"observation.state": np.zeros((1, 9), np.float32)}
        assert RemotePolicy(server.url, token="s3cret").act(state).shape == (1, 7)
        with pytest.raises(RemotePolicyError, match=r"refused /act: HTTP 401: .*bearer token"):
            RemotePolicy(server.url).act(state)


def test_non_loopback_bind_needs_a_token():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
    check_bind("127.0.0.1", None)
    check_bind("0.0.0.0", "t")
    with pytest.raises(ServeError, match="refusing to serve on 0.0.0.0 without a token"):
        check_bind("0.0.0.0", None)
    with pytest.raises(ServeError, match="without a token"):
        start_server(ZeroPolicy(), host="0.0.0.0")  # refused before binding


def test_resolve_policy_names():
    assert isinstance(resolve_policy("zero"), ZeroPolicy)
    with pytest.raises(ServeError, match="neither a checkpoint directory nor a registry name"):
        resolve_policy("nope")
    with pytest.raises(ServeError, match="cannot be served"):
        resolve_policy("expert")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_help_refusal_and_serving():
    cmd = [sys.executable, "-m", "crest_train.policies.serve"]
    out = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--max-body-bytes" in out.stdout and "--token" in out.stdout
    assert "--convention {libero,raw}" in out.stdout
    env = {"PATH": "", "HF_HUB_OFFLINE": "1"}
    out = subprocess.run(
        [*cmd, "--policy", "zero", "--host", "0.0.0.0"], capture_output=True, text=True, env=env
    )
    assert out.returncode == 2 and out.stderr.strip().startswith("error: refusing to serve")
    port = free_port()
    proc = subprocess.Popen(
        [*cmd, "--policy", "zero", "--port", str(port), "--log-level", "warning"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).json()
                break
            except httpx.TransportError:
                assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
                time.sleep(0.2)
        assert health["policy_id"] == "zero" and health["chunk"] == 1
        client = RemotePolicy(f"http://127.0.0.1:{port}", n_envs=2)
        action = client.act({"observation.state": np.ones((2, 9))})
        assert action.shape == (2, 7) and not action.any()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_expert_policy_from_registry():
    from crest_train.tasks import make_env, make_expert

    envs = [make_env("lift"), make_env("lift")]
    try:
        for e, s in zip(envs, (0, 1), strict=True):
            e.reset(seed=s)
        policy = POLICIES.make("expert", envs=envs)
        assert policy.policy_id == "expert-lift"
        policy.reset(2)
        obs = {"observation.state": np.stack([e.observation()["observation.state"] for e in envs])}
        actions = policy.act(obs)
        ref = make_expert("lift")
        ref.reset()
        assert actions.shape == (2, 7)
        np.testing.assert_array_equal(actions[1], ref.action(envs[1]).astype(np.float32))
        with pytest.raises(ValueError, match="no expert for task 'foo'"):
            POLICIES.make("expert", envs=envs, task="foo")
    finally:
        for e in envs:
            e.close()
