"""The shared stage base: collect labelled data from CREST resets, aggregate, fine-tune.

Subclasses write only ``collect``; aggregation with the expert demos and LeRobot fine-tuning are
shared, so every algo spends its gradient budget the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.candidates import Candidate


@dataclass
class StageContext:
    """What a stage may use.

    Attributes:
        policy: the current policy (a ``LeRobotPolicy``), fine-tuned in place.
        resets: verified states of the TRAIN split (never the audit split).
        make_env: builds a fresh env of the task.
        pool: where the episodes run (see the attribute).
        expert: closed-loop labeller with ``reset()`` and ``action(env) -> (7,)``.
        demo_data: the BC dataset of the train demos: the policy's observation keys
            (``demo_keys``: state keys float32 (N, D), camera images uint8 (N, H, W, 3)),
            ``action`` (N, 7), ``episode_index`` / ``frame_index`` (N,); the stages' new data
            has the same observation keys.
        seed: root seed of the stage's random draws.
        progress: show progress bars.
        round: the stage's index in the run (1 = first stage after the base policy).
        previous: data collected by the run's earlier stages (BC dataset format), aggregated
            by stages with ``aggregate_rounds`` (DAgger); None when there are none.
        fragility: ``"task/phase"`` -> failure rate (in [0, 1]) of the parent stage's audit at
            sigma > 0 (``reset_source.fragility_from_rows``), for ``algo.fragility_weighted``
            resets; the app fills it; None when not asked for.
        train_demos, instruction, out_dir, stage_name, run_dir, command: what an external
            stage (``algo.finetune=external``) exports and the next commands it prints.
    """

    policy: object
    resets: Sequence[Candidate]
    make_env: Callable[[], SimEnv]
    expert: object
    demo_data: dict[str, np.ndarray]
    seed: int
    progress: bool = True
    round: int = 1
    previous: dict[str, np.ndarray] | None = None
    fragility: dict[str, float] | None = None
    pool: object = None
    """Where the stage's episodes run: the run's env pool (``audit.executor``: envs of this
    process, worker processes or Ray actors; ``audit.n_envs`` episodes side by side); None:
    one env of ``make_env``, one episode at a time."""
    train_demos: list = field(default_factory=list)
    """The train split's demos (``algo.finetune=external`` exports them with the new data)."""
    instruction: str = ""
    """The task's language instruction (written into the exports)."""
    out_dir: Path | None = None
    """Where an external stage writes its exports (``checkpoints/<stage>.external``)."""
    stage_name: str = ""
    run_dir: Path | None = None
    command: str = ""
    """The run's command line (an external stage's re-audit command is built from it)."""
    selector: object = None
    """The task's validation selector (``algos.selection.Selector``, with the base's validation
    rows run) when ``algo.select_checkpoints`` >= 2; None otherwise."""


@dataclass
class StageResult:
    """What a stage produced.

    The new policy, its budget (``env_steps``, ``expert_labels``, ``grad_steps``) and the data
    it collected (BC dataset format, saved next to its checkpoint).
    """

    policy: object
    budget: dict[str, int] = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    data: dict[str, np.ndarray] = field(default_factory=dict)


