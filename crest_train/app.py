"""The harden-then-reaudit loop, over one task or a task suite.

demos -> base policy -> CREST audit -> for each stage: algo.train from reset states (train
split) -> save checkpoint -> re-audit on the same matched audit set -> report. With a suite
(``task=suite_default``) every task gets its own demos, policy and stages (state-only policies
differ in observation size per task), all rows go to one ``rows.jsonl`` and the report pools
over tasks with task-clustered statistics. Every step that writes something is resumable: a
rerun in the same run directory reuses the demo files, the checkpoints and the rows written,
when it is a run of the same config (``crest_train.provenance``: the directory's identity and
each artefact's provenance record are checked before anything runs; ``resume=new`` / ``force``
say what a rerun of another config does).

The parts are built by the rooms that own them and handed in here: demos by
``datasets.prepare``, verified sets, official starts, reset states and labellers by
``states``, base policies by ``algos.pretrain``, stages by the ``algos`` registry, rollouts by
``audit``; one task's share of them is a :class:`~crest_train.taskrun.TaskRun`.

Layout: a single-task run keeps its files at the run dir's top (``demos.hdf5``,
``checkpoints/<stage>``); a suite run puts them under ``tasks/<task>/``.
"""

from __future__ import annotations

import functools
import gc
import json
import sys
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from crest_train import faults
from crest_train.audit.rows import save_npz_atomic, write_atomic
from crest_train.config import Config
from crest_train.plugins import arm_algos, task_names
from crest_train.provenance import (
    claim_run,
    code_version,
    config_hash,
    render_provenance,
    resolve_run_dir,
    save_config,
    stage_name,
)
from crest_train.taskrun import TaskRun, make_task_env, task_view


