"""The config's names resolved against the plugin registries (tasks, policies, algos, ...).

``crest_train.config`` imports nothing of the library, so it checks values only; this module
checks that every name a config gives is registered (a miss lists the known names), that the
combination can run (a suite needs per-task checkpoints; stages need a trainable policy), and
turns the config into what the app runs: the task names and each arm's algo config.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from crest_train.config import (
    RESETS_SUFFIX,
    AlgoConfig,
    ArmConfig,
    Config,
    check,
    check_name,
    to_config,
)
from crest_train.policies.build import trainable


def register_configs() -> None:
    """Store every schema in Hydra's ConfigStore, each algo's own config class included."""
    from crest_train.algos import algo_schemas
    from crest_train.config import register_configs as register

    register(algo_schemas())


def validated(cfg) -> Config:
    """The composed DictConfig as a validated :class:`Config`, its names checked.

    Raises:
        ValueError: ``config error: <field>: <why>``.
    """
    obj = to_config(cfg)
    check_plugins(obj)
    return obj


def task_names(cfg: Config) -> tuple[str, ...]:
    """The tasks a config runs: a suite's, or the one task named."""
    from crest_train.tasks import SUITES

    return tuple(SUITES.get(cfg.task.name, (cfg.task.name,)))


def check_plugins(cfg: Config) -> None:
    """Raise a config error for a name no registry knows or a combination that cannot run."""
    _check_task(cfg.task.name)
    _check_names(cfg)
    tasks = task_names(cfg)
    check(
        cfg.demos.path is None or len(tasks) == 1,
        "demos.path",
        f"one demo file cannot serve the suite '{cfg.task.name}'; pick one task",
    )
    _check_checkpoints(cfg, tasks)
    _check_trainable_inputs(cfg, tasks)
    _check_render(cfg, tasks)
    _check_checkpoint_files(cfg, tasks)
    external = cfg.algo.finetune == "external"
    check(
        cfg.stages == 0 or trainable(cfg.policy.type) or external,
        "stages",
        f"policy '{cfg.policy.type}' cannot be trained here; use stages=0 (audit only) or "
        "algo.finetune=external (collect and export the stage's data)",
    )
    check(
        not cfg.arms or trainable(cfg.policy.type),
        "arms",
        f"policy '{cfg.policy.type}' cannot be trained; arms need a LeRobot policy",
    )


def _check_task(name: str) -> None:
    from crest_train.tasks import SUITES, TASKS

    known = [*TASKS.known(), *sorted(SUITES)]
    check(
        name in SUITES or TASKS.find(name) is not None,
        "task",
        f"unknown task '{name}'; known: {', '.join([*known, *TASKS.patterns()])}",
    )


def _check_names(cfg: Config) -> None:
    from crest_train.algos import ALGOS
    from crest_train.audit.auditor import ORACLES
    from crest_train.audit.executor import EXECUTORS
    from crest_train.policies import POLICIES
    from crest_train.states.injection import CONSTRUCTIONS
    from crest_train.states.labellers import LABELLERS
    from crest_train.states.perturbations import PERTURBATIONS
    from crest_train.states.reset_source import SIGMA_DISTS
    from crest_train.states.verified import RESET_STATES

    check_name("policy", cfg.policy.type, POLICIES.known())
    if cfg.policy.obs_convention != "auto":
        from crest_train.policies.conventions import CONVENTIONS

        check_name("policy.obs_convention", cfg.policy.obs_convention, CONVENTIONS.known())
    check_name("audit.family", cfg.audit.family, PERTURBATIONS.known())
    check_name("audit.construction", cfg.audit.construction, sorted(CONSTRUCTIONS))
    check_name("audit.executor", cfg.audit.executor, EXECUTORS.known())
    for oracle in cfg.audit.oracles:
        check_name("audit.oracles", oracle, sorted(ORACLES))
    check_name("algo", cfg.algo.name, ALGOS.known())
    own = ALGOS.get(cfg.algo.name).config
    check(
        type(cfg.algo) is own,
        "algo.name",
        f"'{cfg.algo.name}' is configured by {own.__name__} (algo={cfg.algo.name}), "
        f"not {type(cfg.algo).__name__}",
    )
    check_name("algo.reset_family", cfg.algo.reset_family, PERTURBATIONS.known())
    check_name("algo.reset_sigma_dist", cfg.algo.reset_sigma_dist, SIGMA_DISTS.known())
    check_name("algo.resets", cfg.algo.resets, RESET_STATES.known())
    check_name("algo.expert", cfg.algo.expert, LABELLERS.known())
    for arm in cfg.arms:
        check_name("arms", arm.algo, ALGOS.known())
        check_name("arms.resets", arm.resets, RESET_STATES.known())
        arm_algo(cfg.algo, arm)  # its overrides name fields of its algo, with valid values


