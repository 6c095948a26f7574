"""Where rows and artefacts come from: the code version, the config's hash and a run's identity.

**Run identity.** A run directory belongs to one config and one code version family, recorded
in its ``identity.json`` by the first run that writes there:

- the config is the resolved config less the row-neutral fields (:func:`identity_fields`:
  :data:`ROW_NEUTRAL`, :data:`STEPPING`, ``task.fast_step``; ``task.fast_osc`` only when
  off), hashed by :func:`config_hash`
  into every row's ``config_hash`` (and so into every row's key);
- the code family is the package version (``crest_train.__version__``): commits within one
  version are one family (each row's ``code_version`` still names its commit); a change that
  alters rows bumps the version.

A rerun in the same directory (:func:`resolve_run_dir`, before anything is built) compares its
config with the record, field by field. ``resume`` (a top-level config field) says what a
difference does:

- ``check`` (the default): the run stops with one line naming the changed fields as dotted
  paths, ``old -> new`` (exit 2), before anything is read or written.
- ``new``: the run goes to ``<run dir>/identities/<config_hash>_v<version>/``, a run directory
  of its own (its own demos, checkpoints, rows and report; a rerun with ``resume=new`` resumes
  it). Nothing is pooled with the original run, whose files are left as they were.
- ``force`` (unsafe): the directory is reused anyway, as if the config were the recorded one:
  demos, checkpoints and rows found there are reused whatever made them, new rows carry the
  directory's ``config_hash`` plus ``forced_config_hash`` (this config's), and the run is
  listed under ``forced`` in ``identity.json`` with its changed fields. A report of such a
  directory can mix configs (e.g. an old sigma's column, another policy's rows).

**Artefact provenance.** Each demo file and checkpoint the run makes in its directory gets a
sidecar ``<artefact>.provenance.json`` (:func:`artefact_problem`, :func:`write_artefact_record`),
written before the artefact: the config fields the artefact depends on and the code family.
One found on disk is reused only when its record matches; otherwise (or with no record: made
before records were kept) the run stops with the same kind of line, unless ``resume=force``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import subprocess
import time
from dataclasses import asdict
from pathlib import Path

from crest_train.audit.rows import IDENTITY_FILE, read_rows, write_atomic
from crest_train.config import Config, RenderConfig
from crest_train.errors import InputError

ROW_NEUTRAL = ("progress", "wandb", "arms", "train_seeds", "resume")
"""Top-level config fields that cannot change a row: progress bars, wandb logging, the list
of arms and the number of training seeds (they decide which chains run; each chain's rows
depend on ``algo``'s shared fields, the arm's name and its training seed, which rows carry as
their stage; an arm's own settings are checked through its checkpoints' records) and what a
rerun does on a mismatch (``resume``)."""

STEPPING = ("executor", "n_workers", "ray_address")
"""Audit fields that say where rollouts step, not what they compute: the policy acts in this
process on the whole ``n_envs``-wide batch whichever executor steps the envs
(``audit.executor``'s docstring; tests/audit/test_executor.py checks serial, process and Ray
rows equal). ``audit.n_envs`` is not here: it is the width of every policy batch, which a
diffusion policy's noise is drawn for from one generator (and batched float results are not
guaranteed bitwise equal across widths), so it can change rows."""

RETRYING = ("tries", "backoff_s", "give_up_after", "max_in_flight", "trust_processor_code")
"""Policy fields that say how a policy is reached, not what it answers: how a remote policy's
requests are retried (an answered request's action is the same after any number of retries; a
rollout cut short by an outage is a ``transient`` error row, redone by a rerun) and whether a
checkpoint may import processor code (it loads the same policy or is refused), and how many
requests may be in flight at once (each env's actions come from its own chunks whatever the
timing)."""

IDENTITIES = "identities"
"""Where ``resume=new`` puts a run whose config differs from its directory's."""

_SHOWN = 4
"""Changed fields named in a refusal; the rest are counted."""


