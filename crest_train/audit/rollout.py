"""One batched rollout loop: (start state, perturbation, seed) jobs in, outcome dicts out.

Envs step in lockstep so the policy sees one batch (B, D) per control step, LeRobot-style. The
envs are either a plain list (in this process) or an env pool whose envs live in worker
processes or Ray actors (``crest_train.audit.executor``): the loop, the batch composition and
the policy calls (one per control step, in this process) are the same, so the rows are too.

A remote policy (``policies.remote.RemotePolicy``: ``overlaps``) is not waited for in lockstep:
envs whose chunk requests are in flight do not hold up the others, which step on their queued
actions (``run_batch``'s ``overlap``). Each env's actions come only from its own chunks, asked
with its own observation, so the rows are the lockstep ones whatever the server's timing.

Images are rendered only where they are read. A policy may say, after each ``act``, which envs'
images its next ``act`` reads (``needs_images() -> (B,) bool``: a chunking policy whose queue for
env ``i`` still holds actions reads nothing of env ``i``); those envs step with images, the others
step state-only (same physics) and their image keys in the next batch are zeros of the right
shape. Zeros on purpose: a policy that claims not to read an image but does sees black and acts
differently, which the tests detect. A policy without ``needs_images`` reads every step, and the
first observation of an episode is always rendered; what nobody reads is never rendered (the
observations of a job's restore and perturbation, the one after its last step, and every one of
``run_open_loop``). The rows are bitwise those of rendering every step
(``run_batch(..., render="every_step")``); ``env.renders`` counts the images rendered.

A job that raises or goes numerically unstable (non-finite qpos, or a MuJoCo instability
warning: bad qpos / qvel / qacc / ctrl, after which MuJoCo silently resets the state) ends as
``status="error"`` with its reason: never a silent success or failure.

A worker of an env pool that dies (killed, out of memory) is not a job's failure: the pool
raises :class:`WorkerDied`, and :func:`run_jobs` restarts the pool and reruns that whole batch
(same jobs, same envs, the global RNGs put back to the batch's start), so the rows are those of
an uninterrupted run; a batch's outcomes are yielded only once it has finished.
"""

from __future__ import annotations

import contextlib
import logging
import random
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from tqdm.auto import tqdm

from crest_train.envs.base import Observation, SimEnv, SimState
from crest_train.envs.cameras import IMAGE_KEY_PREFIX
from crest_train.policies.base import Policy
from crest_train.policies.remote import ServerUnavailable
from crest_train.states.perturbations import PERTURBATIONS

log = logging.getLogger(__name__)

INSTABILITY_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC", "mjWARN_BADCTRL")
"""MuJoCo warnings that mean the simulation went unstable (``mj_step`` resets the data after
a bad qpos / qvel / qacc unless autoreset is disabled, so qpos alone would look fine)."""

RENDER_MODES = ("on_query", "every_step")
"""``run_batch``'s ``render``: images only where the policy's ``needs_images`` says it reads
them (the default), or at every step (what a policy without ``needs_images`` gets anyway)."""


class WorkerDied(RuntimeError):
    """An env pool's worker (process or Ray actor) exited or became unreachable.

    Its message is one line naming the executor, the worker and how it died; the pool is
    closed (``restart()`` opens it again, as :func:`run_jobs` does).
    """


@dataclass(frozen=True)
class Job:
    """One rollout to run.

    Attributes:
        key: the row key fields (state id, stage, family, sigma, seed index, ...), copied into
            the outcome.
        start: state to restore before perturbing.
        family: perturbation family name (``none`` for unperturbed starts).
        sigma: perturbation scale in the family's unit.
        noise_seed: seed of the perturbation's generator.
        horizon: control steps allowed.
    """

    key: dict
    start: SimState
    family: str
    sigma: float
    noise_seed: int
    horizon: int
    meta: dict = field(default_factory=dict)