class Runner:
    """Holds the run's parts; each method is one step of the loop.

    ``run_dir`` is where the run was asked to write; ``self.run_dir`` where it does
    (``provenance.resolve_run_dir``: the same, or with ``resume=new`` a directory of its own).

    Raises:
        InputError: ``run_dir`` holds a run of another config (one line naming the fields).
    """

    def __init__(self, cfg: Config, run_dir: Path, command: str = ""):
        self.cfg, self.run_dir, self.command = cfg, resolve_run_dir(cfg, Path(run_dir)), command
        self.progress = cfg.progress
        self.info: dict = {"command": command, "stages": [], "stage_times_s": {}, "budgets": {}}
        self.common = {"code_version": code_version(), "config_hash": config_hash(cfg)}
        names = task_names(cfg)
        self.tasks = {
            t: self._task_run(t, self.run_dir if len(names) == 1 else self.run_dir / "tasks" / t)
            for t in names
        }
        self.info["views"] = {t: asdict(tr.view) for t, tr in self.tasks.items()}
        self.val: dict = {}  # task -> its validation split (``algos.selection.ValSplit``)
        self.selectors: dict = {}  # task -> its ``algos.selection.Selector``
        _check_selection(cfg)
        cameras = any(tr.view.cameras for tr in self.tasks.values())
        self.common.update(render_provenance(cfg, cameras))
        if cameras:
            self.info["render"] = cfg.task.render.flags()

    def _task_run(self, task: str, task_dir: Path) -> TaskRun:
        """A task's part of the run: its view, its env factories (the demo file's env if any)."""
        cfg = self.cfg
        view = task_view(cfg, task)
        env = functools.partial(
            make_task_env,
            task,
            view.horizon,
            cfg.task.fast_step,
            demo_file=cfg.demos.path,
            fast_osc=cfg.task.fast_osc,
        )
        return TaskRun(
            task,
            task_dir,
            functools.partial(
                env,
                cameras=view.cameras,
                image_size=view.image_size,
                render=cfg.task.render.flags(),
            ),
            view=view,
            make_state_env=env,
        )

    def run(self) -> dict:
        """The whole loop; returns the metrics written to metrics.json."""
        from crest_train.audit.report import build_report

        t0 = time.time()
        self.claim()
        save_config(self.cfg, self.run_dir / "config.json")
        try:
            self.setup()
            self.validation()
            # robosuite's MjSim.free runs gc.collect() on every model recompile (a restore of
            # another demo's model): freezing the long-lived setup objects makes that ~3x cheaper
            gc.freeze()
            policies = self.base_beside_oracles()
            if self.cfg.audit.policy_reached:
                self.policy_reached(policies)
            first = self.cfg.audit_stage
            if first != "0_base":  # a re-audit of a policy fine-tuned elsewhere
                self.info.setdefault("parents", {})[first] = self.cfg.audit_parent
                self.info.setdefault("arms", {})[first] = first.split("_", 1)[-1]
            self._timed(first, lambda: self.audit(first, policies), t0)
            self.run_arms(policies)
        finally:
            for tr in self.tasks.values():
                tr.close()
        self.info["wall_time_s"] = time.time() - t0
        write_atomic(self.run_dir / "run_info.json", json.dumps(self.info, indent=2))
        return build_report(self.run_dir)

    def claim(self) -> None:
        """Check what the run would reuse and record the run dir's identity, before any work.

        ``provenance.claim_run``: every demo file and checkpoint found where this run makes
        one must carry a matching provenance record (under ``resume=force`` it is reused with a
        warning, and rows keep the directory's ``config_hash``).

        Raises:
            InputError: the first artefact whose record does not match (one line).
        """
        from crest_train.policies.build import trainable

        cfg = self.cfg
        tasks = [(tr.task, tr.dir, asdict(tr.view)) for tr in self.tasks.values()]
        trains_base = trainable(cfg.policy.type) and not cfg.policy.checkpoint
        rows_hash, notes = claim_run(cfg, self.run_dir, tasks, arm_algos(cfg), trains_base)
        for note in notes:
            print(f"crest_train: {note}", file=sys.stderr)
        if rows_hash != self.common["config_hash"]:
            self.common.update(config_hash=rows_hash, forced_config_hash=config_hash(cfg))

    def setup(self) -> None:
        """Per task: demos, the verified sets and official starts; then one matched plan."""
        from crest_train.audit.rows import RowWriter
        from crest_train.states.candidates import subset_hash

        for tr in self.tasks.values():
            tr.check_view()
        for tr in self.tasks.values():
            tr.dir.mkdir(parents=True, exist_ok=True)
            tr.prepare(self.cfg, self.progress)
            self._done_with(tr)
        matched = subset_hash([c.state_id for tr in self.tasks.values() for c in tr.plan.states])
        for tr in self.tasks.values():
            tr.plan = replace(tr.plan, subset_hash=matched)
        self.writer = RowWriter(self.run_dir / "rows.jsonl")
        per_task = {t: tr.counts for t, tr in self.tasks.items()}
        self.info.update(
            {k: sum(c[k] for c in per_task.values()) for k in next(iter(per_task.values()))}
        )
        a = self.cfg.audit
        self.info.update(
            tasks=list(self.tasks),
            per_task=per_task,
            subset_hash=matched,
            construction=a.construction,
            audit={
                "auc_upper": a.auc_upper,
                "clean_tol": a.clean_tol,
                "clean_margin": a.clean_margin,
            },
        )
        replay = {t: tr.replay for t, tr in self.tasks.items() if tr.replay}
        if replay:
            self.info["demo_replay"] = {
                t: {k: v for k, v in r.items() if k != "per_demo"} for t, r in replay.items()
            }
        entries = [e for tr in self.tasks.values() for e in tr.entries]
        write_atomic(self.run_dir / "verified.json", json.dumps(entries, indent=1))

    def validation(self) -> None:
        """Hold out each task's validation split (``algo.val_states``; none when 0)."""
        from crest_train.algos.selection import validation_split

        n = self.cfg.algo.val_states
        if not n or not self.cfg.stages:
            return
        for t, tr in self.tasks.items():
            self.val[t] = validation_split(tr.resets, n, self.cfg.seed, t)
        self.info["validation"] = {t: v.record() for t, v in self.val.items()}

    def select_base(self, base: dict) -> None:
        """The base's validation rows, once per task, when an arm selects checkpoints."""
        from crest_train.algos.selection import ROWS_FILE, Selector, validation_plan

        if not self.val or not any(a.select_checkpoints for a in arm_algos(self.cfg).values()):
            return
        a = self.cfg.audit
        for t, tr in self.tasks.items():
            plan = validation_plan(tr.plan, self.val[t], a.auc_upper)
            rows = self.run_dir / ROWS_FILE
            sel = Selector(plan, rows, self.common, a.auc_upper, a.clean_margin, self.progress)
            self.info.setdefault("validation_base", {})[t] = sel.run_base(tr.env_pool(), base[t])
            self.selectors[t] = sel
            self._done_with(tr)

    def _record_selection(self, name: str, budgets: dict) -> None:
        """A stage's selection records (from its budget files) into run_info and selection.json."""
        from crest_train.algos.selection import RECORD_FILE

        sel = {t: b["info"].get("selection") for t, b in budgets.items() if b}
        sel = {t: r for t, r in sel.items() if r}
        if not sel:
            return
        self.info.setdefault("selection", {})[name] = sel
        record = {"validation": self.info.get("validation", {}), "stages": self.info["selection"]}
        write_atomic(self.run_dir / RECORD_FILE, json.dumps(record, indent=2))

    def _done_with(self, tr: TaskRun) -> None:
        """Free a suite task's envs until its next phase (one task's envs alive at a time).

        Not for ``policy=expert``: that policy acts through the envs it was built with.
        """
        if len(self.tasks) > 1 and self.cfg.policy.type != "expert":
            tr.release()

    def oracle(self) -> None:
        """The configured oracles on every task's audit set (policy-independent, once)."""
        from crest_train.audit.auditor import run_oracle

        for tr in self.tasks.values():
            demos = {d.name: d for d in tr.audit_demos}
            pool = tr.env_pool(setup=True)  # experts act: no images (``audit.phases._quiet``)
            for kind in self.cfg.audit.oracles:
                run_oracle(pool, tr.plan, demos, self.writer, self.common, kind, self.progress)
            self._done_with(tr)

    def base_beside_oracles(self) -> dict:
        """The base policies (``base_policies``) and the oracles' rows (``oracle``).

        The oracles do not depend on the policy. When BC trains the base here (one core) while
        the env workers are other processes (``process`` / ``ray``) and the run has one task,
        the oracles run in a second thread beside BC instead of after it, so the workers are
        not idle through BC. Rows, their order and the checkpoint are those of the sequential
        order: the oracles' are the only rows written meanwhile, and BC reads no env.
        An error in either is raised (BC's first); a BC error leaves the oracle thread to end
        when ``run`` closes the pools.
        """
        if not self._bc_beside_oracles():
            policies = self.base_policies()
            self.oracle()
            return policies
        failed: list[BaseException] = []

        def oracles() -> None:
            try:
                self.oracle()
            except BaseException as exc:  # re-raised in this thread below
                failed.append(exc)

        beside = threading.Thread(target=oracles, name="crest-oracles", daemon=True)
        beside.start()
        policies = self.base_policies()
        beside.join()
        if failed:
            raise failed[0]
        return policies

    def _bc_beside_oracles(self) -> bool:
        """One task, oracles to run, a base BC trains here, env workers in other processes."""
        from crest_train.policies.build import trainable

        cfg = self.cfg
        if len(self.tasks) != 1 or not cfg.audit.oracles or cfg.policy.checkpoint:
            return False
        tr = next(iter(self.tasks.values()))
        return trainable(cfg.policy.type) and tr._executor(cfg.audit)[0] != "serial"

    def base_policies(self) -> dict:
        """Every task's stage-0 policy (``algos.pretrain.base_policy``); records BC's cost.

        A policy behind a server is probed once here, before any of its rollouts.
        """
        from crest_train.algos.pretrain import base_policy

        out = {}
        for t, tr in self.tasks.items():
            out[t] = base_policy(
                self.cfg,
                t,
                tr.train_demos,
                tr.dir,
                lambda tr=tr: tr.rollout_envs(self.cfg.audit),
                self.progress,
                view=tr.view,
                instruction=tr.instruction(),
            )
            tr.probe(out[t])
            record = tr.dir / "checkpoints" / "0_base.train.json"
            if record.exists() and not self.cfg.policy.checkpoint:
                self.info.setdefault("base_training", {})[t] = json.loads(record.read_text())
            self._done_with(tr)
        return out

    def policy_reached(self, policies: dict) -> None:
        """Harvest and verify each base policy's own held-out states; plan their audit."""
        for t, tr in self.tasks.items():
            counts = tr.harvest_reached(self.cfg.audit, policies[t])
            self.info.setdefault("policy_reached", {})[t] = counts
            self._done_with(tr)

    def audit(self, stage: str, policies: dict, train_seed: int | None = None) -> None:
        """Official starts and the CREST grid of every task for one stage's policies, as rows.

        The base stage also runs the full-horizon control (``audit.full_horizon``). With
        ``train_seeds`` > 1 a trained stage's rows carry their ``train_seed``.
        """
        from crest_train.audit.auditor import run_and_record, stage_jobs

        a, base = self.cfg.audit, not self.info["stages"] and stage == "0_base"
        for t, tr in self.tasks.items():
            env0, pid = tr.env0, policies[t].policy_id
            jobs = stage_jobs(
                a, tr.plan, tr.starts, stage, pid, env0.task, env0.horizon, base, tr.reached
            )
            desc = f"audit {stage}" + (f" {t}" if len(self.tasks) > 1 else "")
            common = self.common
            if train_seed is not None and self.cfg.train_seeds > 1:
                common = {**common, "train_seed": train_seed}
            run_and_record(
                tr.rollout_envs(a), policies[t], jobs, self.writer, common, desc, self.progress
            )
            self._done_with(tr)
        self.info["stages"].append(stage)

    def run_arms(self, base: dict) -> None:
        """Every arm's chain of ``stages`` rounds from the base policies, each round audited.

        With several arms or ``train_seeds`` > 1, each chain starts from a fresh load of the
        base checkpoints (stages fine-tune in place), so every chain branches from the same
        weights. Training seed 0 is the chain ``<i>_<arm>`` as before; seed ``s`` >= 1 is the
        chain ``<i>_<arm>_s<s>``, whose collection and optimisation draw from
        :func:`train_seed_root` (``seed``, ``s``) instead of ``seed``.
        """
        n = 0
        self.select_base(base)
        for s in range(self.cfg.train_seeds):
            for arm, algo in arm_algos(self.cfg).items():
                policies = base if n == 0 else self.base_policies()
                n, parent = n + 1, "0_base"
                for i in range(1, self.cfg.stages + 1):
                    ts = time.time()
                    name, policies = self.stage(i, policies, arm, algo, parent, s)
                    if policies is None:  # algo.finetune=external: fine-tuned elsewhere
                        break
                    self._timed(name, lambda nm=name, p=policies, s=s: self.audit(nm, p, s), ts)
                    parent = name

    def stage(
        self, i: int, policies: dict, arm: str, algo, parent: str, train_seed: int = 0
    ) -> tuple[str, dict]:
        """Train round i of ``arm`` for every task from ``parent``'s policies (or reload them)."""
        chain = arm if train_seed == 0 else f"{arm}_s{train_seed}"
        name = stage_name(i, arm, train_seed)
        self.info.setdefault("parents", {})[name] = parent
        self.info.setdefault("arms", {})[name] = arm
        if self.cfg.train_seeds > 1:
            self.info.setdefault("train_seeds", {})[name] = train_seed
        twin = {a.name: a.twin for a in self.cfg.arms if a.twin}.get(arm)
        if twin:  # an explicitly named initial-state twin (same round, same training seed)
            suffix = f"_s{train_seed}" if train_seed else ""
            self.info.setdefault("twins", {})[name] = f"{i}_{twin}{suffix}"
        root = train_seed_root(self.cfg.seed, train_seed)
        out, budgets = {}, {}
        for t, tr in self.tasks.items():
            out[t], budgets[t] = self._stage_task(tr, i, chain, algo, policies[t], parent, root)
            self._done_with(tr)
        self._record_selection(name, budgets)
        if all(b is not None for b in budgets.values()):
            self.info["budgets"][name] = {
                "budget": _sum_budgets([b["budget"] for b in budgets.values()]),
                "per_task": budgets,
            }
        if any(p is None for p in out.values()):
            external = {t: b["info"].get("external", {}) for t, b in budgets.items() if b}
            self.info.setdefault("external", {})[name] = external
            _print_external(name, external)
            return name, None
        return name, out

    def _stage_task(
        self, tr: TaskRun, i: int, arm: str, algo, policy, parent: str, seed: int | None = None
    ):
        """One task's round: reload its checkpoint, or train the algo and save the result.

        ``arm`` is the chain's name (``<arm>`` or ``<arm>_s<k>``), ``seed`` its root seed.
        """
        from crest_train.algos import ALGOS
        from crest_train.algos.base import stage_context
        from crest_train.policies import load_policy

        ckpt = tr.dir / "checkpoints" / f"{i}_{arm}"
        budget_path = ckpt.with_suffix(".budget.json")
        external = algo.finetune == "external"
        if ckpt.exists():
            policy = load_policy(
                str(ckpt), trust_processor_code=self.cfg.policy.trust_processor_code
            )
        elif external and budget_path.exists():  # collected and exported by an earlier run
            policy = None
        else:
            ctx = stage_context(
                tr,
                algo,
                policy,
                self.cfg.seed if seed is None else seed,
                i,
                arm,
                self.writer.path,
                parent,
                self.progress,
                run_dir=self.run_dir,
                command=self.command,
                validation=self.val.get(tr.task),
                selector=self.selectors.get(tr.task) if algo.select_checkpoints else None,
            )
            result = ALGOS.make(algo.name, algo).train(ctx)
            policy = result.policy
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            if result.data:
                save_npz_atomic(ckpt.with_suffix(".data.npz"), result.data)
            write_atomic(budget_path, json.dumps({"budget": result.budget, "info": result.info}))
            faults.point("stage.saved")
            if policy is not None:  # last: a checkpoint on disk is a finished stage
                policy.save(ckpt, extra_files=self._render_files(tr, policy))
        budget = json.loads(budget_path.read_text()) if budget_path.exists() else None
        return policy, budget

    def _render_files(self, tr: TaskRun, policy) -> dict[str, str]:
        """``render.json`` for a stage checkpoint whose policy reads the task's images."""
        from crest_train.policies.render_record import render_files

        features = getattr(getattr(policy, "config", None), "input_features", None) or {}
        cameras = [c for c in tr.view.cameras if f"observation.images.{c}" in features]
        return render_files(cameras, tr.view.image_size, self.cfg.task.render.flags())

    def _timed(self, name: str, fn, t0: float) -> None:
        fn()
        self.info["stage_times_s"][name] = time.time() - t0


