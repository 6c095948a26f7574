"""A cost model of audits and comparisons: unit costs measured here, wall time predicted (#20.7).

    OMP_NUM_THREADS=1 uv run python benchmarks/cost_model.py [--quick] [--check smoke|small|none]
        [--latency 0.1] [--efficiency 0.85] [--units measure|reference] [--record FILE]

Three parts, printed as one markdown section (``--record`` appends it to a results file):

(a) **Unit costs**, measured in this run on this machine: the fast state-only control step and
    the scripted expert's step (demo recording) per task (``lift`` and ``libero_object/0``), a
    hard reset with a new seed (an official start's snapshot), building an env, restores (same
    model; another model: a compile), one camera image per camera and size on
    ``libero_object/0`` (agentview 128 / 224 / 256, wrist 256), ``crest_mlp`` ``act`` on batches
    of 1 and 8, the verification of one candidate (prefix replay + expert suffix + zero-action
    control, timed against the step model), one BC / fine-tune gradient step (batch 256, CPU,
    one thread) and the LeRobot policy build.
(b) **The model** (pure functions of this module, stdlib only, tested in
    ``tests/test_cost_model.py``): a run's config and a few task shapes (demo length, horizon,
    verified fraction) give per-task job and step counts per phase (demos, verification,
    official starts, base BC, oracles, the audit grid per stage, training collection,
    fine-tuning); unit costs + where the policy acts (in this process, or behind M servers with
    a per-request latency, chunks of K actions and the images they need) + N CPU workers (each
    phase's parallel fraction, speed-up 1 + (N - 1) e) give the wall seconds per phase. Printed
    for the paper-scale audit (4 LIBERO suites x 10 tasks, the paper's main grid) and for
    ``+experiment=compare_interventions``, N = 2, 16, 64, 256 workers, the policy in-process or
    an OpenVLA-OFT-like server (M = 1, 4, 8), for three regimes of what the pool runs
    (``TODAY``, ``POOLED``, ``ALL_POOLED``). ``--units reference`` prints only this part, with
    ``REFERENCE_UNITS`` (quiet-box values) instead of measuring.
(c) **The check**: a small real run (``--check smoke``: ``+experiment=smoke``; ``small``: a cut
    ``+experiment=dart_recovery``; both with ``audit.executor=serial``) in a fresh process, its
    phases timed by wrapping the functions the app calls (``WRAPPED``); predicted from its
    config and the unit costs measured before it and again (``--quick`` sizes) right after it
    (their mean: the load of a shared box moves), side by side per phase, with the ratio.
    ``none`` skips it; (b) then uses (a) alone.

``--quick`` shrinks the measurements (about five minutes with the smoke check on a loaded box).

Formulas (docs/SCALING.md gives them in prose):

- phase wall = W_env * ((1 - p) + p * g / S(n)) + W_policy + W_grad, S(n) = 1 + (n - 1) e,
  n = min(N, the phase's parallel units), g the lockstep straggler factor (grid phases with
  n > 1 only, else 1), p the phase's parallel fraction (``TODAY``: the audit grid only).
- W_env = env steps x step + expert steps x expert + resets x reset + restores x restore +
  model switches x compile + env builds x build + renders x render (+ pool start-ups).
- W_policy, in-process: grid: (g x env steps / B) / K acts of batch B; training: acting steps /
  K acts of batch 1. act(B) = a + b B (fitted to B = 1, 8).
- W_policy, remote: requests = acting steps / K + acting jobs (K - 1) / (2K) (each job's last
  chunk is half used on average); grid: (g x env steps / B) / K refill rounds, each
  ceil((B / g) / C) latencies, C = min(client in-flight, M x server concurrency); training:
  requests x latency x ((1 - p) + p / min(C, n)). Renders on query: requests x cameras.
- W_grad = gradient steps x grad step (never parallel here).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

# =============================================================================== (b) the model

PHASES = (
    "setup",
    "demos",
    "verification",
    "official_starts",
    "base_bc",
    "oracles",
    "audit_base",
    "audit_stages",
    "collection",
    "finetune",
)
"""The phases of a run, in run order (``setup``: the process's first env; ``audit_stages``:
every trained stage's re-audit)."""

TODAY: dict[str, float] = {p: 0.0 for p in PHASES} | {"audit_base": 1.0, "audit_stages": 1.0}
"""Parallel fraction per phase as the code stands (``audit.executor=process``): only the audit
grid steps in worker processes; demos, verification, official starts, oracles and training
collection run in one env of the main process; gradient steps are one process's."""

POOLED: dict[str, float] = TODAY | {"verification": 1.0, "official_starts": 1.0, "collection": 1.0}
"""Verification, official starts and training collection through the env pool too (the
``executor=auto`` work under way); demos, oracles and gradient steps stay serial."""

ALL_POOLED: dict[str, float] = POOLED | {"demos": 1.0, "oracles": 1.0}
"""Every env phase through the env pool (demos and oracles as well); gradient steps serial."""


def family(task: str) -> str:
    """The unit-cost key of a task: ``libero`` for ``libero_*`` tasks, else ``robosuite``."""
    return "libero" if task.startswith("libero") else "robosuite"


@dataclass(frozen=True)
class UnitCosts:
    """Unit costs in seconds (measured by :func:`measure_units`, or given by hand).

    Mappings are keyed by :func:`family` (``robosuite``, ``libero``); ``render_s`` by
    ``"<camera>@<pixels>"`` (``agentview@256``).

    Attributes:
        step_s: one fast, state-only control step (physics + controller + observation).
        expert_s: the scripted expert's (or an oracle's) action on top of the step.
        reset_s: a hard reset with a new seed (an official start's snapshot; a demo's start).
        build_s: building one more env in a process that has built one.
        first_build_s: the first env of a process (imports, robosuite's first make).
        restore_s: restoring a snapshot of the env's loaded model (by family).
        switch_s: restoring a snapshot of another model (compile or copy of that model).
        render_s: one camera image.
        act_a_s, act_b_s: in-process policy ``act`` on B envs costs ``act_a_s + B act_b_s``.
        verify_step_s: one step of verification (prefix replay, expert suffix, zero actions),
            all in: measured ``verified_set`` time over its steps (by family).
        grad_step_s: one BC / fine-tune gradient step (``crest_mlp``, batch 256, CPU, 1 thread).
        bc_call_s: a ``train_bc`` call's fixed cost (optimizer, tensors) beside its steps.
        ppo_step_s: one PPO minibatch step of residual RL (assumed = ``grad_step_s`` unless set).
        pool_start_s: starting a process pool of workers (spawn, imports), in parallel.
        policy_first_s: the process's first LeRobot policy build (imports LeRobot).
        policy_build_s: building (or loading) another one.
    """

    step_s: Mapping[str, float]
    expert_s: Mapping[str, float]
    reset_s: Mapping[str, float]
    build_s: Mapping[str, float]
    first_build_s: Mapping[str, float]
    restore_s: Mapping[str, float]
    switch_s: float
    render_s: Mapping[str, float]
    act_a_s: float
    act_b_s: float
    grad_step_s: float
    verify_step_s: Mapping[str, float] | None = None
    bc_call_s: float = 0.0
    ppo_step_s: float | None = None
    pool_start_s: float = 6.0
    policy_first_s: float = 0.0
    policy_build_s: float = 0.0

    def act_s(self, batch: int) -> float:
        """In-process ``act`` on ``batch`` envs, seconds."""
        return self.act_a_s + batch * self.act_b_s


FIRST_COSTS = ("first_build_s", "policy_first_s")
"""Once-per-process costs: only a process's first measurement sees them."""


def mean_costs(a: UnitCosts, b: UnitCosts) -> UnitCosts:
    """The field-wise mean of two measurements of the unit costs (mappings key by key).

    ``FIRST_COSTS`` are ``a``'s: a second measurement in the same process cannot see them.
    """
    out = {}
    for f in dataclasses.fields(UnitCosts):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in FIRST_COSTS:
            out[f.name] = x
        elif isinstance(x, Mapping):
            out[f.name] = {k: (x[k] + y[k]) / 2 for k in x}
        elif x is None or y is None:
            out[f.name] = x if y is None else y
        else:
            out[f.name] = (x + y) / 2
    return UnitCosts(**out)


REFERENCE_UNITS = UnitCosts(
    # the quiet-box step costs of benchmarks/RESULTS.md (2026-12-14 05:31, load 0.5-1.0)
    step_s={"robosuite": 2.59e-3, "libero": 4.19e-3},
    # this session's median expert / step and verification / step ratios (2026-12-21, four
    # runs at load 3-6) times those quiet steps: about 0.33 / 0.6 and 1.07 / 1.0
    expert_s={"robosuite": 0.85e-3, "libero": 2.5e-3},
    verify_step_s={"robosuite": 2.77e-3, "libero": 4.2e-3},
    # docs/DESIGN.md facts (stock robosuite 1.4.0): hard reset 0.26 s / 1 s, env build
    # 0.2 s / 0.8-1 s, the first make of a process 3.5 s
    reset_s={"robosuite": 0.26, "libero": 1.0},
    build_s={"robosuite": 0.2, "libero": 0.9},
    first_build_s={"robosuite": 3.5, "libero": 3.5},
    # RESULTS.md quiet run: restore 0.18 ms, a restore that recompiles 207 ms; LIBERO's
    # restore: this session's lowest (0.35 ms)
    restore_s={"robosuite": 0.18e-3, "libero": 0.35e-3},
    switch_s=0.207,
    # RESULTS.md libero_object/0 renders (2026-12-14 04:23, OSMesa, load 1.6-2.1): agentview
    # 69 ms at 128 px, 82 ms at 256 px (224 px: between), wrist at 256 px 141 - 82 = 59 ms
    render_s={
        "agentview@128": 0.069,
        "agentview@224": 0.079,
        "agentview@256": 0.082,
        "wrist@256": 0.059,
    },
    # RESULTS.md quiet run: crest_mlp act 0.45 ms (B = 1), 0.61 ms (B = 8)
    act_a_s=0.427e-3,
    act_b_s=0.023e-3,
    # this session's lowest measurements (load 3.7): a BC step, a train_bc call, LeRobot
    grad_step_s=18.9e-3,
    bc_call_s=3.4e-3,
    policy_first_s=18.4,
    policy_build_s=5.2e-3,
    pool_start_s=6.0,
)
"""Unit costs of a quiet box of this kind, each with its source: the step costs, act,
restores and renders measured on a quiet box (benchmarks/RESULTS.md, docs/DESIGN.md); the
rest this session's lowest or ratio-scaled values (not measured quiet). ``--units reference``
prints (b) with them."""


@dataclass(frozen=True)
class TaskShape:
    """What a task's demos and horizon look like (not in the config).

    Attributes:
        task: the task name (``lift``, ``libero_10/3``).
        demo_len: mean control steps of a demo (L).
        horizon: the task's horizon, control steps (H: official starts, full-horizon control).
        verified_frac: the fraction of candidates the validity filter keeps.
        model_per_demo: whether every demo and seeded start has its own model XML (lift
            samples its cube size at build: True; LIBERO: one model per task).
        file_demos: demos in a user's file, all replayed when read (0: scripted demos).
    """

    task: str
    demo_len: float
    horizon: int
    verified_frac: float = 1.0
    model_per_demo: bool = False
    file_demos: int = 0


@dataclass(frozen=True)
class Rates:
    """Assumed outcomes, which set how long rollouts run (not in the config).

    Attributes:
        policy_success: the policy's success rate over the CREST grid (clean and perturbed).
        start_success: the policy's success rate from official starts.
        oracle_success: the tracking oracle's success rate from perturbed states.
        stretch: steps to success over the expert's remaining steps (policy and oracle).
        collect_stretch: the same for the training episodes (a noisy expert or policy from
            perturbed resets).
        straggler: g, a lockstep batch's length over its jobs' mean length (the batch runs
            until its longest job ends).
        demo_cached: the scripted demos come from the demo cache (no recording).
    """

    policy_success: float = 0.7
    start_success: float = 0.9
    oracle_success: float = 0.8
    stretch: float = 1.3
    collect_stretch: float = 1.3
    straggler: float = 2.0
    demo_cached: bool = False


@dataclass(frozen=True)
class Serving:
    """Where the policy acts.

    Attributes:
        remote: behind servers (True) or in this process (False).
        chunk: K, actions per inference (a request's chunk; OpenVLA-OFT: 8).
        cameras: images each inference needs, ``"<camera>@<pixels>"``, rendered on query.
        latency_s: seconds per request, server side plus network (remote only).
        servers: M servers.
        server_concurrency: requests one server answers at once at that latency.
        client_inflight: requests the client keeps in flight (None: as many as envs ask;
            today's client: 1, one URL).
        overlap: the rollout steps envs with queued actions while other envs' requests are
            in flight, so a lockstep phase costs max(env, policy) instead of their sum (the
            overlapped acting under way in ``policies.remote``; not in the tables).
    """

    remote: bool = False
    chunk: int = 1
    cameras: tuple[str, ...] = ()
    latency_s: float = 0.1
    servers: int = 1
    server_concurrency: int = 1
    client_inflight: int | None = None
    overlap: bool = False

    def concurrency(self) -> int:
        """C: requests in flight at once."""
        c = self.servers * self.server_concurrency
        return c if self.client_inflight is None else min(c, self.client_inflight)


@dataclass(frozen=True)
class Scale:
    """The CPU side.

    Attributes:
        workers: N worker processes (cores).
        efficiency: e, speed-up per added worker (measured 0.83-0.87 on this box).
        parallel: phase -> parallel fraction p (``TODAY`` or ``POOLED``).
        envs_per_worker: lockstep envs per worker; the audit's batch is
            B = max(audit.n_envs, N x envs_per_worker).
    """

    workers: int = 1
    efficiency: float = 0.85
    parallel: Mapping[str, float] = field(default_factory=lambda: dict(TODAY))
    envs_per_worker: int = 1

    def speedup(self, n: int) -> float:
        """S(n) = 1 + (n - 1) e for n >= 1 workers."""
        return 1.0 + (max(1, n) - 1) * self.efficiency


@dataclass
class Work:
    """The counted work of one phase of one task (sums over its jobs).

    Attributes:
        env_steps: control steps (rollouts, episodes, demo recording and replay).
        verify_steps: control steps of the verification (at ``verify_step_s``).
        expert_steps: steps whose action the scripted expert or an oracle computes.
        acting_steps: steps whose action the policy computes.
        acting_jobs: rollouts / episodes the policy acts in.
        jobs: rollouts / episodes / candidates (the phase's parallel units).
        resets, restores, switches, builds: hard resets, restores of the loaded model,
            restores of another model, env builds.
        pool_starts: process pools started (only counted with N > 1 workers).
        grad_steps, ppo_steps: gradient steps (BC / fine-tune; PPO minibatches).
        bc_calls: ``train_bc`` calls (base BC, each fine-tuning).
        policy_builds: LeRobot policies built or loaded (the base; each later chain's reload).
        lockstep: the policy acts once per lockstep step on a batch of ``batch`` envs.
        batch: B.
    """

    env_steps: float = 0.0
    verify_steps: float = 0.0
    expert_steps: float = 0.0
    acting_steps: float = 0.0
    acting_jobs: float = 0.0
    jobs: float = 0.0
    resets: float = 0.0
    restores: float = 0.0
    switches: float = 0.0
    builds: float = 0.0
    pool_starts: float = 0.0
    grad_steps: float = 0.0
    ppo_steps: float = 0.0
    bc_calls: float = 0.0
    policy_builds: float = 0.0
    lockstep: bool = False
    batch: int = 1

    def __add__(self, other: Work) -> Work:
        out = Work(lockstep=self.lockstep or other.lockstep, batch=max(self.batch, other.batch))
        for f in dataclasses.fields(Work):
            if f.name not in ("lockstep", "batch"):
                setattr(out, f.name, getattr(self, f.name) + getattr(other, f.name))
        return out

    def scaled(self, k: float) -> Work:
        """This work ``k`` times (k runs of the same phase)."""
        out = dataclasses.replace(self)
        for f in dataclasses.fields(Work):
            if f.name not in ("lockstep", "batch"):
                setattr(out, f.name, getattr(self, f.name) * k)
        return out


# ------------------------------------------------------------------ job counts from a config
def grid_size(a) -> int:
    """Rollouts per matched state: the clean job + ``n_seeds`` per perturbed sigma."""
    return 1 + len(a.sigmas) * a.n_seeds


def audit_job_counts(a, states: int, base: bool, reached: int = 0) -> dict[str, int]:
    """One stage's audit jobs of one task (``auditor.stage_jobs``), by kind.

    Args:
        a: the audit config (``AuditConfig``: sigmas, n_seeds, official_starts, start_sigmas,
            full_horizon).
        states: the task's matched verified states.
        base: the base stage (adds the full-horizon control).
        reached: policy-reached states (``audit.policy_reached``).

    Returns:
        ``official`` (starts x (1 + start sigmas)), ``crest`` (states x grid), ``reached``
        (reached x grid), ``full_horizon`` (states x (1 + n_seeds): sigma 0 and auc_upper).
    """
    return {
        "official": a.official_starts * (1 + len(a.start_sigmas)),
        "crest": states * grid_size(a),
        "reached": reached * grid_size(a),
        "full_horizon": states * (1 + a.n_seeds) if base and a.full_horizon else 0,
    }


def oracle_job_count(a, states: int) -> int:
    """Oracle rollouts of one task: every oracle from every (state, sigma, seed)."""
    return len(a.oracles) * states * grid_size(a)


def candidate_counts(cfg) -> dict[str, int]:
    """Candidates per task: ``audit`` (n_audit x phases), ``train`` (n_train x phases, when
    stages train: their reset states)."""
    phases = len(cfg.audit.phases)
    trains = cfg.stages > 0
    return {"audit": cfg.demos.n_audit * phases, "train": cfg.demos.n_train * phases * trains}


def study_counts(cfg, n_arms: int) -> dict[str, int]:
    """Stage counts of a run: ``audits`` (base + stages x arms x seeds) and ``trainings``."""
    trainings = cfg.stages * n_arms * cfg.train_seeds
    return {"audits": 1 + trainings, "trainings": trainings}


def verified_states(candidates: int, frac: float) -> int:
    """Verified states out of ``candidates`` at a kept fraction (rounded to the nearest)."""
    return int(math.floor(candidates * frac + 0.5))


# ------------------------------------------------------------------ per-phase work of a task
def _remaining(shape: TaskShape, phases: Sequence[float]) -> float:
    """Mean expert remaining steps (1 - tau) L over ``phases``."""
    return sum((1.0 - p) * shape.demo_len for p in phases) / len(phases)


def _mean_steps(success: float, to_success: float, horizon: float) -> float:
    """Mean rollout length: success at ``to_success`` (capped at the horizon), else the horizon."""
    return success * min(to_success, horizon) + (1.0 - success) * horizon


def demo_work(cfg, shape: TaskShape, rates: Rates) -> Work:
    """Demos: a user's file replayed when read, or scripted demos recorded (unless cached)."""
    L = shape.demo_len
    if shape.file_demos:
        n = shape.file_demos
        return Work(env_steps=n * L, jobs=n, resets=n, builds=1)
    if rates.demo_cached:
        return Work()
    n = cfg.demos.n_train + cfg.demos.n_audit
    return Work(env_steps=n * L, expert_steps=n * L, jobs=n, resets=n, builds=1)


def verification_work(cfg, shape: TaskShape) -> Work:
    """Prefix replay to every phase (once per demo), expert suffix and zero-action per candidate.

    Per demo: one restore of its start (another model where each demo has its own),
    max(tau) L replay steps; per candidate: two restores, the suffix (1 - tau) L steps and
    ``zero_steps`` zero actions (both stop at success: a valid suffix succeeds near its end).
    """
    a, L = cfg.audit, shape.demo_len
    demos = cfg.demos.n_audit + (cfg.demos.n_train if cfg.stages > 0 else 0)
    per_demo = max(a.phases) * L + sum((1.0 - p) * L for p in a.phases)
    cands = demos * len(a.phases)
    steps = demos * per_demo + cands * a.zero_steps
    switches = demos if shape.model_per_demo else 0
    return Work(
        verify_steps=steps,
        jobs=cands,
        restores=demos + 2 * cands - switches,
        switches=switches,
    )


def official_start_work(cfg) -> Work:
    """Official starts: a hard reset per seeded start (its snapshot)."""
    n = cfg.audit.official_starts
    return Work(resets=n, jobs=n)


def base_bc_work(cfg, trains_base: bool = True) -> Work:
    """The base policy's BC (``policy.bc_steps``) and its build, when it is trained here."""
    if not trains_base:
        return Work()
    return Work(grad_steps=cfg.policy.bc_steps, bc_calls=1, policy_builds=1)


def oracle_work(cfg, shape: TaskShape, rates: Rates, states: int) -> Work:
    """Oracles (``audit.oracles``) from every (state, sigma, seed), in one env, state-major.

    The suffix oracle replays the demo's remaining (1 - tau) L actions open loop; the
    tracking oracle servoes (expert-like cost per step) for up to remaining + buffer steps.
    """
    a = cfg.audit
    rem = _remaining(shape, a.phases)
    jobs = states * grid_size(a)
    work = Work()
    for kind in a.oracles:
        if kind == "oracle_suffix":
            w = Work(env_steps=jobs * rem, jobs=jobs)
        else:
            steps = _mean_steps(rates.oracle_success, rem * rates.stretch, rem + a.buffer_steps)
            w = Work(env_steps=jobs * steps, expert_steps=jobs * steps, jobs=jobs)
        models = states if shape.model_per_demo else 0
        w.restores, w.switches = jobs - models, models
        work = work + w
    return work


def audit_work(
    cfg,
    shape: TaskShape,
    rates: Rates,
    states: int,
    base: bool,
    batch: int,
    reached: int = 0,
) -> Work:
    """One stage's audit of one task: official starts, the CREST grid, the full-horizon control.

    Rollout lengths: a success at ``stretch`` x the expert's remaining steps (official starts:
    x L), else the horizon (``remaining`` mode: remaining + buffer; ``full``: H).
    """
    a, L, H = cfg.audit, shape.demo_len, shape.horizon
    n = audit_job_counts(a, states, base, reached)
    rem = _remaining(shape, a.phases)
    crest_h = H if a.horizon_mode == "full" else rem + a.buffer_steps
    p, r = rates.policy_success, rates.stretch
    steps = (
        n["official"] * _mean_steps(rates.start_success, L * r, H)
        + (n["crest"] + n["reached"]) * _mean_steps(p, rem * r, crest_h)
        + n["full_horizon"] * _mean_steps(p, rem * r, H)
    )
    jobs = sum(n.values())
    models = (states + n["official"]) if shape.model_per_demo else 1
    switches = models + batch if shape.model_per_demo else 0
    return Work(
        env_steps=steps,
        acting_steps=steps,
        acting_jobs=jobs,
        jobs=jobs,
        restores=jobs - switches,
        switches=switches,
        builds=batch,
        pool_starts=1,
        lockstep=True,
        batch=batch,
    )


def collection_work(algo, shape: TaskShape, rates: Rates, phases: Sequence[float]) -> Work:
    """One training stage's data collection on one task (``algo``: the arm's algo config).

    ``dart`` / ``dagger`` / ``filtered_bc``: episodes from perturbed reset states (CREST
    resets at ``algo.reset_phases`` or the audit phases; the demos' starts for
    ``initial_states``; a mix for ``mixed``) until ``n_episodes`` or the label budget;
    ``bc``: fresh demos until the label budget (or n_episodes); ``residual_rl``:
    ``rl_frames`` (whole batches) policy steps, PPO minibatches on top.
    """
    name, L = algo.name, shape.demo_len
    if name == "bc":
        n = math.ceil(algo.label_budget / L) if algo.label_budget else algo.n_episodes
        return Work(env_steps=n * L, expert_steps=n * L, jobs=n, resets=n, builds=1)
    if name == "residual_rl":
        batches = math.ceil(algo.rl_frames / algo.rl_frames_per_batch)
        frames = batches * algo.rl_frames_per_batch
        per_batch = algo.ppo_epochs * math.ceil(algo.rl_frames_per_batch / algo.ppo_minibatch)
        ep = _remaining(shape, list(algo.reset_phases) or phases) + algo.buffer_steps
        return Work(
            env_steps=frames,
            acting_steps=frames,
            acting_jobs=frames / ep,
            jobs=frames / ep,
            restores=frames / ep,
            builds=1,
            ppo_steps=batches * per_batch,
        )
    crest_rem = _remaining(shape, list(algo.reset_phases) or phases)
    frac_initial = {"crest": 0.0, "initial_states": 1.0, "mixed": algo.mixed_initial_fraction}
    rem = frac_initial[algo.resets] * L + (1 - frac_initial[algo.resets]) * crest_rem
    policy_acts = name in ("filtered_bc", "dagger")
    success = rates.policy_success if name == "filtered_bc" else 1.0
    per_ep = _mean_steps(success, rem * rates.collect_stretch, rem + algo.buffer_steps)
    episodes = float(algo.n_episodes)
    if algo.label_budget:
        kept = per_ep * (success if name == "filtered_bc" else 1.0)
        episodes = min(episodes, math.ceil(algo.label_budget / kept))
    steps = episodes * per_ep
    acting = steps
    if name == "dagger":  # round 1: beta; the learner acts on the (1 - beta) share
        acting = steps * (1.0 - getattr(algo, "beta", 1.0))
    return Work(
        env_steps=steps,
        expert_steps=steps if name in ("dart", "dagger") else 0.0,
        acting_steps=acting if policy_acts else 0.0,
        acting_jobs=episodes if policy_acts else 0.0,
        jobs=episodes,
        restores=episodes,
        builds=1,
    )


def finetune_work(algo) -> Work:
    """One stage's fine-tuning: ``finetune_steps`` BC steps (residual RL: none, PPO instead)."""
    if algo.name == "residual_rl":
        return Work()
    return Work(grad_steps=algo.finetune_steps, bc_calls=1)


def run_work(
    cfg,
    shapes: Mapping[str, TaskShape],
    rates: Rates,
    arms: Mapping[str, object],
    batch: int | None = None,
    trains_base: bool = True,
    reached: int = 0,
) -> dict[str, dict[str, Work]]:
    """Every phase's work of every task of a run: ``{task: {phase: Work}}``.

    Args:
        cfg: the run's config (``crest_train.config.Config`` or an object with its fields).
        shapes: task -> its shape (every task of the run).
        rates: assumed outcomes.
        arms: arm name -> its algo config (``plugins.arm_algos(cfg)``).
        batch: B, lockstep envs of the audit (None: ``audit.n_envs``).
        trains_base: the base policy is trained here (BC).
        reached: policy-reached states per task.
    """
    b = batch or cfg.audit.n_envs
    counts = study_counts(cfg, len(arms))
    reached = reached if cfg.audit.policy_reached else 0
    out = {}
    for task, shape in shapes.items():
        states = verified_states(candidate_counts(cfg)["audit"], shape.verified_frac)
        w = {
            "demos": demo_work(cfg, shape, rates),
            "verification": verification_work(cfg, shape),
            "official_starts": official_start_work(cfg),
            "base_bc": base_bc_work(cfg, trains_base),
            "oracles": oracle_work(cfg, shape, rates, states),
            "audit_base": audit_work(cfg, shape, rates, states, True, b, reached),
        }
        re_audit = audit_work(cfg, shape, rates, states, False, b, reached)
        if len(shapes) == 1:  # one task: its envs and pool outlive the stages
            re_audit.builds = re_audit.pool_starts = 0
        w["audit_stages"] = re_audit.scaled(counts["trainings"])
        collect, tune = Work(), Work()
        for algo in arms.values():
            k = cfg.stages * cfg.train_seeds
            collect = collect + collection_work(algo, shape, rates, cfg.audit.phases).scaled(k)
            tune = tune + finetune_work(algo).scaled(k)
        chains = len(arms) * cfg.train_seeds if cfg.stages else 0
        if trains_base and chains > 1:  # every chain after the first reloads the base
            tune.policy_builds += chains - 1
        w["collection"], w["finetune"] = collect, tune
        out[task] = w
    return out


# ------------------------------------------------------------------ seconds
def phase_seconds(
    work: Work,
    costs: UnitCosts,
    serving: Serving,
    scale: Scale,
    phase: str,
    task: str,
    straggler: float = 1.0,
) -> dict[str, float]:
    """Wall seconds of one phase of one task: ``env``, ``policy``, ``grad`` and ``total``.

    Args:
        work: the phase's counted work.
        costs: unit costs.
        serving: where the policy acts.
        scale: workers, their efficiency and the phase's parallel fraction.
        phase: the phase's name (a key of ``scale.parallel``).
        task: the task (its :func:`family` picks the unit costs).
        straggler: g, lockstep batch length over its jobs' mean (``Rates.straggler``).

    See the module docstring for the formulas.
    """
    fam = family(task)
    p = float(scale.parallel.get(phase, 0.0))
    units = work.batch if work.lockstep else max(1.0, work.jobs)
    n = int(min(scale.workers, units)) if p > 0 else 1
    g_env = straggler if work.lockstep and n > 1 else 1.0
    K = max(1, serving.chunk)
    requests = 0.0
    if work.acting_steps:
        requests = work.acting_steps / K + work.acting_jobs * (K - 1) / (2 * K)
    renders = requests * sum(costs.render_s[c] for c in serving.cameras)
    verify = costs.verify_step_s or costs.step_s
    w_env = (
        work.env_steps * costs.step_s[fam]
        + work.verify_steps * verify[fam]
        + work.expert_steps * costs.expert_s[fam]
        + work.resets * costs.reset_s[fam]
        + work.restores * costs.restore_s[fam]
        + work.switches * costs.switch_s
        + work.builds * costs.build_s[fam]
        + renders
    )
    env = w_env * ((1.0 - p) + p * g_env / scale.speedup(n))
    if n > 1:
        env += work.pool_starts * costs.pool_start_s
    policy = 0.0
    if work.acting_steps and work.lockstep:
        refills = straggler * work.env_steps / work.batch / K
        if serving.remote:
            alive = work.batch / straggler
            policy = refills * math.ceil(alive / serving.concurrency()) * serving.latency_s
        else:
            policy = refills * costs.act_s(work.batch)
    elif work.acting_steps and serving.remote:
        policy = requests * serving.latency_s * ((1.0 - p) + p / min(serving.concurrency(), n))
    elif work.acting_steps:
        policy = work.acting_steps / K * costs.act_s(1)
    ppo = costs.ppo_step_s if costs.ppo_step_s is not None else costs.grad_step_s
    grad = work.grad_steps * costs.grad_step_s + work.ppo_steps * ppo
    grad += work.bc_calls * costs.bc_call_s + work.policy_builds * costs.policy_build_s
    if serving.remote:  # the served policy is trained elsewhere (algo.finetune=external)
        grad = 0.0
    acting = max(env, policy) if serving.overlap and work.lockstep else env + policy
    return {"env": env, "policy": policy, "grad": grad, "total": acting + grad}


def predict(
    works: Mapping[str, Mapping[str, Work]],
    costs: UnitCosts,
    serving: Serving,
    scale: Scale,
    rates: Rates,
    first_build: bool = True,
) -> dict[str, dict[str, float]]:
    """Wall seconds per phase, summed over tasks (tasks run one after the other).

    Returns:
        ``{phase: {env, policy, grad, total}}`` plus ``"all"`` (the sums); the first env of
        the process (``first_build_s``) is the ``setup`` phase when ``first_build``.
    """
    keys = ("env", "policy", "grad", "total")
    out: dict[str, dict[str, float]] = {p: dict.fromkeys(keys, 0.0) for p in PHASES}
    for task, phases in works.items():
        for phase, work in phases.items():
            s = phase_seconds(work, costs, serving, scale, phase, task, rates.straggler)
            for k, v in s.items():
                out[phase][k] += v
    if first_build and works:
        first = costs.first_build_s[family(next(iter(works)))]
        out["setup"]["env"] += first
        out["setup"]["total"] += first
    builds = any(p.get("base_bc", Work()).policy_builds for p in works.values())
    if builds and not serving.remote:
        out["base_bc"]["grad"] += costs.policy_first_s
        out["base_bc"]["total"] += costs.policy_first_s
    out["all"] = {k: sum(out[p][k] for p in PHASES) for k in keys}
    return out


def counted(works: Mapping[str, Mapping[str, Work]]) -> dict[str, Work]:
    """The work per phase summed over tasks."""
    out = {p: Work() for p in PHASES}
    for phases in works.values():
        for p, w in phases.items():
            out[p] = out[p] + w
    return out


# ------------------------------------------------------------------ the two studies
LIBERO_SUITES = {
    # suite: (assumed mean demo length L of LIBERO's HDF5 demos, OFT's step limit H)
    "libero_spatial": (120, 220),
    "libero_object": (150, 280),
    "libero_goal": (150, 300),
    "libero_10": (280, 520),
}
"""Paper-scale audit task shapes. H: ``envs.libero_eval.TASK_MAX_STEPS`` (OFT's limits); L:
an assumption (not measured here: LIBERO's demo files are not on this box), about 55-60 % of
the longest demo OFT's eval script names (193 / 254 / 270 / 505)."""

PAPER_STATES = 351
"""Matched late-phase states over the 40 tasks (the paper's Table XIV, main seed)."""


@dataclass(frozen=True)
class Study:
    """A named workload: its config, task shapes, arms and assumed outcomes."""

    name: str
    cfg: object
    shapes: dict[str, TaskShape]
    arms: dict[str, object]
    rates: Rates
    trains_base: bool = True
    reached: int = 0


def paper_study(cfg) -> Study:
    """The paper-scale audit: 4 LIBERO suites x 10 tasks, ``audit=paper``, stages=0.

    ``cfg``: the composed ``task=libero_10 audit=paper stages=0 demos.n_audit=6
    audit.official_starts=5`` (6 demos x 2 late phases = 12 candidates per task; the kept
    fraction 351 / 480 gives the paper's 351 matched states; 5 official starts per task as
    the paper; LIBERO's 50 file demos per task replayed when read; the policy-reached probe
    at ~5 states per task, its harvest not counted).
    """
    cands = candidate_counts(cfg)["audit"] * 40
    frac = PAPER_STATES / cands
    shapes = {
        f"{suite}/{i}": TaskShape(f"{suite}/{i}", L, H, frac, False, file_demos=50)
        for suite, (L, H) in LIBERO_SUITES.items()
        for i in range(10)
    }
    # the paper's three-seed pooled rates: clean ~0.97, sigma .01/.03/.1/.2 ~0.87/.62/.33/.13
    grid = (0.97 + 3 * (0.87 + 0.62 + 0.33 + 0.13)) / 13
    rates = Rates(policy_success=grid, start_success=0.97, stretch=1.0)
    return Study("paper-scale audit", cfg, shapes, {}, rates, trains_base=False, reached=5)


def compare_study(cfg, arms: dict, lift_len: float) -> Study:
    """``+experiment=compare_interventions``: suite_default's 4 tasks, 9 arms x 3 seeds.

    Task shapes: the measured lift demo length for all four tasks (stack, pick_place_can and
    door demos are longer; an assumption), horizon 150 (``lift``'s; an assumption for the
    others), every candidate verified (lift keeps 100 % here).
    """
    shapes = {
        t: TaskShape(t, lift_len, 150, 1.0, model_per_demo=True)
        for t in ("lift", "stack", "pick_place_can", "door")
    }
    return Study("compare_interventions", cfg, shapes, arms, Rates(policy_success=0.9))


def servings(latency_s: float) -> dict[str, Serving]:
    """The table's columns: the policy in-process (``crest_mlp``, state), or an OpenVLA-OFT-like
    server (chunks of 8, agentview + wrist at 256 px per request) on M = 1, 4, 8 servers."""
    oft = {"remote": True, "chunk": 8, "cameras": ("agentview@256", "wrist@256")}
    return {
        "in-process": Serving(),
        **{
            f"M={m}": Serving(**oft, latency_s=latency_s, servers=m, client_inflight=None)
            for m in (1, 4, 8)
        },
    }


def table(
    study: Study,
    costs: UnitCosts,
    latency_s: float,
    workers: Sequence[int],
    parallel: Mapping[str, float],
    efficiency: float,
) -> dict[tuple[int, str], dict[str, dict[str, float]]]:
    """``{(N, column): predict(...)}`` over workers N and the :func:`servings` columns."""
    out = {}
    for n in workers:
        scale = Scale(n, efficiency, dict(parallel))
        batch = max(study.cfg.audit.n_envs, n * scale.envs_per_worker)
        works = run_work(
            study.cfg,
            study.shapes,
            study.rates,
            study.arms,
            batch,
            study.trains_base,
            study.reached,
        )
        for col, serving in servings(latency_s).items():
            out[(n, col)] = predict(works, costs, serving, scale, study.rates)
    return out


def fmt_s(s: float) -> str:
    """Seconds as a short duration: 45 s, 12 min, 3.4 h, 2.1 d."""
    if s < 120:
        return f"{s:.0f} s"
    if s < 2 * 3600:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} d"


