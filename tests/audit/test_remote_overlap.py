"""Remote policies overlapped with simulation: lockstep rows, whatever the server's timing.

With a policy that overlaps (``RemotePolicy``), ``run_batch`` steps the envs that have actions
queued while other envs' requests are in flight. Each env's actions come only from its own
chunks, asked with its own observation, so its trajectory is the lockstep one. Checked on lift
(real MuJoCo) against a real server (the project's FastAPI app, uvicorn on 127.0.0.1, real
json_numpy): a per-session stateful policy behind it, random delays per request (drawn in
arrival order, so the answers come back in a different order every run) and chunks of
different lengths per env and request. The rows, every executed action, the final simulator
states and every request each session received must be the lockstep ones, bitwise; so must job
errors (at start and mid-rollout), an outage's transient rows and the images sent on query.
"""

import functools
import json
import threading
import time
from collections import defaultdict

import json_numpy
import numpy as np
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from crest_train.audit.rollout import Job, LocalEnvs, overlaps, run_batch, run_jobs
from crest_train.envs import cameras
from crest_train.policies.conventions import ConventionPolicy
from crest_train.policies.remote import RemotePolicy, RemotePolicyError
from crest_train.policies.serve import PolicyService, make_app, start_app
from crest_train.tasks import make_env

N_ENVS = 4
HORIZONS = (23, 17, 30, 12, 19, 26, 9)
"""Seven jobs: two batches of four envs (the second short), staggered ends, mid-chunk too."""
FAMILIES = (("none", 0.0), ("robot_joint", 0.05), ("object_xy", 0.01), ("robot_joint", 0.02))
CAMERAS, SIZE = ("agentview", "wrist"), 32
IMAGE_KEYS = tuple(cameras.image_key(c) for c in CAMERAS)


def chunk_len(session: str, n: int) -> int:
    """K of a session's ``n``-th request (1-based): 1..5, differing by env and request."""
    env = int(session.rsplit("/", 1)[1])
    return 1 + (3 * env + 2 * n) % 5


class Reactive:
    """A per-session stateful policy: ``0.5 tanh(W x + 0.3 sin(k))``.

    ``x``: the state (9), env state (10) and, where sent, each image's mean colour (3 per
    camera, in [0, 1]); ``k``: the actions given since ``reset``. A request carrying another
    step's observation, or a session's requests served out of order, changes the actions.
    """

    policy_id = "reactive"

    def __init__(self) -> None:
        self.k = 0

    def reset(self, n_envs: int = 1) -> None:
        self.k = 0

    def act(self, obs: dict) -> np.ndarray:
        feats = [obs["observation.state"][0], obs["observation.environment_state"][0]]
        feats += [obs[k][0].mean(axis=(0, 1)) / 255.0 for k in IMAGE_KEYS if k in obs]
        x = np.concatenate(feats).astype(np.float64)
        w = np.random.default_rng(x.size).normal(scale=0.5, size=(7, x.size))
        self.k += 1
        return (0.5 * np.tanh(w @ x + 0.3 * np.sin(self.k)))[None].astype(np.float32)