StartResult = tuple[Observation | None, dict]
"""What starting a job gives: the first observation (None if the start failed) and the outcome
fields it sets (the perturbation's measurements and ``success``, or ``status`` / ``error``)."""

StepResult = tuple[Observation | None, bool, str]
"""What one control step gives: the observation (None if ``step`` raised), whether the task
predicate holds, and the error (``""`` if none; the step counts when the observation is set)."""


@runtime_checkable
class EnvBackend(Protocol):
    """What :func:`run_batch` needs from its envs: env ``i`` runs ``jobs[i]`` of a batch."""

    def __len__(self) -> int:
        """Number of envs (the batch size)."""
        ...

    def start(self, jobs: Sequence[Job]) -> list[StartResult]:
        """Start ``jobs[i]`` on env ``i`` (restore, perturb, first observation).

        A job's own failure is an error result, never an exception.
        """
        ...

    def step(
        self,
        indices: Sequence[int],
        actions: Sequence[np.ndarray],
        t: int,
        images: Sequence[bool] | None = None,
    ) -> list:
        """Step env ``indices[j]`` with ``actions[j]`` (control step ``t``).

        ``images[j]``: whether env ``indices[j]``'s observation renders its cameras (None: all
        do). :func:`run_batch` passes ``images`` only when some entry is False, so a backend
        of envs without cameras may leave it out.

        Returns one :data:`StepResult` per index, in order.
        """
        ...

    def close(self) -> None:
        """Release the envs."""
        ...

    # Optional: ``restart() -> None``, rebuild every worker after :class:`WorkerDied` (env
    # pools with workers; :func:`run_jobs` calls it and reruns the batch).


def _without_images(env: SimEnv):
    """``env.without_images()`` where the env has it (renders skipped inside), else nothing."""
    off = getattr(env, "without_images", None)
    return off() if off is not None else contextlib.nullcontext()


def _start(env: SimEnv, job: Job) -> tuple[Observation, dict]:
    """Restore, perturb (unrendered: nobody reads those observations), first observation."""
    with _without_images(env):
        env.restore(job.start)
        clear_instability_warnings(env)
        if job.family == "none" or job.sigma == 0.0:
            from crest_train.states.fidelity import no_change

            measures = no_change(env)
        else:
            rng = np.random.default_rng(job.noise_seed)
            measures = PERTURBATIONS.get(job.family)(env, job.sigma, rng)
    return env.observation(), measures


def stack_obs(obs: Sequence[Observation]) -> dict[str, np.ndarray]:
    """B observations -> one batch dict {key: (B, ...)} for ``policy.act``.

    State keys become float32; camera images (``observation.images.*``) stay uint8 (B, H, W, 3).
    """
    return {
        k: np.stack([o[k] for o in obs]).astype(
            np.uint8 if k.startswith("observation.images.") else np.float32
        )
        for k in obs[0]
    }


def _mj_data(env: SimEnv):
    """The env's raw ``mujoco.MjData`` if it has one (robosuite's ``env.sim.data._data``)."""
    data = getattr(getattr(env, "sim", None), "data", None)
    data = getattr(data, "_data", data)
    return data if hasattr(data, "warning") else None


def clear_instability_warnings(env: SimEnv) -> None:
    """Zero MuJoCo's instability warning counters (they count since the data was made)."""
    data = _mj_data(env)
    if data is None:
        return
    import mujoco

    for name in INSTABILITY_WARNINGS:
        data.warning[getattr(mujoco.mjtWarning, name)].number = 0


def _unstable(env: SimEnv) -> str | None:
    q = env.qpos()
    if not np.all(np.isfinite(q)):
        return "non-finite qpos"
    data = _mj_data(env)
    if data is None:
        return None
    import mujoco

    for name in INSTABILITY_WARNINGS:
        w = data.warning[getattr(mujoco.mjtWarning, name)]
        if w.number:
            what = name.removeprefix("mjWARN_").lower()
            return (
                f"MuJoCo instability warning: {what} at index {w.lastinfo} "
                f"({w.number}x; the state was reset by MuJoCo)"
            )
    return None


