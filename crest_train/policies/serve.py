"""Serve any crest_train policy on the OpenVLA-OFT ``/act`` protocol (FastAPI + uvicorn).

``python -m crest_train.policies.serve --policy <checkpoint dir | registry name>
[--convention raw|libero] [--host 127.0.0.1] [--port 8777] [--token T] [--max-body-bytes N]``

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

  A body lacking an input feature of the served policy (a LeRobot policy's
  ``input_features``) is answered 400 with a one-line error naming the feature. As in
  OpenVLA-OFT's ``deploy.py``, a body ``{"encoded": "<json_numpy string>"}`` is accepted and
  then answered double-encoded (a JSON string holding the json_numpy text), and an exception
  raised by the policy is answered with the JSON string ``"error"`` (HTTP 200; the traceback
  is logged).
* ``GET /health``: ``{"status": "ok", "policy_id": ..., "chunk": K, "sessions": n,
  "convention": ...}``.

Sessions: every distinct ``session`` gets its own policy state (action queue, observation
history), so one server drives many client envs; ``reset: true`` (or a new session) starts a
fresh episode for that session. The least recently used sessions beyond ``max_sessions`` are
dropped. A request without ``session`` is stateless: it is answered from a freshly reset state,
like OpenVLA-OFT's server. The chunk of a request is what in-process ``act`` would return for
this and the next K - 1 steps; for policies with ``n_obs_steps > 1`` the server's history holds
only the observations of query steps (the client sends none in between).

Errors: malformed bodies and bodies lacking a feature the policy reads -> 400, body beyond
``--max-body-bytes`` -> 413, missing or wrong ``Authorization: Bearer <token>`` (when a token
is set) -> 401; each a one-line JSON ``{"error": ...}``. Binding to anything but a loopback
address requires a token.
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

log = logging.getLogger(__name__)


class ServeError(ValueError):
    """A server that must not or cannot start (one-line message)."""


class BadRequest(ValueError):
    """A request body that does not follow the protocol (answered 400)."""


class MissingFeature(BadRequest):
    """A well-formed body lacking an input feature of the served policy (answered 400)."""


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
            MissingFeature: the observation lacks an input feature of the policy.
        """
        if self.convention == "libero":
            obs, session, reset = parse_libero_body(body, self.features)
        else:
            obs, session, reset = parse_body(body)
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


def parse_body(body: Any) -> tuple[dict[str, np.ndarray], str | None, bool]:
    """``(obs, session, reset)`` of a decoded ``/act`` body.

    ``obs`` maps each ``observation.*`` key to a (1, ...) array: uint8 kept (images), any other
    numeric dtype as float32.

    Raises:
        BadRequest: not an object, no ``observation.*`` arrays, non-numeric values, or wrongly
            typed ``instruction`` / ``session`` / ``reset``.
    """
    if not isinstance(body, dict):
        raise BadRequest(f"body must be a JSON object, got {type(body).__name__}")
    obs = _observation_arrays(body)
    if not obs:
        raise BadRequest(f"body has no {OBS_PREFIX}* arrays (keys: {sorted(body)[:8]})")
    return (obs, *_session_fields(body))


def _observation_arrays(body: dict[str, Any]) -> dict[str, np.ndarray]:
    """Each ``observation.*`` value of ``body`` as a (1, ...) array (uint8 kept, else float32)."""
    obs = {}
    for key, value in body.items():
        if not key.startswith(OBS_PREFIX):
            continue
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):
            raise BadRequest(f"{key} is not an array") from None
        if arr.dtype != np.uint8:
            if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
                raise BadRequest(f"{key} must be numeric, got dtype {arr.dtype}")
            arr = arr.astype(np.float32)
        obs[key] = arr[None]
    return obs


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
    body: Any, features: tuple[str, ...] | None = None
) -> tuple[dict[str, np.ndarray], str | None, bool]:
    """``(obs, session, reset)`` of a decoded OpenVLA-OFT LIBERO body.

    ``state`` (8,) becomes ``observation.state`` (1, 9) float32; ``full_image`` /
    ``wrist_image`` are turned back from OFT's convention (``oft_image``) into
    ``observation.images.agentview`` /
    ``observation.images.wrist`` (1, H, W, 3) uint8 when ``features`` names them (or is
    ``None``); ``observation.*`` arrays in the body are kept as they are and win.

    Raises:
        BadRequest: not an object, ``state`` missing or not 8 finite numbers, an image that is
            not HWC uint8 RGB, or a malformed ``observation.*`` / session field.
    """
    if not isinstance(body, dict):
        raise BadRequest(f"body must be a JSON object, got {type(body).__name__}")
    if "state" not in body:
        raise BadRequest(f"an OpenVLA-OFT body needs 'state' (keys: {sorted(body)[:8]})")
    try:
        state = np.asarray(body["state"], dtype=np.float64)
    except (TypeError, ValueError):
        raise BadRequest("state must be 8 numbers") from None
    if state.shape != (8,) or not np.all(np.isfinite(state)):
        raise BadRequest(f"state must be 8 finite numbers, got shape {state.shape}")
    obs = {STATE_KEY: state_from_libero(state)[None]}
    for name, key in LIBERO_IMAGES:
        if name not in body or (features is not None and key not in features):
            continue
        image = body[name]
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3):
            raise BadRequest(f"{name} must be an (H, W, 3) uint8 array")
        if image.shape[-1] != 3:
            raise BadRequest(f"{name} must be (H, W, 3), got {image.shape}")
        obs[key] = oft_image(image)[None]
    obs.update(_observation_arrays(body))
    return (obs, *_session_fields(body))


# ---------------------------------------------------------------------------------------------
# HTTP app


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
        except MissingFeature as exc:
            return fail(400, str(exc))
        except Exception as exc:  # any decoding failure is the client's: 400, one line
            return fail(400, f"malformed body: {type(exc).__name__}: {exc}")
        try:
            chunk = await run_in_threadpool(service.infer, *parsed)
        except Exception:  # as OpenVLA-OFT's deploy.py: log, answer "error"
            log.error("policy raised on /act:\n%s", traceback.format_exc())
            return JSONResponse("error")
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

    Returns:
        A handle with ``url``, ``port``, ``service`` and ``stop()``.

    Raises:
        ServeError: non-loopback ``host`` without ``token``, an unknown convention, or the
            server did not start.
    """
    check_bind(host, token)
    if convention not in CONVENTIONS:
        raise ServeError(f"convention: {convention!r} not in {CONVENTIONS}")
    if isinstance(policy, str | Path):
        policy = resolve_policy(str(policy))
    service = PolicyService(policy, max_sessions=max_sessions, convention=convention)
    app = make_app(service, token, max_body_bytes)
    return start_app(app, host, port, service=service, log_level=log_level)


def resolve_policy(spec: str, device: str | None = None) -> Any:
    """The policy named by ``--policy``: a checkpoint directory or an argument-free registry name.

    Raises:
        ServeError: neither a directory nor a buildable registry name.
    """
    from crest_train.policies import POLICIES, load_policy

    if Path(spec).is_dir():
        return load_policy(spec, device=device)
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
    parser.add_argument("--log-level", default="info", help="uvicorn log level")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the server in the foreground until interrupted."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        check_bind(args.host, args.token)
        sock = _bind(args.host, args.port)
        policy = resolve_policy(args.policy, device=args.device)
    except (ServeError, OSError) as exc:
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
