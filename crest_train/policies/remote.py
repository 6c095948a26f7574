"""Policies served over HTTP: the OpenVLA-OFT ``/act`` protocol and our own server's variant.

Wire protocol (OpenVLA-OFT ``vla-scripts/deploy.py``): ``POST {url}/act`` with a JSON body in
which numpy arrays are encoded by ``json_numpy`` (``{"__numpy__": base64, "dtype", "shape"}``);
the answer is a JSON (json_numpy) action chunk, a list of K arrays (A,) or one (K, A) array, or
the JSON string ``"error"`` when the server's inference raised (our server also sends the
one-line reason in an ``X-Crest-Error`` header, which ``RemotePolicyError`` then quotes).

Two conventions share the HTTP, retry and chunk-queue code (``RemotePolicy``):

* ``"libero"`` (``OpenVLAOFTRemotePolicy``, for a real OpenVLA-OFT server). The body is what
  OpenVLA-OFT's LIBERO eval builds (``run_libero_eval.prepare_observation``): ``full_image`` and
  ``wrist_image`` (HWC uint8: LIBERO's raw OpenGL frame turned 180 degrees, as
  ``libero_utils.get_libero_image`` does, which is our top-row-first image mirrored left to
  right: ``oft_image``),
  ``state`` = EEF position (3, metres), EEF axis-angle (3, radians; robosuite's
  ``quat2axisangle``), gripper qpos (2) as float64 (8,), and ``instruction``. Each returned action
  goes through ``process_action``: gripper mapped from [0, 1] to [-1, 1] and binarised
  (``normalize_gripper_action(binarize=True)``), then its sign flipped
  (``invert_gripper_action``: the RLDS loader stores 0 = close, robosuite wants +1 = close).
  With ``send_obs=True`` the body also carries the env's other ``observation.*`` arrays as they
  are (``observation.environment_state``, ...; not ``observation.state`` nor the images, which
  ``state`` / ``full_image`` / ``wrist_image`` already carry) plus ``session`` / ``reset``: a
  real OpenVLA-OFT server ignores them; our server in ``--convention libero`` feeds them to the
  served policy, so state policies can be served behind the OFT body.
* ``"raw"`` (``RemotePolicy``, for ``crest_train.policies.serve``). The body holds every
  ``observation.*`` array of one env as sent, plus ``instruction``, ``session`` and ``reset``;
  the answer's actions are executed unchanged.

Each env has its own queue; a chunk is executed open-loop and the server is asked again only
when that env's queue is empty (OpenVLA-OFT's ``action_queue``), so ``needs_images()`` (True
where the queue is empty) lets the rollout render an env's cameras only at the steps whose
observation is sent. ``reset(n)`` / ``reset_envs(ids)``
clear queues; in the raw convention the next request of a reset env carries ``reset: true`` so
the server clears that session's state (also in the LIBERO convention with ``send_obs``).

Images and instruction (LIBERO convention): every request of every env carries that env's
``observation.images.agentview`` / ``observation.images.wrist`` (B, H, W, 3) uint8 (the app
renders them for ``policy=openvla_oft_remote``: ``task.cameras``) and the task's language
instruction. An observation lacking either image is an error (one line naming ``task.cameras``)
and so is an empty instruction (naming ``policy.instruction``), unless the client is built with
``blind=True``: the explicit state-only opt-out, which sends black 224x224x3 images (a warning
says so once); an OpenVLA-OFT model then acts blind: useful to exercise the protocol, not to
measure the VLA.

Overlapped acting (``overlaps``): besides the lockstep ``act`` (one call per control step for
the whole batch, which waits for every request it sends), the rollout may drive envs one by one
(``audit.rollout.run_batch``): ``submit(i, obs_i)`` sends env ``i``'s request in the background
(at most ``max_workers`` in flight across envs, the others wait in turn), ``collect()`` moves the
chunks that have arrived into their queues, ``pop(i)`` takes env ``i``'s next action, so envs
with queued actions step while the others' requests are in flight. Env ``i``'s actions come
only from its own chunks, asked with its own observation at the step its queue ran empty, so
each env's action sequence (and the server's view of each session) is that of lockstep
whatever the timing. ``reset`` / ``reset_envs`` drop the requests in flight of the envs they
reset (waiting for those already sent; their answers are discarded).

Outages: a request that meets a connection error, a time-out or a 5xx answer is retried
``tries`` times in all, sleeping ``backoff_s * 2**k`` between attempts (defaults 6 and 1 s:
1 + 2 + 4 + 8 + 16 = 31 s), one WARNING line per retry naming the url. When its tries run out
it raises :class:`ServerUnavailable` (a ``RemotePolicyError``; one line naming the url and the
last cause): the rollout loop turns the batch's unfinished rollouts into error rows marked
``transient`` (redone on resume) and goes on, so a server back within the audit serves the next
batch. After ``give_up_after`` such requests in a row (default 3: ~1.5 min of a dead server)
the client raises a plain ``RemotePolicyError`` instead, which stops the run with one line; an
answered request resets the count.

``probe(obs)`` sends one request built from a real observation batch (env 0) before any
rollout and checks the answer: JSON (json_numpy), a finite (K, ``action_dim``) chunk (K >= 1,
or ``chunk`` when given); anything else raises ``RemotePolicyError`` naming the url and the
field. The probe's chunk is discarded and no env's queue or session changes.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
import warnings
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from typing import Any

import numpy as np

from crest_train.errors import InputError
from crest_train.policies.base import ObservationBatch

log = logging.getLogger(__name__)

STATE_KEY = "observation.state"
AGENTVIEW_KEY = "observation.images.agentview"
WRIST_KEY = "observation.images.wrist"
OFT_IMAGE_SIZE = 224
"""Side of the square images OpenVLA-OFT's processor expects (pixels)."""
CONVENTIONS = ("libero", "raw")
OBS_PREFIX = "observation."
LIBERO_CARRIED = (STATE_KEY, AGENTVIEW_KEY, WRIST_KEY)
"""``observation.*`` keys the OFT body already carries (as ``state``, ``full_image``,
``wrist_image``): not repeated by ``send_obs``."""