# =============================================================================== (a) unit costs
QUICK = {"rounds": 2, "steps": 25, "demos": 2, "reps": 15, "renders": 4, "grad": 30}
DEFAULT = {"rounds": 4, "steps": 50, "demos": 4, "reps": 100, "renders": 8, "grad": 100}
MEASURED_TASKS = {"robosuite": "lift", "libero": "libero_object/0"}
RENDERS = (("agentview", 128), ("agentview", 224), ("agentview", 256), ("wrist", 256))


def _median(xs: Sequence[float]) -> float:
    import statistics

    return statistics.median(xs)


def _timed(fn, *args, **kwargs) -> tuple[object, float]:
    import time

    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def measure_units(size: dict) -> tuple[UnitCosts, dict]:
    """Measure every unit cost on this machine; returns them and what else was seen.

    The extra dict holds demo lengths per family, the verification check (measured against
    the step model), the cached-model switch and the state-only observation's cost.
    """
    import sys
    import time
    from pathlib import Path

    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import robosuite  # noqa: F401  (imports are not an env build: outside the timings)
    import throughput  # noqa: E402  (the step and inference timers, reused)

    import crest_train.envs.libero_env  # noqa: F401
    from crest_train.datasets.generate import bc_arrays, record_expert_demo
    from crest_train.envs import ENV_STATE_KEY, STATE_KEY
    from crest_train.envs.robosuite_env import clear_shared_models
    from crest_train.states.verified import verified_set
    from crest_train.tasks import make_env, make_expert

    first, build, reset, step, expert, restore, verify = {}, {}, {}, {}, {}, {}, {}
    extra: dict = {"demo_len": {}, "verify": {}, "stock_s": {}}
    demos_of: dict = {}
    for fam, task in MEASURED_TASKS.items():
        env, first[fam] = _timed(make_env, task)
        builds = [_timed(make_env, task) for _ in range(2)]
        build[fam] = _median([t for _, t in builds])
        for e, _ in builds:
            e.close()
        c = throughput.step_cost(task, size["rounds"], size["steps"])
        step[fam] = c["fast"] / 1e3
        extra["stock_s"][fam] = c["stock"] / 1e3
        resets = [_timed(env.reset, seed=10_000 + i)[1] for i in range(3)]
        reset[fam] = _median(resets)
        demos, per_step = [], []
        ex = make_expert(task)
        for s in range(size["demos"]):
            env.reset(seed=s)  # a hard reset, timed apart; the demo's reset then restores it
            demo, t = _timed(record_expert_demo, env, ex, s, f"demo_{s}")
            if demo is None:
                continue
            demos.append(demo)
            per_step.append(t / demo.length)
        demos_of[fam] = demos
        extra["demo_len"][fam] = sum(d.length for d in demos) / len(demos)
        expert[fam] = max(0.0, _median(per_step) - step[fam])
        # verification: the run's candidate build and checks, against the step model
        phases = (0.0, 0.25, 0.5, 0.75)
        clear_shared_models()
        venv = make_env(task)
        (cands, verdicts, kept), t = _timed(verified_set, venv, demos, phases, 10, False)
        steps = sum(
            max(phases) * d.length + sum((1 - p) * d.length for p in phases) + 10 * len(phases)
            for d in demos
        )
        extra["verify"][fam] = {"s": t, "cands": len(cands), "kept": len(kept), "steps": steps}
        verify[fam] = t / steps
        snap = cands[-1].state
        venv.restore(snap)
        restore[fam] = _median([_timed(venv.restore, snap)[1] for _ in range(size["reps"])])
        venv.close()
        env.close()
    # another model's snapshot (lift: each demo its own cube size): compile, then cached switch
    lift = demos_of["robosuite"]
    clear_shared_models()
    env = make_env("lift")
    env.restore(lift[0].init_snapshot)
    cold = [_timed(env.restore, d.init_snapshot)[1] for d in lift[1:]]
    warm = [_timed(env.restore, d.init_snapshot)[1] for d in lift for _ in range(2)]
    env.close()
    extra["switch_cached_s"] = _median(warm)
    # renders (libero_object/0, robosuite's look) and the observation with and without images
    from crest_train.envs import cameras

    env = make_env("libero_object/0", cameras=("agentview", "wrist"), camera_size=256)
    env.reset(seed=0)
    env.observation()  # the GL context
    render: dict[str, float] = {}
    for cam, px in RENDERS:
        cid = env.sim.model.camera_name2id(cameras.robosuite_camera(cam))
        cameras.render_rgb(env.sim, cid, px, px)  # warm (a context per size)
        times = []
        for _ in range(size["renders"]):
            t0 = time.perf_counter()
            cameras.render_rgb(env.sim, cid, px, px)
            times.append(time.perf_counter() - t0)
        render[f"{cam}@{px}"] = _median(times)
    obs_img = _median([_timed(env.observation)[1] for _ in range(size["renders"])])
    obs_state = _median([_timed(env.observation, images=False)[1] for _ in range(20)])
    extra["obs_images_s"], extra["obs_state_s"] = obs_img, obs_state
    env.close()
    # the policy: crest_mlp act on 1 and 8 envs; a BC gradient step (batch 256)
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    data = bc_arrays(lift, (STATE_KEY, ENV_STATE_KEY))
    policy, policy_first = _timed(POLICIES.make, "crest_mlp", data=data, seed=0)
    _, policy_build = _timed(POLICIES.make, "crest_mlp", data=data, seed=1)
    obs_pool = [{k: v[t] for k, v in d.obs.items()} for d in lift for t in (0, 20)]
    inf = {
        r["B"]: r["batched"] / 1e3
        for r in throughput.inference(policy, obs_pool, [1, 8], size["reps"])
    }
    b = max(0.0, (inf[8] - inf[1]) / 7)
    train_bc(policy, data, steps=5, progress=False)  # warm-up
    _, t_short = _timed(train_bc, policy, data, steps=5, progress=False)
    _, t = _timed(train_bc, policy, data, steps=size["grad"], progress=False)
    per_grad = (t - t_short) / (size["grad"] - 5)
    costs = UnitCosts(
        step_s=step,
        expert_s=expert,
        reset_s=reset,
        build_s=build,
        first_build_s=first,
        restore_s=restore,
        switch_s=_median(cold),
        render_s=render,
        act_a_s=inf[1] - b,
        act_b_s=b,
        grad_step_s=per_grad,
        verify_step_s=verify,
        bc_call_s=max(0.0, t_short - 5 * per_grad),
        policy_first_s=policy_first,
        policy_build_s=policy_build,
    )
    extra["act_s"] = inf
    extra["grad_steps"] = size["grad"]
    return costs, extra