def start_env(env: SimEnv, job: Job) -> StartResult:
    """Restore and perturb ``env`` for ``job``; an exception or instability is an error result."""
    fields: dict = {}
    try:
        o, measures = _start(env, job)
        fields.update(measures)
        reason = _unstable(env)
        if reason:
            raise FloatingPointError(reason)
        fields["success"] = bool(env.success())
    except Exception as exc:  # a crash is an error row, reported and counted
        fields.update(status="error", error=f"start: {type(exc).__name__}: {exc}")
        return None, fields
    return o, fields


def step_env(env: SimEnv, action: np.ndarray, t: int, images: bool = True) -> StepResult:
    """One control step of ``env``; an exception or instability is an error result.

    Args:
        env: the env.
        action: (7,) action.
        t: the control step (named in errors).
        images: render the env's cameras into the observation (False: the state keys only;
            an env without cameras is stepped as usual).
    """
    try:
        if images or not getattr(env, "image_keys", ()):
            o = env.step(action)
        else:
            o = env.step(action, images=False)
    except Exception as exc:
        return None, False, f"step {t}: {type(exc).__name__}: {exc}"
    try:
        reason = _unstable(env)
        if reason:
            raise FloatingPointError(reason)
        return o, bool(env.success()), ""
    except Exception as exc:
        return o, False, f"step {t}: {type(exc).__name__}: {exc}"