class JitteryService(PolicyService):
    """The project's service with a random delay per request and per-request chunk lengths.

    Records every request by session (``requests``: (observation, reset) in arrival order),
    the most requests inside ``infer`` at once (``peak``) and, per session, each request's
    (arrival, answer) ``time.monotonic()`` (``times``). ``slow``: session suffix -> delay in s
    that replaces the random one for that env.
    """

    def __init__(self, max_delay_s: float, min_delay_s: float = 0.0, seed: int = 0, slow=None):
        super().__init__(Reactive())
        self.delays = np.random.default_rng(seed)
        self.min_delay_s, self.max_delay_s = min_delay_s, max_delay_s
        self.slow = slow or {}
        self.requests: dict[str, list] = defaultdict(list)
        self.times: dict[str, list] = defaultdict(list)
        self.busy = self.peak = 0
        self._count = threading.Lock()

    def infer(self, obs, session, reset):
        arrival = time.monotonic()
        with self._count:
            self.busy += 1
            self.peak = max(self.peak, self.busy)
            self.requests[session].append((obs, reset))
            n = len(self.requests[session])
            delay = self.delays.uniform(self.min_delay_s, self.max_delay_s)
        delay = self.slow.get(session.rsplit("/", 1)[1], delay)
        try:
            time.sleep(delay)  # outside the service's lock: requests overlap here
            with self._lock:
                policy = self._session(session, reset)
                chunk = [policy.act(obs)[0] for _ in range(chunk_len(session, n))]
            return np.stack(chunk)
        finally:
            with self._count:
                self.busy -= 1
                self.times[session].append((arrival, time.monotonic()))

    def by_env(self) -> dict[str, list]:
        """The requests keyed by env index (session ids differ per client object)."""
        return {s.rsplit("/", 1)[1]: r for s, r in self.requests.items()}


class Faulty:
    """A lift env whose ``after``-th step since its last restore raises (a job's own error)."""

    def __init__(self, env, after: int):
        self.env, self.after, self.steps = env, after, 0

    def restore(self, state):
        self.steps = 0
        return self.env.restore(state)

    def step(self, action, **kwargs):
        self.steps += 1
        if self.steps == self.after:
            raise RuntimeError("actuator fault")
        return self.env.step(action, **kwargs)

    def __getattr__(self, name):
        return getattr(self.env, name)


class Recorded(LocalEnvs):
    """Envs in this process recording every step: env -> [(t, action, monotonic time)]."""

    def __init__(self, envs):
        super().__init__(envs)
        self.log: dict[int, list] = defaultdict(list)

    def step(self, indices, actions, t, images=None):
        for i, a in zip(indices, actions, strict=True):
            self.log[i].append((t, np.array(a), time.monotonic()))
        if images is None:
            return super().step(indices, actions, t)
        return super().step(indices, actions, t, images)


def _same(a: list[dict], b: list[dict]) -> bool:
    """Equal as written to rows.jsonl (JSON, so NaN measurements compare equal)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _same_requests(a: dict[str, list], b: dict[str, list]) -> bool:
    """Every env's requests, in order: the same observation arrays and ``reset`` flags."""
    if sorted(a) != sorted(b):
        return False
    for env in a:
        if len(a[env]) != len(b[env]):
            return False
        for (obs, reset), (ref, ref_reset) in zip(a[env], b[env], strict=True):
            if reset != ref_reset or sorted(obs) != sorted(ref):
                return False
            if not all(np.array_equal(obs[k], ref[k]) for k in ref):
                return False
    return True


def _actions(log: dict[int, list]) -> dict[int, list]:
    return {i: [(t, a.tobytes()) for t, a, _ in steps] for i, steps in log.items()}


@pytest.fixture(scope="module")
def lift():
    envs = [make_env("lift") for _ in range(N_ENVS)]
    yield envs
    for env in envs:
        env.close()


@pytest.fixture(scope="module")
def start(lift):
    lift[0].reset(1)
    return lift[0].snapshot()  # one model: no recompile between jobs


def _jobs(start, horizons=HORIZONS) -> list[Job]:
    out = []
    for k, horizon in enumerate(horizons):
        family, sigma = FAMILIES[k % len(FAMILIES)]
        key = {"state_id": "s1", "family": family, "sigma": sigma, "seed_idx": k}
        out.append(Job(key, start, family, sigma, 100 + k, horizon))
    return out


