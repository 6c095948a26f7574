"""Typed Hydra configs: one dataclass per group, registered in the ConfigStore.

Values are checked in ``__post_init__``, which runs when the composed config is turned into
objects (``OmegaConf.to_object``) before anything else: a bad value fails at composition with
the field's name. This module imports nothing of the library: names that a registry knows (tasks,
policies, perturbation families, algos) are checked against the registries by
``crest_train.plugins.check_plugins``, and each algorithm's own config dataclass (a subclass of
:class:`AlgoConfig`) lives beside the algorithm and is stored in the ConfigStore as
``algo/<name>_schema`` by :func:`register_configs`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore

_IMAGE_PREFIX = "observation.images."


def check(cond: bool, field_name: str, msg: str) -> None:
    """Raise ``ValueError("config error: <field_name>: <msg>")`` unless ``cond``."""
    if not cond:
        raise ValueError(f"config error: {field_name}: {msg}")


def check_name(group: str, name: str, known: list[str]) -> None:
    """A config error unless ``name`` is one of ``known`` (the message lists them)."""
    check(name in known, f"{group}", f"unknown {group} '{name}'; known: {', '.join(known)}")


RENDER_FLAGS = ("reflections", "shadows", "skybox")
"""MuJoCo scene flags a run can turn off (``mjRND_REFLECTION``, ``mjRND_SHADOW``,
``mjRND_SKYBOX``)."""


@dataclass
class RenderConfig:
    """How camera images are rendered; the defaults keep robosuite's look.

    robosuite's reflective floor and table cost about half of a render on a CPU box
    (``benchmarks/RESULTS.md``). The settings are recorded in every row (``render``) and beside
    a checkpoint trained here (``render.json``): a policy is audited under the settings it was
    trained with, and a checkpoint whose recorded settings differ stops the run unless
    ``allow_mismatch``.
    """

    reflections: bool = True
    shadows: bool = True
    skybox: bool = True
    allow_mismatch: bool = False
    """Audit a checkpoint under other render settings than the ones it records."""

    def flags(self) -> dict[str, bool]:
        """``{reflections, shadows, skybox}`` as bools (what the env applies)."""
        return {k: bool(getattr(self, k)) for k in RENDER_FLAGS}


@dataclass
class TaskConfig:
    """The simulator task, or a task suite.

    With a suite (``suite_default``, ``libero_object``, ``libero_10``) every task runs with its
    own demos and policy and the report pools them. A LIBERO task is named
    ``libero_<suite>/<i>`` (``task.name=libero_object/3``). ``horizon`` 0 means each task's
    default (control steps; LIBERO: OFT's per-suite limit, e.g. 280 for libero_object).
    """

    name: str = "lift"
    horizon: int = 0
    fast_step: bool = True
    """Step robosuite through ``envs.fast_step`` (MuJoCo's split step around the controller,
    no redundant forward passes): bitwise the stock result in about half the time. False runs
    robosuite's own substep loop (the stock path)."""
    fast_osc: bool = False
    """With ``fast_step``, run every substep with the OSC, torque clip and gripper fused into
    one compiled function (``envs.fast_osc``): the same equations with other
    floating-point rounding (a Cholesky solve for robosuite's inverse and pseudo-inverses), so
    not bitwise the stock result; ``benchmarks/osc_agreement.py`` measures states and paired
    outcomes against the exact path. Off by default (opt-in). Unlike ``fast_step`` it enters the
    run's ``config_hash`` when on. Envs it does not fit (a non-Panda gripper) step exactly."""
    cameras: list[str] | None = None
    """Cameras rendered into every observation as ``observation.images.<camera>``
    (``agentview``, ``wrist``, or a robosuite camera name). None (the default): those the policy
    reads (a checkpoint's image features under its ``policy.obs_convention``; an
    ``openvla_oft_remote`` policy: agentview and wrist), else none. ``[]``: none. Demos,
    audits and every stage render the same cameras."""
    image_size: int | None = None
    """Side of the square camera images, pixels. None: a checkpoint's image shape, else the
    observation convention's (256 for ``lerobot_libero`` and ``openvla_oft``: what their LIBERO
    evals render; OFT's server resizes to 224), else 128."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """Renderer settings of the camera images (reflections, shadows, skybox)."""

    def __post_init__(self) -> None:
        check(bool(self.name), "task", "must name a task or a suite")
        check(self.horizon >= 0, "task.horizon", f"must be >= 0, got {self.horizon}")
        check(
            self.fast_step or not self.fast_osc,
            "task.fast_osc",
            "needs task.fast_step=true (the fused OSC runs inside the fast step)",
        )
        check(
            self.image_size is None or self.image_size > 0,
            "task.image_size",
            f"must be > 0 pixels, got {self.image_size}",
        )
        if self.cameras is not None:
            cams = list(self.cameras)
            check(len(set(cams)) == len(cams), "task.cameras", f"repeated camera in {cams}")


@dataclass
class DemoConfig:
    """Scripted-expert demos: ``n_train`` for training, ``n_audit`` held out for the audit."""

    n_train: int = 40
    n_audit: int = 10
    seed: int = 0
    variation: bool = False
    """Seeded per-demo variation of the scripted expert (``make_varied_expert(task, seed)``:
    a random via waypoint, arm speed scaling per phase, an approach offset, the expert's own
    gain/height draws; experiments/experts.md). Off by default: deterministic, near-unimodal
    demos. Varied demos are generated per run (not cached)."""
    path: str | None = None
    """A robomimic HDF5 demo file to use instead of scripted demos: its first ``n_train``
    demos train, the next ``n_audit`` are audited (single task only)."""
    cache: bool = True
    """Reuse scripted demos from the demo cache (``$CREST_TRAIN_CACHE/demos``, else
    ``~/.cache/crest_train/demos``; keyed by task, seed, count and code version). The run dir
    always gets its own copy."""

    def __post_init__(self) -> None:
        check(self.n_train >= 1, "demos.n_train", f"must be >= 1, got {self.n_train}")
        check(self.n_audit >= 1, "demos.n_audit", f"must be >= 1, got {self.n_audit}")
        if self.path is not None:
            from pathlib import Path

            check(Path(self.path).is_file(), "demos.path", f"no file at '{self.path}'")


@dataclass
class PolicyConfig:
    """The policy under audit.

    A LeRobot type (``crest_mlp``, ``act``, ``diffusion``) is trained by BC on the train demos,
    or loaded from ``checkpoint`` (a ``save_pretrained`` directory). Control and remote
    policies (``zero``, ``expert``, ``remote``, ``openvla_oft_remote``) are audited as they are;
    the remote ones talk to ``url``.
    """

    type: str = "crest_mlp"
    bc_steps: int = 3000
    batch_size: int = 256
    lr: float | None = None
    overrides: dict = field(default_factory=dict)
    checkpoint: str | None = None
    url: str | None = None
    instruction: str = ""
    tries: int = 6
    """Remote policies: attempts per request on connection errors, time-outs and 5xx answers."""
    backoff_s: float = 1.0
    """Remote policies: first sleep between attempts, seconds (doubles each retry: 31 s in all
    for 6 tries). A request whose tries run out ends its batch's rollouts as transient error
    rows, redone by a rerun."""
    give_up_after: int = 3
    """Remote policies: requests in a row left unanswered after which the run stops with one
    line (0: never; an answered request resets the count)."""
    max_in_flight: int = 8
    """Remote policies: chunk requests in flight at once across envs (``RemotePolicy``'s
    ``max_workers``); envs with actions queued step meanwhile."""
    trust_processor_code: bool = False
    """Let ``checkpoint``'s processor files name steps by a ``"class"`` import path: LeRobot
    imports and calls that code when it loads them. Off: such a checkpoint is refused with one
    line naming the file and the class, at config time (``policies.checkpoint``)."""
    binarize_gripper: bool = True
    """openvla_oft_remote: snap the answered gripper to its sign (OpenVLA-OFT's LIBERO eval)."""
    send_obs: bool = False
    """openvla_oft_remote: also send the ``observation.*`` arrays the OpenVLA-OFT body lacks
    (e.g. ``observation.environment_state``) for our server in ``--convention libero``; a real
    OpenVLA-OFT server ignores them."""
    obs_convention: str = "auto"
    """How env observations are shown to the policy: ``crest`` (our keys: 9-D state, env state,
    ``observation.images.<camera>`` top row first), ``lerobot_libero`` (LeRobot's LIBERO env:
    ``observation.images.image`` / ``image2``, 180-degree turned, 8-D state) or ``openvla_oft``
    (OFT's LIBERO eval). ``auto``: read off a checkpoint's ``input_features`` where unambiguous,
    ``openvla_oft`` for ``openvla_oft_remote``, else ``crest``."""
    inputs: list[str] | None = None
    """Observation keys a policy trained here reads (``observation.state``,
    ``observation.environment_state``, ``observation.images.<camera>``). None: the proprio state
    and every rendered camera when the task renders cameras (a vision policy finds the objects in
    its images), else the proprio and object state."""

    def __post_init__(self) -> None:
        from pathlib import Path

        check(self.bc_steps >= 1, "policy.bc_steps", f"must be >= 1, got {self.bc_steps}")
        check(self.batch_size >= 1, "policy.batch_size", f"must be >= 1, got {self.batch_size}")
        if self.checkpoint is not None and "%task%" not in self.checkpoint:
            check(
                Path(self.checkpoint).is_dir(),
                "policy.checkpoint",
                f"no checkpoint directory at '{self.checkpoint}'",
            )
        if self.type in ("remote", "openvla_oft_remote"):
            check(bool(self.url), "policy.url", f"policy '{self.type}' needs policy.url")
        check(self.tries >= 1, "policy.tries", f"must be >= 1, got {self.tries}")
        check(self.backoff_s >= 0, "policy.backoff_s", f"must be >= 0, got {self.backoff_s}")
        check(
            self.give_up_after >= 0,
            "policy.give_up_after",
            f"must be >= 0, got {self.give_up_after}",
        )
        check(
            self.max_in_flight >= 1,
            "policy.max_in_flight",
            f"must be >= 1, got {self.max_in_flight}",
        )
        if self.inputs is not None:
            known = ("observation.state", "observation.environment_state")
            bad = [k for k in self.inputs if k not in known and not k.startswith(_IMAGE_PREFIX)]
            check(
                not bad and bool(self.inputs),
                "policy.inputs",
                f"unknown observation key(s) {bad}; known: {', '.join(known)}, "
                "observation.images.<camera>"
                if bad
                else "must name at least one observation key",
            )

    def checkpoint_for(self, task: str) -> str:
        """The checkpoint directory of ``task`` (``%task%`` in ``checkpoint`` is replaced)."""
        assert self.checkpoint is not None
        return self.checkpoint.replace("%task%", task)


@dataclass
class AuditConfig:
    """The CREST audit (sigma in the family's unit: rad for robot_joint)."""

    phases: list[float] = field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75])
    family: str = "robot_joint"
    construction: str = "replay"
    """How mid-task states are built: ``replay`` (prefix replay from the demo's first state, the
    paper's), ``injection`` (the recorded flat state k, ``reset_to_flat``),
    ``robomimic_injection`` (robomimic's ``reset_to`` verbatim) or ``repaired_injection``
    (injection plus the controller/gripper/placement state rebuilt from the recorded states
    and actions). See experiments/injection_validity.md."""
    sigmas: list[float] = field(default_factory=lambda: [0.01, 0.03, 0.1])
    n_seeds: int = 2
    buffer_steps: int = 40
    horizon_mode: str = "remaining"
    """``remaining``: expert's remaining steps + buffer_steps; ``full``: the task's horizon from
    every state (the full-horizon control)."""
    full_horizon: bool = True
    """Also run the base stage's sigma 0 and ``auc_upper`` jobs with the task's whole horizon
    (kind ``full_horizon``): the control for failures caused by too little suffix time."""
    oracles: list[str] = field(default_factory=lambda: ["oracle_suffix", "oracle_tracking"])
    """Policy-independent oracles run once from every perturbed audit state: the open-loop
    expert suffix and the demo-tracking (IK/OSC) corrective expert."""
    policy_reached: bool = False
    """Also audit states the base policy reaches on its successful official-start rollouts
    (at ``phases`` of each rollout), kept where the scripted expert completes the task from
    them: held-out states in no demo (rows of kind ``policy_reached``)."""
    zero_steps: int = 10
    official_starts: int = 50
    start_sigmas: list[float] = field(default_factory=lambda: [0.03])
    """Official starts are also run with their initial arm joints perturbed (``start`` family,
    rad), one noise seed each."""
    official_seed: int = 100_000
    auc_upper: float = 0.03
    clean_tol: float = 0.02
    """The old two-sided rule |R_0 - R_0(base)| <= clean_tol (a fraction), shown for reference."""
    clean_margin: float = 0.05
    """A stage holds the clean rate when the one-sided 95% upper bound of its paired R_0 drop
    against the base (Tango's score bound) is <= clean_margin, or its R_0 did not fall; rises
    never fail. With no changed state the bound is z^2 / (n + z^2): 0.05 needs >= 52 states."""
    n_envs: int = 8
    executor: str = "auto"
    """Where every phase's envs step (verification, official starts, oracles, the audit, the
    stages' collection): ``auto`` (the default: ``process`` on a machine with more than one
    core, else ``serial``), ``serial`` (this process), ``process`` (``n_workers`` worker
    processes) or ``ray`` (Ray actors; ``ray_address`` or a local ``ray.init``). A policy
    acts in this process on the whole ``n_envs`` batch (the scripted expert of
    ``policy=expert`` beside its env, in the worker), so every executor gives the same rows
    and stage data."""
    n_workers: int = 0
    """Worker processes / Ray actors (at most ``n_envs``); 0: one per core of this machine
    (``os.sched_getaffinity``)."""
    ray_address: str | None = None
    """The Ray cluster ``executor=ray`` connects to (``ray.init(address=...)``): ``auto`` (the
    one ``ray start`` started on this machine) or ``<head ip>:6379`` (its GCS); ``ray://...``
    (Ray Client) also needs ``grpcio`` (``ray[client]``), which the lock lacks. None:
    ``RAY_ADDRESS``, else a local Ray for the run. Every node needs this repo's environment;
    the policy still acts in this process."""
    seed: int = 0

    def __post_init__(self) -> None:
        check(bool(self.phases), "audit.phases", "must not be empty")
        check(
            self.ray_address is None or self.executor == "ray",
            "audit.ray_address",
            f"is read by audit.executor=ray only, got executor '{self.executor}'",
        )
        check(
            self.ray_address is None or bool(str(self.ray_address).strip()),
            "audit.ray_address",
            "must not be empty (leave it unset for a local Ray)",
        )
        check(
            all(0 <= p < 1 for p in self.phases),
            "audit.phases",
            f"need 0 <= tau < 1, got {list(self.phases)}",
        )
        check(
            all(s > 0 for s in self.sigmas),
            "audit.sigmas",
            f"must be > 0 (0 is always added), got {list(self.sigmas)}",
        )
        check(
            any(abs(s - self.auc_upper) < 1e-12 for s in self.sigmas),
            "audit.sigmas",
            f"must contain audit.auc_upper={self.auc_upper} for the AUC, got {list(self.sigmas)}",
        )
        check(self.n_seeds >= 1, "audit.n_seeds", f"must be >= 1, got {self.n_seeds}")
        check(
            all(s > 0 for s in self.start_sigmas),
            "audit.start_sigmas",
            f"must be > 0 (the unperturbed start always runs), got {list(self.start_sigmas)}",
        )
        check(
            self.buffer_steps >= 0, "audit.buffer_steps", f"must be >= 0, got {self.buffer_steps}"
        )
        check(
            self.official_starts >= 0,
            "audit.official_starts",
            f"must be >= 0, got {self.official_starts}",
        )
        check(0 <= self.clean_tol <= 1, "audit.clean_tol", f"is a fraction, got {self.clean_tol}")
        check(
            0 <= self.clean_margin < 1,
            "audit.clean_margin",
            f"is a fraction in [0, 1), got {self.clean_margin}",
        )
        check(self.n_envs >= 1, "audit.n_envs", f"must be >= 1, got {self.n_envs}")
        check(self.n_workers >= 0, "audit.n_workers", f"must be >= 0, got {self.n_workers}")
        check(
            self.horizon_mode in ("remaining", "full"),
            "audit.horizon_mode",
            f"must be remaining or full, got '{self.horizon_mode}'",
        )


