"""Serve any crest_train policy on the OpenVLA-OFT ``/act`` protocol (FastAPI + uvicorn).

``python -m crest_train.policies.serve --policy <checkpoint dir | registry name>
[--convention raw|libero] [--host 127.0.0.1] [--port 8777] [--token T] [--max-body-bytes N]
[--trust-processor-code]``

A checkpoint is checked before it is read (``policies.checkpoint``): a processor file naming a
step by ``"class"`` import path (code LeRobot would import and run) stops the server at start
(exit 2, one line naming the file and the class) unless ``--trust-processor-code`` is given.

Routes:

* ``POST /act``: a json_numpy body (OpenVLA-OFT's encoding) holding one env's observation,
  plus optional ``instruction`` (str, ignored by state-only policies), ``session`` (str or
  int) and ``reset`` (bool). The observation, by ``--convention``:

  * ``raw`` (default): ``observation.*`` arrays (``observation.state`` (D_s,),
    ``observation.environment_state`` (D_e,), ...; what ``RemotePolicy(convention="raw")``
    sends). The answer is the policy's next action chunk, float32 (K, A) with K = the
    policy's ``n_action_steps`` (1 for unchunked policies), json_numpy-encoded.
  * ``libero``: OpenVLA-OFT's LIBERO body (what ``OpenVLAOFTRemotePolicy`` sends): ``state``
    (8,) = EEF position, axis-angle, 2 gripper qpos, mapped back to ``observation.state``
    (position, quaternion xyzw, gripper qpos; ``remote.state_from_libero``); ``full_image`` /
    ``wrist_image`` (HWC uint8, OFT's LIBERO convention: ``remote.oft_image``) turned back into
    ``observation.images.agentview`` / ``observation.images.wrist`` when the policy reads
    them; any ``observation.*`` arrays in the body taken as they are (privileged state a real
    OFT server would ignore; they win over the ones rebuilt from ``state`` / images). The
    answer is in OFT's action convention: the chunk with its gripper g (robosuite, -1 open,
    +1 close) mapped to (1 - g) / 2 in [0, 1] (0 = close), float64 (K, A): the exact inverse
    of the client's ``process_action`` when it does not binarise.

  Observation checks (both conventions), each a 400 whose one-line ``error`` starts with the
  body key: every ``observation.*`` array and OFT's ``state`` must be real numbers (int or
  float; not bool, complex, strings or objects), finite (no NaN / inf, nor beyond float32's
  range, as they are fed in float32), and, where the served policy declares its
  ``input_features`` (a LeRobot policy), of the feature's shape (``observation.state:
  expected finite float array of shape (9,), got complex128``); images
  (``observation.images.*``, ``full_image``, ``wrist_image``) must be (H, W, 3) uint8, of the
  feature's (3, H, W) size where declared. A body lacking an input feature of the served
  policy is answered 400 with a one-line error naming the feature. As in OpenVLA-OFT's
  ``deploy.py``, a body ``{"encoded": "<json_numpy string>"}`` is accepted and then answered
  double-encoded (a JSON string holding the json_numpy text), and an exception raised by the
  policy is answered with the JSON string ``"error"`` (HTTP 200, kept for OFT clients); its
  one-line reason (``<ExceptionType>: <message>``) is logged at ERROR level (the traceback at
  DEBUG) and sent in the ``X-Crest-Error`` response header.
* ``GET /health``: ``{"status": "ok", "policy_id": ..., "chunk": K, "sessions": n,
  "convention": ...}``.

Sessions: every distinct ``session`` gets its own policy state (action queue, observation
history), so one server drives many client envs; ``reset: true`` (or a new session) starts a
fresh episode for that session. The least recently used sessions beyond ``max_sessions`` are
dropped. A request without ``session`` is stateless: it is answered from a freshly reset state,
like OpenVLA-OFT's server. The chunk of a request is what in-process ``act`` would return for
this and the next K - 1 steps; for policies with ``n_obs_steps > 1`` the server's history holds
only the observations of query steps (the client sends none in between).

Errors: malformed bodies, bad observation values (above) and bodies lacking a feature the
policy reads -> 400, body beyond ``--max-body-bytes`` -> 413, missing or wrong
``Authorization: Bearer <token>`` (when a token is set) -> 401; each a one-line JSON
``{"error": ...}``. Binding to anything but a loopback address requires a token.
"""