def _audit(envs, jobs, service, overlap, render="on_query", **client):
    """(rows, executed actions, final states, requests by env, step log) of one audit."""
    backend = Recorded(envs)
    with start_app(make_app(service)) as server:
        policy = RemotePolicy(server.url, convention="raw", n_envs=len(envs), **client)
        rows = list(run_jobs(backend, policy, jobs, progress=False, overlap=overlap, render=render))
        assert not any(policy.in_flight(i) for i in range(len(envs)))  # nothing left out
        policy.close()
    finals = [env.flat_state() for env in envs]
    return rows, _actions(backend.log), finals, service.by_env(), backend.log


def test_rows_actions_states_and_requests_are_the_lockstep_ones(lift, start):
    """Random delays, chunks of 1..5 per env and request, 3 in flight: lockstep, bitwise."""
    envs = [*lift[:3], Faulty(lift[3], after=7)]  # env 3's job errors at step 6 (7th step)
    jobs = _jobs(start)
    jobs[5] = Job({**jobs[5].key, "family": "nope"}, start, "nope", 0.1, 105, 26)  # start error
    ref = _audit(envs, jobs, JitteryService(0.0), overlap=False, max_workers=3)
    got = {
        seed: _audit(envs, jobs, JitteryService(0.012, seed=seed), overlap=True, max_workers=3)
        for seed in (1, 2)
    }
    rows = ref[0]
    assert len(rows) == len(jobs) == 7
    assert [r["steps"] for r in rows] == [23, 17, 30, 6, 19, 0, 9]
    assert (
        rows[3]["status"] == "error" and rows[3]["error"] == "step 6: RuntimeError: actuator fault"
    )
    assert rows[5]["status"] == "error" and rows[5]["error"].startswith("start: ")
    assert sum(len(r) for r in ref[3].values()) > 2 * len(jobs)  # several chunks per job
    for seed, (g_rows, g_actions, g_finals, g_requests, _) in got.items():
        assert _same(g_rows, rows), seed  # every field of every row
        assert g_actions == ref[1], seed  # each env's (step, action) sequence, bitwise
        assert all(np.array_equal(a, b) for a, b in zip(g_finals, ref[2], strict=True)), seed
        assert _same_requests(g_requests, ref[3]), seed  # what each session was sent


def test_envs_step_while_another_envs_request_is_in_flight(lift, start):
    """Env 0's server answers in 0.4 s: the others step meanwhile (lockstep: they wait)."""
    jobs = _jobs(start, (16, 16, 16, 16))
    counts = {}
    for overlap in (False, True):
        service = JitteryService(0.0, slow={"0": 0.4})
        *_, log = _audit(lift, jobs, service, overlap=overlap, max_workers=4)
        t0, t1 = service.times[_env0(service)][0]  # env 0's first request: arrival, answer
        counts[overlap] = sum(t0 < when < t1 for i in (1, 2, 3) for _, _, when in log[i])
    assert counts[False] == 0  # lockstep: every env waits for env 0's first chunk
    assert counts[True] >= 3 * 4  # overlapped: the others run through their chunks


def _env0(service: JitteryService) -> str:
    (session,) = [s for s in service.times if s.endswith("/0")]
    return session


def test_requests_go_out_concurrently_up_to_max_workers(lift, start):
    """Requests held 0.1 s each: 3 at once at the server with max_workers=3, never 4."""
    jobs = _jobs(start, (6, 6, 6, 6))
    for max_workers in (1, 3):
        service = JitteryService(0.1, min_delay_s=0.1)
        rows, *_ = _audit(lift, jobs, service, overlap=True, max_workers=max_workers)
        assert [r["steps"] for r in rows] == [6] * 4
        assert service.peak == max_workers