class RemotePolicyError(InputError):
    """A policy server could not be reached or did not give usable actions (one-line message).

    An ``InputError``: the CLI prints it as one line and exits with status 2.
    """


class ServerUnavailable(RemotePolicyError):
    """A request's tries ran out on connection errors, time-outs or 5xx answers (one line).

    The server, not the rollout, failed: the rollout loop records the rollouts it cut short as
    error rows marked ``transient`` (redone on resume) and goes on. Left uncaught, it stops the
    run with its line as any ``RemotePolicyError`` does.
    """


# ---------------------------------------------------------------------------------------------
# LIBERO conventions (pure functions; unit-tested)


def oft_image(image: np.ndarray) -> np.ndarray:
    """Our HWC image (top row first) as OpenVLA-OFT's LIBERO eval feeds it, and back.

    OFT's ``get_libero_image`` turns robosuite's raw OpenGL frame (bottom row first: ``raw``)
    by 180 degrees, ``raw[::-1, ::-1]``. Our renders are ``raw[::-1]`` (``envs.cameras``), so
    OFT's image is ours mirrored left to right, ``img[:, ::-1]``; the map is its own inverse.
    """
    return np.ascontiguousarray(np.asarray(image)[:, ::-1])


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle (x, y, z) * angle, radians, of quaternions (..., 4) in (x, y, z, w) order.

    robosuite's ``transform_utils.quat2axisangle`` (which OpenVLA-OFT copies), vectorised: ``w``
    is clipped to [-1, 1]; the angle is ``2 acos(w)`` in [0, 2 pi] (no sign canonicalisation, as
    in the original); a zero rotation gives zeros.

    Args:
        quat: float (..., 4), unit quaternions xyzw.

    Returns:
        float64 (..., 3).
    """
    quat = np.asarray(quat, dtype=np.float64)
    w = np.clip(quat[..., 3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    safe = np.where(den > 0.0, den, 1.0)
    out = quat[..., :3] * (2.0 * np.arccos(w) / safe)[..., None]
    return np.where((den > 0.0)[..., None], out, 0.0)


def libero_state(state: np.ndarray) -> np.ndarray:
    """OpenVLA-OFT's 8-D LIBERO proprio from ``observation.state`` rows.

    Args:
        state: float (..., >= 9): EEF position (3, metres), EEF quaternion xyzw (4), gripper
            finger qpos (2, metres), the layout of ``envs.spec.ROBOT_STATE_KEYS``.

    Returns:
        float64 (..., 8): position (3), axis-angle (3, radians), gripper qpos (2).
    """
    state = np.asarray(state, dtype=np.float64)
    if state.shape[-1] < 9:
        raise ValueError(
            f"{STATE_KEY} needs >= 9 values (pos, quat xyzw, 2 gripper), got {state.shape}"
        )
    return np.concatenate(
        [state[..., :3], quat2axisangle(state[..., 3:7]), state[..., 7:9]], axis=-1
    )


def axisangle2quat(vec: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) xyzw of axis-angle vectors (..., 3), radians.

    robosuite's ``transform_utils.axisangle2quat``, vectorised: ``w = cos(angle / 2)``, so an
    angle in (pi, 2 pi] (what ``quat2axisangle`` gives for ``w < 0``) comes back with ``w < 0``:
    ``axisangle2quat(quat2axisangle(q)) == q`` for unit ``q`` up to rounding (``w = -1``
    excepted: it gives the zero vector, hence ``(0, 0, 0, 1)``). A zero vector gives
    ``(0, 0, 0, 1)``.

    Returns:
        float64 (..., 4).
    """
    vec = np.asarray(vec, dtype=np.float64)
    angle = np.linalg.norm(vec, axis=-1)
    safe = np.where(angle > 0.0, angle, 1.0)
    xyz = vec * (np.sin(angle / 2.0) / safe)[..., None]
    return np.concatenate([xyz, np.cos(angle / 2.0)[..., None]], axis=-1)


