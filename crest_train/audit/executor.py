"""Where the rollout envs live: this process, worker processes, or Ray actors.

Every pool holds ``n_envs`` envs of one task, built by a picklable ``make_env`` (e.g.
``functools.partial(crest_train.taskrun.make_task_env, task, horizon)``), and offers what
``crest_train.audit.rollout.run_batch`` needs (``EnvBackend``): start jobs on envs 0..B-1 and
step a subset of envs with given actions (each rendering its cameras or not, as the rollout
asks: ``images`` flags, see ``run_batch``'s ``render``). The policy stays in the calling process
and sees one (B, D) batch per control step whatever the pool, so the batches, and therefore the
rows, are those of the serial path.

Env ``i`` lives on worker ``i % n_workers``, so a partial last batch still spreads over all
workers. A job that raises or goes unstable inside a worker is an error result for that job
only (``start_env`` / ``step_env`` catch it there); a worker that dies (killed, out of memory)
raises :class:`WorkerDied` in the calling process (one line naming the executor, the worker
and how it died), and the pool is then closed. ``restart()`` builds every worker afresh and
opens the pool again; ``rollout.run_jobs`` does so and reruns the batch the death cut short
(bounded: ``max_restarts`` per call), so a killed worker costs one batch, not the run.

- ``serial``: :class:`SerialEnvPool`, the envs in this process (the default path).
- ``process``: :class:`EnvPool`, ``multiprocessing`` workers (spawn context) over pipes, like
  gymnasium's ``AsyncVectorEnv``; each worker builds its own envs.
- ``ray``: :class:`RayEnvPool`, one Ray actor per worker, for more than one machine
  (``pip install crest_train[ray]``; ``ray.init`` is called if Ray is not initialised yet).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import multiprocessing as mp
import os
import pickle
import signal
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from crest_train.audit.rollout import (
    EnvBackend,
    Job,
    LocalEnvs,
    StartResult,
    StepResult,
    WorkerDied,
    start_env,
    step_env,
)
from crest_train.envs.base import SimEnv, SimState
from crest_train.registry import Registry

log = logging.getLogger(__name__)

EXECUTORS: Registry = Registry("executor")
"""Executor name -> ``pool(make_env, n_envs, n_workers, **kwargs)`` (``make_env_pool``)."""

_POLL_S = 1.0
"""How often a waiting call checks that its worker is still alive, seconds."""


__all__ = [
    "EXECUTORS",
    "EnvPool",
    "InProcessEnvs",
    "RayEnvPool",
    "SerialEnvPool",
    "WorkerDied",
    "WorkerEnvs",
    "WorkerError",
    "make_env_pool",
    "pool_map",
]


class WorkerError(RuntimeError):
    """A pool worker raised outside a job (building envs, a bad command); carries its traceback."""


def _layout(n_envs: int, n_workers: int) -> list[list[int]]:
    """Global env ids held by each worker: env ``i`` on worker ``i % n_workers``."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if n_workers < 1:
        raise ValueError(f"n_workers must be >= 1, got {n_workers}")
    n_workers = min(n_workers, n_envs)
    return [list(range(w, n_envs, n_workers)) for w in range(n_workers)]


def _writeable(job: Job) -> Job:
    """The job with writeable state arrays; a job whose arrays are writeable is returned as is.

    Ray hands out read-only, zero-copy arrays, which ``mujoco.mj_setState`` refuses.
    """
    st = job.start
    if not isinstance(st, SimState) or (st.mujoco.flags.writeable and st.flat.flags.writeable):
        return job  # (a malformed state fails in start_env, as that job's error row)
    start = dataclasses.replace(
        st,
        mujoco=st.mujoco.copy(),
        flat=st.flat.copy(),
        extras={k: np.array(v) for k, v in st.extras.items()},
    )
    return dataclasses.replace(job, start=start)


@dataclasses.dataclass
class _Raised:
    """An exception an ``apply`` function raised in a worker, carried back to be re-raised."""

    exc: BaseException
    tb: str


