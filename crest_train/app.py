"""The harden-then-reaudit stage loop.

demos -> BC base policy -> CREST audit -> for each stage: algo.train from CREST resets (train
split) -> save checkpoint -> re-audit on the same matched audit set -> report. Every step that
writes something is resumable: a rerun in the same run directory reuses the demo file, the
checkpoints and the rows already written.
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from crest_train.config import Config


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

    Fields that cannot change a row (progress bars, wandb logging) are left out.
    """
    fields = {k: v for k, v in asdict(cfg).items() if k not in ("progress", "wandb")}
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def make_task_env(task: str, horizon: int):
    """A fresh env of the task (module-level so it pickles for worker processes)."""
    from crest_train.envs import make_env

    env = make_env(task)
    if horizon:
        env.horizon = horizon
    return env


def prepare_demos(cfg: Config, make_env, run_dir: Path, progress: bool):
    """Generate (or reuse) the run's demo file; split it into train and held-out audit demos."""
    from crest_train.datasets.generate import generate_demos
    from crest_train.datasets.robomimic_hdf5 import read_demos, write_demos
    from crest_train.envs.experts import make_expert

    path = run_dir / "demos.hdf5"
    n = cfg.demos.n_train + cfg.demos.n_audit
    if not path.exists():
        task = cfg.task.name
        varied = None
        if cfg.demos.variation:

            def varied(s: int):
                return make_expert(task, rng=np.random.default_rng(s))

        demos = generate_demos(
            make_env,
            make_expert(task),
            n,
            cfg.demos.seed,
            progress=progress,
            expert_for_seed=varied,
        )
        env = make_env()
        write_demos(path, env.env_args(), demos)
        env.close()
    demos = read_demos(path)
    if len(demos) != n:
        raise ValueError(f"{path}: has {len(demos)} demos, config asks for {n}; use a new run dir")
    return demos[: cfg.demos.n_train], demos[cfg.demos.n_train :]


def verified_set(env, demos, phases, zero_steps, progress: bool = True):
    """Candidates by prefix replay, their verdicts, and the verified ones (in candidate order)."""
    from crest_train.audit.candidates import build_candidates, verify

    cands = build_candidates(env, demos, phases, progress)
    verdicts = verify(env, cands, demos, zero_steps, progress)
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    return cands, verdicts, kept


def official_starts(env, n: int, seed0: int):
    """The task's own seeded starts (held-out seeds, disjoint from demo seeds)."""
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
    return policy