def state_from_libero(state: np.ndarray) -> np.ndarray:
    """``observation.state`` rows from OFT's 8-D LIBERO proprio (``libero_state``'s inverse).

    Args:
        state: float (..., 8): position (3), axis-angle (3, radians), gripper qpos (2).

    Returns:
        float32 (..., 9): position, quaternion xyzw, gripper qpos. Position and gripper come
        back exactly; the quaternion comes back unit: the rounding defect of a float32
        quaternion fed to ``libero_state`` is lost, which costs ~1 ulp for ``w >= -0.5`` (the
        envs' EEF quaternions have ``|w| ~ 0.01``) but grows like ``1 / sqrt(1 - w**2)``
        towards ``w = -1`` (axis-angle angle -> 2 pi; ~5e-4 at ``w < -0.999``).
    """
    state = np.asarray(state, dtype=np.float64)
    if state.shape[-1] != 8:
        raise ValueError(
            f"a LIBERO state has 8 values (pos, axis-angle, 2 gripper), got {state.shape}"
        )
    out = np.concatenate([state[..., :3], axisangle2quat(state[..., 3:6]), state[..., 6:8]], -1)
    return out.astype(np.float32)


def libero_gripper_to_env(actions: np.ndarray, binarize: bool = True) -> np.ndarray:
    """OpenVLA-OFT's ``process_action``: gripper [0, 1] -> [-1, 1] (binarised), then inverted.

    Computed in float64 (then cast), so ``libero_gripper_to_env(env_gripper_to_libero(a),
    binarize=False) == a`` exactly for float32 ``a`` with a gripper of 0 or ``|g| >= 2**-29``
    (below that, off by < 2**-53).

    Args:
        actions: float (..., A), gripper command last; OFT's 0 = close, 1 = open.
        binarize: Snap the gripper to its sign (-1, 0 or +1) as OFT's LIBERO eval does.

    Returns:
        float32 (..., A) copy with robosuite's gripper convention (-1 open, +1 close).
    """
    out = np.array(actions, dtype=np.float64, copy=True)
    g = 2.0 * out[..., -1] - 1.0
    if binarize:
        g = np.sign(g)
    out[..., -1] = -g
    return out.astype(np.float32)


def env_gripper_to_libero(actions: np.ndarray) -> np.ndarray:
    """``libero_gripper_to_env``'s inverse (unbinarised): robosuite g in [-1, 1] -> (1 - g) / 2.

    What an OpenVLA-OFT server answers: gripper in [0, 1] with 0 = close (robosuite +1).

    Args:
        actions: float (..., A), robosuite gripper command last (-1 open, +1 close).

    Returns:
        float64 (..., A) copy (float64 keeps the round trip exact for float32 inputs).
    """
    out = np.array(actions, dtype=np.float64, copy=True)
    out[..., -1] = (1.0 - out[..., -1]) / 2.0
    return out


# ---------------------------------------------------------------------------------------------
# HTTP