@dataclass
class AlgoConfig:
    """The fields every training stage shares; each algorithm subclasses it beside its code.

    ``crest_train.algos.<name>`` declares ``<Name>Config(AlgoConfig)`` with the algorithm's
    own fields and validation (DART's ``action_noise``, DAgger's ``beta``, residual RL's PPO
    settings); the ``algo`` config group picks it (``algo=dagger``).
    """

    name: str = "dart"
    n_episodes: int = 200
    reset_family: str = "robot_joint"
    reset_sigmas: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.03, 0.1])
    reset_sigma_dist: str = "choice"
    """How each episode's reset sigma is drawn (family unit: rad for robot_joint): ``choice``
    = uniform over ``reset_sigmas``; ``uniform`` / ``log_uniform`` over ``reset_sigma_range``
    (``log_uniform`` needs low > 0)."""
    reset_sigma_range: list[float] = field(default_factory=lambda: [0.0, 0.1])
    """[low, high] of the ``uniform`` / ``log_uniform`` sigma distributions (family unit)."""
    fragility_weighted: bool = False
    """Draw reset states toward the parent audit's fragile (task, phase) cells: weight =
    ``fragility_floor`` + failure rate at sigma > 0 (instead of cycling the states in order)."""
    fragility_floor: float = 0.1
    """Weight every reset state keeps under ``fragility_weighted`` (> 0)."""
    buffer_steps: int = 40
    finetune_steps: int = 2000
    batch_size: int = 256
    lr: float | None = None
    resets: str = "crest"
    """Where episodes start: ``crest`` (verified mid-task train states), ``initial_states``
    (the train demos' own initial states only: the twin that shows what CREST resets add) or
    ``mixed`` (CREST resets with a fraction ``mixed_initial_fraction`` of initial states)."""
    mixed_initial_fraction: float = 0.5
    """Under ``resets=mixed``: the fraction of episodes that start from an initial state."""
    reset_phases: list[float] = field(default_factory=list)
    """Phase-targeted resets: keep only the verified train states at these phases (e.g.
    ``[0.75]``: late phases, which the twin's episodes reach with little noise left); empty:
    every phase of ``audit.phases``."""
    expert: str = "scripted"
    """The labeller: ``scripted`` (the built-in task's scripted expert) or ``corrective`` (the
    demo-tracking corrective expert: servo toward the reset state's own demo, for any demo
    file; ``bc`` needs ``scripted``: it records fresh demos from new starts)."""
    label_budget: int = 0
    """Expert labels a stage may collect (0: ``n_episodes`` decides); equal budgets make
    algos comparable."""
    finetune: str = "inprocess"
    """``inprocess``: the stage trains the policy here. ``external`` (a policy we cannot train
    in-process: OpenVLA-OFT behind its server, any remote policy): the stage collects its data,
    exports it (LIBERO-format HDF5 and a LeRobotDataset) and stops with the next commands; the
    fine-tuned server is re-audited by a later run with ``policy.url`` of the new server."""
    select_checkpoints: int = 0
    """Checkpoint selection on the validation split (issue 18; ``algos.selection``). 0 (the
    default): the stage keeps its last fine-tuning step, as before. k >= 2: the weights are
    copied after k evenly spaced fine-tuning steps (``j * finetune_steps // k``, j = 1..k; the
    last is the plain result), each copy is run from the validation states (``val_states``) at
    sigma 0 and the audit's sigmas up to ``audit.auc_upper`` (the audit's family, horizon and
    seed count, noise seeds of its own), and the stage keeps the copy with the best validation
    AUC[0, ``audit.auc_upper``] among those whose validation R_0 is non-inferior to the base's
    (the audit's one-sided rule: Tango 95% bound of the paired drop <= ``audit.clean_margin``,
    or no drop); when none is, the last copy, recorded as a fallback. Needs ``val_states`` >= 1
    and ``finetune=inprocess``; costs k x (1 + n_seeds x sigmas) rollouts per validation
    state per stage, plus the base's once per task."""
    val_states: int = 0
    """Train-side verified states held out as the validation split: the verified states of
    whole train demos, the demos taken in an order drawn from the run's ``seed`` until at
    least this many states are held out. Their demos start no episode of any arm (neither
    their mid-task states nor their initial states) and they are never audit states (the audit
    split is other demos); their demos stay in the BC data. 0 (the default): no split, every
    verified train state is a reset state. The run's value holds for every arm (an arm may not
    override it); the split is recorded in ``run_info.json`` (``validation``)."""

    def __post_init__(self) -> None:
        check(self.n_episodes >= 1, "algo.n_episodes", f"must be >= 1, got {self.n_episodes}")
        check(
            bool(self.reset_sigmas) and all(s >= 0 for s in self.reset_sigmas),
            "algo.reset_sigmas",
            f"must be non-empty and >= 0, got {list(self.reset_sigmas)}",
        )
        rng = list(self.reset_sigma_range)
        check(
            len(rng) == 2 and 0 <= rng[0] <= rng[1],
            "algo.reset_sigma_range",
            f"must be [low, high] with 0 <= low <= high, got {rng}",
        )
        check(
            self.reset_sigma_dist != "log_uniform" or rng[0] > 0,
            "algo.reset_sigma_range",
            f"log_uniform needs low > 0, got {rng}",
        )
        _positive(self, "fragility_floor", "algo")
        check(
            0 <= self.mixed_initial_fraction <= 1,
            "algo.mixed_initial_fraction",
            f"is a fraction in [0, 1], got {self.mixed_initial_fraction}",
        )
        check(
            all(0 <= p < 1 for p in self.reset_phases),
            "algo.reset_phases",
            f"need 0 <= tau < 1, got {list(self.reset_phases)}",
        )
        check(
            self.finetune_steps >= 1,
            "algo.finetune_steps",
            f"must be >= 1, got {self.finetune_steps}",
        )
        check(self.label_budget >= 0, "algo.label_budget", f"must be >= 0, got {self.label_budget}")
        check(
            self.finetune in ("inprocess", "external"),
            "algo.finetune",
            f"must be inprocess or external, got '{self.finetune}'",
        )
        self._check_selection()

    def _check_selection(self) -> None:
        """``select_checkpoints`` is 0 or in [2, finetune_steps], with a validation split."""
        k = self.select_checkpoints
        non_negative(self, "val_states")
        check(
            k == 0 or 2 <= k <= self.finetune_steps,
            "algo.select_checkpoints",
            f"must be 0 (off) or 2..algo.finetune_steps={self.finetune_steps}, got {k}",
        )
        check(
            k == 0 or self.val_states >= 1,
            "algo.select_checkpoints",
            "needs a validation split: set algo.val_states >= 1",
        )
        check(
            k == 0 or self.finetune == "inprocess",
            "algo.select_checkpoints",
            "needs algo.finetune=inprocess (an external fine-tuning has no checkpoints here)",
        )