class Runner:
    """Holds the run's parts; each method is one step of the loop."""

    def __init__(self, cfg: Config, run_dir: Path, command: str = ""):
        self.cfg, self.run_dir, self.command = cfg, Path(run_dir), command
        self.progress = cfg.progress
        self.make_env = functools.partial(make_task_env, cfg.task.name, cfg.task.horizon)
        self.info: dict = {"command": command, "stages": [], "stage_times_s": {}, "budgets": {}}
        self.common = {"code_version": code_version(), "config_hash": config_hash(cfg)}

    def setup(self) -> None:
        """Demos, envs, the matched audit set, the train reset set, the official starts."""
        from crest_train.audit.auditor import AuditPlan
        from crest_train.audit.candidates import subset_hash
        from crest_train.audit.rows import RowWriter

        a = self.cfg.audit
        self.train_demos, self.audit_demos = prepare_demos(
            self.cfg, self.make_env, self.run_dir, self.progress
        )
        self.envs = [self.make_env() for _ in range(a.n_envs)]
        env0, pb = self.envs[0], self.progress
        cands, verdicts, kept = verified_set(env0, self.audit_demos, a.phases, a.zero_steps, pb)
        _, _, self.resets = verified_set(env0, self.train_demos, a.phases, a.zero_steps, pb)
        if not kept:
            raise RuntimeError("no audit candidate passed the expert-suffix validity filter")
        if not self.resets:
            raise RuntimeError("no train candidate passed the validity filter: no DART resets")
        ids = [c.state_id for c in kept]
        self.plan = AuditPlan(
            kept,
            a.family,
            a.sigmas,
            a.n_seeds,
            a.buffer_steps,
            a.seed,
            subset_hash(ids),
            horizon_mode=a.horizon_mode,
            task_horizon=env0.horizon,
        )
        self.starts = official_starts(self.envs[0], a.official_starts, a.official_seed)
        self.writer = RowWriter(self.run_dir / "rows.jsonl")
        self.info.update(
            candidates=len(cands),
            valid=sum(v.valid for v in verdicts),
            zero_terminal=sum(v.zero_terminal for v in verdicts),
            verified=len(kept),
            train_verified=len(self.resets),
            subset_hash=self.plan.subset_hash,
            audit={"auc_upper": a.auc_upper, "clean_tol": a.clean_tol},
        )
        arm = np.asarray(env0.arm_qpos_indices)
        entries = [
            {
                **asdict(v),
                "task": c.task,
                "phase": c.phase,
                "k": c.k,
                "arm_qpos": c.state.flat[1 + arm].tolist(),
            }
            for c, v in zip(cands, verdicts, strict=True)
        ]
        (self.run_dir / "verified.json").write_text(json.dumps(entries, indent=1))

    def audit(self, stage: str, policy) -> None:
        """Official starts and the CREST grid for one stage's policy, as rows."""
        from crest_train.audit.auditor import audit_jobs, official_start_jobs, run_and_record

        env0 = self.envs[0]
        jobs = official_start_jobs(self.starts, env0.task, env0.horizon, stage, policy.policy_id)
        jobs += audit_jobs(self.plan, stage, policy.policy_id)
        run_and_record(
            self.envs, policy, jobs, self.writer, self.common, f"audit {stage}", self.progress
        )
        self.info["stages"].append(stage)

    def stage(self, i: int, policy):
        """Train stage i with the configured algo (or reload its checkpoint)."""
        from crest_train.algos import make_algo
        from crest_train.algos.base import StageContext
        from crest_train.datasets.generate import bc_arrays
        from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
        from crest_train.envs.experts import make_expert
        from crest_train.policies import load_policy

        name = f"{i}_{self.cfg.algo.name}"
        ckpt = self.run_dir / "checkpoints" / name
        budget_path = ckpt.with_suffix(".budget.json")
        if ckpt.exists():
            policy = load_policy(str(ckpt))
        else:
            ctx = StageContext(
                policy=policy,
                resets=self.reset_states(),
                make_env=self.make_env,
                expert=make_expert(self.cfg.task.name),
                demo_data=bc_arrays(self.train_demos, (STATE_KEY, ENV_STATE_KEY)),
                seed=self.cfg.seed + 1000 * i,
                progress=self.progress,
            )
            result = make_algo(self.cfg.algo.name, self.cfg.algo).train(ctx)
            policy = result.policy
            policy.save(ckpt)
            budget_path.write_text(json.dumps({"budget": result.budget, "info": result.info}))
        if budget_path.exists():
            self.info["budgets"][name] = json.loads(budget_path.read_text())
        return name, policy

    def reset_states(self):
        """The stage's reset source: verified train states, or the train demos' initial states."""
        from crest_train.audit.candidates import Candidate

        if self.cfg.algo.resets == "crest":
            return self.resets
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
            for d in self.train_demos
        ]

    def base_policy(self):
        """The stage-0 policy: a checkpoint, BC on the train demos, or a control/remote one."""
        from crest_train.policies import load_policy, make_policy

        p = self.cfg.policy
        if p.checkpoint:
            return load_policy(p.checkpoint)
        if p.trainable:
            ckpt = self.run_dir / "checkpoints" / "0_base"
            return train_base(self.cfg, self.train_demos, ckpt, self.progress)
        if p.type == "expert":
            return make_policy("expert", envs=self.envs)
        if p.type in ("remote", "openvla_oft_remote"):
            return make_policy(p.type, url=p.url, instruction=p.instruction, n_envs=len(self.envs))
        return make_policy(p.type)

    def oracle(self) -> None:
        """The perturbed expert-suffix oracle on the audit set (policy-independent, once)."""
        from crest_train.audit.auditor import run_oracle_suffix

        demos = {d.name: d for d in self.audit_demos}
        run_oracle_suffix(self.envs[0], self.plan, demos, self.writer, self.common, self.progress)

    def run(self) -> dict:
        """The whole loop; returns the metrics written to metrics.json."""
        from crest_train.audit.report import build_report

        t0 = time.time()
        self.setup()
        self.oracle()
        policy = self.base_policy()
        self._timed("0_base", lambda: self.audit("0_base", policy), t0)
        for i in range(1, self.cfg.stages + 1):
            ts = time.time()
            name, policy = self.stage(i, policy)
            self._timed(name, lambda n=name, p=policy: self.audit(n, p), ts)
        self.info["wall_time_s"] = time.time() - t0
        (self.run_dir / "run_info.json").write_text(json.dumps(self.info, indent=2))
        metrics = build_report(self.run_dir)
        for env in self.envs:
            env.close()
        return metrics

    def _timed(self, name: str, fn, t0: float) -> None:
        fn()
        self.info["stage_times_s"][name] = time.time() - t0