class ActClient:
    """``POST {url}/act`` with json_numpy bodies, time-outs and bounded retries with backoff.

    Connection errors, time-outs and 5xx answers are retried (``tries`` attempts in all, sleeping
    ``backoff_s * 2**k`` between them, one WARNING line each); 4xx answers and the ``"error"``
    answer are not. Thread-safe (``RemotePolicy`` may post from several threads).

    Args:
        url: Server root, e.g. ``http://127.0.0.1:8777`` (a trailing ``/act`` is accepted).
        timeout_s: Per-request time-out (connect, read, write), seconds.
        tries: Attempts per request (>= 1); the default 6 with ``backoff_s=1`` waits 31 s.
        backoff_s: First sleep between attempts, seconds (>= 0); doubles each retry.
        token: Sent as ``Authorization: Bearer <token>`` when given.
        give_up_after: Requests in a row whose tries ran out after which a request raises a
            plain ``RemotePolicyError`` (stop the run) instead of ``ServerUnavailable``
            (record and go on); 0: never. An answered request resets the count.
    """

    def __init__(
        self,
        url: str,
        timeout_s: float = 30.0,
        tries: int = 6,
        backoff_s: float = 1.0,
        token: str | None = None,
        give_up_after: int = 3,
    ):
        import httpx

        if tries < 1:
            raise ValueError(f"tries: must be >= 1, got {tries}")
        if backoff_s < 0:
            raise ValueError(f"backoff_s: must be >= 0, got {backoff_s}")
        if give_up_after < 0:
            raise ValueError(f"give_up_after: must be >= 0, got {give_up_after}")
        url = url.rstrip("/")
        self.url = url[: -len("/act")] if url.endswith("/act") else url
        self.tries = tries
        self.backoff_s = backoff_s
        self.give_up_after = give_up_after
        self.outages = 0
        """Requests in a row whose tries ran out (0 once a request is answered)."""
        self._lock = threading.Lock()
        headers = {"Content-Type": "application/json"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._http = httpx.Client(timeout=timeout_s, headers=headers)
        quiet = logging.getLogger("httpx")  # one INFO line per request: one per control step
        if quiet.level == logging.NOTSET:
            quiet.setLevel(logging.WARNING)

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def post(self, route: str, body: dict[str, Any]) -> Any:
        """The decoded JSON answer of ``POST {url}{route}``.

        Raises:
            ServerUnavailable: no answer after ``tries`` attempts (connection errors, time-outs,
                5xx), fewer than ``give_up_after`` requests in a row.
            RemotePolicyError: the same, the ``give_up_after``-th request in a row; a 4xx
                answer, a body that is not JSON, or the answer ``"error"``.
        """
        import json_numpy

        data = json_numpy.dumps(body)
        reply = self._request("POST", route, content=data)
        try:
            out = json_numpy.loads(reply.text)
        except ValueError as exc:
            raise RemotePolicyError(
                f"server at {self.url} sent a body that is not JSON for {route}: {exc}"
            ) from None
        if isinstance(out, str) and out == "error":
            reason = reply.headers.get("x-crest-error")  # our server's one-line reason
            said = f": {_one_line(reason)}" if reason else ""
            raise RemotePolicyError(f"server at {self.url} answered 'error' for {route}{said}")
        return out

    def get(self, route: str) -> Any:
        """The decoded JSON answer of ``GET {url}{route}`` (same retries and errors as ``post``)."""
        import json_numpy

        return json_numpy.loads(self._request("GET", route).text)

    def _request(self, method: str, route: str, **kwargs: Any):
        import httpx

        reason = ""
        for attempt in range(self.tries):
            try:
                reply = self._http.request(method, self.url + route, **kwargs)
            except httpx.TransportError as exc:
                reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            else:
                if reply.status_code < 500:
                    with self._lock:
                        self.outages = 0
                    if reply.status_code >= 400:
                        raise RemotePolicyError(
                            f"server at {self.url} refused {route}: HTTP {reply.status_code}: "
                            f"{_error_text(reply)}"
                        )
                    return reply
                reason = f"HTTP {reply.status_code}: {_one_line(reply.text)}"
            if attempt + 1 < self.tries:
                delay = self.backoff_s * 2**attempt
                log.warning(
                    "server at %s: %s %s failed (%s); retry %d of %d in %.3g s",
                    self.url,
                    method,
                    route,
                    _one_line(reason),
                    attempt + 1,
                    self.tries - 1,
                    delay,
                )
                time.sleep(delay)
        message = f"server at {self.url} unreachable after {self.tries} tries: {_one_line(reason)}"
        with self._lock:
            self.outages += 1
            outages = self.outages
        if self.give_up_after and outages >= self.give_up_after:
            raise RemotePolicyError(
                f"{message}; {outages} requests in a row unanswered, stopping (rerun the same "
                "command once the server is back: finished rollouts are kept, failed ones redone)"
            )
        raise ServerUnavailable(message)


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _error_text(reply: Any) -> str:
    """The ``error`` field of a JSON error answer (our server's), else the body, one line."""
    try:
        body = reply.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("error"), str):
        return _one_line(body["error"])
    return _one_line(reply.text)