def code_version() -> str:
    """Package version plus the git commit when run from a checkout."""
    from crest_train import __version__

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5
        ).stdout.strip()

    try:
        sha = git("rev-parse", "--short", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if sha else False
    except (OSError, subprocess.SubprocessError):
        sha, dirty = "", False
    if not sha:
        return __version__
    return f"{__version__}+{sha}" + (".dirty" if dirty else "")


def code_family() -> str:
    """The code version family rows and artefacts are comparable within: the package version."""
    from crest_train import __version__

    return __version__


def identity_fields(record: dict) -> dict:
    """The fields of a resolved config (``asdict(cfg)`` or a saved ``config.json``) rows depend on.

    Left out: :data:`ROW_NEUTRAL`, :data:`STEPPING`, :data:`RETRYING` and ``task.fast_step``
    (bitwise the stock result), so adding an arm to a finished comparison keeps the identity
    of the rows already written. Fields added after rows were first written are left out at
    their defaults, so a run that does not use them keeps its earlier hash: ``task.fast_osc``
    (other rounding, so other rows) is in the hash only when on.
    """
    fields = {
        k: copy.deepcopy(v) for k, v in record.items() if k not in ROW_NEUTRAL and k != "algo_class"
    }
    fields["task"] = {k: v for k, v in fields["task"].items() if k != "fast_step"}
    if not fields["task"].get("fast_osc", False):
        fields["task"].pop("fast_osc", None)
    if fields["task"].get("render") == asdict(RenderConfig()):
        del fields["task"]["render"]
    if fields["policy"].get("inputs") is None:
        fields["policy"].pop("inputs", None)
    fields["audit"] = {k: v for k, v in fields["audit"].items() if k not in STEPPING}
    fields["policy"] = {k: v for k, v in fields["policy"].items() if k not in RETRYING}
    if isinstance(fields.get("algo"), dict):
        fields["algo"] = _without_unused(fields["algo"])
    return fields


LATER_ALGO_FIELDS = ("select_checkpoints", "val_states")
"""Algo fields added after stages were first saved (issue 18's checkpoint selection): left
out of the identities while 0 (off), so runs that do not select keep their hashes."""


def _without_unused(algo: dict) -> dict:
    """``algo`` without the :data:`LATER_ALGO_FIELDS` that are 0."""
    return {k: v for k, v in algo.items() if not (k in LATER_ALGO_FIELDS and v == 0)}


def config_hash(cfg: Config) -> str:
    """12 hex digits of :func:`identity_fields` of the config (JSON, sorted keys)."""
    return _digest(identity_fields(asdict(cfg)))


def _digest(fields: dict) -> str:
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def render_provenance(cfg: Config, cameras: bool) -> dict:
    """The row field ``render`` (the renderer flags) when the run renders cameras, else ``{}``.

    State-only runs add nothing, so their rows stay as they were.
    """
    return {"render": cfg.task.render.flags()} if cameras else {}


def save_config(cfg: Config, path: Path) -> None:
    """The resolved config as JSON (``config.json`` in the run dir; the report reads its bounds)."""
    record = {**asdict(cfg), "algo_class": type(cfg.algo).__name__}
    write_atomic(path, json.dumps(record, indent=1, sort_keys=True))


# --------------------------------------------------------------------------- comparing fields

_UNSET = object()


def flatten(tree: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists and empty dicts are values)."""
    out: dict = {}
    for k, v in tree.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_fields(old: dict, new: dict) -> list[str]:
    """``"<dotted path> <old> -> <new>"`` for every field that differs (nested dicts)."""
    a, b = flatten(old), flatten(new)

    def show(v) -> str:
        return "(unset)" if v is _UNSET else json.dumps(v)

    return [
        f"{k} {show(a.get(k, _UNSET))} -> {show(b.get(k, _UNSET))}"
        for k in sorted(a.keys() | b.keys())
        if a.get(k, _UNSET) != b.get(k, _UNSET)
    ]


def _listed(changes: list[str]) -> str:
    more = len(changes) - _SHOWN
    return "; ".join(changes[:_SHOWN]) + (f" (+{more} more)" if more > 0 else "")


# ------------------------------------------------------------------------------- run identity


def identity_record(cfg: Config) -> dict:
    """What ``identity.json`` holds for a run of ``cfg`` (before any ``forced`` entry)."""
    return {
        "config_hash": config_hash(cfg),
        "code_family": code_family(),
        "code_version": code_version(),
        "fields": _plain(identity_fields(asdict(cfg))),
        "forced": [],
    }


def _holds_a_run(run_dir: Path) -> bool:
    names = ("rows.jsonl", "demos.hdf5", "checkpoints", "tasks")
    return any((run_dir / n).exists() for n in names)


def stored_identity(run_dir: Path, cfg: Config) -> dict | None:
    """The identity a run directory belongs to (None: it holds no run yet).

    A directory a run wrote before identities were recorded is read off its ``config.json``
    (the last run's config) and its rows' code version; with neither, off its rows' config
    hashes (a single hash equal to this config's is this config).
    """
    path = run_dir / IDENTITY_FILE
    if path.exists():
        return json.loads(path.read_text())
    if not _holds_a_run(run_dir):
        return None
    rows = read_rows(run_dir / "rows.jsonl")
    versions = {str(r.get("code_version", "")).split("+")[0] for r in rows} - {""}
    family = versions.pop() if len(versions) == 1 else code_family()
    config = run_dir / "config.json"
    if config.exists():
        fields = identity_fields(json.loads(config.read_text()))
        return {"config_hash": _digest(fields), "code_family": family, "fields": fields}
    hashes = sorted({r["config_hash"] for r in rows if "config_hash" in r})
    mine = identity_record(cfg)
    if hashes in ([], [mine["config_hash"]]):
        return {**mine, "code_family": family}
    return {"config_hash": hashes[-1], "code_family": family, "fields": None, "hashes": hashes}


def identity_changes(stored: dict, cfg: Config) -> list[str]:
    """What differs between a directory's identity and a run of ``cfg`` (empty: the same run)."""
    changes = []
    if stored["code_family"] != code_family():
        changes.append(f"code version {stored['code_family']} -> {code_family()}")
    if stored.get("fields") is None:  # only the rows' hashes are known
        mine = config_hash(cfg)
        if stored["hashes"] != [mine]:
            changes.append(f"config_hash {', '.join(stored['hashes'])} -> {mine}")
        return changes
    return changes + changed_fields(stored["fields"], _plain(identity_fields(asdict(cfg))))


def new_identity_dir(run_dir: Path, cfg: Config) -> Path:
    """Where ``resume=new`` runs ``cfg`` beside ``run_dir``'s own run."""
    return Path(run_dir) / IDENTITIES / f"{config_hash(cfg)}_v{code_family()}"


def resolve_run_dir(cfg: Config, run_dir: Path) -> Path:
    """The directory a run of ``cfg`` writes into: ``run_dir``, or its ``resume=new`` subdir.

    Reads only; :func:`claim_run_dir` records the identity once the run starts.

    Raises:
        InputError: one line naming the changed fields, when ``run_dir`` holds a run of
            another config or code family and ``resume`` is ``check`` (the default).
    """
    run_dir = Path(run_dir)
    stored = stored_identity(run_dir, cfg)
    changes = [] if stored is None else identity_changes(stored, cfg)
    if not changes or cfg.resume == "force":
        return run_dir
    new = new_identity_dir(run_dir, cfg)
    if cfg.resume == "new":
        inner = stored_identity(new, cfg)
        if inner is not None and identity_changes(inner, cfg):
            raise InputError(f"{new}: holds another run: {_listed(identity_changes(inner, cfg))}")
        return new
    where = f"resume its run in {new}" if new.exists() else f"run this config in {new}"
    raise InputError(
        f"{run_dir} holds a run of another config: {_listed(changes)}; pass resume=new to "
        f"{where}, or resume=force to reuse this directory anyway (unsafe: the configs' rows mix)"
    )


def claim_run_dir(cfg: Config, run_dir: Path) -> tuple[dict, list[str]]:
    """Record ``run_dir``'s identity (first run) or this forced run.

    Returns:
        (the identity, the fields this run changes: empty unless ``resume=force``). The
        identity's ``config_hash`` is what this run's rows carry: this config's, or under
        ``resume=force`` the directory's.

    Raises:
        InputError: ``run_dir`` holds a run of another config and ``resume`` is not ``force``
            (:func:`resolve_run_dir` sends such a run elsewhere or stops it first).
    """
    run_dir = Path(run_dir)
    stored = stored_identity(run_dir, cfg)
    mine = identity_record(cfg)
    stored = mine if stored is None else {**mine, **stored}
    changes = identity_changes(stored, cfg)
    if changes and cfg.resume != "force":  # resolve_run_dir sends such a run elsewhere
        raise InputError(f"{run_dir} holds a run of another config: {_listed(changes)}")
    if changes:
        stored["forced"] = [*stored["forced"]]
        stored["forced"].append(
            {
                "config_hash": mine["config_hash"],
                "code_version": mine["code_version"],
                "changed": changes,
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            }
        )
    path = run_dir / IDENTITY_FILE
    if changes or not path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(stored, indent=1, sort_keys=True))
    return stored, changes


# -------------------------------------------------------------------------- artefact records


def record_path(artefact: Path) -> Path:
    """The provenance sidecar of an artefact (``demos.hdf5.provenance.json``)."""
    return artefact.with_name(artefact.name + ".provenance.json")


def artefact_problem(artefact: Path, fields: dict, present: bool | None = None) -> str | None:
    """Why the artefact on disk may not be reused by a run needing ``fields`` (None: it may).

    None too when the artefact is absent (it will be made). The answer is one line naming the
    artefact and the changed fields (dotted paths, ``old -> new``).

    Args:
        artefact: the file or directory.
        fields: what this run needs it to depend on (``demo_fields``, ``base_fields``,
            ``stage_fields``).
        present: whether the run would reuse what is there (None: whether ``artefact``
            exists; a stage fine-tuned elsewhere is reused through its budget file).
    """
    if not (artefact.exists() if present is None else present):
        return None
    path = record_path(artefact)
    if not path.exists():
        return (
            f"{artefact}: no provenance record (made before records were kept, or elsewhere); "
            "delete it to rebuild it, or pass resume=force to reuse it"
        )
    record = json.loads(path.read_text())
    changes = []
    if record.get("code_family") != code_family():
        changes.append(f"code version {record.get('code_family')} -> {code_family()}")
    changes += changed_fields(record.get("fields", {}), fields)
    if not changes:
        return None
    return (
        f"{artefact}: made by another config: {_listed(changes)}; delete it to rebuild it, pass "
        "resume=new to run this config in a directory of its own, or resume=force to reuse it"
    )


def write_artefact_record(artefact: Path, fields: dict) -> None:
    """Record what the artefact about to be made at ``artefact`` depends on (before making it).

    Written first, so a run killed before the artefact exists leaves a record of an artefact
    that will be remade, never an artefact without a record.
    """
    record = {"code_family": code_family(), "code_version": code_version(), "fields": fields}
    path = record_path(artefact)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(record, indent=1, sort_keys=True))


def demo_fields(cfg: Config, task: str, horizon: int) -> dict:
    """What a task's scripted ``demos.hdf5`` depends on: task, horizon and the demo settings.

    Args:
        cfg: the run's config (``demos``).
        task: the task (a suite's member task).
        horizon: the episode length the demos were generated with (0: the task's default).
    """
    d = cfg.demos
    demos = {"n_train": d.n_train, "n_audit": d.n_audit, "seed": d.seed, "variation": d.variation}
    return _plain({"task": {"name": task, "horizon": horizon}, "demos": demos})


_REMOTE_ONLY = ("url", "instruction", "binarize_gripper", "send_obs", "checkpoint")
"""Policy fields a policy trained here does not read (remote clients', a checkpoint's)."""


def base_fields(cfg: Config, task: str, view: dict) -> dict:
    """What a task's BC base checkpoint (``checkpoints/0_base``) depends on.

    Its demos (:func:`demo_fields`), the policy's training settings, the run's seed and what
    the policy sees (``view``: ``asdict`` of the task's ``taskrun.View``; render flags when it
    has cameras).
    """
    policy = {k: v for k, v in asdict(cfg.policy).items() if k not in _REMOTE_ONLY}
    fields = {**demo_fields(cfg, task, view["horizon"]), "policy": policy, "seed": cfg.seed}
    fields["view"] = dict(view)
    if view["cameras"]:
        fields["task"]["render"] = cfg.task.render.flags()
    return _plain(fields)


def stage_fields(cfg: Config, stage: str, parent: str, algo, train_seed: int) -> dict:
    """What a stage's checkpoint (or exported data) depends on.

    The arm's own algo config (``algo``: shared fields plus the arm's overrides, which the run
    identity leaves out with the list of arms), its parent stage and training seed, and the
    run's identity (``config_hash``: demos, base, audit) upstream of it.
    """
    return _plain(
        {
            "stage": stage,
            "parent": parent,
            "train_seed": train_seed,
            "algo": {**_without_unused(asdict(algo)), "class": type(algo).__name__},
            "config_hash": config_hash(cfg),
        }
    )


def _plain(tree: dict) -> dict:
    """``tree`` as its JSON reads back (tuples as lists), so records compare equal."""
    return json.loads(json.dumps(tree))


# ------------------------------------------------------------------------------ a run's claim


def stage_name(i: int, arm: str, train_seed: int = 0) -> str:
    """Round ``i`` of ``arm``'s chain of training seed ``train_seed``: ``<i>_<arm>[_s<k>]``.

    The name its rows carry as ``stage`` and its checkpoint is saved under.
    """
    return f"{i}_{arm}" if train_seed == 0 else f"{i}_{arm}_s{train_seed}"


def run_artefacts(
    cfg: Config, tasks: list[tuple[str, Path, dict]], chains: dict, trains_base: bool
) -> list[tuple[Path, dict, bool]]:
    """(path, the fields it depends on, whether it is there) of every artefact a run makes.

    Per task: the scripted demo file, the BC base checkpoint (``trains_base``) and every
    chain's stage checkpoints (a stage fine-tuned elsewhere is there when its budget file is).

    Args:
        cfg: the run's config.
        tasks: (task, its run dir, ``asdict`` of its ``taskrun.View``) per task.
        chains: arm name -> its algo config (``plugins.arm_algos``).
        trains_base: whether the base policy is trained here (a LeRobot type, no checkpoint).
    """
    out = []
    for task, task_dir, view in tasks:
        if not cfg.demos.path:
            demos = task_dir / "demos.hdf5"
            out.append((demos, demo_fields(cfg, task, view["horizon"]), demos.exists()))
        ckpts = task_dir / "checkpoints"
        if trains_base:
            out.append(
                (ckpts / "0_base", base_fields(cfg, task, view), (ckpts / "0_base").exists())
            )
        for s in range(cfg.train_seeds):
            for arm, algo in chains.items():
                parent = "0_base"
                for i in range(1, cfg.stages + 1):
                    name = stage_name(i, arm, s)
                    ckpt = ckpts / name
                    budget = ckpt.with_suffix(".budget.json")
                    there = ckpt.exists() or (algo.finetune == "external" and budget.exists())
                    out.append((ckpt, stage_fields(cfg, name, parent, algo, s), there))
                    parent = name
    return out


def claim_run(
    cfg: Config, run_dir: Path, tasks: list[tuple[str, Path, dict]], chains: dict, trains_base: bool
) -> tuple[str, list[str]]:
    """Check what a run would reuse, record its identity and its artefacts' records.

    Every artefact found where the run makes one (:func:`run_artefacts`) must carry a matching
    record; then ``identity.json`` is written (:func:`claim_run_dir`) and the records of the
    artefacts still to be made. Nothing is written when the run is refused.

    Returns:
        (the ``config_hash`` the run's rows carry, warnings for the user: what
        ``resume=force`` reuses).

    Raises:
        InputError: the first artefact whose record does not match, unless ``resume=force``.
    """
    artefacts = run_artefacts(cfg, tasks, chains, trains_base)
    problems = [p for p in (artefact_problem(*a) for a in artefacts) if p]
    more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
    if problems and cfg.resume != "force":
        raise InputError(problems[0] + more)
    identity, changes = claim_run_dir(cfg, run_dir)
    notes = []
    if changes:
        notes.append(
            f"resume=force: reusing {run_dir}, a run of another config: {_listed(changes)}"
        )
    if problems:
        notes.append(f"resume=force: reusing {problems[0]}{more}")
    for path, fields, present in artefacts:
        if not present:
            write_artefact_record(path, fields)
    return identity["config_hash"], notes