class Outage:
    """A stub ``/act`` app over a ``JitteryService``: 503 or ``"error"`` on chosen requests.

    ``fail``: (env index, request number (1-based)) -> ``"503"`` or ``"error"``.
    """

    def __init__(self, service: JitteryService, fail: dict):
        self.service, self.fail, self.calls = service, fail, defaultdict(int)
        self.app = FastAPI()
        self.app.post("/act")(self.act)

    async def act(self, request: Request):
        body = json_numpy.loads((await request.body()).decode())
        env = body["session"].rsplit("/", 1)[1]
        self.calls[env] += 1
        what = self.fail.get((int(env), self.calls[env]))
        if what == "503":
            return JSONResponse({"detail": "restarting"}, status_code=503)
        if what == "error":
            return JSONResponse("error")
        chunk = await run_in_threadpool(self.service.act, body)
        return Response(json_numpy.dumps(chunk), media_type="application/json")


def _outage_run(envs, jobs, fail, overlap, seed=0):
    stub = Outage(JitteryService(0.01, seed=seed), fail)
    backend = Recorded(envs)
    with start_app(stub.app) as server:
        policy = RemotePolicy(
            server.url, n_envs=len(envs), max_workers=3, tries=1, backoff_s=0.0, give_up_after=0
        )
        try:
            rows = run_batch(backend, policy, jobs, overlap=overlap)
        finally:
            left = [policy.in_flight(i) for i in range(len(envs))]
            calls = sum(stub.calls.values())
            time.sleep(0.1)
            assert sum(stub.calls.values()) == calls  # no request sent after the batch ended
            policy.close()
    assert not any(left)
    return rows, server.url


def _named(row: dict, url: str) -> dict:
    """The row with its server's url (a free port, per run) replaced by ``URL``."""
    return {**row, "error": row["error"].replace(url, "URL")}


def test_an_outage_gives_transient_rows_at_each_envs_own_step(lift, start):
    """Env 2's 3rd request is answered 503 (tries=1): the batch ends, redone on resume."""
    jobs = _jobs(start, (23, 17, 30, 12))
    ref, _ = _outage_run(lift, jobs, {}, overlap=False)
    lockstep, lockstep_url = _outage_run(lift, jobs, {(2, 3): "503"}, overlap=False)
    at = chunk_len("c/2", 1) + chunk_len("c/2", 2)  # env 2's queue ran empty at this step
    for seed in (1, 2):
        rows, url = _outage_run(lift, jobs, {(2, 3): "503"}, overlap=True, seed=seed)
        assert _same([_named(rows[2], url)], [_named(lockstep[2], lockstep_url)])  # lockstep's
        assert rows[2]["steps"] == at and rows[2]["transient"] is True
        assert rows[2]["error"].startswith(
            f"step {at}: server at {url} unreachable after 1 tries: HTTP 503: "
        )
        for row, good in zip(rows, ref, strict=True):  # the others: ended, or cut short
            if row.get("transient"):
                assert row["status"] == "error" and row["steps"] < good["steps"]
                assert row["error"].startswith(f"step {row['steps']}: server at {url} ")
            else:
                assert _same([row], [good])


def test_a_wrong_answer_stops_the_run_as_in_lockstep(lift, start):
    jobs = _jobs(start, (23, 17, 30, 12))
    for overlap in (False, True):
        with pytest.raises(RemotePolicyError, match=r"answered 'error' for /act") as err:
            _outage_run(lift, jobs, {(1, 2): "error"}, overlap=overlap)
        assert type(err.value) is RemotePolicyError  # not ServerUnavailable: the run stops


def test_only_the_remote_client_class_overlaps():
    client = RemotePolicy("http://127.0.0.1:1")
    assert overlaps(client)
    # a wrapper forwarding attributes (it maps each batch in act) must run in lockstep
    assert not overlaps(ConventionPolicy(client, "lerobot_libero"))
    client.close()