def as_chunk(
    answer: Any,
    action_dim: int,
    dtype: Any = np.float32,
    url: str = "",
    chunk_len: int | None = None,
) -> np.ndarray:
    """A server answer (list of K arrays (A,), or (K, A), or one (A,)) as ``dtype`` (K, A).

    Args:
        answer: the decoded answer.
        action_dim: A, the width the answer must have.
        dtype: the chunk's dtype.
        url: the server, named in the errors.
        chunk_len: K the answer must have (None: any K >= 1).

    Raises:
        RemotePolicyError: not numeric, empty, not finite, not ``action_dim`` wide or not
            ``chunk_len`` long (one line naming the server and the answer's shape).
    """
    where = f"server at {url}: " if url else ""
    try:
        chunk = np.asarray(answer, dtype=dtype)
    except (TypeError, ValueError):
        raise RemotePolicyError(
            f"{where}answer to /act is not an action chunk: {_one_line(repr(answer))}"
        ) from None
    if chunk.ndim == 1:
        chunk = chunk[None]
    k = "K" if chunk_len is None else str(chunk_len)
    if (
        chunk.ndim != 2
        or chunk.shape[0] == 0
        or chunk.shape[1] != action_dim
        or (chunk_len is not None and chunk.shape[0] != chunk_len)
    ):
        raise RemotePolicyError(
            f"{where}expected a ({k}, {action_dim}) action chunk, got shape {chunk.shape} "
            f"(action dim {action_dim}: the env's)"
        )
    if not np.all(np.isfinite(chunk)):
        raise RemotePolicyError(f"{where}answered non-finite actions")
    return chunk


# ---------------------------------------------------------------------------------------------
# the policy