# =============================================================================== (c) the check
CHECKS = {
    "smoke": ["+experiment=smoke"],
    "small": [
        "+experiment=dart_recovery",
        "demos.n_train=12",
        "demos.n_audit=4",
        "policy.bc_steps=600",
        "audit.official_starts=10",
        "algo.n_episodes=40",
        "algo.finetune_steps=400",
    ],
}
"""The checked runs: config overrides (``progress=false`` is added)."""

WRAPPED = {
    "setup": ["crest_train.taskrun:TaskRun.check_view"],
    "demos": ["crest_train.datasets.prepare:prepare_demos"],
    "verification": [
        "crest_train.states.verified:verified_set",
        "crest_train.audit.phases:verified_set_on",
    ],
    "official_starts": [
        "crest_train.states.verified:official_starts",
        "crest_train.audit.phases:official_starts_on",
    ],
    "base_bc": ["crest_train.algos.pretrain:base_policy"],
    "oracles": ["crest_train.audit.auditor:run_oracle", "crest_train.audit.phases:oracle_rows_on"],
    "audit": ["crest_train.app:Runner.audit"],
    "collection": [
        "crest_train.algos.resets:ResetStage.collect",
        "crest_train.algos.bc:BC.collect",
    ],
    "finetune": ["crest_train.policies.bc:train_bc"],
    "report": ["crest_train.audit.report:build_report"],
    "claim": ["crest_train.app:Runner.claim"],
}
"""The functions the app calls that the check times, by the phase they are (``train_bc``
inside ``base_policy`` counts as ``base_bc``, the rest of ``base_policy`` as
``base_bc_setup``: building the LeRobot policy, its first import; ``Runner.audit`` of
``0_base`` as ``audit_base``, of other stages as ``audit_stages``). Names the checkout lacks
are skipped (the phase functions moved while this was written: ``audit.phases``)."""


