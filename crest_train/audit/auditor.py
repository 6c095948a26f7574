"""Steps 4-5 of CREST: clean and perturbed rollouts from the verified set, as rows.

The official-start anchor runs beside them.

The noise for (state, seed index) is drawn from ``stable_seed(base_seed, state_id, seed_index)``
and scaled by sigma, so all sigmas, stages and policies see the same perturbation directions:
every comparison is paired.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from crest_train import faults
from crest_train.audit.rollout import Job, run_jobs, run_open_loop
from crest_train.audit.rows import RowWriter, job_row_key
from crest_train.envs.base import SimEnv, SimState
from crest_train.policies.base import Policy
from crest_train.states.candidates import Candidate
from crest_train.states.seeds import stable_seed


@dataclass(frozen=True)
class AuditPlan:
    """What one audit runs: the matched verified set, the grid and the horizon rule.

    Attributes:
        states: the matched verified subset (fixed before any policy runs).
        family: perturbation family name.
        sigmas: perturbed grid (the clean point 0 is always added).
        n_seeds: noise seeds per perturbed sigma.
        buffer_steps: horizon = expert's remaining steps + this buffer (``remaining`` mode).
        base_seed: root of every noise seed.
        subset_hash: hash of the matched subset's ids, written in every row.
        split: which demos the states come from (``audit``).
        horizon_mode: ``remaining`` (default) or ``full`` (the task's whole horizon from every
            state: the paper's full-horizon control, Table VI).
        task_horizon: the task's horizon in control steps, for ``full``.
        kind: the rows' kind: ``crest`` (demo states) or ``policy_reached``.
    """

    states: Sequence[Candidate]
    family: str
    sigmas: Sequence[float]
    n_seeds: int
    buffer_steps: int
    base_seed: int
    subset_hash: str
    split: str = "audit"
    horizon_mode: str = "remaining"
    task_horizon: int = 0
    kind: str = "crest"


def audit_jobs(plan: AuditPlan, stage: str, policy_id: str) -> list[Job]:
    """The clean job (sigma 0, seed index 0) and n_seeds jobs per sigma, for every state."""
    jobs = []
    grid = [(0.0, 0)] + [(float(s), i) for s in plan.sigmas for i in range(plan.n_seeds)]
    for c in plan.states:
        for sigma, seed_index in grid:
            key = {
                "stage": stage,
                "kind": plan.kind,
                "split": plan.split,
                "state_id": c.state_id,
                "family": plan.family,
                "sigma": sigma,
                "seed_index": seed_index,
                "policy_id": policy_id,
            }
            meta = {
                "task": c.task,
                "demo": c.demo,
                "phase": c.phase,
                "subset_hash": plan.subset_hash,
                "rollout_seed": 0,
                "horizon_mode": plan.horizon_mode,
            }
            seed = stable_seed(plan.base_seed, c.state_id, seed_index)
            horizon = (
                plan.task_horizon
                if plan.horizon_mode == "full"
                else c.remaining + plan.buffer_steps
            )
            jobs.append(Job(key, c.state, plan.family, sigma, seed, horizon, meta))
    return jobs


def official_start_jobs(
    starts: Sequence[tuple[int, SimState]],
    task: str,
    horizon: int,
    stage: str,
    policy_id: str,
    start_sigmas: Sequence[float] = (),
    base_seed: int = 0,
) -> list[Job]:
    """Rollouts from the task's own seeded starts (the benchmark anchor).

    One unperturbed rollout per start, plus one per ``start_sigmas`` entry with the ``start``
    family (arm joints of the initial state, rad), its noise seeded by (base_seed, state id).
    """
    jobs = []
    for seed, state in starts:
        sid = f"{task}/start/seed{seed}"
        meta = {"task": task, "demo": "", "phase": 0.0, "subset_hash": "", "rollout_seed": seed}
        for family, sigma in [("none", 0.0)] + [("start", float(s)) for s in start_sigmas]:
            key = {
                "stage": stage,
                "kind": "official_start",
                "split": "heldout_seeds",
                "state_id": sid,
                "family": family,
                "sigma": sigma,
                "seed_index": 0,
                "policy_id": policy_id,
            }
            noise = stable_seed(base_seed, sid, 0) if sigma else 0
            jobs.append(Job(key, state, family, sigma, noise, horizon, meta))
    return jobs


def full_horizon_jobs(plan: AuditPlan, stage: str, policy_id: str, upper: float) -> list[Job]:
    """The full-horizon control (CREST Table VI) as kind ``full_horizon`` jobs.

    The plan's sigma 0 and ``upper`` jobs, rerun with the task's whole horizon from every state.
    """
    jobs = []
    for j in audit_jobs(plan, stage, policy_id):
        if j.sigma == 0.0 or abs(j.sigma - upper) < 1e-12:
            key = {**j.key, "kind": "full_horizon"}
            meta = {**j.meta, "horizon_mode": "full"}
            jobs.append(Job(key, j.start, j.family, j.sigma, j.noise_seed, plan.task_horizon, meta))
    return jobs


def stage_jobs(
    a,
    plan: AuditPlan,
    starts: Sequence[tuple[int, SimState]],
    stage: str,
    policy_id: str,
    task: str,
    horizon: int,
    base: bool = False,
    reached: AuditPlan | None = None,
) -> list[Job]:
    """Every rollout of one stage's audit of one task, in this order.

    Official starts (``a.start_sigmas``), the CREST grid of ``plan``, the grid of the policy's
    own ``reached`` states (if any) and, for the ``base`` stage with ``a.full_horizon``, the
    full-horizon control.

    Args:
        a: the audit config (``AuditConfig``).
        plan: the matched audit plan of the task's verified states.
        starts: the task's official starts, ``[(seed, snapshot)]``.
        stage: the stage name the rows carry (``0_base``, ``1_dart``).
        policy_id: the policy's id the rows carry.
        task: the task name.
        horizon: the task's horizon (control steps) for the official starts.
        base: whether this is the base stage (adds the full-horizon control).
        reached: the plan of the policy's own verified states (``audit.policy_reached``).
    """
    jobs = official_start_jobs(starts, task, horizon, stage, policy_id, a.start_sigmas, a.seed)
    jobs += audit_jobs(plan, stage, policy_id)
    if reached is not None:
        jobs += audit_jobs(reached, stage, policy_id)
    if base and a.full_horizon:
        jobs += full_horizon_jobs(plan, stage, policy_id, a.auc_upper)
    return jobs


def run_and_record(
    envs,
    policy: Policy,
    jobs: Sequence[Job],
    writer: RowWriter,
    common: dict,
    desc: str,
    progress: bool = True,
    max_restarts: int = 3,
) -> int:
    """Run the jobs not yet in ``writer`` and append their rows (+ ``common`` fields).

    ``envs`` is a list of envs (in-process) or an env pool (``crest_train.audit.executor``).
    A pool worker that dies mid-batch: ``run_jobs`` restarts the pool and reruns that batch
    whole (a batch's rows are yielded, so written, only once it has finished), so no row is
    lost or doubled and the batches keep their make-up; after ``max_restarts`` it raises
    ``WorkerDied`` (the rows of finished batches stay written, for a resume).

    Returns:
        Number of rows written now (0 when everything was already there: a resume).
    """
    written = 0
    batch: list[dict] = []

    def done(job: Job) -> bool:
        return writer.has(job_row_key(job, common))

    # The full job list with a ``done`` check (not a filtered list): batches keep the make-up
    # of an uninterrupted run, so a resumed run's policy sees the same batches. Model lanes:
    # each env keeps to one demo's model (far fewer recompiles); rows are keyed, so their
    # order in the file is the batches'.
    outs = run_jobs(
        envs, policy, jobs, desc, progress, done=done, lanes=True, max_restarts=max_restarts
    )
    for out in outs:
        batch.append({**out, **common})
        if len(batch) >= len(envs):
            written += writer.append(batch)
            faults.point("audit.batch")
            batch = []
    return written + writer.append(batch)


ORACLE_STAGE = "oracle"
ORACLES = {"oracle_suffix": "expert_suffix", "oracle_tracking": "eef_tracking"}
"""Oracle row kinds -> their policy id."""


def oracle_jobs(plan: AuditPlan, kind: str = "oracle_suffix") -> list[Job]:
    """An oracle's job for every (state, sigma, seed) of the plan.

    Keys mirror :func:`audit_jobs` (stage ``oracle``, kind ``oracle_suffix`` or
    ``oracle_tracking``, policy ``expert_suffix`` / ``eef_tracking``), so oracle rows join
    policy rows on (state_id, sigma, seed_index).
    """
    jobs = []
    for j in audit_jobs(plan, ORACLE_STAGE, ORACLES[kind]):
        key = {**j.key, "kind": kind}
        jobs.append(Job(key, j.start, j.family, j.sigma, j.noise_seed, j.horizon, j.meta))
    return jobs


class _ClosedLoop:
    """A sized lazy action sequence: each action is ``fn(env)`` read when it is needed.

    Handed to :func:`run_open_loop`, it turns the open-loop runner into a closed-loop one
    without a second rollout loop.
    """

    def __init__(self, env: SimEnv, fn, n: int):
        self.env, self.fn, self.n = env, fn, n

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        for _ in range(self.n):
            yield self.fn(self.env)


def run_oracle(
    env: SimEnv,
    plan: AuditPlan,
    demos: dict,
    writer: RowWriter,
    common: dict,
    kind: str = "oracle_suffix",
    progress: bool = True,
) -> int:
    """Run an oracle from every perturbed audit state; returns rows written.

    ``oracle_suffix``: demo d's recorded actions from k, open loop (the perturbed expert
    suffix). ``oracle_tracking``: the demo-tracking corrective expert (CREST §VI-B IK/OSC
    proportional EEF-tracking oracle: servo back to demo d's grip-site pose, then its suffix),
    closed loop for the job's horizon.

    Args:
        env: any env of the task (restored per job), or an env pool (the jobs spread over
            its workers: ``audit.phases.oracle_rows_on``; the same rows).
        plan: the audit plan whose states, sigmas and seeds the oracle covers.
        demos: demo name -> Demo.
        writer: the run's rows file; keys already written are skipped.
        common: fields added to every row (code version, config hash).
        kind: ``oracle_suffix`` or ``oracle_tracking``.
        progress: show a progress bar.
    """
    from tqdm.auto import tqdm

    from crest_train.states.corrective import DemoTrackingExpert

    ks = {c.state_id: (c.demo, c.k) for c in plan.states}

    def done(j: Job) -> bool:  # the suffix oracle's row records the suffix's length
        name, k = ks[j.key["state_id"]]
        horizon = len(demos[name].actions[k:]) if kind == "oracle_suffix" else None
        return writer.has(job_row_key(j, common, horizon))

    todo = [j for j in oracle_jobs(plan, kind) if not done(j)]
    if hasattr(env, "apply"):  # an env pool (or this process's envs behind its interface)
        from crest_train.audit.phases import oracle_rows_on

        outs = oracle_rows_on(env, todo, demos, ks, kind, progress)
        return writer.append([{**o, **common} for o in outs])
    trackers: dict = {}
    rows = []
    for j in tqdm(todo, desc=kind.replace("_", " "), disable=not progress, leave=False):
        name, k = ks[j.key["state_id"]]
        demo = demos[name]
        if kind == "oracle_suffix":
            actions = demo.actions[k:]
        else:
            if name not in trackers:
                trackers[name] = DemoTrackingExpert(demo)
            trackers[name].track(demo, k)
            actions = _ClosedLoop(env, trackers[name].action, j.horizon)
        rows.append({**run_open_loop(env, j, actions), **common})
    return writer.append(rows)