class RemotePolicy:
    """A batched Policy whose chunks come from an ``/act`` server, one request per env.

    Args:
        url: Server root (``http://host:port``).
        convention: ``"raw"`` (our server: observation arrays in, raw actions out) or
            ``"libero"`` (OpenVLA-OFT: images + 8-D state in, LIBERO gripper conventions out).
        instruction: Task language sent with every request (OFT prompts with it).
        n_envs: Initial number of parallel envs (``reset(n)`` changes it).
        timeout_s: Per-request time-out, seconds.
        tries: Attempts per request on connection errors / time-outs / 5xx (default 6).
        backoff_s: First sleep between attempts, seconds (doubles each retry; default 1: the
            six tries wait 31 s in all).
        give_up_after: Requests in a row left unanswered after which the client stops the run
            (``ActClient``; 0: never).
        token: Bearer token for servers that require one.
        max_workers: Requests in flight at once when several envs need chunks (1: sequential),
            in ``act`` and across ``submit`` calls.
        action_dim: Width of the actions the server must return.
        binarize_gripper: LIBERO convention: snap the gripper to +-1 (as OFT's eval does).
        send_obs: LIBERO convention: also send the ``observation.*`` arrays the OFT body does
            not carry, as they are (privileged state for our server in ``--convention libero``;
            a real OFT server ignores them). The raw convention always sends every array.
        sessions: Send ``session`` / ``reset`` fields (default: on for ``raw`` and for
            ``send_obs``, off otherwise so the body is exactly OFT's).
        blind: LIBERO convention: the explicit state-only opt-out. An observation without
            ``observation.images.agentview`` / ``wrist`` then gets black 224x224 images (warned
            once) and an empty instruction is sent as it is; without it (the default) both are
            errors.
        chunk: K every answer must have (None: any K >= 1; OpenVLA-OFT's LIBERO models: 8).
    """

    def __init__(
        self,
        url: str,
        *,
        convention: str = "raw",
        instruction: str = "",
        n_envs: int = 1,
        timeout_s: float = 30.0,
        tries: int = 6,
        backoff_s: float = 1.0,
        give_up_after: int = 3,
        token: str | None = None,
        max_workers: int = 1,
        action_dim: int = 7,
        binarize_gripper: bool = True,
        send_obs: bool = False,
        sessions: bool | None = None,
        blind: bool = False,
        chunk: int | None = None,
    ):
        if convention not in CONVENTIONS:
            raise ValueError(f"convention: {convention!r} not in {CONVENTIONS}")
        self.client = ActClient(
            url,
            timeout_s=timeout_s,
            tries=tries,
            backoff_s=backoff_s,
            token=token,
            give_up_after=give_up_after,
        )
        self.url = self.client.url
        self.convention = convention
        self.instruction = instruction
        self.action_dim = action_dim
        self.binarize_gripper = binarize_gripper
        self.send_obs = send_obs
        self.blind = blind
        self.chunk = chunk
        self.sessions = (convention == "raw" or send_obs) if sessions is None else sessions
        self.max_workers = max(1, int(max_workers))
        self.requests = 0
        """Requests answered so far (for tests and throughput accounting)."""
        self._client_id = uuid.uuid4().hex[:12]
        self._warned_blind = False
        self._pool: ThreadPoolExecutor | None = None
        self._inflight: dict[int, Future] = {}
        self.reset(n_envs)

    overlaps = True
    """Offers ``submit`` / ``collect`` / ``pop``: the rollout may step envs with queued actions
    while other envs' requests are in flight (``audit.rollout.run_batch``)."""

    @property
    def policy_id(self) -> str:
        """``remote@<url>`` (raw) or ``openvla_oft_remote@<url>`` (libero)."""
        prefix = "openvla_oft_remote" if self.convention == "libero" else "remote"
        return f"{prefix}@{self.url}"

    def session_id(self, env: int) -> str:
        """The server-side session of env ``env``: unique per client object and env index."""
        return f"{self._client_id}/{env}"

    def health(self) -> Any:
        """The server's ``GET /health`` answer (our server: status and policy id)."""
        return self.client.get("/health")

    def close(self) -> None:
        """Drop the requests in flight (waiting for those sent), close the HTTP connection pool."""
        self._drop(list(self._inflight))
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self.client.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # episodes -----------------------------------------------------------------------------------

    def reset(self, n_envs: int = 1) -> None:
        """Start ``n_envs`` fresh episodes: requests in flight dropped, queues emptied.

        The next request of every env carries ``reset``.
        """
        self._drop(list(self._inflight))
        self.n_envs = n_envs
        self._queues: list[deque] = [deque() for _ in range(n_envs)]
        self._fresh = [True] * n_envs
        self._active = [True] * n_envs

    def set_active(self, active) -> None:
        """Which envs still roll out, (B,) bool.

        Ended ones ask the server nothing until ``reset`` and get zero actions (the rollout
        discards them): a 7B server is not queried for lanes whose episode is over.
        """
        self._active = [bool(a) for a in active]

    def reset_envs(self, env_ids: list[int] | np.ndarray) -> None:
        """Start fresh episodes in some envs only; the others keep their queues and requests.

        The reset envs' requests in flight are dropped (``_drop``).
        """
        ids = [int(i) for i in np.asarray(env_ids, dtype=int).reshape(-1)]
        self._drop(ids)
        for i in ids:
            self._queues[i].clear()
            self._fresh[i] = True

    def needs_images(self) -> np.ndarray:
        """Whether the next ``act`` sends env ``i``'s observation (its images), bool (B,).

        True where env ``i``'s chunk queue is empty: only those envs ask the server, so the
        rollout renders only their cameras (the others execute queued actions and send
        nothing). Called after ``act``.
        """
        return np.array([not q for q in self._queues], dtype=bool)

    # acting -------------------------------------------------------------------------------------

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """One action per env; envs with an empty queue ask the server for a new chunk.

        Args:
            obs: Feature name -> (B, ...) arrays with B == ``n_envs``: ``observation.state``
                (B, >= 9) float32 and, for ``raw``, whatever else the served policy reads;
                optional images (B, H, W, 3) uint8 under ``observation.images.{agentview,wrist}``.

        Returns:
            float32 (B, action_dim) actions, env-ready (LIBERO gripper conventions applied).

        Raises:
            ServerUnavailable: a request's tries ran out (``ActClient.post``): the server,
                not the episode, failed; no queue was filled.
            RemotePolicyError: the server answered wrongly or stopped answering for
                ``give_up_after`` requests in a row (see ``ActClient.post``), or (LIBERO
                convention, without ``blind``) the observation lacks an image or the
                instruction is empty.
        """
        batch = len(next(iter(obs.values())))
        if batch != self.n_envs:
            raise ValueError(
                f"batch of {batch} observations for n_envs={self.n_envs}; call reset(n)"
            )
        self._check_inputs(obs)
        need = [i for i, q in enumerate(self._queues) if not q and self._active[i]]
        if need:
            bodies = [self._body(obs, i) for i in need]
            if self.max_workers > 1 and len(need) > 1:
                futures = [self._workers().submit(self.client.post, "/act", b) for b in bodies]
                wait_futures(futures)  # all answered or failed before any error is raised
                answers = [f.result() for f in futures]
            else:
                answers = [self.client.post("/act", b) for b in bodies]
            for i, answer in zip(need, answers, strict=True):
                self._queues[i].extend(self._decode(answer))
                self._fresh[i] = False
                self.requests += 1
        dim = self.action_dim
        return np.stack([q.popleft() if q else np.zeros(dim) for q in self._queues]).astype(
            np.float32
        )

    # overlapped acting (the rollout steps envs one by one) --------------------------------------

    def queued(self, env: int) -> int:
        """Actions queued for env ``env`` (0: its next action needs a request)."""
        return len(self._queues[env])

    def in_flight(self, env: int) -> bool:
        """Whether a request of env ``env`` is out (sent, or waiting for a free slot)."""
        return env in self._inflight

    def submit(self, env: int, obs: ObservationBatch) -> None:
        """Ask the server for env ``env``'s next chunk in the background (``collect`` takes it).

        The request is ``act``'s for that env: the same body (``reset`` set on an episode's
        first request), at most ``max_workers`` requests in flight across envs.

        Args:
            env: the env, ``0 <= env < n_envs``, with an empty queue and no request in flight.
            obs: env ``env``'s observation as a batch of one, feature name -> (1, ...) arrays
                (``audit.rollout.stack_obs([o])``: the row ``act`` would read).

        Raises:
            ValueError: ``env`` out of range, with actions queued or a request in flight, or
                ``obs`` not a batch of one.
            RemotePolicyError: (LIBERO convention, without ``blind``) the observation lacks an
                image or the instruction is empty; nothing is sent.
        """
        if not 0 <= env < self.n_envs:
            raise ValueError(f"env {env} out of range for n_envs={self.n_envs}")
        if self._queues[env] or env in self._inflight:
            raise ValueError(f"env {env} has actions queued or a request in flight")
        batch = len(next(iter(obs.values())))
        if batch != 1:
            raise ValueError(f"submit takes one env's observation (batch of 1), got {batch}")
        self._check_inputs(obs)
        body = self._body(obs, env, row=0)
        self._inflight[env] = self._workers().submit(self._ask, body)

    def collect(self, wait: bool = False) -> list[int]:
        """Move the chunks that have arrived into their envs' queues.

        Args:
            wait: first block until a request in flight finishes (none in flight: no wait).

        Returns:
            The envs whose queues were filled, ascending.

        Raises:
            ServerUnavailable, RemotePolicyError: a finished request failed (as ``act`` would;
                the lowest such env's, whose queue stays empty). Chunks of lower envs are
                already queued; other finished requests wait for the next call.
        """
        if wait and self._inflight and not any(f.done() for f in self._inflight.values()):
            wait_futures(list(self._inflight.values()), return_when=FIRST_COMPLETED)
        filled = []
        for i in sorted(i for i, f in self._inflight.items() if f.done()):
            chunk = self._inflight.pop(i).result()  # raises the request's error
            self._queues[i].extend(chunk)
            self._fresh[i] = False
            self.requests += 1
            filled.append(i)
        return filled

    def pop(self, env: int) -> np.ndarray:
        """Env ``env``'s next queued action, float32 (action_dim,), env-ready.

        Raises:
            IndexError: its queue is empty (``submit`` then ``collect`` first).
        """
        return np.asarray(self._queues[env].popleft(), dtype=np.float32)

    def _workers(self) -> ThreadPoolExecutor:
        """The ``max_workers`` threads requests are posted from (made on first use)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.max_workers, thread_name_prefix="remote-act")
        return self._pool

    def _ask(self, body: dict[str, Any]) -> np.ndarray:
        """One request's decoded chunk (K, action_dim) (in a worker thread)."""
        return self._decode(self.client.post("/act", body))

    def _drop(self, envs: list[int]) -> None:
        """Forget the requests in flight of ``envs``; answers and errors are discarded.

        Those not yet sent are cancelled; those sent are waited for, so that no thread still
        posts for these envs afterwards (a request in its retries waits them out, as ``act``).
        """
        futures = [self._inflight.pop(i) for i in envs if i in self._inflight]
        for f in futures:
            f.cancel()
        wait_futures(futures)

    def probe(self, obs: ObservationBatch) -> np.ndarray:
        """One request built from env 0 of a real observation batch; the checked chunk.

        For the app to call once before any rollout: a server that answers a wrong chunk shape
        or action dim, non-finite actions, a non-JSON body or ``"error"`` stops the run here,
        in one line. The chunk is discarded: no env's queue, session or ``reset`` flag changes
        (the request uses a session of its own, reset).

        Args:
            obs: an observation batch as ``act`` takes it (B >= 1; only env 0 is sent).

        Returns:
            The decoded chunk (K, ``action_dim``), env-ready (as ``act`` would execute it).

        Raises:
            RemotePolicyError: the inputs (images, instruction) or the answer are wrong; the
                message names the url (``policy.url``) and the field.
        """
        self._check_inputs(obs)
        body = self._body(obs, 0)
        if self.sessions:
            body["session"] = f"{self._client_id}/probe"
            body["reset"] = True
        try:
            answer = self.client.post("/act", body)
            return self._decode(answer)
        except RemotePolicyError as exc:
            raise RemotePolicyError(f"policy.url: probe failed: {exc}") from None

    def _check_inputs(self, obs: ObservationBatch) -> None:
        """LIBERO convention: the images and instruction OFT prompts with are there."""
        if self.convention != "libero" or self.blind:
            return
        missing = [k for k in (AGENTVIEW_KEY, WRIST_KEY) if k not in obs]
        if missing:
            raise RemotePolicyError(
                f"task.cameras: the observation lacks {', '.join(missing)}; the OpenVLA-OFT "
                "client sends the task's agentview and wrist images in every request (render "
                "them: task.cameras=[agentview,wrist])"
            )
        if not self.instruction.strip():
            raise RemotePolicyError(
                "policy.instruction: empty; the OpenVLA-OFT client sends the task's language "
                "instruction in every request (set policy.instruction or use a task with one)"
            )

    def _body(self, obs: ObservationBatch, i: int, row: int | None = None) -> dict[str, Any]:
        """Env ``i``'s request body from row ``row`` of ``obs`` (default: row ``i``)."""
        r = i if row is None else row
        if self.convention == "libero":
            body = {
                "full_image": self._image(obs, AGENTVIEW_KEY, r),
                "wrist_image": self._image(obs, WRIST_KEY, r),
                "state": libero_state(obs[STATE_KEY][r]),
                "instruction": self.instruction,
            }
            if self.send_obs:
                for k, v in obs.items():
                    if k.startswith(OBS_PREFIX) and k not in LIBERO_CARRIED:
                        body[k] = np.ascontiguousarray(v[r])
        else:
            body = {k: np.ascontiguousarray(v[r]) for k, v in obs.items()}
            body["instruction"] = self.instruction
        if self.sessions:
            body["session"] = self.session_id(i)
            body["reset"] = self._fresh[i]
        return body

    def _image(self, obs: ObservationBatch, key: str, i: int) -> np.ndarray:
        """Env ``i``'s image under ``key`` in OFT's convention (``oft_image``), else black.

        Black only with ``blind`` (``_check_inputs`` refuses a missing image otherwise).
        Non-224 images are sent at their own size: OFT's server resizes them with its training
        pipeline (``prepare_images_for_vla`` -> ``resize_image_for_policy``).
        """
        if key in obs:
            image = np.asarray(obs[key][i])
            if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
                raise ValueError(
                    f"{key} must be (B, H, W, 3) uint8, got {image.shape} {image.dtype}"
                )
            return oft_image(image)
        if not self._warned_blind:
            warnings.warn(
                f"no {key} in the observation: sending black {OFT_IMAGE_SIZE}x{OFT_IMAGE_SIZE} "
                "images (blind=True: state-only deployment)",
                stacklevel=3,
            )
            self._warned_blind = True
        return np.zeros((OFT_IMAGE_SIZE, OFT_IMAGE_SIZE, 3), np.uint8)

    def _decode(self, answer: Any) -> np.ndarray:
        if self.convention == "libero":
            chunk = as_chunk(answer, self.action_dim, np.float64, self.url, self.chunk)
            return libero_gripper_to_env(chunk, binarize=self.binarize_gripper)
        return as_chunk(answer, self.action_dim, np.float32, self.url, self.chunk)


class OpenVLAOFTRemotePolicy(RemotePolicy):
    """Client of an OpenVLA-OFT ``deploy.py`` server (LIBERO convention by default).

    ``policy_id`` is ``openvla_oft_remote@<url>``. See the module docstring for what is sent
    and how the answer is post-processed; all arguments are ``RemotePolicy``'s.
    """

    def __init__(
        self, url: str = "http://127.0.0.1:8777", *, convention: str = "libero", **kwargs: Any
    ):
        super().__init__(url, convention=convention, **kwargs)

    @property
    def policy_id(self) -> str:
        """``openvla_oft_remote@<url>`` whatever the convention."""
        return f"openvla_oft_remote@{self.url}"
