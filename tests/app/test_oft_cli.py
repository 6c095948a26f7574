"""A LIBERO audit through the CLI of an OpenVLA-OFT-protocol server, seen from the server's side.

The stand-in is written to OpenVLA-OFT's ``vla-scripts/deploy.py`` (FastAPI + uvicorn, like
OFT's): ``POST /act`` with a json_numpy body (or ``{"encoded": ...}``), ``instruction`` read off
the body, a chunk of 8 actions answered as a json_numpy list of (7,) arrays, ``"error"`` when
the handler raises. It records every body, so the test checks what a real OFT server would be
given: the task's two camera images turned as OFT's LIBERO eval turns them
(``get_libero_image``: the raw OpenGL frame ``[::-1, ::-1]``), the 8-D state
(``prepare_observation``: EEF pos, axis-angle, gripper qpos) and LIBERO's instruction, in every
request, for every env. Not our ``policies.serve``: this checks the convention from the other
side.
"""

import json
import threading
import time

import json_numpy
import numpy as np
import pytest

from tests import runs

TASK = "libero_object/0"
SIZE = 64
OFT_CHUNK = 8
"""OpenVLA-OFT's LIBERO models answer NUM_ACTIONS_CHUNK = 8 actions of ACTION_DIM = 7."""
OFFICIAL_SEED = 100_000
"""``audit.official_seed`` default: LIBERO's official initial state 0."""

OVERRIDES = [
    *runs.TINY_AUDIT,
    f"task={TASK}",
    "policy=openvla_oft_remote",
    f"task.image_size={SIZE}",
]


class RecordingOFTServer:
    """OpenVLA-OFT's ``deploy.py`` ``/act`` (FastAPI + uvicorn) answering a fixed chunk."""

    def __init__(self, chunk: np.ndarray):
        import uvicorn
        from fastapi import FastAPI, Request
        from fastapi.responses import JSONResponse, Response

        self.chunk = chunk
        self.bodies: list[dict] = []
        app = FastAPI()

        @app.post("/act")
        async def act(request: Request):
            try:
                payload = json_numpy.loads((await request.body()).decode())
                if double_encode := "encoded" in payload:
                    assert len(payload.keys()) == 1, "Only uses encoded payload!"
                    payload = json_numpy.loads(payload["encoded"])
                self.bodies.append(payload)
                payload["instruction"]  # deploy.py: instruction = observation["instruction"]
                action = [a for a in self.chunk]
                text = json_numpy.dumps(action)
                return JSONResponse(text) if double_encode else Response(text)
            except Exception:  # deploy.py: log, answer "error"
                return "error"

        config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        for _ in range(2000):
            if self.server.started:
                break
            time.sleep(0.01)
        assert self.server.started, "stand-in OFT server did not start"
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(10)


def libero_language(task: str) -> str:
    """LIBERO's own language instruction of ``libero_<suite>/<i>`` (LIBERO's benchmark API)."""
    from libero.libero import benchmark

    suite, index = task.split("/")
    return benchmark.get_benchmark_dict()[suite]().get_task(int(index)).language


def oft_frames_of_official_start() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OFT's ``full_image``, ``wrist_image`` and state at official start 0, rendered here.

    Our env renders top row first, i.e. robosuite's raw OpenGL frame (bottom row first)
    flipped in height (``envs.cameras``); OFT's ``get_libero_image`` turns the raw frame by 180
    degrees: ``raw[::-1, ::-1]``.
    """
    from crest_train.tasks import make_env

    env = make_env(TASK, cameras=("agentview", "wrist"), camera_size=SIZE)
    try:
        obs = env.reset(seed=OFFICIAL_SEED)
        obs = env.observation()
    finally:
        env.close()
    raw = {k: obs[f"observation.images.{k}"][::-1] for k in ("agentview", "wrist")}
    state = np.asarray(obs["observation.state"], np.float64)
    return raw["agentview"][::-1, ::-1], raw["wrist"][::-1, ::-1], state


@pytest.mark.slow
@pytest.mark.long
def test_libero_audit_sends_real_images_state_and_instruction(tmp_path):
    from robosuite.utils.transform_utils import quat2axisangle  # what OFT's eval calls

    chunk = np.zeros((OFT_CHUNK, 7), np.float64)
    chunk[:, -1] = 1.0  # OFT's gripper: 1 = open (robosuite -1)
    with RecordingOFTServer(chunk) as server:
        runs.run_crest(
            *OVERRIDES, f"policy.url={server.url}", f"hydra.run.dir={tmp_path}", timeout=900
        )
        bodies = list(server.bodies)
    rows = runs.read_rows(tmp_path / "rows.jsonl")
    policy_rows = [r for r in rows if not r["kind"].startswith("oracle")]
    assert policy_rows and {r["policy_id"] for r in policy_rows} == {
        f"openvla_oft_remote@{server.url}"
    }
    # every rollout of n steps asked ceil(n / 8) chunks (plus at most one probe)
    asked = sum(-(-int(r["steps"]) // OFT_CHUNK) for r in policy_rows)
    assert asked <= len(bodies) <= asked + 1, (asked, len(bodies))

    language = libero_language(TASK)
    assert language == "pick up the alphabet soup and place it in the basket"
    for i, body in enumerate(bodies):
        assert set(body) == {"full_image", "wrist_image", "state", "instruction"}, i
        assert body["instruction"] == language, i
        for key in ("full_image", "wrist_image"):
            img = body[key]
            assert isinstance(img, np.ndarray) and img.dtype == np.uint8, (i, key)
            assert img.shape == (SIZE, SIZE, 3), (i, key, img.shape)
            assert img.any() and img.std() > 5, (i, key, "black or flat image")
        state = body["state"]
        assert isinstance(state, np.ndarray) and state.shape == (8,), (i, state)
        assert state.dtype == np.float64 and np.all(np.isfinite(state)), i
        assert 0 <= state[6] <= 0.05 and -0.05 <= state[7] <= 0, (i, state[6:])  # finger qpos
    assert len({b["full_image"].tobytes() for b in bodies}) > 1  # not one image over and over

    # official start 0, rendered here, is what the server saw at that start's first request
    full, wrist, our_state = oft_frames_of_official_start()
    match = [b for b in bodies if np.array_equal(b["full_image"], full)]
    assert match, "no request carried official start 0's agentview turned as OFT's eval turns it"
    np.testing.assert_array_equal(match[0]["wrist_image"], wrist)
    axis_angle = quat2axisangle(our_state[3:7].copy())
    expected = np.concatenate([our_state[:3], axis_angle, our_state[7:9]])
    np.testing.assert_allclose(match[0]["state"], expected, atol=1e-5)
    info = json.loads((tmp_path / "run_info.json").read_text())
    assert info["tasks"] == [TASK]