class PhaseClock:
    """Exclusive wall time per phase: time goes to the innermost wrapped call running."""

    def __init__(self):
        import time

        self.now = time.perf_counter
        self.stack: list[str] = []
        self.totals: dict[str, float] = {}
        self.t = self.now()

    def _charge(self) -> None:
        t = self.now()
        top = self.stack[-1] if self.stack else "other"
        self.totals[top] = self.totals.get(top, 0.0) + t - self.t
        self.t = t

    def wrap(self, phase: str, fn):
        import functools

        @functools.wraps(fn)
        def inner(*args, **kwargs):
            name = phase
            if phase == "finetune" and "base_bc_setup" in self.stack:
                name = "base_bc"
            if phase == "base_bc":
                name = "base_bc_setup"
            if phase == "audit":
                stage = args[1] if len(args) > 1 else kwargs.get("stage")
                name = "audit_base" if stage == "0_base" else "audit_stages"
            self._charge()
            self.stack.append(name)
            try:
                return fn(*args, **kwargs)
            finally:
                self._charge()
                self.stack.pop()

        return inner

    def install(self) -> list[str]:
        """Wrap every function of :data:`WRAPPED` where it is looked up at call time.

        Returns:
            The targets wrapped (those the checkout has).
        """
        import importlib

        done = []
        for phase, targets in WRAPPED.items():
            for target in targets:
                mod_name, attr = target.split(":")
                try:
                    obj = importlib.import_module(mod_name)
                    *owners, name = attr.split(".")
                    for o in owners:
                        obj = getattr(obj, o)
                    fn = getattr(obj, name)
                except (ImportError, AttributeError):
                    continue
                setattr(obj, name, self.wrap(phase, fn))
                done.append(target)
        return done