def _check_selection(cfg: Config) -> None:
    """Every arm shares the run's validation split, and only BC fine-tuning stages select.

    Raises:
        InputError: an arm overrides ``val_states``, or selects checkpoints with an algo that
            does not fine-tune by ``Stage.train`` (``residual_rl``).
    """
    from crest_train.algos import ALGOS
    from crest_train.algos.base import Stage
    from crest_train.errors import InputError

    for arm, algo in arm_algos(cfg).items():
        if algo.val_states != cfg.algo.val_states:
            raise InputError(
                f"arms.{arm}.overrides: val_states is the run's validation split "
                f"(algo.val_states={cfg.algo.val_states}), the same for every arm"
            )
        if algo.select_checkpoints and ALGOS.get(algo.name).train is not Stage.train:
            raise InputError(
                f"algo.select_checkpoints: arm {arm} ({algo.name}) does not fine-tune by BC, "
                "so it has no fine-tuning checkpoints to select"
            )


def train_seed_root(seed: int, train_seed: int) -> int:
    """The root seed of training seed ``train_seed`` of a run seeded ``seed``.

    Seed 0 is the run's seed itself (rows of ``train_seeds=1`` runs are unchanged); seed k >= 1
    is drawn from ``numpy.random.SeedSequence([seed, k])``, so seeds never collide with the
    rounds' ``seed + 1000 * i``.
    """
    if train_seed == 0:
        return seed
    return int(np.random.SeedSequence([seed, train_seed]).generate_state(1)[0])


def _print_external(stage: str, external: dict) -> None:
    """Tell the user where a stage's exported data went and what to run next."""
    print(f"stage {stage}: algo.finetune=external; the collected data is exported:")
    for task, ext in external.items():
        for fmt, path in ext.get("exports", {}).items():
            print(f"  {task} {fmt}: {path}")
        for command in ext.get("next", []):
            print(f"  next: {command}")


def _sum_budgets(budgets: list[dict]) -> dict:
    """Key-wise sum of per-task budget dicts (numbers only)."""
    out: dict = {}
    for b in budgets:
        for k, v in b.items():
            out[k] = out.get(k, 0) + v
    return out