def _check_checkpoints(cfg: Config, tasks: tuple[str, ...]) -> None:
    ckpt = cfg.policy.checkpoint
    if ckpt is None:
        return
    check(
        len(tasks) == 1 or "%task%" in ckpt,
        "policy.checkpoint",
        "a suite needs one checkpoint per task: put %task% in the path",
    )
    for t in tasks:
        path = cfg.policy.checkpoint_for(t)
        check(Path(path).is_dir(), "policy.checkpoint", f"no checkpoint at '{path}'")


def _check_checkpoint_files(cfg: Config, tasks: tuple[str, ...]) -> None:
    """Each checkpoint's files present and readable, and no processor code (before any work)."""
    if cfg.policy.checkpoint is None:
        return
    from crest_train.errors import InputError
    from crest_train.policies.checkpoint import check_checkpoint
    from crest_train.policies.conventions import checkpoint_input_features, detect

    for t in tasks:
        path = cfg.policy.checkpoint_for(t)
        if cfg.policy.obs_convention == "auto":  # a feature no convention gives, named first
            try:
                features = checkpoint_input_features(path)
            except InputError:  # no readable config.json: check_checkpoint names the problem
                features = None
            if features is not None:
                try:
                    detect(features, path)
                except InputError as exc:
                    check(False, "policy.checkpoint", str(exc).splitlines()[0])
        try:  # JSON and safetensors headers only: no torch, no LeRobot
            check_checkpoint(path, trust_processor_code=cfg.policy.trust_processor_code)
        except InputError as exc:
            check(False, "policy.checkpoint", str(exc).splitlines()[0])


def _check_trainable_inputs(cfg: Config, tasks: tuple[str, ...]) -> None:
    """Stages train in-process on our observation keys.

    An image checkpoint of another observation convention (``lerobot_libero``, ...) cannot be
    fine-tuned here.
    """
    ckpt = cfg.policy.checkpoint
    if ckpt is None or (cfg.stages == 0 and not cfg.arms) or cfg.algo.finetune == "external":
        return
    from crest_train.errors import InputError
    from crest_train.policies.conventions import checkpoint_input_features, detect

    for t in tasks:
        path = cfg.policy.checkpoint_for(t)
        try:
            features = checkpoint_input_features(path)
        except InputError:  # no readable config.json: loading it names the problem
            continue
        images = [k for k, f in features.items() if str(f.get("type", "")).upper() == "VISUAL"]
        convention = cfg.policy.obs_convention
        if convention == "auto":
            convention = detect(features, path) or "crest"
        check(
            not images or convention == "crest",
            "stages",
            f"the checkpoint reads images ({', '.join(images)}) in the '{convention}' "
            "convention; stages train in-process on our observation keys: use stages=0 "
            "(audit only) or algo.finetune=external",
        )


def _check_render(cfg: Config, tasks: tuple[str, ...]) -> None:
    """A checkpoint trained here on images is audited under the render flags it records."""
    if cfg.policy.checkpoint is None or cfg.task.render.allow_mismatch:
        return
    from crest_train.policies.render_record import RENDER_RECORD, read_render_record

    want = cfg.task.render.flags()
    for t in tasks:
        path = cfg.policy.checkpoint_for(t)
        record = read_render_record(path)
        if record is None:
            continue
        diff = {k: v for k, v in record["render"].items() if want.get(k) != v}
        check(
            not diff,
            "task.render",
            f"{path}/{RENDER_RECORD} records images rendered with "
            + ", ".join(f"{k}={v}" for k, v in diff.items())
            + "; set "
            + " ".join(f"task.render.{k}={str(v).lower()}" for k, v in diff.items())
            + " or task.render.allow_mismatch=true",
        )


def arm_algo(shared: AlgoConfig, arm: ArmConfig) -> AlgoConfig:
    """The algo config of one arm: its algo's config class, with ``shared``'s common fields.

    Every field the arm's algo shares by name with ``shared`` (the run's ``algo``: budgets,
    reset sigmas, fine-tuning steps, and e.g. ``action_noise`` between DART and filtered BC)
    comes from ``shared``; the others keep their defaults; then the arm's ``overrides``.

    Raises:
        ValueError: an override names a field the arm's algo does not have, or a bad value.
    """
    from crest_train.algos import ALGOS

    cls = ALGOS.get(arm.algo).config
    names = {f.name for f in dataclasses.fields(cls)}
    for key in arm.overrides:
        check(key in names, f"arms.{arm.name}.overrides", f"{arm.algo} has no field '{key}'")
    values = {f.name: getattr(shared, f.name) for f in dataclasses.fields(shared)}
    values = {k: v for k, v in values.items() if k in names}
    return cls(**{**values, **arm.overrides, "name": arm.algo, "resets": arm.resets})


def arm_algos(cfg: Config) -> dict[str, AlgoConfig]:
    """The run's chains: arm name -> its algo config; without ``arms``, one chain of ``algo``."""
    if not cfg.arms:
        return {cfg.algo.name + RESETS_SUFFIX.get(cfg.algo.resets, ""): cfg.algo}
    return {arm.name: arm_algo(cfg.algo, arm) for arm in cfg.arms}
