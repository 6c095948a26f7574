"""Checkpoint selection on a validation split of train-side verified states (issue 18).

A stage that fine-tunes can overshoot: the last step may trade clean success for recovery. With
``algo.select_checkpoints`` = k >= 2 the stage keeps one of k fine-tuning checkpoints, chosen on
states the audit never sees:

- **The validation split** (:func:`validation_split`): the verified states of whole train demos,
  the demos taken in an order drawn from the run's seed until at least ``algo.val_states``
  states are held out. Their demos start no episode (:func:`without_validation`; neither their
  mid-task states nor their initial states), so the candidates are not scored on the
  neighbourhoods they were trained from; the audit split is other demos, so no validation state
  is an audit state. The demos stay in the BC data: validation states lie on trajectories the
  base was cloned from, so absolute validation rates are optimistic; every comparison is
  paired against the base on the same states.
- **The candidates** (:func:`checkpoint_steps`, :func:`weight_snapshots`): copies of the
  weights after steps ``j * finetune_steps // k`` (j = 1..k) of the stage's one fine-tuning
  run, taken by an optimizer step hook, so the fine-tuning is bitwise the unselected one and
  the last candidate is its result.
- **The validation rollouts** (:class:`Selector`): the audit's jobs (``auditor.audit_jobs``) on
  the validation states: sigma 0 plus the audit's sigmas up to ``audit.auc_upper`` (the only
  points the AUC reads), ``audit.n_seeds`` noise seeds each, the audit's family and horizon,
  noise seeds from ``stable_seed(audit.seed, "validation")`` (the audit's own seeds are not
  reused), run through the stage's env pool. Rows go to ``validation_rows.jsonl`` (kind
  ``validation``, split ``train_val``; append-only and keyed like ``rows.jsonl``, so a rerun
  redoes none), never to the audit's rows. The base's rows are run once per task.
- **The rule** (:func:`score`, :func:`choose`): a candidate is non-inferior when the one-sided
  95% Tango bound of its paired validation R_0 drop against the base is within
  ``audit.clean_margin``, or its R_0 did not fall (the audit's clean-held rule,
  ``seed_stats.clean_held``); among those the best validation AUC[0, ``audit.auc_upper``]
  (``metrics.curve_metrics``, the audit's AUC) is kept, a tie going to the later checkpoint.
  When none is non-inferior the last checkpoint is kept (the stage's plain result: selection
  never moves away from it without a candidate that passes) and the record says
  ``fallback: true`` with the reason; the audit then shows whether the clean rate held.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from crest_train.states.candidates import Candidate
from crest_train.states.seeds import stable_seed

VAL_KIND = "validation"
"""The ``kind`` of validation rows."""
VAL_SPLIT = "train_val"
"""The ``split`` of validation rows (train-side states, never the audit split)."""
ROWS_FILE = "validation_rows.jsonl"
"""The run dir's validation rows (``audit.rows`` format; not read by the audit's report)."""
RECORD_FILE = "selection.json"
"""The run dir's selection records: stage -> task -> :meth:`Selector.select`'s record."""
BASE_STAGE = "0_base"
"""The stage name of the base's validation rows."""
RULE = (
    "best validation AUC among the checkpoints whose validation R_0 is non-inferior to the "
    "base's (one-sided 95% Tango bound of the paired drop <= audit.clean_margin, or no drop); "
    "none: the last checkpoint"
)


# ----------------------------------------------------------------------------- the split


@dataclass(frozen=True)
class ValSplit:
    """One task's validation split.

    Attributes:
        states: the held-out verified train states (in the train split's order).
        demos: the train demos they come from (sorted names); these demos start no episode.
        seed: the seed of the demos' order (``stable_seed(run seed, "validation_split", task)``).
    """

    states: tuple[Candidate, ...] = ()
    demos: tuple[str, ...] = ()
    seed: int = 0

    def record(self) -> dict:
        """JSON-ready: counts, demos, seed and state ids."""
        ids = [c.state_id for c in self.states]
        return {"states": len(ids), "demos": list(self.demos), "seed": self.seed, "state_ids": ids}