class Stage:
    """Base of every training intervention."""

    name = "stage"
    aggregate_rounds = False
    """Train on the demos + every earlier stage's data + this stage's (DAgger's aggregate),
    instead of demos + this stage's only."""

    def __init__(self, cfg):
        self.cfg = cfg

    def collect(self, ctx: StageContext) -> tuple[dict[str, np.ndarray], dict]:
        """New labelled data (BC dataset format) and its budget counts."""
        raise NotImplementedError

    def train(self, ctx: StageContext) -> StageResult:
        """Collect, aggregate with the demos, fine-tune; returns the new policy and budget.

        With ``algo.finetune=external`` the stage collects, exports the data and returns
        ``StageResult(policy=None, info={"external": ...})`` instead of fine-tuning
        (``algos.external.train_external``). With ``algo.select_checkpoints`` = k >= 2 the
        weights are copied after k evenly spaced fine-tuning steps and the policy ends with
        the one ``ctx.selector`` keeps on the validation split (``algos.selection``; its
        record is ``info["selection"]``); with 0 the fine-tuning is as before, bitwise.
        """
        if getattr(self.cfg, "finetune", "inprocess") == "external":
            from crest_train.algos.external import train_external

            budget, info, new = train_external(self, ctx)
            return StageResult(None, budget, info, new)
        from crest_train.algos.selection import checkpoint_steps, weight_snapshots
        from crest_train.datasets.generate import concat_bc
        from crest_train.policies.bc import train_bc

        new, budget = self.collect(ctx)
        parts = [ctx.demo_data]
        if self.aggregate_rounds and ctx.previous:
            parts.append(ctx.previous)
        if new and new["action"].size:
            parts.append(new)
        data = concat_bc(*parts) if len(parts) > 1 else ctx.demo_data
        steps = checkpoint_steps(self.cfg.finetune_steps, self.cfg.select_checkpoints)
        with weight_snapshots(ctx.policy, steps) as snapshots:
            losses = train_bc(
                ctx.policy,
                data,
                steps=self.cfg.finetune_steps,
                batch_size=self.cfg.batch_size,
                seed=ctx.seed,
                lr=self.cfg.lr,
                progress=ctx.progress,
                stage=f"{ctx.stage_name or self.name} fine-tuning",
            )
        budget = {**budget, "grad_steps": self.cfg.finetune_steps}
        n_new = int(new["action"].shape[0]) if new else 0
        info = {"new_samples": n_new, "train_samples": int(data["action"].shape[0])}
        info["final_loss"] = float(losses[-1])
        k = max(1, len(losses) // 10)  # mean loss of the first / last tenth of the steps
        info["loss_first"] = float(np.mean(losses[:k]))
        info["loss_last"] = float(np.mean(losses[-k:]))
        if getattr(self, "last_resets", None) is not None:
            info["resets"] = self.last_resets
        if steps:
            from crest_train.algos.selection import select_snapshot

            info["selection"] = select_snapshot(ctx, snapshots, steps)
        return StageResult(ctx.policy, budget, info, new)


def stage_context(
    run,
    algo,
    policy,
    seed: int,
    i: int,
    arm: str,
    rows_path=None,
    parent: str = "0_base",
    progress: bool = True,
    run_dir=None,
    command: str = "",
    validation=None,
    selector=None,
) -> StageContext:
    """What round ``i`` of ``arm`` may use on one task of a run.

    The demo data holds the observation keys the policy reads (``demo_keys``): an image
    policy's holds its cameras' images, so ``run.train_demos`` must carry them
    (``datasets.demo_images``) when it reads any.

    Args:
        run: the task's part of the run (``task``, ``dir``, ``make_env``, ``resets``: the
            verified train states, ``train_demos``; a ``crest_train.taskrun.TaskRun``).
        algo: the arm's algo config (``resets`` and ``expert`` pick the registries' entries).
        policy: the policy the round starts from.
        seed: the run's seed (the round's root seed is ``seed + 1000 * i``).
        i: the round (1 = the first stage after the base policy).
        arm: the arm's name (its earlier rounds' data are ``<j>_<arm>.data.npz``).
        rows_path: the run's rows, read for ``algo.fragility_weighted`` (parent's audit).
        parent: the stage whose audit gives the fragility weights.
        progress: show progress bars.
        run_dir: the run directory (external stages).
        command: the run's command line (an external stage builds its re-audit from it).
        validation: the task's validation split (``algos.selection.ValSplit``): its demos
            start no episode (neither their verified states nor their initial states); None:
            every train state and demo is a reset source.
        selector: the task's validation selector (``StageContext.selector``).
    """
    from crest_train.algos.selection import without_validation
    from crest_train.datasets.generate import bc_arrays
    from crest_train.states.labellers import LABELLERS
    from crest_train.states.verified import RESET_STATES, at_phases

    resets, starts = without_validation(run.resets, run.train_demos, validation)
    ctx = StageContext(
        policy=policy,
        resets=RESET_STATES.get(algo.resets)(at_phases(resets, algo.reset_phases), starts, algo),
        make_env=run.make_env,
        # the labeller travels to the env workers: the demos without their observations
        expert=LABELLERS.get(algo.expert)(run.task, [replace(d, obs={}) for d in run.train_demos]),
        demo_data=bc_arrays(run.train_demos, demo_keys(policy)),
        seed=seed + 1000 * i,
        progress=progress,
        round=i,
        previous=previous_data(run.dir / "checkpoints", i, arm),
        train_demos=list(run.train_demos),
        instruction=run.instruction() if hasattr(run, "instruction") else "",
        out_dir=run.dir / "checkpoints" / f"{i}_{arm}.external",
        stage_name=f"{i}_{arm}",
        run_dir=run_dir,
        command=command,
        pool=run.stage_pool() if hasattr(run, "stage_pool") else None,
        selector=selector,
    )
    if algo.fragility_weighted:
        ctx.fragility = task_fragility(rows_path, run.task, parent)
    return ctx


def demo_keys(policy) -> tuple[str, ...]:
    """The observation keys of a stage's BC data for ``policy``: the inputs it reads, + state.

    A LeRobot policy's ``config.input_features`` keys (state, environment state, camera images
    ``observation.images.<camera>``, in the config's order), then ``observation.state`` and
    ``observation.environment_state`` where missing (every demo has them; a residual stage
    normalises by them, and ``train_bc`` reads only the policy's inputs). Any other policy (a
    fixed or remote one, none) and a policy reading another observation convention
    (``policies.conventions.ConventionPolicy``: its inputs are not our keys): those two only.
    """
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies.conventions import ConventionPolicy

    state = (STATE_KEY, ENV_STATE_KEY)
    if isinstance(policy, ConventionPolicy):
        return state
    features = getattr(getattr(policy, "config", None), "input_features", None) or {}
    return (*features, *(k for k in state if k not in features))


def previous_data(ckpt_dir, i: int, arm: str) -> dict | None:
    """The data collected by rounds 1..i-1 of ``arm`` (``<i>_<arm>.data.npz``), or None.

    ``np.savez`` keeps every array's dtype: camera images come back uint8 (N, H, W, 3).
    """
    from crest_train.datasets.generate import concat_bc

    files = [ckpt_dir / f"{j}_{arm}.data.npz" for j in range(1, i)]
    parts = [dict(np.load(f, allow_pickle=False)) for f in files if f.exists()]
    return concat_bc(*parts) if parts else None


def task_fragility(rows_path, task: str, parent: str) -> dict[str, float]:
    """``task/phase`` -> failure rate at sigma > 0 in ``parent``'s audit of ``task``."""
    from crest_train.audit.rows import read_rows
    from crest_train.states.reset_source import fragility_from_rows

    rows = [r for r in read_rows(rows_path) if r.get("task", task) == task]
    return fragility_from_rows(rows, parent)