@pytest.mark.usefixtures("offscreen_gl")
def test_images_are_rendered_and_sent_on_query_as_in_lockstep(start):
    """Agentview + wrist at 32 px: same rows, requests (real images), renders as lockstep."""
    make = functools.partial(make_env, "lift", cameras=CAMERAS, camera_size=SIZE)
    envs = [make() for _ in range(3)]
    jobs = _jobs(start, (14, 11, 8))
    try:
        runs, renders = {}, {}
        for name, overlap, render in (
            ("lockstep", False, "on_query"),
            ("overlapped", True, "on_query"),
            ("every_step", True, "every_step"),
        ):
            before = sum(int(env.renders) for env in envs)
            service = JitteryService(0.01, seed=3)
            runs[name] = _audit(envs, jobs, service, overlap, render, max_workers=2)
            renders[name] = sum(int(env.renders) for env in envs) - before
    finally:
        for env in envs:
            env.close()
    ref = runs["lockstep"]
    for name in ("overlapped", "every_step"):
        rows, actions, finals, requests, _ = runs[name]
        assert _same(rows, ref[0]) and actions == ref[1], name
        assert all(np.array_equal(a, b) for a, b in zip(finals, ref[2], strict=True)), name
        assert _same_requests(requests, ref[3]), name
    bodies = [obs for reqs in ref[3].values() for obs, _ in reqs]
    assert len(bodies) > len(jobs)
    assert all(set(IMAGE_KEYS) <= set(obs) for obs in bodies)
    assert all(obs[k].std() > 5 for obs in bodies for k in IMAGE_KEYS)  # rendered, not zeros
    assert renders["overlapped"] == renders["lockstep"] == len(CAMERAS) * len(bodies)
    assert renders["every_step"] > 2 * renders["overlapped"]


def test_the_openvla_oft_client_submits_the_bodies_act_sends():
    """LIBERO convention (images, 8-D state, instruction, gripper mapping): submit == act."""
    from crest_train.policies.remote import OpenVLAOFTRemotePolicy

    rng = np.random.default_rng(4)
    steps, n = 5, 2
    quat = rng.normal(size=(steps, n, 4))
    state = np.concatenate(
        [rng.normal(size=(steps, n, 3)), quat / np.linalg.norm(quat, axis=-1, keepdims=True)]
        + [rng.uniform(0, 0.04, size=(steps, n, 2))],
        axis=-1,
    ).astype(np.float32)
    images = {k: rng.integers(0, 255, (steps, n, 16, 16, 3), dtype=np.uint8) for k in IMAGE_KEYS}
    batches = [
        {"observation.state": state[t], **{k: v[t] for k, v in images.items()}}
        for t in range(steps)
    ]
    app, seen = FastAPI(), []

    @app.post("/act")
    async def act(request: Request):
        body = json_numpy.loads((await request.body()).decode())
        seen.append(body)
        x = float(np.asarray(body["state"]).sum() + np.asarray(body["full_image"]).mean())
        chunk = [np.array([np.sin(x + k)] * 6 + [k % 2], np.float64) for k in range(3)]
        return Response(json_numpy.dumps(chunk), media_type="application/json")

    got = {}
    with start_app(app) as server:
        for mode in ("act", "submit"):
            seen.clear()
            client = OpenVLAOFTRemotePolicy(server.url, instruction="lift it", n_envs=n)
            actions = []
            for obs in batches:
                if mode == "act":
                    actions.append(client.act(obs))
                    continue
                for i in range(n):
                    if not client.queued(i):
                        client.submit(i, {k: v[i : i + 1] for k, v in obs.items()})
                while not all(client.queued(i) for i in range(n)):
                    client.collect(wait=True)
                actions.append(np.stack([client.pop(i) for i in range(n)]))
            client.close()
            got[mode] = np.stack(actions), sorted(json_numpy.dumps(b) for b in seen)
    assert len(got["act"][1]) == n * 2  # a request per env every 3 steps: steps 0 and 3
    np.testing.assert_array_equal(got["submit"][0], got["act"][0])
    assert got["submit"][1] == got["act"][1]  # the same bodies, bitwise (no session ids)
    assert set(np.unique(got["act"][0][..., -1])) == {-1.0, 1.0}  # OFT gripper mapped