def validation_split(resets: Sequence[Candidate], n_states: int, seed: int, task: str) -> ValSplit:
    """Hold out the verified states of whole train demos until at least ``n_states`` are out.

    The demos (sorted by name) are permuted by ``default_rng(stable_seed(seed, "validation_split",
    task))`` and taken in that order; every verified state of a taken demo is held out.

    Args:
        resets: the task's verified train states (``TaskRun.resets``).
        n_states: ``algo.val_states`` (0: an empty split).
        seed: the run's seed.
        task: the task name.

    Raises:
        InputError: the split would hold out every demo (no reset state would be left).
    """
    if n_states <= 0:
        return ValSplit()
    names = sorted({c.demo for c in resets})
    split_seed = stable_seed(seed, "validation_split", task)
    order = [names[i] for i in np.random.default_rng(split_seed).permutation(len(names))]
    held, count = [], 0
    for name in order:
        if count >= n_states:
            break
        held.append(name)
        count += sum(c.demo == name for c in resets)
    if len(held) == len(names):
        from crest_train.errors import InputError

        raise InputError(
            f"algo.val_states={n_states}: {task}'s train split has {len(resets)} verified states "
            f"in {len(names)} demos; holding out {count} leaves no reset state (lower "
            "algo.val_states or raise demos.n_train)"
        )
    out = set(held)
    return ValSplit(tuple(c for c in resets if c.demo in out), tuple(sorted(held)), split_seed)


def without_validation(resets: Sequence[Candidate], demos: Sequence, split: ValSplit | None):
    """The reset states and train demos left once the split's demos are out.

    Returns:
        (reset states, demos) as lists; as given when ``split`` is None or empty.
    """
    if split is None or not split.demos:
        return list(resets), list(demos)
    out = set(split.demos)
    return [c for c in resets if c.demo not in out], [d for d in demos if d.name not in out]


def validation_plan(plan, split: ValSplit, auc_upper: float):
    """The audit plan ``plan`` moved to the validation states (an ``auditor.AuditPlan``).

    Same family, seed count, buffer and horizon rule; sigmas cut to ``<= auc_upper``; noise
    seeds rooted at ``stable_seed(plan.base_seed, "validation")``; kind ``validation``, split
    ``train_val``.
    """
    from crest_train.states.candidates import subset_hash

    sigmas = [float(s) for s in plan.sigmas if s <= auc_upper + 1e-12]
    return replace(
        plan,
        states=list(split.states),
        sigmas=sigmas,
        base_seed=stable_seed(plan.base_seed, "validation"),
        subset_hash=subset_hash([c.state_id for c in split.states]),
        split=VAL_SPLIT,
        kind=VAL_KIND,
    )


# ------------------------------------------------------------------------- the candidates