def compose(overrides: Sequence[str]):
    """The validated config of ``overrides`` (as the CLI composes it)."""
    from pathlib import Path

    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    import crest_train
    from crest_train.plugins import register_configs, validated

    register_configs()
    conf = Path(crest_train.__file__).parent / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return validated(hydra_compose(config_name="config", overrides=list(overrides)))


def _child(run_dir: str, out: str, overrides: Sequence[str]) -> int:
    """The checked run, in this fresh process: compose, time the phases, run the app."""
    import json
    import os
    import time
    from pathlib import Path

    t0 = time.perf_counter()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(1)
    cfg = compose(overrides)
    from crest_train.app import Runner

    clock = PhaseClock()
    wrapped = clock.install()
    t_imports = time.perf_counter() - t0
    clock.t = clock.now()
    Runner(cfg, Path(run_dir), "benchmarks/cost_model.py check").run()
    clock._charge()
    totals = dict(clock.totals)
    totals["imports"] = t_imports
    result = {"phases": totals, "wall_s": time.perf_counter() - t0, "wrapped": wrapped}
    Path(out).write_text(json.dumps(result))
    return 0


def run_check(name: str, costs: UnitCosts, lift_len: float) -> dict:
    """Run the checked config in a fresh process; predict it; compare per phase."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    import time
    from pathlib import Path

    from crest_train.plugins import arm_algos

    overrides = [*CHECKS[name], "audit.executor=serial", "progress=false"]
    tmp = Path(tempfile.mkdtemp(prefix="cost_model_check_"))
    run_dir, out = tmp / "run", tmp / "phases.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", CREST_TRAIN_CACHE=str(tmp / "cache"))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", str(run_dir), str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run([*cmd, *overrides], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after, _ = measure_units(QUICK)  # the load moves: the unit costs again, right after
    # a process's first env and LeRobot build happen once: the second measurement keeps (a)'s
    after = dataclasses.replace(after, **{k: getattr(costs, k) for k in FIRST_COSTS})
    units = {"before": costs, "after": after, "mean": mean_costs(costs, after)}
    if proc.returncode:
        raise RuntimeError(f"check run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    measured = json.loads(out.read_text())
    info = json.loads((run_dir / "run_info.json").read_text())
    rows = [json.loads(x) for x in (run_dir / "rows.jsonl").read_text().splitlines() if x]
    cfg = compose(overrides)
    arms = arm_algos(cfg)
    shape = TaskShape(cfg.task.name, lift_len, _horizon(cfg.task.name), 1.0, True)
    a_priori = Rates(policy_success=0.9)
    seen = observed_rates(rows, cfg, lift_len)
    eps = [b["budget"] for b in info.get("budgets", {}).values() if b["budget"].get("episodes")]
    if eps:
        phases = cfg.algo.reset_phases or cfg.audit.phases
        rem = _remaining(TaskShape(cfg.task.name, lift_len, 0), phases)
        per_ep = sum(b["env_steps"] for b in eps) / sum(b["episodes"] for b in eps)
        seen = dataclasses.replace(seen, collect_stretch=per_ep / rem)
    shape_seen = dataclasses.replace(shape, verified_frac=info["verified"] / info["candidates"])
    preds = {}
    for label, rates, sh in (("a priori", a_priori, shape), ("seen outcomes", seen, shape_seen)):
        works = run_work(cfg, {cfg.task.name: sh}, rates, arms)
        for when, u in units.items():
            preds[(label, when)] = predict(works, u, Serving(), Scale(1, parallel=TODAY), rates)
    return {
        "name": name,
        "overrides": overrides,
        "measured": measured["phases"],
        "wrapped": measured["wrapped"],
        "child_wall_s": measured["wall_s"],
        "process_wall_s": wall,
        "step_s": {k: u.step_s["robosuite"] for k, u in units.items()},
        "units": units,
        "run_info": info,
        "pred": preds,
        "rates_seen": seen,
        "counts": _row_counts(rows),
        "counts_pred": {
            k: counted(run_work(cfg, {cfg.task.name: s}, r, arms))
            for k, r, s in (("a priori", a_priori, shape), ("seen outcomes", seen, shape_seen))
        },
    }


def _horizon(task: str) -> int:
    from crest_train.tasks import make_env

    env = make_env(task)
    h = env.horizon
    env.close()
    return h


def _row_counts(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Jobs and env steps per row stage group (``oracle``, ``0_base``, re-audits)."""
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        group = {"oracle": "oracles", "0_base": "audit_base"}.get(r["stage"], "audit_stages")
        o = out.setdefault(group, {"jobs": 0, "env_steps": 0})
        o["jobs"] += 1
        o["env_steps"] += r["steps"]
    return out