def _positive(obj, name: str, prefix: str) -> None:
    value = getattr(obj, name)
    check(value > 0, f"{prefix}.{name}", f"must be > 0, got {value}")


def non_negative(obj, name: str, prefix: str = "algo") -> None:
    """A config error unless the field ``name`` of ``obj`` is >= 0."""
    value = getattr(obj, name)
    check(value >= 0, f"{prefix}.{name}", f"must be >= 0, got {value}")


RESETS_SUFFIX = {"initial_states": "_twin", "mixed": "_mixed"}
"""A default arm name's suffix by its ``resets``."""


@dataclass
class ArmConfig:
    """One chain of a comparison: an algorithm and where its episodes start.

    ``name`` (the stages' names: ``1_<name>``) defaults to ``algo``, with ``_twin`` added for
    ``resets: initial_states`` and ``_mixed`` for ``resets: mixed``. ``overrides`` sets fields
    of the arm's own algo config (e.g. ``{rl_frames: 3000}`` for ``residual_rl``); the fields
    every algo shares come from ``algo``, so budgets are shared. ``twin`` names the arm this
    one is compared with as its initial-state twin (default ``<name>_twin``), so several
    CREST-reset variants can share one twin.
    """

    algo: str = "dart"
    resets: str = "crest"
    name: str = ""
    overrides: dict = field(default_factory=dict)
    twin: str = ""

    def __post_init__(self) -> None:
        if not self.name:
            self.name = self.algo + RESETS_SUFFIX.get(self.resets, "")


