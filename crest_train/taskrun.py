"""One task's part of a run: its files, demos, envs, matched audit plan and reset states.

The app keeps one :class:`TaskRun` per task (one, or a suite's) and asks each for the parts of
a step; the parts themselves are built by the rooms that own them (``datasets.prepare``,
``states.verified``, ``audit``, ``algos``).
"""

from __future__ import annotations

import functools
import json
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from crest_train.config import AuditConfig, Config

DEFAULT_IMAGE_SIZE = 128
"""Side of camera images (pixels) when neither the config nor the convention sets one."""

IMAGE_PREFIX = "observation.images."


def make_task_env(
    task: str,
    horizon: int,
    fast_step: bool = True,
    cameras: tuple[str, ...] = (),
    image_size: int = DEFAULT_IMAGE_SIZE,
    demo_file: str | None = None,
    render: dict | None = None,
    fast_osc: bool = False,
):
    """A fresh env of the task (module-level so it pickles for worker processes).

    Args:
        task: the task name.
        horizon: episode length in control steps (0: the task's, or the demo file's, default).
        fast_step: step through ``envs.fast_step`` (bitwise the stock loop).
        cameras: cameras rendered into every observation (empty: state only).
        image_size: side of the square camera images, pixels.
        demo_file: a user's demo file: the env is the one the file records (its controller
            config, robots, control frequency), not the task's default.
        render: renderer flags of the images (``reflections``, ``shadows``, ``skybox``;
            None: robosuite's look); only with cameras.
        fast_osc: fuse the OSC of every substep (``envs.fast_osc``: rounding-only, opt-in).
    """
    kwargs: dict = {} if fast_step else {"fast_step": False}
    if fast_osc:
        kwargs["fast_osc"] = True
    if cameras:
        kwargs |= {"cameras": tuple(cameras), "camera_size": int(image_size)}
        if render is not None:
            kwargs["render"] = dict(render)
    try:
        if demo_file:
            from crest_train.datasets.prepare import make_file_env

            env = make_file_env(demo_file, **kwargs)
        else:
            from crest_train.tasks import make_env

            env = make_env(task, **kwargs)
    except ValueError as exc:
        if not cameras or "camera" not in str(exc):
            raise
        from crest_train.errors import InputError

        raise InputError(f"task.cameras: {str(exc).splitlines()[0]}") from None
    if horizon:
        env.horizon = horizon
    return env


@dataclass(frozen=True)
class View:
    """What the policy of a task sees: its observation convention and the rendered cameras.

    Attributes:
        convention: the observation convention (``policies.conventions``: ``crest``,
            ``lerobot_libero``, ``openvla_oft``).
        cameras: cameras rendered into every observation (empty: state only).
        image_size: side of the square images, pixels.
        horizon: the episode length the convention sets for the task (0: the task's own).
        detected: whether the convention was read off a checkpoint's input features.
    """

    convention: str = "crest"
    cameras: tuple[str, ...] = ()
    image_size: int = DEFAULT_IMAGE_SIZE
    horizon: int = 0
    detected: bool = False


def task_view(cfg: Config, task: str) -> View:
    """The convention, cameras and image size a run shows the policy of ``task``.

    ``policy.obs_convention=auto``: a checkpoint's input features decide (``crest`` when they
    match ours), ``openvla_oft`` for ``openvla_oft_remote``, else ``crest``. ``task.cameras``
    None: the cameras the policy reads (a checkpoint's image features; OFT: agentview and
    wrist). ``task.image_size`` None: the checkpoint's image size, else the convention's.

    Raises:
        InputError: a checkpoint whose input features match no convention (names the feature).
    """
    from crest_train.policies import conventions

    p, t = cfg.policy, cfg.task
    features = None
    if p.checkpoint:
        features = conventions.checkpoint_input_features(p.checkpoint_for(task))
    name, detected = p.obs_convention, False
    if name == "auto":
        found = None if features is None else conventions.detect(features, p.checkpoint_for(task))
        if found is not None:
            name, detected = found, True
        elif p.checkpoint:
            name = "crest"
        else:
            name = "openvla_oft" if p.type == "openvla_oft_remote" else "crest"
    convention = conventions.CONVENTIONS.get(name)
    cameras, size = conventions.cameras_and_size(name, features)
    if p.type == "openvla_oft_remote" and not cameras:
        cameras = ("agentview", "wrist")
    read = [k.removeprefix(IMAGE_PREFIX) for k in p.inputs or () if k.startswith(IMAGE_PREFIX)]
    if t.cameras is not None:
        cameras = tuple(t.cameras)
    elif read and not cameras:
        cameras = tuple(read)
    unseen = [c for c in read if c not in cameras]
    if unseen:
        from crest_train.errors import InputError

        raise InputError(
            f"policy.inputs: {', '.join(IMAGE_PREFIX + c for c in unseen)} is not rendered "
            f"(task.cameras={list(cameras)})"
        )
    size = t.image_size or size or convention.image_size or DEFAULT_IMAGE_SIZE
    horizon = t.horizon or convention.step_limit(task)
    return View(name, tuple(cameras), int(size), int(horizon), detected)