def observed_rates(rows: list[dict], cfg, demo_len: float) -> Rates:
    """The outcomes a run's rows show: success rates, the stretch and the straggler factor.

    The straggler g is read from the rows' order: ``run_and_record`` appends each lockstep
    batch's ``audit.n_envs`` rows together, so consecutive runs of that many rows of a stage
    are its batches; g = sum of batch maxima x B / sum of steps.
    """
    pol = [r for r in rows if r["stage"] != "oracle"]
    crest = [r for r in pol if r["kind"] in ("crest", "full_horizon")]
    starts = [r for r in pol if r["kind"] == "official_start"]
    tracking = [r for r in rows if r["kind"] == "oracle_tracking"]

    def rate(rs):
        return sum(bool(r["success"]) for r in rs) / len(rs) if rs else 0.0

    ok = [r for r in crest if r["success"] and r["kind"] == "crest"]
    rem = [r["horizon"] - cfg.audit.buffer_steps for r in ok]
    stretch = sum(r["steps"] for r in ok) / max(1, sum(rem)) if ok else 1.0
    b = cfg.audit.n_envs
    maxima = steps = 0
    by_stage: dict[str, list[int]] = {}
    for r in pol:
        by_stage.setdefault(r["stage"], []).append(int(r["steps"]))
    for s in by_stage.values():
        for i in range(0, len(s), b):
            maxima += max(s[i : i + b]) * len(s[i : i + b])
            steps += sum(s[i : i + b])
    return Rates(
        policy_success=rate(crest),
        start_success=rate(starts),
        oracle_success=rate(tracking) if tracking else 0.8,
        stretch=stretch,
        straggler=maxima / max(1, steps),
    )


