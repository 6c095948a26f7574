"""Render on query: a rollout renders an env's cameras only where the policy will read them.

A chunked image policy (an untrained LeRobot ``crest_mlp`` over both cameras and the state, K
actions per model call, one queue per env) reads env ``i``'s images only when env ``i``'s queue
is empty (``LeRobotPolicy.needs_images``); ``run_batch`` asks ``needs_images()`` after each ``act``
and steps the other envs state-only, showing the policy zero images for them. The rows, the
actions and the final simulator states must be bitwise those of rendering every step, with
fewer renders (``env.renders``); a policy that claims not to read but reads sees the zeros and
acts differently (the check can fail). Lift, agentview + wrist at 32 px, real MuJoCo renders.

Skipped when no offscreen GL context can be made (MUJOCO_GL=egl with a GPU, or libosmesa6).
"""

import functools
import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

from crest_train.audit.executor import make_env_pool
from crest_train.audit.rollout import Job, LocalEnvs, run_batch, run_jobs, step_env
from crest_train.envs import ENV_STATE_KEY, STATE_KEY, cameras
from crest_train.policies.conventions import ConventionPolicy
from crest_train.policies.lerobot_policy import LeRobotPolicy
from crest_train.tasks import make_env

torch.set_num_threads(1)

CAMERAS, SIZE = ("agentview", "wrist"), 32
K, HORIZON, N_ENVS = 4, 14, 3
IMAGE_KEYS = tuple(cameras.image_key(c) for c in CAMERAS)
MAKE_CAM_LIFT = functools.partial(make_env, "lift", cameras=CAMERAS, camera_size=SIZE)


pytestmark = pytest.mark.usefixtures("offscreen_gl")


class Logged:
    """A policy that reads every step as far as the rollout knows (no ``needs_images``).

    Records the actions it gives: one list of (B, 7) arrays per batch (``reset``).
    """

    def __init__(self, inner):
        self.inner, self.policy_id, self.log = inner, inner.policy_id, []

    def reset(self, n_envs: int = 1) -> None:
        self.inner.reset(n_envs)
        self.log.append([])

    def act(self, obs):
        actions = self.inner.act(obs)
        self.log[-1].append(np.array(actions))
        return actions


class Says(Logged):
    """The policy's own ``needs_images`` (``LeRobotPolicy``'s: True where the queue is empty)."""

    def needs_images(self) -> np.ndarray:
        return self.inner.needs_images()


class Lies(Logged):
    """Claims never to read images after the start, but reads them at every chunk refill."""

    def needs_images(self) -> np.ndarray:
        return np.zeros(self.inner.n_envs, dtype=bool)