@dataclass
class TaskRun:
    """One task of a run.

    The in-process envs (``envs``, ``n_envs`` of them; ``env0`` builds only the first) and the
    executor's pool are built on first use; ``release`` frees them between a suite's tasks (a
    LIBERO env holds ~0.3 GB: eight per task for ten tasks do not fit in 24 GB) and they are
    rebuilt on the next use (restores are exact, so rows do not depend on it).
    """

    task: str
    dir: Path
    make_env: object
    n_envs: int = 1
    view: View = field(default_factory=View)
    """What the policy sees (convention, cameras); the envs render ``view.cameras``."""
    make_state_env: object = None
    """Builds the same env without cameras (demo preparation: the expert reads no images);
    None: ``make_env``."""
    train_demos: list = field(default_factory=list)
    audit_demos: list = field(default_factory=list)
    plan: object = None
    starts: list = field(default_factory=list)
    resets: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    entries: list = field(default_factory=list)
    reached: object = None
    replay: dict = field(default_factory=dict)
    """A user's demo file replayed before the split (``datasets.prepare.replay_check``'s
    summary: demos, succeeded, excluded, max deviation); empty for our own demos."""
    pool: object = None
    """The run's env pool (``audit.executor`` resolved to other than serial), built on first
    use; every phase's envs step there."""
    audit_cfg: AuditConfig | None = None
    """The run's audit config (executor, ``n_envs``, workers), set by ``prepare``."""
    _envs: list = field(default_factory=list)

    def _ensure(self, n: int) -> list:
        while len(self._envs) < n:
            self._envs.append(self.make_env())
        return self._envs

    @property
    def envs(self) -> list:
        """The ``n_envs`` in-process envs (built on first use)."""
        return self._ensure(self.n_envs)

    @property
    def env0(self):
        """The first in-process env (setup, oracles, official starts); builds only it."""
        return self._ensure(1)[0]

    def _executor(self, a: AuditConfig | None = None) -> tuple[str, int]:
        from crest_train.audit.executor import resolve_executor

        a = a or self.audit_cfg or AuditConfig()
        return resolve_executor(a.executor, a.n_workers, a.n_envs)

    def rollout_envs(self, a: AuditConfig | None = None) -> object:
        """Where audit rollouts step: the in-process envs (a list), or the executor's pool."""
        a = a or self.audit_cfg or AuditConfig()
        name, n_workers = self._executor(a)
        if name == "serial":
            return self.envs
        if self.pool is None:
            from crest_train.audit.executor import make_env_pool

            kw = {"init_kwargs": {"address": a.ray_address}} if a.ray_address else {}
            self.pool = make_env_pool(name, self.make_env, a.n_envs, n_workers, **kw)
            self.pool.task = self.task  # an expert built on the pool reads its task
        return self.pool

    def env_pool(self, setup: bool = False) -> object:
        """The rollout envs behind the pool interface (``apply``, ``pool_map``).

        Serial: this process's envs (``setup``: the first only, so verification builds no
        more); otherwise the executor's pool.
        """
        from crest_train.audit.executor import InProcessEnvs

        envs = self.rollout_envs()
        if isinstance(envs, list):
            envs = InProcessEnvs([self.env0] if setup else envs)
            envs.task = self.task
        return envs

    def stage_pool(self) -> object:
        """Where a stage's collection episodes run (``algos.base.StageContext.pool``)."""
        return self.env_pool()

    def _demo_pool(self, cfg: Config) -> object:
        """The pool scripted demos are generated on, or None (generated in this process).

        Only a worker pool (``audit.executor`` not serial) of envs bitwise the env the demos
        are recorded in: no cameras (the expert reads no images), no ``task.fast_osc`` (the
        demo cache records on the stock step), no user file (``demos.path``: nothing to
        generate).
        """
        if cfg.demos.path or self.view.cameras or cfg.task.fast_osc:
            return None
        if self._executor(cfg.audit)[0] == "serial":
            return None
        return self.rollout_envs(cfg.audit)

    def check_view(self) -> None:
        """Build the first env now: a camera the task lacks stops before any rollout.

        Raises:
            InputError: ``task.cameras: unknown camera(s) ...``.
        """
        _ = self.env0

    def probe(self, policy) -> None:
        """A policy that can check its server (``probe``) asks it once, before any rollout.

        Raises:
            InputError: the answer has the wrong shape (the remote client names url and field).
        """
        probe = getattr(policy, "probe", None)
        if probe is None:
            return
        from crest_train.audit.rollout import stack_obs

        start = self.starts[0][1] if self.starts else self.plan.states[0].state
        probe(stack_obs([self.env0.restore(start)]))

    def instruction(self) -> str:
        """The task's language instruction (LIBERO's from its BDDL, else the task plugin's)."""
        from crest_train.tasks import TASKS

        return getattr(self.env0, "language", "") or TASKS.get(self.task).instruction

    def release(self) -> None:
        """Close the envs and the pool; the next use builds them again."""
        for env in self._envs:
            env.close()
        self._envs.clear()
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    close = release

    def prepare(self, cfg: Config, progress: bool) -> None:
        """Demos, the verified sets (audit split; train split when stages run), official starts.

        Raises:
            RuntimeError: no audit (or, with stages, no train) candidate passed the filter.
        """
        from crest_train.audit.phases import official_starts_on, verified_set_on
        from crest_train.datasets.prepare import prepare_demos
        from crest_train.states.verified import verdict_counts, verdict_entries

        a = self.audit_cfg = cfg.audit
        self.train_demos, self.audit_demos = prepare_demos(
            cfg.demos,
            self.task,
            self.make_state_env or self.make_env,
            self.dir,
            self.view.horizon,
            progress,
            replay=self.replay,
            pool=self._demo_pool(cfg),
        )
        if self.view.cameras and _trains_here(cfg):
            self.train_demos = self.demos_with_images(cfg, progress)
        self.n_envs = a.n_envs
        env0 = self.env0
        pool = self.env_pool(setup=True)  # the expert verifies: no images (``phases._quiet``)
        cands, verdicts, kept = verified_set_on(
            pool, self.audit_demos, a.phases, a.zero_steps, progress, a.construction
        )
        if cfg.stages:  # the train split's verified states are the stages' reset states
            _, _, self.resets = verified_set_on(
                pool, self.train_demos, a.phases, a.zero_steps, progress
            )
        if not kept:
            raise RuntimeError(f"{self.task}: no audit candidate passed the validity filter")
        if cfg.stages and not self.resets:
            raise RuntimeError(f"{self.task}: no train candidate passed the validity filter")
        self.plan = _plan(a, kept, env0.horizon)
        self.starts = official_starts_on(pool, env0, a.official_starts, a.official_seed)
        self.counts = {**verdict_counts(verdicts), "train_verified": len(self.resets)}
        self.entries = verdict_entries(env0, cands, verdicts)

    def demos_with_images(self, cfg: Config, progress: bool) -> list:
        """The train demos with the view's camera images, rendered from their states once.

        Cached in ``demo_images.hdf5`` (reused only for the same cameras, size, render flags
        and demos: ``datasets.demo_images.demo_images_cached``). Audit demos need none: the
        audit renders what the policy reads, live.
        """
        from crest_train.datasets.demo_images import demo_images_cached

        key = {
            "cameras": list(self.view.cameras),
            "image_size": int(self.view.image_size),
            "render": cfg.task.render.flags(),
        }
        return demo_images_cached(
            self.train_demos, self.make_env, self.dir / "demo_images.hdf5", key, progress
        )

    def harvest_reached(self, a: AuditConfig, policy) -> dict:
        """Verify the base policy's own held-out states; plan their audit; returns counts."""
        from crest_train.audit.policy_states import harvest, verify_reached
        from crest_train.audit.rows import write_atomic
        from crest_train.policies.scripted import ScriptedPolicy
        from crest_train.states.verified import verdict_counts
        from crest_train.tasks import make_expert

        envs = self.env_pool()
        cands = harvest(envs, policy, self.starts, a.phases, self.env0.horizon)
        verifier = ScriptedPolicy(
            functools.partial(make_expert, self.task), envs, "scripted_expert"
        )
        verdicts = verify_reached(envs, verifier, cands, a.buffer_steps, a.zero_steps)
        kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
        self.reached = replace(
            self.plan, states=kept, split="policy_reached", kind="policy_reached"
        )
        entries = [
            {**asdict(v), "verifier": verifier.policy_id, "verified": v.verified} for v in verdicts
        ]
        write_atomic(self.dir / "policy_reached.json", json.dumps(entries, indent=1))
        return {**verdict_counts(verdicts), "verifier": verifier.policy_id}


def _trains_here(cfg: Config) -> bool:
    """Whether this run trains a policy on the train demos (BC of the base, or stages)."""
    from crest_train.policies.build import trainable

    base = trainable(cfg.policy.type) and not cfg.policy.checkpoint
    return base or cfg.stages > 0 or bool(cfg.arms)


@contextmanager
def images_off(env):
    """Render no cameras in ``env``'s observations inside the block (the physics is the same).

    For steps no policy reads (verification, oracles, official-start snapshots): a render costs
    ~70 ms per camera per step on a CPU box.
    """
    cameras = getattr(env, "cameras", ())
    if not cameras:
        yield env
        return
    env.cameras = ()
    try:
        yield env
    finally:
        env.cameras = cameras


def _plan(a: AuditConfig, kept: list, task_horizon: int):
    from crest_train.audit.auditor import AuditPlan

    return AuditPlan(
        kept,
        a.family,
        a.sigmas,
        a.n_seeds,
        a.buffer_steps,
        a.seed,
        "",
        horizon_mode=a.horizon_mode,
        task_horizon=task_horizon,
    )