def checkpoint_steps(finetune_steps: int, k: int) -> list[int]:
    """The fine-tuning steps (1-based, increasing) after which the k candidates are copied.

    ``j * finetune_steps // k`` for j = 1..k (the last is ``finetune_steps``); [] when k < 2.
    """
    if k < 2:
        return []
    return [j * finetune_steps // k for j in range(1, k + 1)]


def weights(policy) -> dict:
    """A detached copy of ``policy.model``'s state dict (name -> tensor)."""
    return {k: v.detach().clone() for k, v in policy.model.state_dict().items()}


def load_weights(policy, state: dict) -> None:
    """Put ``state`` (:func:`weights`) into ``policy``; eval mode, fresh episodes."""
    policy.model.load_state_dict(state)
    policy.model.eval()
    policy.reset(policy.n_envs)


@contextmanager
def weight_snapshots(policy, steps: Sequence[int]) -> Iterator[dict[int, dict]]:
    """Copies of ``policy``'s weights after optimizer steps ``steps`` (1-based) inside the block.

    A global torch optimizer step post-hook counts the steps of optimizers over the model's
    parameters (other optimizers are ignored) and copies the weights after each listed step; it
    draws no random number and changes no weight, so the training is bitwise the same. No
    ``steps``: no hook.

    Yields:
        step -> :func:`weights` copy, filled as the block runs.
    """
    out: dict[int, dict] = {}
    if not steps:
        yield out
        return
    from torch.optim.optimizer import register_optimizer_step_post_hook

    params = {id(p) for p in policy.model.parameters()}
    want, count = set(steps), [0]

    def hook(optimizer, args, kwargs) -> None:
        if not any(id(p) in params for g in optimizer.param_groups for p in g["params"]):
            return
        count[0] += 1
        if count[0] in want:
            out[count[0]] = weights(policy)

    handle = register_optimizer_step_post_hook(hook)
    try:
        yield out
    finally:
        handle.remove()


# ------------------------------------------------------------------------------ the rule


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def score(rows: Sequence[dict], base_rows: Sequence[dict], auc_upper: float, margin: float):
    """A candidate's validation numbers, and whether its R_0 is non-inferior to the base's.

    Args:
        rows: the candidate's validation rows (one policy).
        base_rows: the base's validation rows on the same states and noise seeds.
        auc_upper: ``audit.auc_upper`` (sigma's unit).
        margin: ``audit.clean_margin`` (a fraction).

    Returns:
        ``r0``, ``auc`` (pooled R_sigma and AUC[0, auc_upper], ``metrics.curve_metrics``; NaN
        where error rows leave none), ``states``, ``errors`` (error rows), and on the states
        both have ok clean rows: ``drop`` (point estimate of R_0(base) - R_0, a fraction),
        ``upper`` (its one-sided 95% Tango bound), ``n_paired``, ``n_drop``, ``n_rise``;
        ``non_inferior`` (``seed_stats.clean_held``), ``why`` when it cannot be computed.
    """
    from crest_train.audit.metrics import curve_metrics
    from crest_train.audit.seed_stats import clean_drop_upper, clean_held, paired_state_curves

    m = curve_metrics(rows, auc_upper)
    out = {
        "r0": m["r_sigma"].get("0", {}).get("rate", float("nan")),
        "auc": m.get("auc", float("nan")),
        "states": m["states"],
        "errors": sum(r["status"] != "ok" for r in rows),
    }
    curves = paired_state_curves(rows, base_rows)
    sig = [float(s) for s in curves["sigmas"]]
    if not len(curves["states"]) or 0.0 not in sig:
        return {**out, "non_inferior": False, "why": "no state with ok clean rows on both sides"}
    c = sig.index(0.0)
    d = clean_drop_upper(curves["b"][:, c], curves["a"][:, c])
    out |= {"drop": d["drop"], "upper": d["upper"], "n_paired": d["n"]}
    out |= {"n_drop": d["n_drop"], "n_rise": d["n_rise"]}
    return {**out, "non_inferior": clean_held(d["upper"], margin, drop=d["drop"])}


def choose(candidates: Sequence[dict]) -> dict:
    """The selection rule on scored candidates, given in fine-tuning order.

    Among the candidates with ``non_inferior`` and a finite ``auc``, the best ``auc`` (a tie
    goes to the later one); none: the last candidate, as a fallback.

    Returns:
        ``kept`` (index), ``fallback`` (bool), ``reason`` (one sentence).
    """
    if not candidates:
        raise ValueError("choose: no candidate")
    n = len(candidates)
    ok = [i for i, c in enumerate(candidates) if c["non_inferior"] and _finite(c["auc"])]
    if not ok:
        return {
            "kept": n - 1,
            "fallback": True,
            "reason": f"none of the {n} candidates has a validation R_0 non-inferior to the "
            "base's: kept the last checkpoint (the stage's plain result)",
        }
    best = max(ok, key=lambda i: (candidates[i]["auc"], i))
    return {
        "kept": best,
        "fallback": False,
        "reason": f"best validation AUC ({candidates[best]['auc']:.3f}) of the {len(ok)} of {n} "
        "candidates whose validation R_0 is non-inferior to the base's",
    }


def _json_safe(x):
    """NaN / inf -> None, recursively (the records are strict JSON)."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# ---------------------------------------------------------------------------- the runner


class Selector:
    """One task's validation rollouts and the rule, for every stage that selects.

    Args:
        plan: the task's validation plan (:func:`validation_plan`).
        rows_path: the run's ``validation_rows.jsonl``.
        common: fields every validation row carries (``code_version``, ``config_hash``).
        auc_upper: ``audit.auc_upper`` (sigma's unit).
        margin: ``audit.clean_margin`` (a fraction).
        progress: show progress bars.
    """

    def __init__(
        self,
        plan,
        rows_path: Path,
        common: dict,
        auc_upper: float,
        margin: float,
        progress: bool = True,
    ):
        from crest_train.audit.rows import RowWriter

        self.plan, self.common, self.progress = plan, dict(common), progress
        self.auc_upper, self.margin = float(auc_upper), float(margin)
        self.writer = RowWriter(rows_path)
        self.ids = {c.state_id for c in plan.states}
        self.base_id: str | None = None
        self.base_rows: list[dict] = []

    def _run(self, envs, policy, stage: str, step: int) -> tuple[str, list[dict]]:
        """The validation rollouts of ``policy`` as ``stage`` (written, or found); its rows."""
        from crest_train.audit.auditor import audit_jobs, run_and_record
        from crest_train.audit.rows import read_rows

        pid = policy.policy_id
        jobs = [
            replace(j, meta={**j.meta, "finetune_step": step})
            for j in audit_jobs(self.plan, stage, pid)
        ]
        desc = f"validation {stage}" + (f" step {step}" if step else "")
        run_and_record(envs, policy, jobs, self.writer, self.common, desc, self.progress)
        h = self.common.get("config_hash")
        rows = [
            r
            for r in read_rows(self.writer.path)
            if r.get("kind") == VAL_KIND
            and r["stage"] == stage
            and r["policy_id"] == pid
            and r["state_id"] in self.ids
            and r.get("config_hash") == h
        ]
        return pid, rows

    def run_base(self, envs, policy) -> dict:
        """The base's validation rows (once per task); returns its R_0 and AUC."""
        self.base_id, self.base_rows = self._run(envs, policy, BASE_STAGE, 0)
        return self.base_summary()

    def base_summary(self) -> dict:
        """``policy_id``, ``r0``, ``auc``, ``states``, ``errors`` of the base's rows."""
        from crest_train.audit.metrics import curve_metrics

        m = curve_metrics(self.base_rows, self.auc_upper)
        return {
            "policy_id": self.base_id,
            "r0": m["r_sigma"].get("0", {}).get("rate", float("nan")),
            "auc": m.get("auc", float("nan")),
            "states": m["states"],
            "errors": sum(r["status"] != "ok" for r in self.base_rows),
        }

    def select(self, policy, snapshots: dict[int, dict], stage: str, envs) -> dict:
        """Score every snapshot on the validation states, keep one in ``policy`` by the rule.

        Args:
            policy: the stage's policy (its weights are replaced by the kept snapshot's).
            snapshots: fine-tuning step -> :func:`weights` copy.
            stage: the stage's name (the rows' ``stage``).
            envs: the stage's env pool (``StageContext.pool``) or a list of envs.

        Returns:
            The stage's selection record (JSON-ready): the rule, the split's size, the base's
            and every candidate's validation numbers, ``kept`` (its name ``step<n>``),
            ``kept_step``, ``kept_policy_id``, ``fallback``, ``reason``, ``rollouts`` and
            ``env_steps`` of the candidates' validation rows.
        """
        if self.base_id is None:
            raise RuntimeError("Selector.select: run_base first (the base's validation rows)")
        cands, steps, n_rows = [], 0, 0
        for step in sorted(snapshots):
            load_weights(policy, snapshots[step])
            pid, rows = self._run(envs, policy, stage, step)
            steps += sum(int(r.get("steps", 0)) for r in rows)
            n_rows += len(rows)
            scored = score(rows, self.base_rows, self.auc_upper, self.margin)
            cands.append({"name": f"step{step}", "step": step, "policy_id": pid, **scored})
        choice = choose(cands)
        kept = cands[choice["kept"]]
        load_weights(policy, snapshots[kept["step"]])
        if policy.policy_id != kept["policy_id"]:
            raise RuntimeError(f"{stage}: the kept snapshot did not load back ({kept['name']})")
        record = {
            "rule": RULE,
            "margin": self.margin,
            "auc_upper": self.auc_upper,
            "sigmas": [0.0, *self.plan.sigmas],
            "n_seeds": self.plan.n_seeds,
            "val_states": len(self.ids),
            "val_subset_hash": self.plan.subset_hash,
            "base": self.base_summary(),
            "candidates": cands,
            "kept": kept["name"],
            "kept_step": kept["step"],
            "kept_policy_id": kept["policy_id"],
            "fallback": choice["fallback"],
            "reason": choice["reason"],
            "rollouts": n_rows,
            "env_steps": steps,
        }
        return _json_safe(record)


def select_snapshot(ctx, snapshots: dict[int, dict], steps: Sequence[int]) -> dict:
    """A stage's selection among its fine-tuning snapshots (``Stage.train``'s last step).

    Runs on ``ctx.pool`` (or one env of ``ctx.make_env`` without a pool) with
    ``ctx.selector``; ``ctx.policy`` ends with the kept weights.

    Raises:
        ValueError: no selector in ``ctx`` (the app builds one from ``algo.val_states``).
        RuntimeError: a snapshot was not taken (the training ran fewer optimizer steps).
    """
    if ctx.selector is None:
        raise ValueError(
            "algo.select_checkpoints: the stage has no validation selector (StageContext."
            "selector; the app builds one per task from algo.val_states)"
        )
    stage = ctx.stage_name or "stage"
    missing = [s for s in steps if s not in snapshots]
    if missing:
        raise RuntimeError(f"{stage}: no weights copied after fine-tuning steps {missing}")
    if ctx.pool is not None:
        return ctx.selector.select(ctx.policy, snapshots, stage, ctx.pool)
    from crest_train.audit.executor import InProcessEnvs

    pool = InProcessEnvs([ctx.make_env()], owns=True)
    try:
        return ctx.selector.select(ctx.policy, snapshots, stage, pool)
    finally:
        pool.close()