def _same(a: list[dict], b: list[dict]) -> bool:
    """Equal as written to rows.jsonl (JSON, so NaN measurements compare equal)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


@pytest.fixture(scope="module")
def envs():
    envs = [MAKE_CAM_LIFT() for _ in range(N_ENVS)]
    yield envs
    for env in envs:
        env.close()


@pytest.fixture(scope="module")
def jobs(envs):
    envs[0].reset(1)
    start = envs[0].snapshot()  # one model: no rebuild (and new GL context) between jobs
    families = (("none", 0.0), ("robot_joint", 0.05), ("object_xy", 0.01))
    out = []
    for s in range(2):
        for k, (family, sigma) in enumerate(families):
            key = {"state_id": "s1", "family": family, "sigma": sigma, "seed_idx": s}
            # staggered horizons: envs end at different steps, mid-chunk included
            out.append(Job(key, start, family, sigma, 100 * s + k, HORIZON - 3 * k))
    return out


def _executed(log: list[list[np.ndarray]], rows: list[dict]) -> np.ndarray:
    """The actions the envs executed, flat: batch b, step t, env i for t < its steps.

    (The policy also acts for envs whose job has ended; the rollout discards those.)
    """
    out = []
    for b, steps in enumerate(log):
        for t, actions in enumerate(steps):
            for i, row in enumerate(rows[b * N_ENVS : (b + 1) * N_ENVS]):
                if t < row["steps"]:
                    out.append(actions[i])
    return np.concatenate(out)


def _run(envs, policy, jobs, render):
    """(rows, executed actions, final flat states, renders) of one audit."""
    backend = envs if hasattr(envs, "renders") else LocalEnvs(envs)
    before = np.array(backend.renders())
    rows = list(run_jobs(backend, policy, jobs, progress=False, render=render))
    assert len(policy.log) == -(-len(jobs) // N_ENVS)  # one reset per batch
    finals = [env.flat_state() for env in envs] if isinstance(envs, list) else None
    renders = int((np.array(backend.renders()) - before).sum())
    return rows, _executed(policy.log, rows), finals, renders


@pytest.fixture(scope="module")
def data(envs):
    """BC data with rendered images: 12 frames of lift (reset 1, random moves), random labels."""
    env, rng = envs[1], np.random.default_rng(5)
    frames = [env.reset(1)]
    frames += [env.step(a) for a in rng.uniform(-0.6, 0.6, size=(11, 7))]
    out = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    out["action"] = rng.uniform(-1.0, 1.0, size=(len(frames), 7)).astype(np.float32)
    return out


def _model(data):
    """An untrained ``crest_mlp`` over both cameras and the state, chunks of K (seeded)."""
    return LeRobotPolicy.from_config("crest_mlp", data, seed=0, chunk_size=K, n_action_steps=K)


@pytest.fixture(scope="module")
def policy(data):
    """The model, truthful; every test resets it (its queues) through the rollout."""
    model = _model(data)
    assert set(IMAGE_KEYS) <= set(model.config.input_features)  # it reads both cameras
    return model


@pytest.fixture(scope="module")
def every_step(envs, jobs, policy):
    return _run(envs, Says(policy), jobs, "every_step")


@pytest.fixture(scope="module")
def on_query(envs, jobs, policy):
    return _run(envs, Says(policy), jobs, "on_query")


def test_env_step_without_images_is_the_same_physics(envs):
    env = envs[0]
    env.reset(1)
    rng = np.random.default_rng(2)
    snap, actions = env.snapshot(), rng.uniform(-0.6, 0.6, size=(6, 7))
    actions[3:, 6] = 1.0  # close the gripper midway
    rendered = [env.step(a) for a in actions]
    qpos = env.qpos()
    env.restore(snap)
    renders = env.renders
    plain = [env.step(a, images=False) for a in actions]
    assert env.renders == renders  # nothing rendered
    assert all(list(o) == [STATE_KEY, ENV_STATE_KEY] for o in plain)
    assert all(set(o) == {STATE_KEY, ENV_STATE_KEY, *IMAGE_KEYS} for o in rendered)
    for a, b in zip(rendered, plain, strict=True):
        assert np.array_equal(a[STATE_KEY], b[STATE_KEY])
        assert np.array_equal(a[ENV_STATE_KEY], b[ENV_STATE_KEY])
    assert np.array_equal(env.qpos(), qpos)
    o, _, error = step_env(env, actions[0], 0, images=False)  # the rollout's step passes it
    assert error == "" and IMAGE_KEYS[0] not in o and env.renders == renders
    o, _, error = step_env(env, actions[0], 1)
    assert error == "" and set(IMAGE_KEYS) <= set(o) and env.renders == renders + len(CAMERAS)
    state_only = make_env("lift")  # an env without cameras is stepped as usual
    state_only.reset(1)
    o, _, error = step_env(state_only, actions[0], 0, images=False)
    assert error == "" and list(o) == [STATE_KEY, ENV_STATE_KEY] and state_only.renders == 0
    state_only.close()


def test_on_query_gives_every_step_rows_with_fewer_renders(every_step, on_query, jobs):
    rows, actions, finals, renders = on_query
    ref_rows, ref_actions, ref_finals, ref_renders = every_step
    assert len(rows) == len(jobs) == 6
    assert _same(rows, ref_rows)  # every field
    assert np.array_equal(actions, ref_actions)  # every action of every step, bitwise
    assert all(np.array_equal(a, b) for a, b in zip(finals, ref_finals, strict=True))
    assert all(r["status"] == "ok" and not r["success"] for r in rows)
    assert sorted({r["steps"] for r in rows}) == [HORIZON - 6, HORIZON - 3, HORIZON]
    # every step: the start + one per step, per camera; on query: the start + one per chunk
    steps = sum(r["steps"] for r in rows)
    assert ref_renders == len(CAMERAS) * (len(rows) + steps)
    assert renders < ref_renders / 2
    # chunk boundaries only: 1 start + ceil(steps / K) - 1 refills (the last obs is never read)
    want = sum(1 + max(0, -(-r["steps"] // K) - 1) for r in rows)
    assert renders == len(CAMERAS) * want


def test_a_policy_without_needs_images_renders_every_step(envs, jobs, policy, every_step):
    policy = Logged(policy)
    backend = LocalEnvs(envs)
    before = sum(backend.renders())
    rows = run_batch(backend, policy, jobs[:N_ENVS])
    assert _same(rows, every_step[0][:N_ENVS])
    # every observation but the one after a job's last step (never read)
    assert sum(backend.renders()) - before == len(CAMERAS) * sum(r["steps"] for r in rows)


def test_a_policy_that_lies_acts_differently(envs, jobs, policy, every_step):
    """Claims not to read images between chunks but reads them at every refill: sees zeros."""
    _, liar_actions, _, renders = _run(envs, Lies(policy), jobs, "on_query")
    _, ref_actions, _, _ = every_step
    assert renders == len(CAMERAS) * len(jobs)  # the starts only
    assert liar_actions.shape == ref_actions.shape  # (no job ended early)
    first_chunk = N_ENVS * K * 7  # steps 0..K-1 of batch 0 act on the start images: the same
    assert np.array_equal(liar_actions[:first_chunk], ref_actions[:first_chunk])
    # the zero images change the later chunks: the bitwise check above would fail (an untrained
    # model's actions move little with its images, so the size of the change is not asserted)
    assert not np.array_equal(liar_actions, ref_actions)
    differs = np.flatnonzero(liar_actions != ref_actions)
    assert differs.min() >= first_chunk and differs.size > liar_actions.size // 4


def test_convention_policy_forwards_needs_images(envs, policy):
    wrapped = ConventionPolicy(policy, "crest")
    wrapped.reset(2)
    assert wrapped.needs_images().tolist() == [True, True]
    obs = {k: np.stack([v, v]) for k, v in envs[0].reset(1).items()}
    wrapped.act(obs)
    assert wrapped.needs_images().tolist() == [False, False]  # K - 1 actions queued
    plain = ConventionPolicy(Logged(policy), "crest")
    plain.reset(3)
    assert plain.needs_images().tolist() == [True] * 3


def image_server():
    """A raw-convention ``/act`` app whose K-action chunk is a function of the images sent."""
    import json_numpy
    from fastapi import FastAPI, Request
    from fastapi.responses import Response

    app = FastAPI()
    app.state.bodies = []

    @app.post("/act")
    async def act(request: Request):
        body = json_numpy.loads((await request.body()).decode())
        app.state.bodies.append(body)
        feats = [np.asarray(body[k], np.float64).mean(axis=(0, 1)) / 255.0 for k in IMAGE_KEYS]
        x = np.concatenate([*feats, np.asarray(body[STATE_KEY], np.float64)[:3]])
        w = np.random.default_rng(7).normal(size=(K * 7, x.size))
        chunk = (0.6 * np.tanh(4.0 * (w @ x - w.sum(axis=1) * 0.4))).reshape(K, 7)
        return Response(json_numpy.dumps(list(chunk)), media_type="application/json")

    return app


def test_remote_client_sends_rendered_images_only_at_refills(envs, jobs):
    """Our ``/act`` client over real HTTP: same rows and requests, fewer renders, no zeros sent."""
    from crest_train.policies.remote import RemotePolicy
    from crest_train.policies.serve import start_app

    batch, backend, results = jobs[:N_ENVS], LocalEnvs(envs), {}
    app = image_server()
    with start_app(app) as server:
        for render in ("every_step", "on_query"):
            policy = RemotePolicy(server.url, convention="raw", chunk=K)
            app.state.bodies.clear()
            before = sum(backend.renders())
            rows = run_batch(backend, policy, batch, render=render)
            finals = [env.flat_state() for env in envs]
            bodies = list(app.state.bodies)
            results[render] = rows, finals, bodies, sum(backend.renders()) - before
            policy.close()
    (rows, finals, bodies, renders), (ref_rows, ref_finals, ref_bodies, ref_renders) = (
        results["on_query"],
        results["every_step"],
    )
    assert _same(rows, ref_rows)
    assert all(np.array_equal(a, b) for a, b in zip(finals, ref_finals, strict=True))
    want = sum(1 + max(0, -(-r["steps"] // K) - 1) for r in rows)  # start + refills
    assert len(bodies) == len(ref_bodies) == want
    assert renders == len(CAMERAS) * want < ref_renders
    for body, ref in zip(bodies, ref_bodies, strict=True):  # the same requests, bitwise
        keys = [k for k in ref if k.startswith("observation.")]
        assert set(IMAGE_KEYS) <= set(keys)
        assert all(np.array_equal(np.asarray(body[k]), np.asarray(ref[k])) for k in keys)
        # a rendered image, never the zero fill
        assert all(np.asarray(body[k]).std() > 5 for k in IMAGE_KEYS)


@pytest.mark.slow
def test_process_pool_gives_the_serial_rows_and_renders(envs, jobs, policy, on_query):
    """Workers step (rendering or not, as asked) and count: the serial rows, bitwise."""
    rows, actions, _, renders = on_query
    with make_env_pool("process", MAKE_CAM_LIFT, N_ENVS, 2) as pool:
        got = _run(pool, Says(policy), jobs, "on_query")
        assert len(pool.renders()) == N_ENVS
    assert _same(got[0], rows)
    assert np.array_equal(got[1], actions)
    assert got[3] == renders