from __future__ import annotations

import argparse
import copy
import hmac
import ipaddress
import logging
import os
import socket
import sys
import threading
import traceback
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crest_train.errors import InputError
from crest_train.policies.remote import (
    AGENTVIEW_KEY,
    CONVENTIONS,
    STATE_KEY,
    WRIST_KEY,
    env_gripper_to_libero,
    oft_image,
    state_from_libero,
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8777
DEFAULT_MAX_BODY_BYTES = 8 * 2**20
"""8 MiB: two 224x224x3 uint8 images json_numpy-encoded take ~0.2 MiB."""
DEFAULT_MAX_SESSIONS = 1024
TOKEN_ENV = "CREST_SERVE_TOKEN"
NOT_SERVABLE = {
    "expert": "it reads the simulator of envs bound in-process",
    "remote": "it is a client of another server",
    "openvla_oft_remote": "it is a client of another server",
}
OBS_PREFIX = "observation."
IMAGE_PREFIX = "observation.images."
ERROR_HEADER = "X-Crest-Error"
"""Header of an ``"error"`` answer: the one-line reason the policy raised."""
MAX_HEADER_CHARS = 1000

log = logging.getLogger(__name__)


class ServeError(ValueError):
    """A server that must not or cannot start (one-line message)."""


class BadRequest(ValueError):
    """A request body that does not follow the protocol (answered 400)."""


class MissingFeature(BadRequest):
    """A well-formed body lacking an input feature of the served policy (answered 400)."""


class BadObservation(BadRequest):
    """An observation value of the wrong kind, shape or dtype, or not finite (answered 400).

    Its message starts with the body key: ``observation.state: expected ...``.
    """


@dataclass(frozen=True)
class ObsSpec:
    """What one observation must be in a body (one env, no batch axis).

    Attributes:
        image: (H, W, 3) uint8 (else real numbers, fed as float32).
        shape: the shape it must have (images (H, W, 3)); None: any.
    """

    image: bool
    shape: tuple[int, ...] | None = None

    def expected(self) -> str:
        """``finite float array of shape (9,)`` / ``uint8 image of shape (H, W, 3)``."""
        if self.image:
            return f"uint8 image of shape {self.shape or '(H, W, 3)'}"
        return "finite float array" + (f" of shape {self.shape}" if self.shape is not None else "")


# ---------------------------------------------------------------------------------------------
# binding policy


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (127.0.0.0/8, ::1 or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Refuse a non-loopback bind without a token.

    Raises:
        ServeError: ``host`` is not loopback and ``token`` is empty.
    """
    if not is_loopback(host) and not token:
        raise ServeError(
            f"refusing to serve on {host} without a token: pass --token or set {TOKEN_ENV} "
            "(clients then send 'Authorization: Bearer <token>')"
        )


# ---------------------------------------------------------------------------------------------
# policy service (framework-free)


def session_factory(policy: Any) -> Callable[[], Any]:
    """A callable returning a fresh, independent per-session copy of ``policy``.

    A ``LeRobotPolicy`` (anything with ``model``, ``preprocessor``, ``postprocessor``) gets new
    adapters sharing the weights and processors; other policies are deep-copied; a callable
    without ``act`` is taken as the factory itself.
    """
    if callable(policy) and not hasattr(policy, "act"):
        return policy
    if all(hasattr(policy, a) for a in ("model", "preprocessor", "postprocessor")):
        cls = type(policy)
        return lambda: cls(policy.model, policy.preprocessor, policy.postprocessor)
    return lambda: copy.deepcopy(policy)


def input_features(policy: Any) -> tuple[str, ...] | None:
    """The observation keys ``policy`` reads (a LeRobot policy's ``config.input_features``).

    ``None`` when the policy does not declare them (control and test policies).
    """
    features = getattr(getattr(policy, "config", None), "input_features", None)
    return None if features is None else tuple(features)


def observation_specs(policy: Any) -> dict[str, ObsSpec]:
    """Body key -> ``ObsSpec`` of the features ``policy`` declares (empty: none declared).

    A LeRobot ``PolicyFeature`` (or ``{"type", "shape"}`` dict) of type ``VISUAL`` (or any
    ``observation.images.*`` key) is an image whose (3, H, W) shape is sent (H, W, 3); any
    other feature must have its shape. A feature without a shape checks kind only.
    """
    features = getattr(getattr(policy, "config", None), "input_features", None) or {}
    specs = {}
    for key, feature in features.items():
        get = feature.get if isinstance(feature, dict) else lambda a, f=feature: getattr(f, a, None)
        kind = get("type")
        kind = getattr(kind, "name", kind)
        shape = get("shape")
        shape = None if shape is None else tuple(int(d) for d in shape)
        image = kind == "VISUAL" or key.startswith(IMAGE_PREFIX)
        if image and shape is not None:
            shape = (shape[1], shape[2], 3) if len(shape) == 3 and shape[0] == 3 else None
        specs[key] = ObsSpec(image, shape)
    return specs


class PolicyService:
    """Sessions and inference behind ``/act``: one policy state per client env.

    Calls are serialised by a lock (sessions share weights and processors).

    Args:
        policy: A Policy (``act``/``reset``), or a zero-argument factory of fresh ones.
        max_sessions: Sessions kept; the least recently used beyond it are dropped.
        convention: ``"raw"`` (``observation.*`` bodies, raw actions) or ``"libero"``
            (OpenVLA-OFT bodies and action convention); see the module docstring.
    """

    def __init__(
        self, policy: Any, max_sessions: int = DEFAULT_MAX_SESSIONS, convention: str = "raw"
    ):
        if convention not in CONVENTIONS:
            raise ServeError(f"convention: {convention!r} not in {CONVENTIONS}")
        self._factory = session_factory(policy)
        template = policy if hasattr(policy, "act") else self._factory()
        self.policy_id = str(template.policy_id)
        self.chunk = int(getattr(template, "n_action_steps", 1) or 1)
        self.features = input_features(template)
        self.specs = observation_specs(template)
        self.convention = convention
        self.max_sessions = max_sessions
        self._sessions: OrderedDict[str, Any] = OrderedDict()
        self._anonymous = self._factory()
        self._lock = threading.Lock()

    @property
    def n_sessions(self) -> int:
        """Sessions currently held."""
        return len(self._sessions)

    def parse(self, body: Any) -> tuple[dict[str, np.ndarray], str | None, bool]:
        """``(obs, session, reset)`` of a decoded body in this service's convention.

        Raises:
            BadRequest: the body does not follow the protocol.
            BadObservation: an observation of the wrong kind, shape or dtype, or not finite.
            MissingFeature: the observation lacks an input feature of the policy.
        """
        if self.convention == "libero":
            obs, session, reset = parse_libero_body(body, self.features, self.specs)
        else:
            obs, session, reset = parse_body(body, self.specs)
        for key in self.features or ():
            if key not in obs:
                hint = (
                    "an OpenVLA-OFT body carries only state, full_image and wrist_image; "
                    "send it too (client send_obs=true, policy.send_obs=true)"
                    if self.convention == "libero"
                    else "send every observation.* array the policy reads"
                )
                raise MissingFeature(
                    f"served policy {self.policy_id} needs {key}, absent from the body ({hint})"
                )
        return obs, session, reset

    def act(self, body: dict[str, Any]) -> np.ndarray:
        """The next action chunk (K, A) for one env's request body (see ``infer``).

        Raises:
            BadRequest: the body does not follow the protocol (or lacks a feature).
            Exception: whatever the policy raises (answered ``"error"``).
        """
        return self.infer(*self.parse(body))

    def infer(self, obs: dict[str, np.ndarray], session: str | None, reset: bool) -> np.ndarray:
        """The next action chunk of ``session`` for a parsed observation.

        Returns:
            float32 (K, A) (raw), or float64 (K, A) in OFT's gripper convention (libero).
        """
        with self._lock:
            policy = self._session(session, reset)
            actions = [np.asarray(policy.act(obs), dtype=np.float32)[0] for _ in range(self.chunk)]
        chunk = np.stack(actions)
        return env_gripper_to_libero(chunk) if self.convention == "libero" else chunk

    def _session(self, session: str | None, reset: bool) -> Any:
        if session is None:
            self._anonymous.reset(1)
            return self._anonymous
        policy = self._sessions.get(session)
        if policy is None:
            policy = self._factory()
            self._sessions[session] = policy
            reset = True
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        self._sessions.move_to_end(session)
        if reset:
            policy.reset(1)
        return policy


def parse_body(
    body: Any, specs: dict[str, ObsSpec] | None = None
) -> tuple[dict[str, np.ndarray], str | None, bool]:
    """``(obs, session, reset)`` of a decoded ``/act`` body.

    ``obs`` maps each ``observation.*`` key to a (1, ...) array: images uint8, everything else
    float32 (``check_observation``).

    Args:
        body: the decoded body.
        specs: body key -> ``ObsSpec`` of the served policy (``observation_specs``).

    Raises:
        BadRequest: not an object, no ``observation.*`` arrays, or wrongly typed
            ``instruction`` / ``session`` / ``reset``.
        BadObservation: an observation of the wrong kind, shape or dtype, or not finite.
    """
    if not isinstance(body, dict):
        raise BadRequest(f"body must be a JSON object, got {type(body).__name__}")
    obs = _observation_arrays(body, specs)
    if not obs:
        raise BadRequest(f"body has no {OBS_PREFIX}* arrays (keys: {sorted(body)[:8]})")
    return (obs, *_session_fields(body))


def _observation_arrays(
    body: dict[str, Any], specs: dict[str, ObsSpec] | None = None
) -> dict[str, np.ndarray]:
    """Each ``observation.*`` value of ``body``, checked, as a (1, ...) array."""
    specs = specs or {}
    obs = {}
    for key, value in body.items():
        if key.startswith(OBS_PREFIX):
            spec = specs.get(key) or ObsSpec(image=key.startswith(IMAGE_PREFIX))
            obs[key] = check_observation(key, value, spec)[None]
    return obs


def check_observation(key: str, value: Any, spec: ObsSpec, dtype: type = np.float32) -> np.ndarray:
    """One env's observation ``value`` checked against ``spec``: uint8 image or real array.

    Args:
        key: the body key (named in the error).
        value: a json_numpy-decoded array, or a (nested) JSON list of numbers.
        spec: what it must be.
        dtype: the float dtype a non-image is returned in (it must be finite in float32,
            the dtype policies read, either way).

    Returns:
        The (H, W, 3) uint8 image, or the ``dtype`` array (no batch axis).

    Raises:
        BadObservation: one line starting with ``key``, e.g. ``observation.state: expected
            finite float array of shape (9,), got complex128``.
    """
    arr = _as_array(key, value, spec)
    if spec.image:
        if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[-1] != 3:
            raise BadObservation(
                f"{key}: expected {spec.expected()}, got {arr.dtype} of shape {arr.shape}"
            )
        if spec.shape is not None and arr.shape != spec.shape:
            raise BadObservation(f"{key}: expected {spec.expected()}, got shape {arr.shape}")
        return arr
    if arr.dtype.kind not in "iuf":
        raise BadObservation(f"{key}: expected {spec.expected()}, got {arr.dtype}")
    if spec.shape is not None and arr.shape != spec.shape:
        raise BadObservation(f"{key}: expected {spec.expected()}, got shape {arr.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        finite = np.isfinite(arr.astype(np.float32))
    if not finite.all():
        raw = arr.astype(np.float64)
        nan, inf = int(np.isnan(raw).sum()), int(np.isinf(raw).sum())
        big = int((~finite).sum()) - nan - inf
        parts = [f"{n} {what}" for n, what in ((nan, "NaN"), (inf, "inf")) if n]
        parts += [f"{big} beyond float32's range"] if big else []
        first = int(np.flatnonzero(~finite.reshape(-1))[0])
        raise BadObservation(
            f"{key}: expected {spec.expected()}, got {' and '.join(parts)} (first at flat "
            f"index {first})"
        )
    return arr.astype(dtype)


def _as_array(key: str, value: Any, spec: ObsSpec) -> np.ndarray:
    """``value`` as an ndarray; a JSON list must hold only (nested lists of) int / float."""
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, list):
        bad = _non_number(value)
        if bad is not None:
            raise BadObservation(
                f"{key}: expected {spec.expected()}, got a list holding {type(bad).__name__}"
            )
        try:
            return np.asarray(value)
        except ValueError:  # ragged
            raise BadObservation(f"{key}: expected {spec.expected()}, got a ragged list") from None
    if isinstance(value, int | float) and not isinstance(value, bool):
        return np.asarray(value)
    raise BadObservation(f"{key}: expected {spec.expected()}, got {type(value).__name__}")


def _non_number(items: list) -> Any:
    """The first element (depth first) that is neither an int / float nor a list, else None."""
    stack = [items]
    while stack:
        for item in stack.pop():
            if isinstance(item, list):
                stack.append(item)
            elif isinstance(item, bool) or not isinstance(item, int | float):
                return item
    return None


def _session_fields(body: dict[str, Any]) -> tuple[str | None, bool]:
    """``(session, reset)`` of a body, its ``instruction`` type checked."""
    if not isinstance(body.get("instruction", ""), str):
        raise BadRequest("instruction must be a string")
    session = body.get("session")
    if session is not None and (isinstance(session, bool) or not isinstance(session, str | int)):
        raise BadRequest("session must be a string or an integer")
    reset = body.get("reset", False)
    if not isinstance(reset, bool):
        raise BadRequest("reset must be true or false")
    return None if session is None else str(session), reset


LIBERO_IMAGES = (("full_image", AGENTVIEW_KEY), ("wrist_image", WRIST_KEY))


def parse_libero_body(
    body: Any,
    features: tuple[str, ...] | None = None,
    specs: dict[str, ObsSpec] | None = None,
) -> tuple[dict[str, np.ndarray], str | None, bool]:
    """``(obs, session, reset)`` of a decoded OpenVLA-OFT LIBERO body.

    ``state`` (8,) becomes ``observation.state`` (1, 9) float32; ``full_image`` /
    ``wrist_image`` are turned back from OFT's convention (``oft_image``) into
    ``observation.images.agentview`` /
    ``observation.images.wrist`` (1, H, W, 3) uint8 when ``features`` names them (or is
    ``None``; they are checked either way); ``observation.*`` arrays in the body are kept as
    they are and win.

    Args:
        body: the decoded body.
        features: the served policy's input keys (None: undeclared).
        specs: body key -> ``ObsSpec`` of the served policy (``observation_specs``); the
            state and images rebuilt from OFT's fields are checked against it too.

    Raises:
        BadRequest: not an object, ``state`` missing, or a malformed session field.
        BadObservation: ``state`` not 8 finite real numbers, an image that is not HWC uint8
            RGB (of the policy's size), or a bad ``observation.*`` array.
    """
    specs = specs or {}
    if not isinstance(body, dict):
        raise BadRequest(f"body must be a JSON object, got {type(body).__name__}")
    if "state" not in body:
        raise BadRequest(f"an OpenVLA-OFT body needs 'state' (keys: {sorted(body)[:8]})")
    state = check_observation("state", body["state"], ObsSpec(False, (8,)), np.float64)
    rebuilt = state_from_libero(state)
    if STATE_KEY in specs and STATE_KEY not in body:
        _check_rebuilt(f"state (as {STATE_KEY})", rebuilt, specs[STATE_KEY])
    obs = {STATE_KEY: rebuilt[None]}
    for name, key in LIBERO_IMAGES:
        if name not in body:
            continue
        image = check_observation(name, body[name], ObsSpec(image=True))
        if features is not None and key not in features:
            continue  # checked, not mapped: the policy does not read it
        if key in specs and key not in body:
            _check_rebuilt(f"{name} (as {key})", image, specs[key])
        obs[key] = oft_image(image)[None]
    obs.update(_observation_arrays(body, specs))
    return (obs, *_session_fields(body))


def _check_rebuilt(name: str, arr: np.ndarray, spec: ObsSpec) -> None:
    if spec.shape is not None and arr.shape != spec.shape:
        raise BadObservation(
            f"{name}: the served policy expects {spec.expected()}, got shape {arr.shape}"
        )


# ---------------------------------------------------------------------------------------------
# HTTP app


def error_reason(exc: BaseException) -> str:
    """``<ExceptionType>: <message>`` on one line (whitespace runs collapsed)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def header_text(text: str, limit: int = MAX_HEADER_CHARS) -> str:
    """``text`` as a header value: one line, ASCII (others backslash-escaped), ``limit`` chars."""
    text = " ".join(text.split()).encode("ascii", "backslashreplace").decode("ascii")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def make_app(
    service: PolicyService,
    token: str | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
):
    """The FastAPI app serving ``service`` (see the module docstring for the protocol)."""
    import json_numpy
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response
    from starlette.concurrency import run_in_threadpool

    app = FastAPI(
        title="crest_train policy server", docs_url=None, redoc_url=None, openapi_url=None
    )
    expected = f"Bearer {token}".encode() if token else None

    def fail(status: int, message: str, **headers: str) -> JSONResponse:
        return JSONResponse(
            {"error": " ".join(message.split())}, status_code=status, headers=headers
        )

    async def authorise(request: Request, call_next):
        if expected is not None:
            given = request.headers.get("authorization", "").encode()
            if not hmac.compare_digest(given, expected):
                return fail(401, "missing or wrong bearer token", **{"WWW-Authenticate": "Bearer"})
        return await call_next(request)

    app.middleware("http")(authorise)

    @app.get("/health")
    async def health() -> dict:
        return {
            "status": "ok",
            "policy_id": service.policy_id,
            "chunk": service.chunk,
            "sessions": service.n_sessions,
            "convention": service.convention,
        }

    async def act(request: Request):
        declared = request.headers.get("content-length")
        if declared is not None:
            if not declared.isdigit():
                return fail(400, "malformed Content-Length")
            if int(declared) > max_body_bytes:
                return fail(413, f"body of {declared} bytes exceeds the limit of {max_body_bytes}")
        raw = bytearray()
        async for part in request.stream():
            raw += part
            if len(raw) > max_body_bytes:
                return fail(413, f"body exceeds the limit of {max_body_bytes} bytes")
        try:
            body = json_numpy.loads(raw.decode("utf-8"))
            double_encoded = isinstance(body, dict) and "encoded" in body
            if double_encoded:
                if len(body) != 1 or not isinstance(body["encoded"], str):
                    raise BadRequest("an 'encoded' body must hold only the encoded string")
                body = json_numpy.loads(body["encoded"])
            parsed = service.parse(body)
        except (MissingFeature, BadObservation) as exc:
            return fail(400, str(exc))
        except Exception as exc:  # any decoding failure is the client's: 400, one line
            return fail(400, f"malformed body: {type(exc).__name__}: {exc}")
        try:
            chunk = await run_in_threadpool(service.infer, *parsed)
        except Exception as exc:  # as OpenVLA-OFT's deploy.py: log, answer "error"
            reason = error_reason(exc)
            log.error("policy raised on /act: %s", reason)
            log.debug("policy traceback:\n%s", traceback.format_exc())
            return JSONResponse("error", headers={ERROR_HEADER: header_text(reason)})
        text = json_numpy.dumps(chunk)
        if double_encoded:
            return JSONResponse(text)
        return Response(text, media_type="application/json")

    # this module uses postponed annotations: hand FastAPI the Request class itself
    act.__annotations__["request"] = Request
    app.post("/act")(act)
    return app


# ---------------------------------------------------------------------------------------------
# running


@dataclass
class ServerHandle:
    """A server running in a background thread (``start_server``).

    Attributes:
        url: ``http://host:port`` to hand to a ``RemotePolicy``.
        host: Bound address.
        port: Bound port (the free port picked when 0 was asked).
        service: The ``PolicyService`` behind the app (``None`` for a foreign app).
    """

    url: str
    host: str
    port: int
    service: PolicyService | None
    _server: Any
    _thread: threading.Thread

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask uvicorn to exit and wait for its thread."""
        self._server.should_exit = True
        self._thread.join(timeout_s)

    def __enter__(self) -> ServerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _bind(host: str, port: int) -> socket.socket:
    family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(address)
    sock.set_inheritable(True)
    return sock


def _uvicorn_server(app, log_level: str):
    import uvicorn

    config = uvicorn.Config(app, log_level=log_level, lifespan="off", access_log=False)
    return uvicorn.Server(config)


def _url(host: str, port: int) -> str:
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def start_app(
    app: Any,
    host: str = DEFAULT_HOST,
    port: int = 0,
    service: PolicyService | None = None,
    log_level: str = "warning",
    startup_timeout_s: float = 20.0,
) -> ServerHandle:
    """Run any ASGI ``app`` under uvicorn in a daemon thread; ``port=0`` picks a free port.

    Raises:
        ServeError: uvicorn did not start within ``startup_timeout_s`` seconds.
    """
    sock = _bind(host, port)
    server = _uvicorn_server(app, log_level)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    waiter = threading.Event()
    for _ in range(int(startup_timeout_s / 0.01)):
        if server.started or not thread.is_alive():
            break
        waiter.wait(0.01)
    if not server.started:
        server.should_exit = True
        sock.close()
        raise ServeError(f"policy server on {host}:{port} did not start")
    bound = sock.getsockname()[1]
    return ServerHandle(_url(host, bound), host, bound, service, server, thread)


def start_server(
    policy: Any,
    host: str = DEFAULT_HOST,
    port: int = 0,
    token: str | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    max_sessions: int = DEFAULT_MAX_SESSIONS,
    log_level: str = "warning",
    convention: str = "raw",
    trust_processor_code: bool = False,
) -> ServerHandle:
    """Serve ``policy`` from a background thread (tests, notebooks).

    Args:
        policy: A Policy, a factory of fresh ones, a checkpoint directory or a registry name.
        host: Address to bind (loopback unless a token is given).
        port: TCP port; 0 picks a free one.
        token: Required bearer token (``None``: none required, loopback only).
        max_body_bytes: Largest accepted ``/act`` body, bytes.
        max_sessions: Sessions kept before the least recently used are dropped.
        log_level: uvicorn's log level.
        convention: ``"raw"`` or ``"libero"`` (OpenVLA-OFT bodies and actions).
        trust_processor_code: a checkpoint directory's processor files may name steps by
            ``"class"`` import path (code it names runs); off: such a checkpoint is refused.

    Returns:
        A handle with ``url``, ``port``, ``service`` and ``stop()``.

    Raises:
        ServeError: non-loopback ``host`` without ``token``, an unknown convention, or the
            server did not start.
        InputError: an incomplete or corrupt checkpoint, or one naming code without trust
            (``CheckpointError``, ``UntrustedCodeError``).
    """
    check_bind(host, token)
    if convention not in CONVENTIONS:
        raise ServeError(f"convention: {convention!r} not in {CONVENTIONS}")
    if isinstance(policy, str | Path):
        policy = resolve_policy(str(policy), trust_processor_code=trust_processor_code)
    service = PolicyService(policy, max_sessions=max_sessions, convention=convention)
    app = make_app(service, token, max_body_bytes)
    return start_app(app, host, port, service=service, log_level=log_level)


def resolve_policy(
    spec: str, device: str | None = None, *, trust_processor_code: bool = False
) -> Any:
    """The policy named by ``--policy``: a checkpoint directory or an argument-free registry name.

    Raises:
        ServeError: neither a directory nor a buildable registry name.
        InputError: a checkpoint that is incomplete, corrupt, or names code without
            ``trust_processor_code`` (``load_policy``).
    """
    from crest_train.policies import POLICIES, load_policy

    if Path(spec).is_dir():
        return load_policy(spec, device=device, trust_processor_code=trust_processor_code)
    if spec in NOT_SERVABLE:
        raise ServeError(f"--policy {spec!r} cannot be served: {NOT_SERVABLE[spec]}")
    if spec in POLICIES:
        try:
            return POLICIES.make(spec)
        except TypeError as exc:
            raise ServeError(
                f"--policy {spec!r} cannot be built without arguments: {exc}"
            ) from None
    raise ServeError(
        f"--policy {spec!r} is neither a checkpoint directory nor a registry name "
        f"(known: {', '.join(POLICIES.known())})"
    )


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser."""
    parser = argparse.ArgumentParser(
        prog="python -m crest_train.policies.serve",
        description="Serve a crest_train policy on the OpenVLA-OFT /act protocol (json_numpy).",
    )
    parser.add_argument(
        "--policy", required=True, help="checkpoint directory or registry name (e.g. zero)"
    )
    parser.add_argument(
        "--convention",
        choices=CONVENTIONS,
        default="raw",
        help="body and action convention: raw (observation.* arrays, raw actions) or libero "
        "(OpenVLA-OFT's state / full_image / wrist_image body, OFT gripper) (default %(default)s)",
    )
    parser.add_argument("--host", default=DEFAULT_HOST, help="bind address (default %(default)s)")
    parser.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help="TCP port (default %(default)s)"
    )
    parser.add_argument(
        "--token",
        default=os.environ.get(TOKEN_ENV),
        help=f"required bearer token; mandatory off loopback (default: ${TOKEN_ENV})",
    )
    parser.add_argument(
        "--max-body-bytes",
        type=int,
        default=DEFAULT_MAX_BODY_BYTES,
        help="largest /act body accepted, bytes (default %(default)s)",
    )
    parser.add_argument(
        "--max-sessions", type=int, default=DEFAULT_MAX_SESSIONS, help="client sessions kept (LRU)"
    )
    parser.add_argument(
        "--device", default=None, help="torch device of a checkpoint (default: its own)"
    )
    parser.add_argument(
        "--trust-processor-code",
        action="store_true",
        help="let a checkpoint's processor files name steps by 'class' import path: LeRobot "
        "imports and calls them, so code the checkpoint names runs (default: refused)",
    )
    parser.add_argument("--log-level", default="info", help="uvicorn log level")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the server in the foreground until interrupted."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        check_bind(args.host, args.token)
        sock = _bind(args.host, args.port)
        policy = resolve_policy(
            args.policy, device=args.device, trust_processor_code=args.trust_processor_code
        )
    except (ServeError, InputError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    service = PolicyService(policy, max_sessions=args.max_sessions, convention=args.convention)
    app = make_app(service, args.token, args.max_body_bytes)
    url = _url(args.host, sock.getsockname()[1])
    print(f"serving {service.policy_id} ({args.convention} convention) on {url}", flush=True)
    _uvicorn_server(app, args.log_level).run(sockets=[sock])
    return 0


if __name__ == "__main__":
    sys.exit(main())
