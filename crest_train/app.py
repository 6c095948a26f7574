"""The harden-then-reaudit stage loop, over one task or a task suite.

demos -> BC base policy -> CREST audit -> for each stage: algo.train from CREST resets (train
split) -> save checkpoint -> re-audit on the same matched audit set -> report. With a suite
(``task=suite_default``) every task gets its own demos, policy and stages (state-only policies
differ in observation size per task), all rows go to one ``rows.jsonl`` and the report pools
over tasks with task-clustered statistics. Every step that writes something is resumable: a
rerun in the same run directory reuses the demo files, the checkpoints and the rows written.

Layout: a single-task run keeps its files at the run dir's top (``demos.hdf5``,
``checkpoints/<stage>``); a suite run puts them under ``tasks/<task>/``.
"""

from __future__ import annotations

import functools
import gc
import hashlib
import json
import shutil
import subprocess
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from crest_train.config import Config
from crest_train.errors import InputError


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


def config_hash(cfg: Config) -> str:
    """12 hex digits of the resolved config (JSON, sorted keys).

    Fields that cannot change a row (progress bars, wandb logging, where and how rollouts
    step (executor, ``task.fast_step``: bitwise the stock result), and
    the list of arms: it decides which chains run, each chain's rows depend on ``algo``'s
    shared fields and the arm's name, which rows carry as their stage) are left out, so
    adding an arm to a finished comparison keeps the identity of the rows already written.
    """
    fields = {k: v for k, v in asdict(cfg).items() if k not in ("progress", "wandb", "arms")}
    fields["task"] = {k: v for k, v in fields["task"].items() if k != "fast_step"}
    fields["audit"] = {
        k: v
        for k, v in fields["audit"].items()
        if k not in ("executor", "n_workers", "ray_address")
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def make_task_env(task: str, horizon: int, fast_step: bool = True):
    """A fresh env of the task (module-level so it pickles for worker processes)."""
    from crest_train.envs import make_env

    env = make_env(task, **({} if fast_step else {"fast_step": False}))
    if horizon:
        env.horizon = horizon
    return env


def _generate_into(cfg: Config, task: str, make_env, path: Path, progress: bool) -> None:
    """Scripted demos of ``task`` into ``path``: copied from the demo cache, or generated."""
    from crest_train.datasets.cache import cached_demos
    from crest_train.datasets.generate import generate_demos
    from crest_train.datasets.robomimic_hdf5 import write_demos
    from crest_train.envs.experts import make_expert

    d = cfg.demos
    n = d.n_train + d.n_audit
    varied = None
    if d.variation:
        from crest_train.envs.experts.variation import make_varied_expert

        def varied(s: int):
            return make_varied_expert(task, s)

    if (
        d.cache and not d.variation and not cfg.task.horizon
    ):  # the cache holds default-horizon demos
        tmp = path.with_suffix(".hdf5.partial")
        shutil.copyfile(cached_demos(task, n, d.seed, progress=progress), tmp)
        tmp.replace(path)  # atomic: a killed copy never leaves a half demo file
        return
    demos = generate_demos(
        make_env, make_expert(task), n, d.seed, progress=progress, expert_for_seed=varied
    )
    env = make_env()
    write_demos(path, env.env_args(), demos)
    env.close()


def prepare_demos(cfg: Config, task: str, make_env, task_dir: Path, progress: bool):
    """The task's demos (a user file, or scripted ones in ``task_dir``), split train / audit.

    Raises:
        InputError: the file is missing, unreadable or neither robomimic nor LIBERO format,
            records another task or an unsupported env, holds fewer demos than
            ``n_train + n_audit``, an empty demo or actions of the wrong dimension.
    """
    d = cfg.demos
    n = d.n_train + d.n_audit
    if d.path:
        path = Path(d.path)
    else:
        path = task_dir / "demos.hdf5"
        if not path.exists():
            _generate_into(cfg, task, make_env, path, progress)
    env = make_env()
    try:
        demos = read_checked_demos(path, task, env.action_dim, env)
    finally:
        env.close()
    if len(demos) < n or (not d.path and len(demos) != n):
        raise InputError(
            f"{path}: has {len(demos)} demos, config asks for demos.n_train + demos.n_audit = {n}"
        )
    return demos[: d.n_train], demos[d.n_train : n]


def read_checked_demos(path: Path, task: str, action_dim: int, env=None) -> list:
    """All demos of a demo file, checked against the task; one-line errors naming it.

    A robomimic file (ours) is read as it is; a LIBERO-format file (LIBERO's datasets,
    ``export_libero``'s) is replayed in ``env``, an env of the task, to get our observations
    (``datasets.libero_hdf5``).
    """
    from crest_train.datasets.libero_hdf5 import is_libero_file, libero_file_task
    from crest_train.datasets.robomimic_hdf5 import read_demos, read_env_args
    from crest_train.envs.tasks import task_for_env_args

    def fail(exc: Exception) -> InputError:
        msg = str(exc).splitlines()[0].strip("'\"")
        return InputError(msg if str(path) in msg else f"{path}: {msg}")

    try:
        libero = is_libero_file(path)
        file_task = libero_file_task(path) if libero else task_for_env_args(read_env_args(path))
        demos = [] if libero else read_demos(path)
    except (OSError, KeyError, ValueError) as exc:
        raise fail(exc) from None
    if file_task != task:
        raise InputError(f"{path}: demos of task '{file_task}', but task.name is '{task}'")
    if libero:
        from crest_train.datasets.libero_hdf5 import read_libero_demos

        try:
            demos = read_libero_demos(path, env)
        except (OSError, KeyError, ValueError) as exc:
            raise fail(exc) from None
    for demo in demos:
        if demo.length == 0:
            raise InputError(f"{path}: data/{demo.name} is empty (no actions)")
        if demo.actions.ndim != 2 or demo.actions.shape[1] != action_dim:
            raise InputError(
                f"{path}: data/{demo.name}/actions has shape {demo.actions.shape}, the task's "
                f"actions are ({action_dim},)"
            )
    return demos


def verified_set(env, demos, phases, zero_steps, progress: bool = True, construction="replay"):
    """Candidates (by ``construction``), their verdicts, and the verified ones (in order)."""
    from crest_train.states.candidates import verify
    from crest_train.states.injection import build_candidates_by

    cands = build_candidates_by(env, demos, phases, construction, progress)
    verdicts = verify(env, cands, demos, zero_steps, progress)
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    return cands, verdicts, kept


def official_starts(env, n: int, seed0: int):
    """The task's own seeded starts (held-out seeds, disjoint from demo seeds).

    LIBERO: seeds ``official_seed(0..49)`` are the official initial states (``audit.official_seed``
    = ``OFFICIAL_SEED0``, the default), any other seed a sampled start.

    Raises:
        InputError: the seeds run past a LIBERO task's official initial states.
    """
    index = getattr(env, "official_index", None)
    if index is not None and n and index(seed0) is not None and index(seed0 + n - 1) is None:
        raise InputError(
            f"audit.official_starts={n} from audit.official_seed={seed0}: {env.task} has "
            f"{env.n_init_states} official initial states"
        )
    out = []
    for i in range(n):
        env.reset(seed=seed0 + i)
        out.append((seed0 + i, env.snapshot()))
    return out


def train_base(cfg: Config, train_demos, ckpt: Path, progress: bool):
    """BC on the train demos, or reload the saved checkpoint when resuming."""
    from crest_train.datasets.generate import bc_arrays
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import load_policy, make_policy
    from crest_train.policies.bc import train_bc

    if ckpt.exists():
        return load_policy(str(ckpt))
    t0 = time.time()
    data = bc_arrays(train_demos, (STATE_KEY, ENV_STATE_KEY))
    policy = make_policy(cfg.policy.type, data=data, seed=cfg.seed, **cfg.policy.overrides)
    train_bc(
        policy,
        data,
        steps=cfg.policy.bc_steps,
        batch_size=cfg.policy.batch_size,
        seed=cfg.seed,
        lr=cfg.policy.lr,
        progress=progress,
    )
    policy.save(ckpt)
    record = {
        "train_time_s": time.time() - t0,
        "bc_steps": cfg.policy.bc_steps,
        "batch_size": cfg.policy.batch_size,
        "frames": int(data["action"].shape[0]),
        "demos": len(train_demos),
    }
    ckpt.with_suffix(".train.json").write_text(json.dumps(record))
    return policy


def _fragility_weighted(algo) -> bool:
    return bool(getattr(algo, "fragility_weighted", False))


def _sum_budgets(budgets: list[dict]) -> dict:
    """Key-wise sum of per-task budget dicts (numbers only)."""
    out: dict = {}
    for b in budgets:
        for k, v in b.items():
            out[k] = out.get(k, 0) + v
    return out


@dataclass
class TaskRun:
    """One task's part of a run: its files, demos, envs, matched audit plan and reset set.

    The in-process envs (``envs``, ``n_envs`` of them; ``env0`` builds only the first) and the
    executor's pool are built on first use; ``release`` frees them between a suite's tasks (a
    LIBERO env holds ~0.3 GB: eight per task for ten tasks do not fit in 24 GB) and they are
    rebuilt on the next use (restores are exact, so rows do not depend on it).
    """

    task: str
    dir: Path
    make_env: object
    n_envs: int = 1
    train_demos: list = field(default_factory=list)
    audit_demos: list = field(default_factory=list)
    plan: object = None
    starts: list = field(default_factory=list)
    resets: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    entries: list = field(default_factory=list)
    reached: object = None
    pool: object = None
    """The audit's env pool (``audit.executor`` other than serial), built on first use."""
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

    def rollout_envs(self, a) -> object:
        """Where audit rollouts step: the in-process envs, or the executor's pool."""
        if a.executor == "serial":
            return self.envs
        if self.pool is None:
            from crest_train.audit.executor import make_env_pool

            kw = {"init_kwargs": {"address": a.ray_address}} if a.ray_address else {}
            self.pool = make_env_pool(a.executor, self.make_env, a.n_envs, a.n_workers, **kw)
        return self.pool

    def release(self) -> None:
        """Close the envs and the pool; the next use builds them again."""
        for env in self._envs:
            env.close()
        self._envs.clear()
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    def close(self) -> None:
        """Close the envs and the pool."""
        self.release()


class Runner:
    """Holds the run's parts; each method is one step of the loop."""

    def __init__(self, cfg: Config, run_dir: Path, command: str = ""):
        self.cfg, self.run_dir, self.command = cfg, Path(run_dir), command
        self.progress = cfg.progress
        self.info: dict = {"command": command, "stages": [], "stage_times_s": {}, "budgets": {}}
        self.common = {"code_version": code_version(), "config_hash": config_hash(cfg)}
        names = cfg.task.tasks
        self.tasks = {
            t: TaskRun(
                t,
                self.run_dir if len(names) == 1 else self.run_dir / "tasks" / t,
                functools.partial(make_task_env, t, cfg.task.horizon, cfg.task.fast_step),
            )
            for t in names
        }

    def setup(self) -> None:
        """Per task: demos, envs, the verified sets and official starts; then one matched plan."""
        from crest_train.audit.rows import RowWriter
        from crest_train.states.candidates import subset_hash

        for tr in self.tasks.values():
            tr.dir.mkdir(parents=True, exist_ok=True)
            self._setup_task(tr)
        ids = [c.state_id for tr in self.tasks.values() for c in tr.plan.states]
        matched = subset_hash(ids)
        for tr in self.tasks.values():
            tr.plan = replace(tr.plan, subset_hash=matched)
        self.writer = RowWriter(self.run_dir / "rows.jsonl")
        a = self.cfg.audit
        per_task = {t: tr.counts for t, tr in self.tasks.items()}
        self.info.update(
            {k: sum(c[k] for c in per_task.values()) for k in next(iter(per_task.values()))}
        )
        self.info.update(
            tasks=list(self.tasks),
            per_task=per_task,
            subset_hash=matched,
            construction=a.construction,
            audit={"auc_upper": a.auc_upper, "clean_tol": a.clean_tol},
        )
        entries = [e for tr in self.tasks.values() for e in tr.entries]
        (self.run_dir / "verified.json").write_text(json.dumps(entries, indent=1))

    def _setup_task(self, tr: TaskRun) -> None:
        from crest_train.audit.auditor import AuditPlan

        a, pb = self.cfg.audit, self.progress
        tr.train_demos, tr.audit_demos = prepare_demos(self.cfg, tr.task, tr.make_env, tr.dir, pb)
        tr.n_envs = a.n_envs
        env0 = tr.env0
        cands, verdicts, kept = verified_set(
            env0, tr.audit_demos, a.phases, a.zero_steps, pb, a.construction
        )
        if self.cfg.stages:  # the train split's verified states are the stages' reset source
            _, _, tr.resets = verified_set(env0, tr.train_demos, a.phases, a.zero_steps, pb)
        if not kept:
            raise RuntimeError(f"{tr.task}: no audit candidate passed the validity filter")
        if self.cfg.stages and not tr.resets:
            raise RuntimeError(f"{tr.task}: no train candidate passed the validity filter")
        tr.plan = AuditPlan(
            kept,
            a.family,
            a.sigmas,
            a.n_seeds,
            a.buffer_steps,
            a.seed,
            "",
            horizon_mode=a.horizon_mode,
            task_horizon=env0.horizon,
        )
        tr.starts = official_starts(env0, a.official_starts, a.official_seed)
        tr.counts = {
            "candidates": len(cands),
            "valid": sum(v.valid for v in verdicts),
            "zero_terminal": sum(v.zero_terminal for v in verdicts),
            "verified": len(kept),
            "train_verified": len(tr.resets),
        }
        arm = np.asarray(env0.arm_qpos_indices)
        tr.entries = [
            {
                **asdict(v),
                "task": c.task,
                "phase": c.phase,
                "k": c.k,
                "arm_qpos": c.state.flat[1 + arm].tolist(),
            }
            for c, v in zip(cands, verdicts, strict=True)
        ]
        self._done_with(tr)

    def _done_with(self, tr: TaskRun) -> None:
        """Free a suite task's envs until its next phase (one task's envs alive at a time).

        Not for ``policy=expert``: that policy acts through the envs it was built with.
        """
        if len(self.tasks) > 1 and self.cfg.policy.type != "expert":
            tr.release()

    def audit(self, stage: str, policies: dict) -> None:
        """Official starts and the CREST grid of every task for one stage's policies, as rows.

        The base stage also runs the full-horizon control (``audit.full_horizon``).
        """
        from crest_train.audit.auditor import (
            audit_jobs,
            full_horizon_jobs,
            official_start_jobs,
            run_and_record,
        )

        a = self.cfg.audit
        base = not self.info["stages"]
        for t, tr in self.tasks.items():
            env0, pid = tr.env0, policies[t].policy_id
            jobs = official_start_jobs(
                tr.starts, env0.task, env0.horizon, stage, pid, a.start_sigmas, a.seed
            )
            jobs += audit_jobs(tr.plan, stage, pid)
            if tr.reached is not None:
                jobs += audit_jobs(tr.reached, stage, pid)
            if base and a.full_horizon:
                jobs += full_horizon_jobs(tr.plan, stage, pid, a.auc_upper)
            desc = f"audit {stage}" + (f" {t}" if len(self.tasks) > 1 else "")
            run_and_record(
                tr.rollout_envs(a), policies[t], jobs, self.writer, self.common, desc, self.progress
            )
            self._done_with(tr)
        self.info["stages"].append(stage)

    def stage(self, i: int, policies: dict, arm: str, algo, parent: str) -> tuple[str, dict]:
        """Train round i of ``arm`` for every task from ``parent``'s policies (or reload them)."""
        name = f"{i}_{arm}"
        self.info.setdefault("parents", {})[name] = parent
        self.info.setdefault("arms", {})[name] = arm
        out, budgets = {}, {}
        for t, tr in self.tasks.items():
            out[t], budgets[t] = self._stage_task(tr, i, arm, algo, policies[t], parent)
            self._done_with(tr)
        if all(b is not None for b in budgets.values()):
            self.info["budgets"][name] = {
                "budget": _sum_budgets([b["budget"] for b in budgets.values()]),
                "per_task": budgets,
            }
        return name, out

    def _stage_task(self, tr: TaskRun, i: int, arm: str, algo, policy, parent: str):
        from crest_train.algos import make_algo
        from crest_train.algos.base import StageContext
        from crest_train.datasets.generate import bc_arrays
        from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
        from crest_train.policies import load_policy

        ckpt = tr.dir / "checkpoints" / f"{i}_{arm}"
        budget_path = ckpt.with_suffix(".budget.json")
        if ckpt.exists():
            policy = load_policy(str(ckpt))
        else:
            ctx = StageContext(
                policy=policy,
                resets=self.reset_states(tr, algo.resets),
                make_env=tr.make_env,
                expert=self.labeller(tr, algo),
                demo_data=bc_arrays(tr.train_demos, (STATE_KEY, ENV_STATE_KEY)),
                seed=self.cfg.seed + 1000 * i,
                progress=self.progress,
                round=i,
                previous=self._previous_data(tr, i, arm),
            )
            if _fragility_weighted(algo):
                ctx.fragility = self._fragility(tr, parent)
            result = make_algo(algo.name, algo).train(ctx)
            policy = result.policy
            policy.save(ckpt)
            if result.data:
                np.savez(ckpt.with_suffix(".data.npz"), **result.data)
            budget_path.write_text(json.dumps({"budget": result.budget, "info": result.info}))
        budget = json.loads(budget_path.read_text()) if budget_path.exists() else None
        return policy, budget

    def _previous_data(self, tr: TaskRun, i: int, arm: str) -> dict | None:
        """The data collected by rounds 1..i-1 of ``arm`` (``<stage>.data.npz``), or None."""
        from crest_train.datasets.generate import concat_bc

        files = [tr.dir / "checkpoints" / f"{j}_{arm}.data.npz" for j in range(1, i)]
        parts = [dict(np.load(f)) for f in files if f.exists()]
        return concat_bc(*parts) if parts else None

    @staticmethod
    def labeller(tr: TaskRun, algo):
        """The stage's expert: the task's scripted one, or the demo-tracking labeller."""
        from crest_train.envs.experts import make_expert
        from crest_train.states.corrective import CorrectiveLabeller

        if algo.expert == "corrective":
            return CorrectiveLabeller(tr.train_demos)
        return make_expert(tr.task)

    def _fragility(self, tr: TaskRun, parent: str) -> dict[str, float]:
        """``task/phase`` -> failure rate at sigma > 0 in ``parent``'s audit of this task."""
        from crest_train.audit.rows import read_rows
        from crest_train.states.reset_source import fragility_from_rows

        rows = [r for r in read_rows(self.writer.path) if r.get("task", tr.task) == tr.task]
        return fragility_from_rows(rows, parent)

    def reset_states(self, tr: TaskRun, resets: str = "crest"):
        """A task's reset source: verified train states, or the train demos' initial states."""
        from crest_train.states.candidates import Candidate

        if resets == "crest":
            return tr.resets
        return [
            Candidate(
                f"{d.init_snapshot.task}/{d.name}/start",
                d.init_snapshot.task,
                d.name,
                0.0,
                0,
                d.length,
                d.init_snapshot,
            )
            for d in tr.train_demos
        ]

    def base_policy(self, tr: TaskRun):
        """A task's stage-0 policy: a checkpoint, BC on its train demos, or a control/remote one."""
        from crest_train.policies import load_policy, make_policy

        p = self.cfg.policy
        if p.checkpoint:
            return load_policy(p.checkpoint_for(tr.task))
        if p.trainable:
            ckpt = tr.dir / "checkpoints" / "0_base"
            policy = train_base(self.cfg, tr.train_demos, ckpt, self.progress)
            record = ckpt.with_suffix(".train.json")
            if record.exists():
                self.info.setdefault("base_training", {})[tr.task] = json.loads(record.read_text())
            return policy
        if p.type == "expert":
            return make_policy("expert", envs=tr.envs)
        if p.type in ("remote", "openvla_oft_remote"):
            oft = {"binarize_gripper": p.binarize_gripper, "send_obs": p.send_obs}
            return make_policy(
                p.type,
                url=p.url,
                instruction=p.instruction,
                n_envs=tr.n_envs,
                **(oft if p.type == "openvla_oft_remote" else {}),
            )
        return make_policy(p.type)

    def policy_reached(self, tr: TaskRun, policy) -> None:
        """Harvest and verify the base policy's own held-out states; plan their audit."""
        from crest_train.audit.policy_states import harvest, verify_reached
        from crest_train.envs.experts import make_expert
        from crest_train.policies.scripted import ScriptedPolicy

        a = self.cfg.audit
        cands = harvest(tr.envs, policy, tr.starts, a.phases, tr.envs[0].horizon)
        verifier = ScriptedPolicy(lambda: make_expert(tr.task), tr.envs, "scripted_expert")
        verdicts = verify_reached(tr.envs, verifier, cands, a.buffer_steps, a.zero_steps)
        kept = [c for c, v in zip(cands, verdicts, strict=True) if v["verified"]]
        tr.reached = replace(tr.plan, states=kept, split="policy_reached", kind="policy_reached")
        counts = {
            "candidates": len(cands),
            "valid": sum(v["valid"] for v in verdicts),
            "zero_terminal": sum(v["zero_terminal"] for v in verdicts),
            "verified": len(kept),
            "verifier": verifier.policy_id,
        }
        self.info.setdefault("policy_reached", {})[tr.task] = counts
        (tr.dir / "policy_reached.json").write_text(json.dumps(verdicts, indent=1))
        self._done_with(tr)

    def oracle(self) -> None:
        """The configured oracles on every task's audit set (policy-independent, once)."""
        from crest_train.audit.auditor import run_oracle

        for tr in self.tasks.values():
            demos = {d.name: d for d in tr.audit_demos}
            for kind in self.cfg.audit.oracles:
                run_oracle(tr.env0, tr.plan, demos, self.writer, self.common, kind, self.progress)
            self._done_with(tr)

    def run(self) -> dict:
        """The whole loop; returns the metrics written to metrics.json."""
        from crest_train.audit.report import build_report

        t0 = time.time()
        try:
            self.setup()
            # robosuite's MjSim.free runs gc.collect() on every model recompile (a restore of
            # another demo's model): freezing the long-lived setup objects makes that ~3x cheaper
            gc.freeze()
            self.oracle()
            policies = {t: self.base_policy(tr) for t, tr in self.tasks.items()}
            if self.cfg.audit.policy_reached:
                for t, tr in self.tasks.items():
                    self.policy_reached(tr, policies[t])
            self._timed("0_base", lambda: self.audit("0_base", policies), t0)
            self.run_arms(policies)
        finally:
            for tr in self.tasks.values():
                tr.close()
        self.info["wall_time_s"] = time.time() - t0
        (self.run_dir / "run_info.json").write_text(json.dumps(self.info, indent=2))
        return build_report(self.run_dir)

    def run_arms(self, base: dict) -> None:
        """Every arm's chain of ``stages`` rounds from the base policies, each round audited.

        With several arms each chain starts from a fresh load of the base checkpoints (stages
        fine-tune in place), so every arm branches from the same weights.
        """
        from crest_train.config import arm_algos

        arms = arm_algos(self.cfg)
        for n, (arm, algo) in enumerate(arms.items()):
            policies = base if n == 0 else {t: self.base_policy(tr) for t, tr in self.tasks.items()}
            parent = "0_base"
            for i in range(1, self.cfg.stages + 1):
                ts = time.time()
                name, policies = self.stage(i, policies, arm, algo, parent)
                self._timed(name, lambda n=name, p=policies: self.audit(n, p), ts)
                parent = name

    def _timed(self, name: str, fn, t0: float) -> None:
        fn()
        self.info["stage_times_s"][name] = time.time() - t0