# =============================================================================== report
WORKERS = (2, 16, 64, 256)


def _load() -> str:
    import os

    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} / {five:.2f} / {fifteen:.2f}"


def unit_lines(costs: UnitCosts, extra: dict) -> list[str]:
    """(a) as a markdown table."""
    v = extra["verify"]
    size_grad = extra["grad_steps"]

    def ms(x: float) -> str:
        return f"{1e3 * x:.2f}" if x < 0.01 else f"{1e3 * x:.1f}"

    lines = [
        "| unit | robosuite (lift) ms | libero (libero_object/0) ms | how |",
        "|---|---|---|---|",
    ]
    for label, key, how in (
        ("control step, fast, state only", "step_s", "`throughput.step_cost` median"),
        ("scripted expert's action (on top of a step)", "expert_s", "demo recording / L - step"),
        ("hard reset, new seed", "reset_s", "`env.reset(seed)`, median of 3"),
        ("env build (not the process's first)", "build_s", "`make_env`, median of 2"),
        ("first env of the process", "first_build_s", "`make_env`, once"),
        ("restore, same model", "restore_s", "`env.restore`, median"),
        ("verification, per step", "verify_step_s", "`verified_set` time / its steps"),
    ):
        m = getattr(costs, key)
        lines.append(f"| {label} | {ms(m['robosuite'])} | {ms(m['libero'])} | {how} |")
    lines += [
        f"| stock step (reference) | {ms(extra['stock_s']['robosuite'])} "
        f"| {ms(extra['stock_s']['libero'])} | `throughput.step_cost` |",
        f"| demo length L (scripted expert) | {extra['demo_len']['robosuite']:.0f} steps "
        f"| {extra['demo_len']['libero']:.0f} steps | mean of the recorded demos |",
        f"| restore of another model (compile) | {ms(costs.switch_s)} | - | lift: each demo "
        f"its own cube size; cached sim afterwards {ms(extra['switch_cached_s'])} ms |",
    ]
    for fam in ("robosuite", "libero"):
        x = v[fam]
        pred = x["steps"] * costs.step_s[fam]
        lines.append(
            f"| verification per candidate ({fam}) | {ms(x['s'] / x['cands'])} | | "
            f"`verified_set`, {x['cands']} candidates ({x['kept']} kept), "
            f"{x['steps']:.0f} steps: step model {pred:.2f} s vs {x['s']:.2f} s measured |"
        )
    for key, s in costs.render_s.items():
        lines.append(f"| render {key} (libero_object/0) | | {ms(s)} | `render_rgb`, median |")
    lines += [
        f"| observation with agentview + wrist @256 | | {ms(extra['obs_images_s'])} "
        f"| state only: {ms(extra['obs_state_s'])} ms |",
        f"| crest_mlp `act`, B = 1 / 8 | {ms(extra['act_s'][1])} / {ms(extra['act_s'][8])} "
        f"| | fit act(B) = {ms(costs.act_a_s)} + {ms(costs.act_b_s)} B ms |",
        f"| BC / fine-tune gradient step (batch 256) | {ms(costs.grad_step_s)} | | "
        f"`train_bc` crest_mlp, CPU, 1 thread: ({size_grad} - 5 steps) difference |",
        f"| `train_bc` call, fixed part | {ms(costs.bc_call_s)} | | a 5-step call less 5 steps |",
        f"| first LeRobot policy build / another | {ms(costs.policy_first_s)} / "
        f"{ms(costs.policy_build_s)} | | `POLICIES.make('crest_mlp')` (the first imports "
        f"LeRobot) |",
        f"| process pool start-up | {ms(costs.pool_start_s)} | | not measured: RESULTS.md "
        f"(5.8-6.2 s for 2 workers) |",
    ]
    return lines


def after_lines(units: dict) -> list[str]:
    """The unit costs measured again after the check (the load moves), and which (b) uses."""
    b, a = units["before"], units["after"]

    def pair(x: float, y: float) -> str:
        return f"{1e3 * x:.1f} -> {1e3 * y:.1f} ms"

    return [
        "",
        "Measured again right after the check run (`--quick` sizes), before -> after: fast step "
        f"lift {pair(b.step_s['robosuite'], a.step_s['robosuite'])}, libero_object/0 "
        f"{pair(b.step_s['libero'], a.step_s['libero'])}; verification step lift "
        f"{pair(b.verify_step_s['robosuite'], a.verify_step_s['robosuite'])}; render "
        f"agentview@256 {pair(b.render_s['agentview@256'], a.render_s['agentview@256'])}; "
        f"grad step {pair(b.grad_step_s, a.grad_step_s)}. (b) and (c) use the mean of the two.",
    ]


def study_lines(study: Study, costs: UnitCosts, latency: float, eff: float) -> list[str]:
    """(b) for one study: its counts, the wall table today and pooled, a breakdown."""
    works = run_work(
        study.cfg, study.shapes, study.rates, study.arms, None, study.trains_base, study.reached
    )
    c = counted(works)
    r = study.rates
    lines = [
        f"**{study.name}**: {len(study.shapes)} tasks; assumed success: grid "
        f"{r.policy_success:.2f}, official starts {r.start_success:.2f}; stretch {r.stretch}, "
        f"straggler g {r.straggler}",
        "",
        "| phase | jobs | env steps | grad steps |",
        "|---|---|---|---|",
    ]
    for p in PHASES[1:]:
        w = c[p]
        steps = w.env_steps + w.verify_steps
        lines.append(f"| {p} | {w.jobs:,.0f} | {steps:,.0f} | {w.grad_steps + w.ppo_steps:,.0f} |")
    for label, par in (
        ("today (only the audit grid in the pool)", TODAY),
        ("verification, official starts and collection pooled too", POOLED),
        ("every env phase pooled (demos and oracles too)", ALL_POOLED),
    ):
        t = table(study, costs, latency, WORKERS, par, eff)
        cols = list(servings(latency))
        lines += [
            "",
            f"Wall time, {label}; e = {eff}; B = max(8, N) lockstep envs:",
            "",
            "| N workers | " + " | ".join(cols) + " |",
            "|---|" + "---|" * len(cols),
        ]
        for n in WORKERS:
            cells = [fmt_s(t[(n, col)]["all"]["total"]) for col in cols]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        if par is TODAY or par is ALL_POOLED:
            what = "today" if par is TODAY else "every env phase pooled"
            lines += ["", f"Where the time goes ({what}):", ""]
            picks = [(2, "in-process"), (256, "in-process"), (16, "M=1"), (256, "M=8")]
            lines += [
                "| phase | " + " | ".join(f"N={n}, {col}" for n, col in picks) + " |",
                "|---|" + "---|" * len(picks),
            ]
            for p in PHASES:
                cells = []
                for key in picks:
                    ph, tot = t[key][p], t[key]["all"]["total"]
                    cells.append(f"{fmt_s(ph['total'])} ({100 * ph['total'] / tot:.0f} %)")
                lines.append(f"| {p} | " + " | ".join(cells) + " |")
            for what in ("env", "policy", "grad"):
                cells = [fmt_s(t[k]["all"][what]) for k in picks]
                lines.append(f"| (all: {what}) | " + " | ".join(cells) + " |")
    return lines