class LocalEnvs:
    """A list of envs in this process behind :class:`EnvBackend` (the default, serial path).

    Args:
        envs: the envs; they stay the caller's (``close`` closes them).
    """

    def __init__(self, envs: Sequence[SimEnv]):
        self.envs = list(envs)

    def __len__(self) -> int:
        return len(self.envs)

    def start(self, jobs: Sequence[Job]) -> list[StartResult]:
        """Start ``jobs[i]`` on env ``i``, one after the other."""
        return [start_env(env, job) for env, job in zip(self.envs, jobs, strict=False)]

    def step(
        self,
        indices: Sequence[int],
        actions: Sequence[np.ndarray],
        t: int,
        images: Sequence[bool] | None = None,
    ) -> list[StepResult]:
        """Step the given envs one after the other (``images``: see :class:`EnvBackend`)."""
        flags = [True] * len(indices) if images is None else list(images)
        return [
            step_env(self.envs[i], a, t, bool(f))
            for i, a, f in zip(indices, actions, flags, strict=True)
        ]

    def renders(self) -> list[int]:
        """Each env's ``renders`` counter (camera images rendered so far; 0 without one)."""
        return [int(getattr(env, "renders", 0)) for env in self.envs]

    def close(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()

    def __enter__(self) -> LocalEnvs:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def as_backend(envs: Sequence[SimEnv] | EnvBackend) -> EnvBackend:
    """An env pool as is; a plain sequence of envs wrapped in :class:`LocalEnvs`."""
    if isinstance(envs, EnvBackend):
        return envs
    return LocalEnvs(envs)


def images_needed(policy: Policy, n: int) -> np.ndarray:
    """Which envs' images the policy's next ``act`` reads, bool (n,).

    The policy's ``needs_images()`` when it has one (checked: n bools), else all True.

    Raises:
        ValueError: ``needs_images()`` did not give n values.
    """
    ask = getattr(policy, "needs_images", None)
    if ask is None:
        return np.ones(n, dtype=bool)
    need = np.asarray(ask(), dtype=bool).reshape(-1)
    if need.shape != (n,):
        raise ValueError(f"needs_images() gave shape {need.shape} for a batch of {n} envs")
    return need


def _fill_images(obs: Observation, zeros: dict[str, np.ndarray]) -> Observation:
    """``obs`` with every image key it lacks set to zeros (an env stepped without images)."""
    missing = {k: v for k, v in zeros.items() if k not in obs}
    return {**obs, **missing} if missing else obs


def overlaps(policy: Policy) -> bool:
    """Whether the policy offers the overlapped interface (``submit`` / ``collect`` / ``pop``).

    Read off the policy's class (``RemotePolicy.overlaps``), not the instance: a wrapper that
    forwards unknown attributes to an inner policy (``ConventionPolicy``, which maps each batch
    in ``act``) must not pass for one, or its mapping would be bypassed.
    """
    return bool(getattr(type(policy), "overlaps", False))


def run_batch(
    envs: Sequence[SimEnv] | EnvBackend,
    policy: Policy,
    jobs: Sequence[Job],
    render: str = "on_query",
    overlap: bool = True,
) -> list[dict]:
    """Run ``len(jobs) <= len(envs)`` rollouts; one outcome dict per job.

    Args:
        envs: a list of envs (stepped here, one after the other) or an env pool
            (``crest_train.audit.executor``: envs stepped in parallel in workers).
        policy: called once per control step on the whole batch (B = ``len(jobs)``), here
            (lockstep); or, for a policy that overlaps (``overlaps``: remote policies) and
            ``overlap``, driven env by env (below).
        jobs: ``jobs[i]`` runs on env ``i``.
        render: ``"on_query"`` (default): after each ``act``, env ``i`` renders its cameras
            at the next step only where the policy's ``needs_images()`` says the next ``act``
            reads them; an env stepped without images shows zero images (uint8, the rendered
            shape) in the next batch; the observation after a job's last step (never read)
            is not rendered. ``"every_step"``: every observation is rendered (as for a
            policy without ``needs_images``). Rows are the same either way for a policy
            whose ``needs_images`` is truthful.
        overlap: for a policy that overlaps, step the envs that have actions queued while
            other envs' requests are in flight (False: lockstep, one ``act`` per step).

    Overlapped: the envs whose queues ran empty send their requests (``policy.submit``, at
    most the policy's ``max_workers`` in flight) with their own observation, and every env
    with an action queued steps by one (``backend.step``, one call per control step among
    them); the loop waits only when no env has an action. Env ``i``'s actions come only from
    its own chunks, asked at the step its queue ran empty with that step's observation
    (rendered as on query), so each env's trajectory, hence its row, is the lockstep one
    whatever the server's timing.

    Outcome: the job's key and meta, plus ``success`` (bool, predicate fired before the
    horizon), ``steps`` (int), ``status`` (``ok`` / ``error``), ``error`` (str), ``noise_seed``,
    ``horizon`` and the perturbation's measurements. When the policy's server is unreachable
    (``policies.remote.ServerUnavailable``) the batch ends there: its unfinished rollouts are
    error rows with ``transient=True`` (``error``: ``step <t>: <reason>``, ``t`` the step the
    rollout had reached), which a rerun redoes (``audit.rows``); overlapped, rollouts that
    had ended before the failure was seen keep their rows.

    Raises:
        ValueError: more jobs than envs, an unknown ``render``, or a ``needs_images()`` of
            the wrong length.
    """
    if render not in RENDER_MODES:
        raise ValueError(f"render must be one of {', '.join(RENDER_MODES)}; got {render!r}")
    backend = as_backend(envs)
    if len(jobs) > len(backend):
        raise ValueError(f"{len(jobs)} jobs for {len(backend)} envs")
    outs: list[dict] = []
    obs: list[Observation | None] = []
    for job, (o, fields) in zip(jobs, backend.start(jobs), strict=True):
        out = {**job.key, **job.meta, "noise_seed": job.noise_seed, "horizon": job.horizon}
        out.update(success=False, steps=0, status="ok", error="")
        out.update(fields)
        outs.append(out)
        obs.append(o)
    template = next((o for o in obs if o is not None), None)
    zeros = {
        k: np.zeros_like(v) for k, v in (template or {}).items() if k.startswith(IMAGE_KEY_PREFIX)
    }
    loop = _overlapped if overlap and overlaps(policy) else _lockstep
    loop(backend, policy, jobs, outs, obs, zeros, render == "on_query" and bool(zeros))
    return outs


def _apply(outs: list[dict], alive: list[bool], i: int, t: int, result: StepResult) -> None:
    """Env ``i``'s control step ``t`` into its outcome; a failure or success ends it."""
    o, success, error = result
    if error:
        outs[i].update(status="error", error=error, success=False)
        alive[i] = False
    elif success:
        outs[i]["success"] = True
        alive[i] = False
    if o is not None:
        outs[i]["steps"] = t + 1


def _lockstep(
    backend: EnvBackend,
    policy: Policy,
    jobs: Sequence[Job],
    outs: list[dict],
    obs: list[Observation | None],
    zeros: dict[str, np.ndarray],
    on_query: bool,
) -> None:
    """One ``policy.act`` on the whole batch per control step, then one ``backend.step``."""
    n = len(jobs)
    alive = [o["status"] == "ok" and not o["success"] for o in outs]
    template = next((o for o in obs if o is not None), None)
    policy.reset(n)
    for t in range(max(j.horizon for j in jobs)):
        if not any(alive):
            break
        batch = stack_obs([_fill_images(o if o is not None else template, zeros) for o in obs])
        if hasattr(policy, "set_active"):  # remote policies: no requests for ended episodes
            policy.set_active([alive[i] and t < jobs[i].horizon for i in range(n)])
        try:
            actions = policy.act(batch)
        except ServerUnavailable as exc:  # the server failed, not the rollouts: redone on resume
            for i in range(n):
                if alive[i] and t < jobs[i].horizon:
                    outs[i].update(status="error", error=f"step {t}: {exc}", transient=True)
            break
        idx = []
        for i in range(n):
            if not alive[i] or t >= jobs[i].horizon:
                alive[i] = False
                continue
            idx.append(i)
        if not idx:
            continue
        acts = [actions[i] for i in idx]
        need = None
        if on_query:
            need = images_needed(policy, n)
            need &= np.array([t + 1 < j.horizon for j in jobs])  # a last obs is never read
        if need is None or need[idx].all():
            results = backend.step(idx, acts, t)
        else:
            results = backend.step(idx, acts, t, images=[bool(need[i]) for i in idx])
        for i, result in zip(idx, results, strict=True):
            if result[0] is not None:
                obs[i] = result[0]
            _apply(outs, alive, i, t, result)


def _overlapped(
    backend: EnvBackend,
    policy,
    jobs: Sequence[Job],
    outs: list[dict],
    obs: list[Observation | None],
    zeros: dict[str, np.ndarray],
    on_query: bool,
) -> None:
    """Envs with actions queued step while other envs' requests are in flight (``run_batch``).

    ``policy``: a policy that overlaps (``RemotePolicy``: ``queued``, ``in_flight``,
    ``submit``, ``collect``, ``pop``, ``needs_images``). Each pass: envs whose queue is empty
    submit their current observation; the chunks that have arrived are queued (the loop blocks
    only when no env has an action); every env with an action queued steps once, one
    ``backend.step`` per control step among them (the step is named in error rows).
    """
    n = len(jobs)
    alive = [
        o["status"] == "ok" and not o["success"] and j.horizon > 0
        for o, j in zip(outs, jobs, strict=True)
    ]
    t = [0] * n  # each env's next control step
    policy.reset(n)
    try:
        while any(alive):
            for i in range(n):
                if alive[i] and not policy.queued(i) and not policy.in_flight(i):
                    policy.submit(i, stack_obs([_fill_images(obs[i], zeros)]))
            policy.collect()
            ready = [i for i in range(n) if alive[i] and policy.queued(i)]
            if not ready:
                policy.collect(wait=True)
                continue
            acts = {i: policy.pop(i) for i in ready}
            need = images_needed(policy, n) if on_query else None
            groups: dict[int, list[int]] = {}  # fixed before stepping: a step moves t[i] on
            for i in ready:
                groups.setdefault(t[i], []).append(i)
            for step in sorted(groups):
                idx = groups[step]
                # a last observation is never read
                flags = [
                    need is None or (bool(need[i]) and step + 1 < jobs[i].horizon) for i in idx
                ]
                a = [acts[i] for i in idx]
                if all(flags):
                    results = backend.step(idx, a, step)
                else:
                    results = backend.step(idx, a, step, images=flags)
                for i, result in zip(idx, results, strict=True):
                    if result[0] is not None:
                        obs[i] = result[0]
                    _apply(outs, alive, i, step, result)
                    t[i] = step + 1
                    if t[i] >= jobs[i].horizon:
                        alive[i] = False
    except ServerUnavailable as exc:  # the server failed, not the rollouts: redone on resume
        for i in range(n):
            if alive[i]:
                outs[i].update(status="error", error=f"step {t[i]}: {exc}", transient=True)
    finally:
        policy.reset(n)  # drops the requests still in flight


def _chunks(jobs: Sequence[Job], size: int) -> Iterator[Sequence[Job]]:
    for i in range(0, len(jobs), size):
        yield jobs[i : i + size]


def model_lanes(jobs: Sequence[Job], n_envs: int) -> list[list[Job]]:
    """The jobs as lockstep batches in which env ``i`` keeps to one model as long as it can.

    Restoring a state of another model (another demo of a task that samples object sizes when
    it builds, e.g. lift's cube) recompiles MuJoCo's model: with batches cut from a
    state-major job list every env loads every demo's model (``n_envs x n_models``
    recompiles). Here the jobs are grouped by ``start.model_xml`` (first appearance, stable
    within a model), cut into ``n_envs`` contiguous lanes, and batch ``b`` is job ``b`` of
    every lane, so env ``i`` runs lane ``i``: about one recompile per (lane, model). Only
    trailing lanes run short, so env ``i`` always gets lane ``i``. The layout depends only on
    ``jobs`` and ``n_envs``.

    Returns:
        ceil(len(jobs) / n_envs) batches of at most ``n_envs`` jobs, every job once.
    """
    models: dict[str, int] = {}
    order = sorted(
        range(len(jobs)),
        key=lambda i: (models.setdefault(jobs[i].start.model_xml, len(models)), i),
    )
    ordered = [jobs[i] for i in order]
    length = -(-len(ordered) // n_envs)
    lanes = [ordered[i * length : (i + 1) * length] for i in range(n_envs)]
    return [[lane[b] for lane in lanes if b < len(lane)] for b in range(length)]


def _rng_states() -> tuple:
    """The global RNG states a policy may draw from: Python's, NumPy's, torch's (if loaded)."""
    torch = sys.modules.get("torch")
    cuda = None
    if torch is not None and torch.cuda.is_initialized():
        cuda = torch.cuda.get_rng_state_all()
    cpu = torch.random.get_rng_state() if torch is not None else None
    return random.getstate(), np.random.get_state(), cpu, cuda


def _set_rng_states(states: tuple) -> None:
    """Put back what :func:`_rng_states` took."""
    py, np_state, cpu, cuda = states
    random.setstate(py)
    np.random.set_state(np_state)
    if cpu is not None:
        sys.modules["torch"].random.set_rng_state(cpu)
    if cuda is not None:
        sys.modules["torch"].cuda.set_rng_state_all(cuda)


def run_jobs(
    envs: Sequence[SimEnv] | EnvBackend,
    policy: Policy,
    jobs: Sequence[Job],
    desc: str = "rollouts",
    progress: bool = True,
    done: Callable[[Job], bool] | None = None,
    lanes: bool = False,
    render: str = "on_query",
    max_restarts: int = 3,
    overlap: bool = True,
) -> Iterator[dict]:
    """Run all jobs in batches of ``len(envs)``, yielding outcomes as each batch finishes.

    Args:
        envs: a list of envs or an env pool (see :func:`run_batch`).
        policy: the batched policy.
        jobs: the jobs, batched in order (``lanes``: in :func:`model_lanes` batches; outcomes
            then come batch by batch in that order, not in ``jobs`` order).
        desc: progress bar label.
        progress: show a progress bar.
        done: with it, ``jobs`` is the full job list and a batch whose jobs are all done is
            skipped; a batch with any job left runs whole (its done jobs' outcomes are yielded
            too, for the caller to drop), so batch composition never depends on what an
            interrupted run had finished.
        lanes: batch as :func:`model_lanes` (each env keeps to one model; the audit's layout)
            instead of consecutive slices of ``jobs``.
        render: when images are rendered: ``"on_query"`` or ``"every_step"`` (see
            :func:`run_batch`).
        max_restarts: how many times this call may restart a pool whose worker died
            (:class:`WorkerDied`; the batch it cut short reruns whole, see the module
            docstring), one log line each.
        overlap: for a policy that overlaps (remote policies), step envs with actions queued
            while other envs' requests are in flight (see :func:`run_batch`; same rows);
            False: lockstep.

    Raises:
        WorkerDied: a worker died once more after ``max_restarts`` restarts (the last death's
            line, with the count), or died in envs that cannot restart (no ``restart()``).
    """
    backend = as_backend(envs)
    chunks = model_lanes(jobs, len(backend)) if lanes else list(_chunks(jobs, len(backend)))
    if done is not None:
        chunks = [c for c in chunks if not all(done(j) for j in c)]
    restart = getattr(backend, "restart", None)
    restarts = 0
    bar = tqdm(total=sum(map(len, chunks)), desc=desc, disable=not progress, leave=False)
    for chunk in chunks:
        rngs = _rng_states() if restart is not None else None
        while True:
            try:
                outs = run_batch(backend, policy, chunk, render=render, overlap=overlap)
                break
            except WorkerDied as exc:
                if restart is None:
                    raise
                if restarts >= max_restarts:
                    raise WorkerDied(f"{exc}; gave up after {restarts} restarts") from exc
                restarts += 1
                log.warning(
                    "%s; restart %d of %d: rebuilding the workers, rerunning its batch of %d jobs",
                    exc,
                    restarts,
                    max_restarts,
                    len(chunk),
                )
                restart()
                _set_rng_states(rngs)
        bar.update(len(chunk))
        yield from outs
    bar.close()


def run_open_loop(env: SimEnv, job: Job, actions: np.ndarray) -> dict:
    """Restore, perturb, then execute ``actions`` open loop (the perturbed expert-suffix oracle).

    Same outcome fields and success/error semantics as :func:`run_batch`; the horizon is
    ``len(actions)``. Nothing reads the observations: the cameras are not rendered.
    """
    out = {**job.key, **job.meta, "noise_seed": job.noise_seed, "horizon": len(actions)}
    out.update(success=False, steps=0, status="ok", error="")
    try:
        with _without_images(env):
            _, measures = _start(env, job)
            out.update(measures)
            reason = _unstable(env)
            if reason:
                raise FloatingPointError(reason)
            out["success"] = bool(env.success())
            for t, action in enumerate(actions):
                if out["success"]:
                    break
                env.step(action)
                out["steps"] = t + 1
                reason = _unstable(env)
                if reason:
                    raise FloatingPointError(reason)
                out["success"] = bool(env.success())
    except Exception as exc:
        out.update(status="error", error=f"{type(exc).__name__}: {exc}", success=False)
    return out