@dataclass
class WandbConfig:
    """Weights & Biases logging: ``offline`` (default, files in the run dir) or ``disabled``.

    What is logged and how runs are grouped: :mod:`crest_train.logging_wandb`.
    """

    mode: str = "offline"
    project: str = "crest_train"
    group: str = ""
    """The wandb group of this run's chains; empty: ``<name>:<run or sweep dir>``."""

    def __post_init__(self) -> None:
        check(
            self.mode in ("offline", "online", "disabled"),
            "wandb.mode",
            f"must be offline, online or disabled, got '{self.mode}'",
        )


@dataclass
class Config:
    """The whole run: demos -> BC policy -> audit -> ``stages`` x (algo stage -> re-audit)."""

    task: TaskConfig = field(default_factory=TaskConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    audit: AuditConfig = field(default_factory=AuditConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    wandb: WandbConfig = field(default_factory=WandbConfig)
    stages: int = 1
    arms: list[ArmConfig] = field(default_factory=list)
    """Branch several interventions from the same base checkpoint and audit set: each arm is
    ``{algo: <name>, resets: crest | initial_states}`` (``initial_states``: the arm's twin),
    trained with ``algo``'s shared fields (budgets shared) for ``stages`` rounds as its own
    chain ``1_<arm>``, ``2_<arm>``, ... Empty: one chain of ``algo``."""
    train_seeds: int = 1
    """Train every chain this many times from the same base (collection and optimisation seeds
    derived from ``seed`` and the training seed), each audited on the same matched states and
    noise seeds: seed 0 is the chain ``<i>_<arm>``, seed k the chain ``<i>_<arm>_s<k>``."""
    seed: int = 0
    progress: bool = True
    name: str = "run"
    audit_stage: str = "0_base"
    """The stage an audit-only run's rows are written as. ``1_<arm>`` re-audits a policy
    fine-tuned elsewhere (``algo.finetune=external``; ``policy.url`` of its new server) as that
    stage of the run it came from: with the same demos, audit and seed settings it audits the
    same matched states at the same noise seeds, and ``python -m crest_train.compare <base run>
    <this run>`` puts it beside that run's base."""
    audit_parent: str = "0_base"
    """The stage ``audit_stage`` was fine-tuned from (the comparison's gain is against it)."""
    resume: str = "check"
    """What a rerun in a run directory that holds a run of another config does
    (``crest_train.provenance``): ``check`` stops with one line naming the changed fields;
    ``new`` runs this config in ``<run dir>/identities/<config_hash>_v<version>/``, a directory
    of its own; ``force`` reuses the directory's demos, checkpoints and rows anyway (unsafe)."""

    def __post_init__(self) -> None:
        check(self.stages >= 0, "stages", f"must be >= 0, got {self.stages}")
        check(self.train_seeds >= 1, "train_seeds", f"must be >= 1, got {self.train_seeds}")
        check(
            self.resume in ("check", "new", "force"),
            "resume",
            f"must be check, new or force, got '{self.resume}'",
        )
        check(
            self.audit_stage == "0_base" or self.stages == 0,
            "audit_stage",
            f"'{self.audit_stage}' names a re-audit: use it with stages=0",
        )
        names = [arm.name for arm in self.arms]
        check(len(set(names)) == len(names), "arms", f"repeated arm in {names}")
        for arm in self.arms:
            check(
                not arm.twin or arm.twin in names,
                "arms.twin",
                f"arm '{arm.name}' names twin '{arm.twin}', which is not an arm of {names}",
            )
        self._vision_default()

    def _vision_default(self) -> None:
        """With cameras, the default policy (``crest_mlp``, no overrides) is the vision preset.

        ``task.cameras=[...]`` alone then trains ``conf/policy/crest_mlp_vision.yaml``'s
        encoder and chunks of 8 (it renders one step in 8) on the proprio state and the
        images; the filled-in values are in the run's ``config.json``. Any
        ``policy.overrides`` (``policy.overrides.chunk_size=1``), ``policy.inputs`` or a
        checkpoint leaves the policy as configured.
        """
        p = self.policy
        if not self.task.cameras or p.type != "crest_mlp" or p.overrides or p.inputs:
            return
        if p.checkpoint:
            return
        preset = _policy_preset("crest_mlp_vision")
        p.overrides = dict(preset["overrides"])
        if p.batch_size == PolicyConfig.batch_size:
            p.batch_size = int(preset["batch_size"])


def _policy_preset(name: str) -> dict:
    """The fields of ``conf/policy/<name>.yaml`` (its ``defaults`` list left out)."""
    from pathlib import Path

    import yaml

    path = Path(__file__).parent / "conf" / "policy" / f"{name}.yaml"
    return {k: v for k, v in yaml.safe_load(path.read_text()).items() if k != "defaults"}


def register_configs(algo_schemas: dict[str, type] | None = None) -> None:
    """Store the schema so YAML files in conf/ are validated against it.

    Args:
        algo_schemas: algo name -> its config dataclass, stored as ``algo/<name>_schema``
            (``crest_train.plugins.algo_schemas()``); the base ``algo/algo_schema`` always.
    """
    cs = ConfigStore.instance()
    cs.store(name="crest_schema", node=Config)
    for group, node in (
        ("task", TaskConfig),
        ("policy", PolicyConfig),
        ("audit", AuditConfig),
        ("algo", AlgoConfig),
    ):
        cs.store(group=group, name=f"{group}_schema", node=node)
    for name, node in (algo_schemas or {}).items():
        cs.store(group="algo", name=f"{name}_schema", node=node)


def _unknown_fields(node, cls, prefix: str) -> None:
    """Raise on keys that the dataclass ``cls`` does not declare (OmegaConf drops them).

    A node composed from a subclass schema (``algo/dagger_schema``) is checked against its
    own class, not the field's declared base.
    """
    import dataclasses
    import typing

    from omegaconf import DictConfig, OmegaConf

    if isinstance(node, DictConfig):
        own = OmegaConf.get_type(node)
        if dataclasses.is_dataclass(own) and issubclass(own, cls):
            cls = own
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in node:
        path = f"{prefix}{key}"
        check(key in names, path, f"unknown field; known: {', '.join(sorted(names))}")
        sub = hints[key]
        if dataclasses.is_dataclass(sub):
            _unknown_fields(node[key], sub, f"{path}.")


def to_config(cfg) -> Config:
    """The composed DictConfig as a validated :class:`Config` (runs every ``__post_init__``).

    Raises:
        ValueError: ``config error: <field>: <why>`` for an unknown field or a bad value.
    """
    from omegaconf import OmegaConf

    _unknown_fields(cfg, Config, "")
    return OmegaConf.to_object(cfg)