def check_lines(chk: dict) -> list[str]:
    """(c): predicted vs measured per phase."""
    m = dict(chk["measured"])
    m["base_bc"] = m.get("base_bc", 0.0) + m.pop("base_bc_setup", 0.0)
    unmodelled = {k: m.pop(k, 0.0) for k in ("imports", "claim", "report", "other")}
    pred = chk["pred"]
    pa, ps = pred[("a priori", "mean")], pred[("seen outcomes", "mean")]
    pb, pf = pred[("seen outcomes", "before")], pred[("seen outcomes", "after")]
    info = chk["run_info"]
    rs = chk["rates_seen"]
    a0 = Rates(policy_success=0.9)
    lines = [
        f"`{' '.join(chk['overrides'])}` in a fresh process (demo cache empty, in-process "
        f"crest_mlp); run_info: {info['candidates']} candidates, {info['verified']} verified, "
        f"{info['train_verified']} train states, stages {info['stages']}; stage_times_s "
        + ", ".join(f"{k} {v:.1f}" for k, v in info["stage_times_s"].items())
        + f"; wall_time_s {info['wall_time_s']:.1f}",
        "",
        f"Outcomes the rows show (the 'seen' column uses them): grid success "
        f"{rs.policy_success:.2f}, official starts {rs.start_success:.2f}, tracking oracle "
        f"{rs.oracle_success:.2f}, stretch {rs.stretch:.2f}, collection stretch "
        f"{rs.collect_stretch:.2f}, straggler g {rs.straggler:.2f} (a priori: "
        f"{a0.policy_success}, {a0.start_success}, {a0.oracle_success}, {a0.stretch}, "
        f"{a0.collect_stretch}, {a0.straggler})",
        "",
        f"Load: the unit costs were measured before the run (a) and again right after it "
        f"(`--quick` sizes); lift's fast step was {1e3 * chk['step_s']['before']:.2f} ms "
        f"before and {1e3 * chk['step_s']['after']:.2f} ms after. Predictions use their mean; "
        f"the 'before' and 'after' columns show how far the box's load alone moves them.",
        "",
        "| phase | predicted a priori s | predicted, seen outcomes s | seen, units before / "
        "after s | measured s | measured / a priori | measured / seen |",
        "|---|---|---|---|---|---|---|",
    ]

    def ratio(x: float, y: float) -> str:
        return f"{x / y:.2f}" if y > 0.05 else "-"

    for p in [*PHASES, "all"]:
        meas = m.get(p, 0.0) if p != "all" else sum(m.get(q, 0.0) for q in PHASES)
        a, s = pa[p]["total"], ps[p]["total"]
        band = f"{pb[p]['total']:.1f} / {pf[p]['total']:.1f}"
        name = p if p != "all" else "**modelled phases**"
        lines.append(
            f"| {name} | {a:.1f} | {s:.1f} | {band} | {meas:.1f} | {ratio(meas, a)} "
            f"| {ratio(meas, s)} |"
        )
    for k, label in (
        ("imports", "imports + compose"),
        ("claim", "provenance claim"),
        ("report", "report (tables, plots)"),
        ("other", "the rest (config save, BC data, row reads, ...)"),
    ):
        lines.append(f"| not modelled: {label} | | | | {unmodelled[k]:.1f} | | |")
    lines += [
        f"| process wall (the run's own wall_time_s: {info['wall_time_s']:.1f}) | | | | "
        f"{chk['process_wall_s']:.1f} | | |",
        "",
        "Counts, predicted (a priori / seen) vs the rows:",
        "",
        "| phase | jobs pred | jobs rows | env steps pred (a priori / seen) | env steps rows |",
        "|---|---|---|---|---|",
    ]
    ca, cs = chk["counts_pred"]["a priori"], chk["counts_pred"]["seen outcomes"]  # Work
    for p in ("oracles", "audit_base", "audit_stages"):
        rows = chk["counts"].get(p, {"jobs": 0, "env_steps": 0})
        lines.append(
            f"| {p} | {ca[p].jobs:.0f} | {rows['jobs']} | {ca[p].env_steps:.0f} / "
            f"{cs[p].env_steps:.0f} | {rows['env_steps']} |"
        )
    for stage, b in info.get("budgets", {}).items():
        lines.append(
            f"| collection {stage} | {ca['collection'].jobs:.0f} | "
            f"{b['budget'].get('episodes', 0)} | {ca['collection'].env_steps:.0f} / "
            f"{cs['collection'].env_steps:.0f} | {b['budget'].get('env_steps', 0)} |"
        )
    return lines


def _studies(lift_len: float) -> tuple[Study, Study]:
    from crest_train.plugins import arm_algos

    paper = paper_study(
        compose(
            [
                "task=libero_10",
                "audit=paper",
                "stages=0",
                "demos.n_audit=6",
                "audit.official_starts=5",
            ]
        )
    )
    ci_cfg = compose(["+experiment=compare_interventions"])
    return paper, compare_study(ci_cfg, arm_algos(ci_cfg), lift_len)


REFERENCE_LIFT_LEN = 36
"""The scripted lift demos' length (36 steps in every run of this benchmark)."""


def reference_report(args) -> int:
    """(b) with :data:`REFERENCE_UNITS` (nothing measured, no check)."""
    import datetime

    started = datetime.datetime.now().astimezone()
    paper, ci = _studies(REFERENCE_LIFT_LEN)
    lines = [
        f"## Cost model with reference unit costs ({started:%Y-%m-%d})",
        "",
        "- command: `OMP_NUM_THREADS=1 uv run python benchmarks/cost_model.py --units reference`",
        "- unit costs: `REFERENCE_UNITS` (quiet-box values of benchmarks/RESULTS.md and "
        "docs/DESIGN.md where they exist, else this session's lowest or ratio-scaled ones)",
        "",
        *study_lines(paper, REFERENCE_UNITS, args.latency, args.efficiency),
        "",
        *study_lines(ci, REFERENCE_UNITS, args.latency, args.efficiency),
    ]
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse
    import datetime
    import os
    import shlex
    import sys
    import time

    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--_child":
        return _child(argv[1], argv[2], argv[3:])
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small measurement sizes")
    parser.add_argument("--check", choices=[*CHECKS, "none"], default="smoke")
    parser.add_argument("--latency", type=float, default=0.1, help="s per remote request")
    parser.add_argument("--efficiency", type=float, default=0.85, help="per added worker")
    parser.add_argument("--record", default=None, help="append the section to this file")
    parser.add_argument(
        "--units",
        choices=["measure", "reference"],
        default="measure",
        help="reference: no measurement, no check; (b) with REFERENCE_UNITS",
    )
    args = parser.parse_args(argv)
    size = QUICK if args.quick else DEFAULT
    if args.units == "reference":
        return reference_report(args)

    started = datetime.datetime.now().astimezone()
    load_start = _load()
    t0 = time.perf_counter()
    costs, extra = measure_units(size)
    load_units = _load()
    t_units = time.perf_counter() - t0
    chk, used = None, costs
    if args.check != "none":
        chk = run_check(args.check, costs, extra["demo_len"]["robosuite"])
        used = chk["units"]["mean"]
    load_end = _load()
    paper, ci = _studies(extra["demo_len"]["robosuite"])

    import mujoco
    import robosuite
    import torch

    command = "python benchmarks/cost_model.py " + " ".join(shlex.quote(a) for a in argv)
    nproc = len(os.sched_getaffinity(0))
    lines = [
        f"## Cost model: unit costs, paper-scale predictions, a checked run ({started:%Y-%m-%d})",
        "",
        f"- command: `OMP_NUM_THREADS=1 uv run {command.strip()}`",
        f"- date: {started:%Y-%m-%d %H:%M %Z}; usable cores {nproc}; load average (1 / 5 / 15 min) "
        f"{load_start} at start, {load_units} after the unit costs ({t_units:.0f} s), "
        f"{load_end} at end; MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}",
        f"- robosuite {robosuite.__version__}, mujoco {mujoco.__version__}, torch "
        f"{torch.__version__} (1 thread)",
        "",
        "(a) unit costs, measured in this run",
        "",
        *unit_lines(costs, extra),
        *(after_lines(chk["units"]) if chk else []),
        "",
        f"(b) predictions (policy behind servers: chunks of 8, agentview + wrist at 256 px "
        f"rendered per request on this box's CPU renderer, {1e3 * args.latency:.0f} ms per "
        f"request, one request at a time per server, the client keeping every env's request "
        f"in flight; in-process: crest_mlp on the state)",
        "",
        *study_lines(paper, used, args.latency, args.efficiency),
        "",
        *study_lines(ci, used, args.latency, args.efficiency),
    ]
    if chk is not None:
        lines += ["", f"(c) model vs a measured run ({chk['name']})", "", *check_lines(chk)]
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