def _apply_caught(fn: Callable, env: SimEnv, slot: dict, arg: Any) -> Any:
    try:
        return fn(env, slot, arg)
    except Exception as exc:
        tb = traceback.format_exc()
        try:
            pickle.dumps(exc)
        except Exception:  # an exception that does not pickle travels as its text
            exc = RuntimeError(f"{type(exc).__name__}: {exc}")
        return _Raised(exc, tb)


def _same(arg: Any) -> Any:
    return arg


def _unwrap(results: list) -> list:
    """Results of ``apply``; the first carried exception is raised.

    The worker's traceback is attached to it as a note.
    """
    for r in results:
        if isinstance(r, _Raised):
            r.exc.add_note(f"raised in an env worker:\n{r.tb}")
            raise r.exc
    return results


class WorkerEnvs:
    """The envs of one worker (a process or a Ray actor) and the two calls run on them.

    Args:
        make_env: builds one env (picklable).
        n: how many envs.
        copy_args: give each ``apply`` function a deep copy of its argument (a Ray actor's:
            Ray hands out read-only, zero-copy arrays, which ``mujoco.mj_setState`` refuses;
            a process worker's arguments are fresh, writeable unpickled objects already).
    """

    def __init__(self, make_env: Callable[[], SimEnv], n: int, copy_args: bool = False):
        from crest_train import faults

        faults.disable()  # a run's fault points count in the run's process, not here
        if "torch" in sys.modules:  # a make_env that imports torch: keep it to one thread
            sys.modules["torch"].set_num_threads(1)
        self.envs = [make_env() for _ in range(n)]
        self.slots: list[dict] = [{} for _ in range(n)]
        """Per-env state an ``apply`` function keeps between calls (an expert, an episode)."""
        self.copy_args = copy_args

    def ready(self) -> int:
        """Number of envs (a Ray actor's readiness probe)."""
        return len(self.envs)

    def pid(self) -> int:
        """The worker's process id (a Ray actor's, for ``RayEnvPool.pids``)."""
        return os.getpid()

    def start(self, items: Sequence[tuple[int, Job]]) -> list[StartResult]:
        """Start each ``(local env index, job)``."""
        return [start_env(self.envs[i], _writeable(job)) for i, job in items]

    def __repr__(self) -> str:
        return f"WorkerEnvs({len(self.envs)} envs)"

    def step(self, items: Sequence[tuple[int, np.ndarray, int, bool]]) -> list[StepResult]:
        """Step each ``(local env index, action, t, images)`` (``images``: render the cameras)."""
        return [step_env(self.envs[i], action, t, images) for i, action, t, images in items]

    def renders(self, items: Sequence = ()) -> list[int]:
        """Each env's ``renders`` counter (camera images rendered so far; 0 without one).

        ``items`` is unused (every pool call carries a list).
        """
        return [int(getattr(env, "renders", 0)) for env in self.envs]

    def apply(self, items: Sequence[tuple[int, Callable, Any]]) -> list:
        """``fn(env, slot, arg)`` for each ``(local env index, fn, arg)``, one after the other.

        An exception is returned (as :class:`_Raised`), not raised, so the caller re-raises
        the function's own error.
        """
        own = copy.deepcopy if self.copy_args else _same
        return [_apply_caught(fn, self.envs[i], self.slots[i], own(arg)) for i, fn, arg in items]

    def close(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()
        self.envs = []
        self.slots = []


class _PoolBase:
    """Scatter/gather over workers.

    Subclasses implement ``_call`` (all workers in parallel), ``_spawn`` (build every worker)
    and ``close``.
    """

    executor = ""
    """The executor's name (:data:`EXECUTORS`), in :class:`WorkerDied` messages."""

    def __init__(self, n_envs: int, n_workers: int):
        self.layout = _layout(n_envs, n_workers)
        self.n_envs = n_envs
        self.n_workers = len(self.layout)
        self._where = {g: (w, j) for w, ids in enumerate(self.layout) for j, g in enumerate(ids)}
        self.closed = False

    def __len__(self) -> int:
        return self.n_envs

    def _call(self, method: str, per_worker: dict[int, list]) -> dict[int, list]:
        raise NotImplementedError

    def _scatter(self, method: str, items: Sequence[tuple[int, tuple]]) -> list:
        """Run ``method`` on ``(global env id, args)`` items; results in item order."""
        if self.closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
        per_worker: dict[int, list] = {}
        order = []
        for g, args in items:
            w, j = self._where[g]
            order.append((w, len(per_worker.setdefault(w, []))))
            per_worker[w].append((j, *args))
        results = self._call(method, per_worker)
        return [results[w][k] for w, k in order]

    def start(self, jobs: Sequence[Job]) -> list[StartResult]:
        """Start ``jobs[i]`` on env ``i`` (in parallel across workers)."""
        if len(jobs) > self.n_envs:
            raise ValueError(f"{len(jobs)} jobs for {self.n_envs} envs")
        return self._scatter("start", [(i, (job,)) for i, job in enumerate(jobs)])

    def step(
        self,
        indices: Sequence[int],
        actions: Sequence[np.ndarray],
        t: int,
        images: Sequence[bool] | None = None,
    ) -> list[StepResult]:
        """Step env ``indices[j]`` with ``actions[j]`` (in parallel across workers).

        ``images[j]``: render env ``indices[j]``'s cameras (None: all do).
        """
        flags = [True] * len(indices) if images is None else [bool(f) for f in images]
        items = [
            (i, (np.asarray(a), t, f)) for i, a, f in zip(indices, actions, flags, strict=True)
        ]
        return self._scatter("step", items)

    def apply(self, fn: Callable, items: Sequence[tuple[int, Any]]) -> list:
        """``fn(env, slot, arg)`` on env ``g`` for each ``(g, arg)``, in the env's worker.

        Items of one worker run one after the other, workers in parallel; results come in
        item order. ``fn`` must pickle (a module-level function or a ``functools.partial``);
        ``slot`` is a dict that lives with the env (kept between calls, lost on restart).

        Raises:
            the exception ``fn`` raised (the first in item order), WorkerDied, WorkerError.
        """
        return _unwrap(self._scatter("apply", [(g, (fn, arg)) for g, arg in items]))

    def heads(self) -> list[int]:
        """One env id per worker (its first env): where ``pool_map`` runs its items."""
        return [ids[0] for ids in self.layout]

    def map(self, fn: Callable, items: Sequence[Any], chunk: int = 1) -> list:
        """:func:`pool_map` on this pool (for callers below the audit layer)."""
        return pool_map(self, fn, items, chunk)

    def _submit(self, w: int, fn: Callable, args: Sequence[Any]) -> None:
        """Start ``fn(env, slot, arg)`` for each of ``args`` on worker ``w``'s first env.

        Returns at once; :meth:`_reply` gives the results. One call per worker at a time.
        """
        raise NotImplementedError

    def _reply(self) -> tuple[int, list]:
        """Wait for the first submitted call to finish: (worker, its raw ``apply`` results).

        Raises:
            WorkerDied: a worker with a call in flight died (the pool is closed).
            WorkerError: a worker's ``apply`` itself failed; the other calls are drained.
        """
        raise NotImplementedError

    def renders(self) -> list[int]:
        """Each env's ``renders`` counter (camera images rendered so far), in env order."""
        if self.closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
        counts = self._call("renders", {w: [] for w in range(self.n_workers)})
        out = [0] * self.n_envs
        for w, ids in enumerate(self.layout):
            for g, count in zip(ids, counts[w], strict=True):
                out[g] = count
        return out

    def restart(self) -> None:
        """Build every worker afresh (fresh envs) and open the pool again.

        After :class:`WorkerDied` (the pool closed itself); an open pool is closed first.

        Raises:
            WorkerError, WorkerDied: as when the pool was built.
        """
        self.close()
        self.closed = False
        self._spawn()

    def _spawn(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


class InProcessEnvs(LocalEnvs):
    """Envs of this process behind the pool interface, ``apply`` included (serial).

    Args:
        envs: the envs; they stay the caller's unless ``owns`` (then ``close`` closes them).
        owns: close the envs on ``close``.
    """

    executor = "serial"

    def __init__(self, envs: Sequence[SimEnv], owns: bool = False):
        super().__init__(envs)
        self.slots: list[dict] = [{} for _ in self.envs]
        self.owns = owns

    def apply(self, fn: Callable, items: Sequence[tuple[int, Any]]) -> list:
        """``fn(env, slot, arg)`` on env ``g`` for each ``(g, arg)``, here, in order."""
        while len(self.slots) < len(self.envs):
            self.slots.append({})
        return [fn(self.envs[g], self.slots[g], arg) for g, arg in items]

    def heads(self) -> list[int]:
        """``[0]``: ``pool_map`` runs every item on the first env."""
        return [0]

    def map(self, fn: Callable, items: Sequence[Any], chunk: int = 1) -> list:
        """:func:`pool_map` on these envs (for callers below the audit layer)."""
        return pool_map(self, fn, items, chunk)

    def close(self) -> None:
        """Close the envs if this object owns them."""
        if self.owns:
            super().close()


class SerialEnvPool(InProcessEnvs):
    """``n_envs`` envs built in this process (the ``serial`` executor; owns and closes them)."""

    def __init__(self, make_env: Callable[[], SimEnv], n_envs: int):
        _layout(n_envs, 1)
        super().__init__([make_env() for _ in range(n_envs)], owns=True)


def _worker_main(conn, make_env: Callable[[], SimEnv], n: int) -> None:
    """A pool process: build the envs, then serve ``(method, items)`` until ``close`` or EOF.

    A parent that is gone (closed pipe: killed, or exited) ends the worker quietly.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    envs = None
    try:
        try:
            envs = WorkerEnvs(make_env, n)
        except Exception:
            conn.send(("error", traceback.format_exc()))
            return
        conn.send(("ok", n))
        while True:
            method, items = conn.recv()
            if method == "close":
                envs.close()
                envs = None
                conn.send(("ok", None))
                return
            try:
                reply = ("ok", getattr(envs, method)(items))
            except Exception:
                reply = ("error", traceback.format_exc())
            conn.send(reply)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return  # the parent is gone
    finally:
        if envs is not None:
            with contextlib.suppress(Exception):
                envs.close()
        conn.close()


class EnvPool(_PoolBase):
    """``n_envs`` envs spread over ``n_workers`` processes (the ``process`` executor).

    Each worker builds its envs with ``make_env`` (pickled to it) and runs ``start_env`` /
    ``step_env`` on them; a step of B envs runs in parallel over the workers.

    Args:
        make_env: builds one env; must pickle (module-level function or ``functools.partial``).
        n_envs: total envs (the batch size).
        n_workers: worker processes (at most ``n_envs``).
        context: ``multiprocessing`` start method (``spawn`` or ``forkserver``; ``fork`` is
            unsafe once torch or MuJoCo threads exist).

    Raises:
        WorkerError: a worker could not build its envs (with its traceback).
    """

    executor = "process"

    def __init__(
        self,
        make_env: Callable[[], SimEnv],
        n_envs: int,
        n_workers: int,
        context: str = "spawn",
    ):
        super().__init__(n_envs, n_workers)
        self._make_env = make_env
        self._ctx = mp.get_context(context)
        self._conns: list = []
        self._procs: list = []
        self._in_flight: set[int] = set()
        self._spawn()

    def _spawn(self) -> None:
        """Start one process per worker and wait until each has built its envs."""
        ctx, make_env = self._ctx, self._make_env
        self._conns, self._procs, self._in_flight = [], [], set()
        try:
            for w, ids in enumerate(self.layout):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker_main,
                    args=(child, make_env, len(ids)),
                    name=f"crest-env-worker-{w}",
                    daemon=True,
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            for w in range(self.n_workers):
                self._recv(w)
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int | None]:
        """Process ids of the workers."""
        return [p.pid for p in self._procs]

    def _died(self, w: int, during: str) -> WorkerDied:
        proc = self._procs[w]
        proc.join(timeout=1.0)
        code = proc.exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        self.close()
        return WorkerDied(
            f"{self.executor} executor: env worker {w} (pid {proc.pid}, envs {self.layout[w]}) "
            f"died during {during}: {how}"
        )

    def _send(self, w: int, msg: tuple) -> None:
        try:
            self._conns[w].send(msg)
        except (BrokenPipeError, EOFError, OSError) as exc:
            raise self._died(w, f"'{msg[0]}'") from exc

    def _recv(self, w: int, during: str = "startup") -> Any:
        status, payload = self._recv_raw(w, during)
        if status != "ok":
            raise WorkerError(self._failed(w, during, payload))
        return payload

    def _recv_raw(self, w: int, during: str) -> tuple[str, Any]:
        conn, proc = self._conns[w], self._procs[w]
        try:
            while not conn.poll(_POLL_S):
                if not proc.is_alive():
                    raise EOFError
            return conn.recv()
        except (EOFError, OSError) as exc:
            raise self._died(w, during) from exc

    def _failed(self, w: int, during: str, tb: str) -> str:
        return f"env worker {w} (pid {self._procs[w].pid}) failed in {during}:\n{tb}"

    def _call(self, method: str, per_worker: dict[int, list]) -> dict[int, list]:
        for w, items in per_worker.items():
            self._send(w, (method, items))
        # read every reply before raising, so the pipes stay in step
        replies = {w: self._recv_raw(w, f"'{method}'") for w in per_worker}
        for w, (status, payload) in replies.items():
            if status != "ok":
                raise WorkerError(self._failed(w, f"'{method}'", payload))
        return {w: payload for w, (_, payload) in replies.items()}

    def _submit(self, w: int, fn: Callable, args: Sequence[Any]) -> None:
        self._send(w, ("apply", [(0, fn, a) for a in args]))
        self._in_flight.add(w)

    def _reply(self) -> tuple[int, list]:
        from multiprocessing.connection import wait

        while True:
            ready = wait([self._conns[w] for w in sorted(self._in_flight)], timeout=_POLL_S)
            if ready:
                w = self._conns.index(ready[0])
                break
            for w in sorted(self._in_flight):
                if not self._procs[w].is_alive():
                    self._in_flight.clear()
                    raise self._died(w, "'apply'")
        self._in_flight.discard(w)
        status, payload = self._recv_raw(w, "'apply'")
        if status != "ok":
            while self._in_flight:  # keep the pipes in step before raising
                v = self._in_flight.pop()
                self._recv_raw(v, "'apply'")
            raise WorkerError(self._failed(w, "'apply'", payload))
        return w, payload

    def close(self) -> None:
        """Ask every live worker to close its envs, then end the processes (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for conn, proc in zip(self._conns, self._procs, strict=True):
            if proc.is_alive():
                with contextlib.suppress(BrokenPipeError, EOFError, OSError):
                    conn.send(("close", None))
        for conn, proc in zip(self._conns, self._procs, strict=True):
            try:
                if proc.is_alive() and conn.poll(10.0):
                    conn.recv()
            except (EOFError, OSError):
                pass
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5.0)
            conn.close()

    def __del__(self):
        if not getattr(self, "closed", True):
            self.close()


class RayEnvPool(_PoolBase):
    """``n_envs`` envs spread over ``n_workers`` Ray actors (the ``ray`` executor).

    Same interface and rows as :class:`EnvPool`; the actors are spread over the nodes of the
    Ray cluster (``SPREAD`` scheduling), and each unpickles ``make_env`` there in the Python
    environment its node was started from (``ray start`` from this repo's venv: the same
    ``crest_train`` commit and dependencies on every node; nothing is shipped).

    Args:
        make_env: builds one env; must pickle.
        n_envs: total envs (the batch size).
        n_workers: actors (at most ``n_envs``).
        num_cpus: CPUs Ray reserves per actor (an actor steps its envs one after the other).
        init_kwargs: ``ray.init`` arguments when Ray is not initialised yet, e.g.
            ``{"address": "auto"}`` (``audit.ray_address``); default: the cluster named by
            ``RAY_ADDRESS``, else a local instance (dashboard off). A Ray initialised here is
            shut down (a cluster: disconnected from) by ``close``.

    Raises:
        WorkerDied: an actor could not build its envs (Ray reports the actor dead, with the
            constructor's exception) or died later.
    """

    executor = "ray"

    def __init__(
        self,
        make_env: Callable[[], SimEnv],
        n_envs: int,
        n_workers: int,
        num_cpus: float = 1.0,
        init_kwargs: dict | None = None,
    ):
        # A driver run under `uv run` would otherwise make Ray ship the working dir to every
        # node and start each actor with `uv run` there (each node building the project's env
        # per job); the actors run the env their node was started from instead. The flag is
        # read when Ray is imported: set RAY_ENABLE_UV_RUN_RUNTIME_ENV=1 for Ray's way.
        os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
        import ray

        super().__init__(n_envs, n_workers)
        self._ray = ray
        self._make_env = make_env
        self._num_cpus = num_cpus
        self._init_kwargs = init_kwargs
        self._owns_ray = False
        self._actors: list = []
        self._in_flight: dict[int, Any] = {}
        self._spawn()

    def _spawn(self) -> None:
        """Start one actor per worker (and Ray, if it is not running) and wait until ready."""
        ray = self._ray
        if not ray.is_initialized():
            kwargs = dict(self._init_kwargs or {})
            if not kwargs.get("address") and not os.environ.get("RAY_ADDRESS"):
                kwargs.setdefault("include_dashboard", False)  # a local Ray, started here
            ray.init(**kwargs)
            self._owns_ray = True
        self._in_flight = {}
        # SPREAD: one actor per node before two on one (Ray's default packs the driver's node)
        actor = ray.remote(num_cpus=self._num_cpus, scheduling_strategy="SPREAD")(WorkerEnvs)
        self._actors = [actor.remote(self._make_env, len(ids), True) for ids in self.layout]
        try:
            self._get({w: a.ready.remote() for w, a in enumerate(self._actors)}, "startup")
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        """Process ids of the actors (on their nodes)."""
        refs = {w: a.pid.remote() for w, a in enumerate(self._actors)}
        return list(self._get(refs, "'pid'").values())

    def _get(self, refs: dict[int, Any], during: str) -> dict[int, Any]:
        ray = self._ray
        out = {}
        for w, ref in refs.items():
            try:
                out[w] = ray.get(ref)
            except ray.exceptions.RayActorError as exc:
                self._stop_actors()  # Ray stays up for a restart(); close() shuts down ours
                self.closed = True
                why = (str(exc).strip().splitlines() or [type(exc).__name__])[0].rstrip(".")
                raise WorkerDied(
                    f"{self.executor} executor: env actor {w} (envs {self.layout[w]}) died "
                    f"during {during}: {why}"
                ) from exc
            except ray.exceptions.RayTaskError as exc:
                raise WorkerError(f"ray env actor {w} failed in {during}:\n{exc}") from exc
        return out

    def _call(self, method: str, per_worker: dict[int, list]) -> dict[int, list]:
        refs = {
            w: getattr(self._actors[w], method).remote(items) for w, items in per_worker.items()
        }
        return self._get(refs, f"'{method}'")

    def _submit(self, w: int, fn: Callable, args: Sequence[Any]) -> None:
        self._in_flight[w] = self._actors[w].apply.remote([(0, fn, a) for a in args])

    def _reply(self) -> tuple[int, list]:
        ready, _ = self._ray.wait(list(self._in_flight.values()), num_returns=1)
        w = next(w for w, ref in self._in_flight.items() if ref == ready[0])
        ref = self._in_flight.pop(w)
        try:
            return w, self._get({w: ref}, "'apply'")[w]
        except WorkerError:
            others, self._in_flight = list(self._in_flight.values()), {}
            self._ray.wait(others, num_returns=len(others))  # drained before raising
            raise
        except WorkerDied:
            self._in_flight = {}
            raise

    def _stop_actors(self) -> None:
        """Close the live actors' envs and kill every actor."""
        ray = self._ray
        for a in self._actors:
            with contextlib.suppress(Exception):  # a dead actor has nothing to close
                ray.get(a.close.remote(), timeout=30)
            with contextlib.suppress(Exception):
                ray.kill(a)
        self._actors = []

    def restart(self) -> None:
        """Start every actor afresh (Ray itself stays up); see :meth:`_PoolBase.restart`."""
        if not self.closed:
            self._stop_actors()
        self.closed = False
        self._spawn()

    def close(self) -> None:
        """Close the actors' envs, kill the actors, and shut down a Ray started here."""
        if not self.closed:
            self.closed = True
            self._stop_actors()
        if self._owns_ray:
            self._owns_ray = False
            self._ray.shutdown()


def pool_map(
    pool,
    fn: Callable[[SimEnv, dict, Any], Any],
    items: Sequence[Any],
    chunk: int = 1,
    desc: str = "",
    progress: bool = False,
    on_result: Callable[[Any], None] | None = None,
    max_restarts: int = 3,
) -> list:
    """``[fn(env, slot, item) for item in items]``, the items spread over the pool's workers.

    For work that is a pure function of its item given an exact restore (building and
    verifying candidate states, official starts, oracle rollouts, DART episodes): the results
    do not depend on which env ran an item, so they are the serial ones whatever the pool.
    Items go out in chunks of ``chunk`` consecutive items (keep a demo's items together: one
    model per chunk): on worker processes and Ray actors each chunk goes to the first free
    worker (:func:`_map_queued`), in this process one after the other.

    Args:
        pool: an env pool (``make_env_pool``) or :class:`InProcessEnvs`.
        fn: ``fn(env, slot, item) -> result`` (``slot``: a dict living with the env, for
            caches); must pickle for worker pools.
        items: the work.
        chunk: consecutive items per worker per round.
        desc: progress-bar label.
        progress: show a progress bar.
        on_result: called here with each result, in item order, as soon as it and every
            earlier one are done.
        max_restarts: how often a worker death may restart the pool (the unfinished work
            reruns).

    Raises:
        the exception ``fn`` raised; WorkerDied after ``max_restarts`` restarts.
    """
    heads = pool.heads()
    with tqdm(total=len(items), desc=desc, disable=not progress, leave=False) as bar:
        if isinstance(pool, _PoolBase) and len(heads) > 1:
            return _map_queued(pool, fn, items, chunk, bar, on_result, max_restarts)
        return _map_rounds(pool, fn, items, chunk, bar, on_result, max_restarts)


def _map_rounds(pool, fn, items, chunk, bar, on_result, max_restarts) -> list:
    """``pool_map`` in rounds: worker ``w`` gets ``chunk`` items per round (in-process pools)."""
    heads = pool.heads()
    per_round = max(1, int(chunk)) * len(heads)
    out: list = []
    restarts = 0
    for r0 in range(0, len(items), per_round):
        block = items[r0 : r0 + per_round]
        size = -(-len(block) // len(heads))  # spread a short last round over every worker
        calls = [(heads[j // size], item) for j, item in enumerate(block)]
        while True:
            try:
                results = pool.apply(fn, calls)
                break
            except WorkerDied as exc:
                restarts = _restart(pool, exc, restarts, max_restarts)
        for r in results:
            if on_result is not None:
                on_result(r)
        out += results
        bar.update(len(block))
    return out


def _restart(pool, exc: WorkerDied, restarts: int, max_restarts: int) -> int:
    """Restart ``pool`` after ``exc`` (its count so far ``restarts``); the new count."""
    if restarts >= max_restarts:
        raise WorkerDied(f"{exc}; gave up after {restarts} restarts") from exc
    restarts += 1
    log.warning("%s; restart %d of %d: rerunning its work", exc, restarts, max_restarts)
    pool.restart()
    return restarts


def _map_queued(pool, fn, items, chunk, bar, on_result, max_restarts) -> list:
    """``pool_map`` on worker processes / actors: each chunk goes to the first free worker.

    Chunks of ``chunk`` consecutive items are handed out in item order, one per worker at a
    time, so a worker with short items is not held up by one with long items (no rounds).
    Results are pure functions of their items, so they are the rounds' whatever worker ran
    which. After an item raised, no later chunk is handed out; the chunks in flight finish
    and the first error in item order is raised. A worker death restarts the pool and reruns
    the chunks not yet done.
    """
    size = max(1, int(chunk))
    chunks = [items[i : i + size] for i in range(0, len(items), size)]
    done: dict[int, list] = {}
    emitted, restarts, failed = 0, 0, False
    while len(done) < len(chunks) and not failed:
        todo = iter([c for c in range(len(chunks)) if c not in done])
        busy: dict[int, int] = {}
        try:
            for w in range(pool.n_workers):
                c = next(todo, None)
                if c is None:
                    break
                pool._submit(w, fn, chunks[c])
                busy[w] = c
            while busy:
                w, results = pool._reply()
                done[busy.pop(w)] = results
                bar.update(len(results))
                failed = failed or any(isinstance(r, _Raised) for r in results)
                nxt = None if failed else next(todo, None)
                if nxt is not None:
                    pool._submit(w, fn, chunks[nxt])
                    busy[w] = nxt
                while not failed and emitted in done:
                    for r in done[emitted] if on_result is not None else ():
                        on_result(r)
                    emitted += 1
        except WorkerDied as exc:
            restarts = _restart(pool, exc, restarts, max_restarts)
    return _unwrap([r for c in sorted(done) for r in done[c]])


def machine_cores() -> int:
    """Cores this process may run on (``os.sched_getaffinity``; ``os.cpu_count`` elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def resolve_executor(executor: str, n_workers: int, n_envs: int) -> tuple[str, int]:
    """The executor and worker count a run uses: ``auto`` and ``n_workers=0`` decided.

    ``auto``: ``process`` when this machine has more than one core, else ``serial``.
    ``n_workers`` 0: one worker per core. Workers never outnumber ``n_envs``.

    Returns:
        (executor name, workers); ``serial`` has 1.
    """
    if executor == "auto":
        executor = "process" if machine_cores() > 1 else "serial"
    if executor == "serial":
        return executor, 1
    n = n_workers or machine_cores()
    return executor, max(1, min(n, n_envs))


def make_env_pool(
    executor: str,
    make_env: Callable[[], SimEnv],
    n_envs: int,
    n_workers: int = 1,
    **kwargs: Any,
) -> EnvBackend:
    """The env pool of an executor: ``serial``, ``process`` or ``ray``.

    Args:
        executor: one of :data:`EXECUTORS` (``auto``: :func:`resolve_executor`).
        make_env: builds one env (picklable for ``process`` and ``ray``).
        n_envs: total envs (the batch size the policy sees).
        n_workers: worker processes / actors (ignored by ``serial``; 0: one per core).
        **kwargs: passed to the pool (``context`` for ``process``; ``num_cpus``,
            ``init_kwargs`` for ``ray``).

    Raises:
        ValueError: unknown executor (the known ones are listed).
    """
    executor, n_workers = resolve_executor(executor, n_workers, n_envs)
    return EXECUTORS.make(executor, make_env, n_envs, n_workers, **kwargs)


@EXECUTORS.register("serial")
def _serial(make_env, n_envs: int, n_workers: int = 1, **kwargs: Any) -> EnvBackend:
    return SerialEnvPool(make_env, n_envs, **kwargs)


EXECUTORS.register("process", EnvPool)
EXECUTORS.register("ray", RayEnvPool)


@EXECUTORS.register("auto")
def _auto(make_env, n_envs: int, n_workers: int = 0, **kwargs: Any) -> EnvBackend:
    name, n = resolve_executor("auto", n_workers, n_envs)
    return EXECUTORS.make(name, make_env, n_envs, n, **kwargs)
