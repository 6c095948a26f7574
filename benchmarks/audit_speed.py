"""A paper-shaped CREST audit, everything on vs a naive serial audit, same rows (issue 9, item 6).

    .venv/bin/python benchmarks/audit_speed.py [--quick] [--workers N] [--slices S]
                                               [--record benchmarks/RESULTS.md]

The audit is CREST's main grid on lift: the verified states of scripted audit demos at the late
phases {0.5, 0.75}, the clean rollout plus robot-joint sigma {0.01, 0.03, 0.1, 0.2} rad x 3
seeds (13 rollouts per state), horizon = the expert's remaining steps + 40, of a ``crest_mlp``
policy behaviour-cloned briefly on separate scripted train demos. The jobs are the app's own
(``audit_jobs``). The paths:

- **naive**: one env with stock stepping (``fast_step=False``); every rollout rebuilds its start
  state by prefix replay (restore the demo's initial snapshot, step its first k actions), then
  perturbs and rolls out; one policy call per step on that env alone (batch of 1).
- **optimised**: the states' snapshots built once by prefix replay (``build_candidates``, inside
  the path's wall time), then restored per rollout; one batched policy call per control step
  over ``n_envs`` (8) envs in lockstep; fast stepping (the default); the envs in this process
  (``audit.executor=serial``) or in N worker processes (``process``, N = cores by default).
  The batches are cut from the ``audit_jobs`` order (``run_jobs``' default, the app's before
  model lanes) or, ``+ model lanes`` (the app's audit default since), the same jobs regrouped
  so that env i keeps to one demo's model (``rollout.model_lanes``): lift samples its cube
  size when the model is built, so every restore of another demo's snapshot switches the
  model (a recompile before issue 20; since, mostly a switch to a cached sim or a copy of a
  model another env compiled: ``RobosuiteEnv`` keeps compiled models, see
  ``benchmarks/restore_cache.py``).

Both run the same ``start_env`` / ``step_env`` / ``run_batch`` code: the naive env's ``restore``
of a candidate snapshot is the prefix replay (checked to land on the snapshot's MuJoCo state,
bitwise). Rows are compared per job as JSON with sorted keys; jobs that differ are rerun naively
with the policy called on the row padded to the batched shape, to tell policy rounding apart
from anything else. Every path runs the audit in ``--slices`` slices of whole demos, the paths
in ABBA order slice by slice, in one process, so that load drift on a shared box hits them
alike; times are sums over the slices. Pool start-up, demo generation, BC training and the
state selection (``verified_set``, the same for every path) are outside the paths' wall times
and reported apart.

``--quick``: 2 audit demos (4 states, 52 rollouts), about three minutes on two cores at load
3 to 4; the default: 8 audit demos (16 states, 208 rollouts), about eight minutes at load 4 to 5.
``--record`` appends the printed section to a results file.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import gc
import json
import os
import shlex
import sys
import time
from collections import Counter

import torch

torch.set_num_threads(1)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from crest_train.audit.auditor import AuditPlan, audit_jobs  # noqa: E402
from crest_train.audit.executor import make_env_pool  # noqa: E402
from crest_train.audit.rollout import Job, LocalEnvs, model_lanes, run_batch, run_jobs  # noqa: E402
from crest_train.datasets.generate import bc_arrays, generate_demos  # noqa: E402
from crest_train.envs import ENV_STATE_KEY, STATE_KEY  # noqa: E402
from crest_train.states.candidates import build_candidates, subset_hash  # noqa: E402
from crest_train.states.verified import verified_set  # noqa: E402
from crest_train.tasks import make_env, make_expert  # noqa: E402

TASK = "lift"
PHASES = (0.5, 0.75)
SIGMAS = (0.01, 0.03, 0.1, 0.2)
N_SEEDS = 3
BUFFER_STEPS = 40
ZERO_STEPS = 10
PAPER_STATES = 85

QUICK = {"audit_demos": 2, "train_demos": 4, "bc_steps": 200, "slices": 2}
DEFAULT = {"audit_demos": 8, "train_demos": 8, "bc_steps": 300, "slices": 2}


# --------------------------------------------------------------------------- timing wrappers
class TimedPolicy:
    """Delegates to a policy and sums the wall time of its ``act`` calls (optionally padded).

    ``pad_to``: call the model on the batch padded with copies of its first row up to this many
    rows and keep the real rows (the batched path's float layout for a batch-of-1 caller).
    """

    def __init__(self, policy, pad_to: int = 0):
        self.policy = policy
        self.pad_to = pad_to
        self.act_s = 0.0
        self.calls = 0
        self._n = 1

    def reset(self, n_envs: int = 1) -> None:
        self._n = n_envs
        self.policy.reset(max(n_envs, self.pad_to))

    def act(self, obs):
        t0 = time.perf_counter()
        if self.pad_to > self._n:
            pad = self.pad_to - self._n
            obs = {k: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) for k, v in obs.items()}
            out = self.policy.act(obs)[: self._n]
        else:
            out = self.policy.act(obs)
        self.act_s += time.perf_counter() - t0
        self.calls += 1
        return out

    def __getattr__(self, name):
        return getattr(self.policy, name)


class TimedBackend:
    """An env pool whose ``start`` / ``step`` calls are timed from the calling process."""

    def __init__(self, inner):
        self.inner = inner
        self.start_s = 0.0
        self.step_s = 0.0
        self.env_steps = 0

    def __len__(self) -> int:
        return len(self.inner)

    def start(self, jobs):
        t0 = time.perf_counter()
        out = self.inner.start(jobs)
        self.start_s += time.perf_counter() - t0
        return out

    def step(self, indices, actions, t):
        t0 = time.perf_counter()
        out = self.inner.step(indices, actions, t)
        self.step_s += time.perf_counter() - t0
        self.env_steps += len(indices)
        return out

    def close(self) -> None:
        self.inner.close()


def _count_rebuilds(env) -> dict:
    """Count and time ``env``'s model switches (a restore of another model's snapshot).

    A switch is a recompile only on a model-cache miss (``RobosuiteEnv._rebuild``).
    """
    stats = {"n": 0, "s": 0.0}
    rebuild = env._rebuild

    def counted(xml):
        t0 = time.perf_counter()
        rebuild(xml)
        stats["n"] += 1
        stats["s"] += time.perf_counter() - t0

    env._rebuild = counted
    return stats


def _integration_state(env) -> np.ndarray:
    model, data = env._mj()
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


class ReplayingEnv:
    """An env whose ``restore`` of a candidate's snapshot is that candidate's prefix replay.

    ``restore(state)`` restores the demo's initial snapshot and steps the demo's first k actions
    (the naive way to reach a mid-task state), then checks the result is the snapshot's MuJoCo
    integration state, bitwise. Everything else is the wrapped env's.

    Args:
        env: the env (stock stepping for the naive path).
        prefixes: ``id(candidate.state)`` -> (the demo's initial snapshot, its first k actions).
    """

    def __init__(self, env, prefixes: dict[int, tuple]):
        self.env = env
        self.prefixes = prefixes
        self.replays = 0
        self.replay_steps = 0
        self.mismatches = 0

    def restore(self, state):
        init, actions = self.prefixes[id(state)]
        obs = self.env.restore(init)
        for a in actions:
            obs = self.env.step(a)
        self.replays += 1
        self.replay_steps += len(actions)
        self.mismatches += not np.array_equal(_integration_state(self.env), state.mujoco)
        return obs

    def __getattr__(self, name):
        return getattr(self.env, name)


# --------------------------------------------------------------------------- setup
def setup(size: dict) -> dict:
    """Demos, a briefly trained crest_mlp, the verified late-phase states and the jobs."""
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    make = functools.partial(make_env, TASK)
    t0 = time.perf_counter()
    audit_demos = generate_demos(
        make, make_expert(TASK), size["audit_demos"], seed=0, progress=False
    )
    train_demos = generate_demos(
        make, make_expert(TASK), size["train_demos"], seed=1000, progress=False
    )
    t_demos = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = bc_arrays(train_demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=size["bc_steps"], batch_size=64, progress=False)
    t_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    env = make_env(TASK)
    cands, _, kept = verified_set(env, audit_demos, PHASES, ZERO_STEPS, progress=False)
    env.close()
    t_select = time.perf_counter() - t0
    kept_ids = [c.state_id for c in kept]
    plan = AuditPlan(kept, "robot_joint", SIGMAS, N_SEEDS, BUFFER_STEPS, 0, subset_hash(kept_ids))
    jobs = audit_jobs(plan, "bench", policy.policy_id)
    by_name = {d.name: d for d in audit_demos}
    prefixes = {
        id(c.state): (by_name[c.demo].init_snapshot, by_name[c.demo].actions[: c.k]) for c in kept
    }
    return {
        "audit_demos": audit_demos,
        "kept": kept,
        "n_candidates": len(cands),
        "policy": policy,
        "jobs": jobs,
        "prefixes": prefixes,
        "setup_s": {"demos": t_demos, "train": t_train, "select": t_select},
    }


def app_batches(jobs, n_envs: int) -> list[list]:
    """The jobs in ``audit_jobs`` order, cut every ``n_envs`` (the app's batches before model
    lanes, and still ``run_jobs``' default)."""
    return [list(jobs[i : i + n_envs]) for i in range(0, len(jobs), n_envs)]


def expected_recompiles(batches) -> int:
    """Model recompiles a batch layout costs (env i runs job i of every batch).

    A fresh env holds a model of its own (a freshly sampled cube), so its first restore
    recompiles too.
    """
    loaded: dict[int, str] = {}
    n = 0
    for batch in batches:
        for i, job in enumerate(batch):
            if loaded.get(i) != job.start.model_xml:
                n += 1
                loaded[i] = job.start.model_xml
    return n


# --------------------------------------------------------------------------- the two paths
def run_optimised(pool, policy, jobs, builder, demos, kept, layout) -> dict:
    """Snapshots by one prefix replay per demo, restored per rollout; batched policy.

    ``layout``: ``app_batches`` (job order) or ``model_lanes`` (model-affine, the app's).
    """
    t0 = time.perf_counter()
    wanted = {c.demo for c in kept}
    cands = build_candidates(
        builder, [d for d in demos if d.name in wanted], PHASES, progress=False
    )
    by_id = {c.state_id: c.state for c in cands}
    # the freshly built snapshots are the verified set's, bitwise
    fresh_equal = all(np.array_equal(by_id[c.state_id].mujoco, c.state.mujoco) for c in kept)
    jobs = [dataclasses.replace(j, start=by_id[j.key["state_id"]]) for j in jobs]
    batches = layout(jobs, len(pool))
    t_build = time.perf_counter() - t0
    backend, timed = TimedBackend(pool), TimedPolicy(policy)
    t0 = time.perf_counter()
    rows = [row for batch in batches for row in run_batch(backend, timed, batch)]
    t_run = time.perf_counter() - t0
    return {
        "rows": rows,
        "wall": t_build + t_run,
        "build": t_build + backend.start_s,
        "build_once": t_build,
        "step": backend.step_s,
        "policy": timed.act_s,
        "env_steps": backend.env_steps,
        "policy_calls": timed.calls,
        "fresh_equal": fresh_equal,
        "expected_recompiles": expected_recompiles(batches),
    }


def run_naive(env: ReplayingEnv, policy, jobs, pad_to: int = 0) -> dict:
    """Prefix replay per rollout, stock stepping, one env, policy on a batch of 1."""
    backend, timed = TimedBackend(LocalEnvs([env])), TimedPolicy(policy, pad_to=pad_to)
    t0 = time.perf_counter()
    rows = list(run_jobs(backend, timed, jobs, progress=False))
    wall = time.perf_counter() - t0
    return {
        "rows": rows,
        "wall": wall,
        "build": backend.start_s,
        "build_once": 0.0,
        "step": backend.step_s,
        "policy": timed.act_s,
        "env_steps": backend.env_steps,
        "policy_calls": timed.calls,
        "expected_recompiles": expected_recompiles(app_batches(jobs, 1)),
    }


def batch_rounding(policy, kept, n_envs: int) -> tuple[int, int, float]:
    """crest_mlp actions on the first ``n_envs`` states: batched vs one env per call.

    Returns (entries that differ, entries, max abs difference).
    """
    from crest_train.audit.rollout import stack_obs

    env = make_env(TASK)
    obs = [env.restore(c.state) for c in kept[:n_envs]]
    env.close()
    policy.reset(len(obs))
    batched = policy.act(stack_obs(obs))
    singles = []
    for o in obs:
        policy.reset(1)
        singles.append(policy.act(stack_obs([o]))[0])
    singles = np.stack(singles)
    return int((batched != singles).sum()), batched.size, float(np.abs(batched - singles).max())


def _json(row: dict) -> str:
    return json.dumps(row, sort_keys=True)


def _job_id(row: dict) -> tuple:
    return (row["state_id"], row["sigma"], row["seed_index"])


def compare_rows(a: list[dict], b: list[dict]) -> dict:
    """Per-job JSON comparison: which jobs differ and in which fields."""
    ra, rb = {_job_id(r): r for r in a}, {_job_id(r): r for r in b}
    differing = [k for k in ra if k not in rb or _json(ra[k]) != _json(rb[k])]
    fields = Counter()
    for k in differing:
        if k in rb:
            for f in sorted(set(ra[k]) | set(rb[k])):
                if _json({f: ra[k].get(f)}) != _json({f: rb[k].get(f)}):
                    fields[f] += 1
    return {
        "same_keys": ra.keys() == rb.keys() and len(a) == len(b),
        "identical": not differing and ra.keys() == rb.keys(),
        "differing": differing,
        "fields": dict(fields),
    }


# --------------------------------------------------------------------------- report
def _sum_runs(runs: list[dict]) -> dict:
    """One path's slices added up (rows concatenated)."""
    out = {k: sum(o[k] for o in runs) for k in ("wall", "build", "build_once", "step", "policy")}
    out.update({k: sum(o[k] for o in runs) for k in ("env_steps", "policy_calls")})
    out["expected_recompiles"] = sum(o["expected_recompiles"] for o in runs)
    if "recompiles" in runs[0]:
        out["recompiles"] = tuple(sum(o["recompiles"][i] for o in runs) for i in (0, 1))
    out["rows"] = [row for o in runs for row in o["rows"]]
    return out


def _order(names: list[str], r: int) -> list[str]:
    return names if r % 2 == 0 else names[::-1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 audit demos, one round")
    parser.add_argument("--workers", type=int, default=None, help="process workers; default cores")
    parser.add_argument("--n-envs", type=int, default=8, help="envs per lockstep batch")
    parser.add_argument("--slices", type=int, default=None, help="ABBA slices (default 2)")
    parser.add_argument("--record", default=None, help="append the section to this file")
    args = parser.parse_args(argv)
    size = dict(QUICK if args.quick else DEFAULT)
    if args.slices:
        size["slices"] = args.slices
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n_workers = args.workers or cores
    n_envs = args.n_envs

    started = datetime.datetime.now().astimezone()
    load_start = os.getloadavg()
    t_start = time.perf_counter()

    s = setup(size)
    policy, jobs, kept = s["policy"], s["jobs"], s["kept"]
    rounding = batch_rounding(policy, kept, n_envs)
    gc_times = []
    for _ in range(3):  # what robosuite's MjSim.free (every recompile) costs in this process
        t0 = time.perf_counter()
        gc.collect()
        gc_times.append(time.perf_counter() - t0)
    make = functools.partial(make_env, TASK)
    builder = make_env(TASK)
    builder.reset(seed=10**6)  # a cube size of no demo: restored before every path
    neutral = builder.snapshot()
    t0 = time.perf_counter()
    serial = make_env_pool("serial", make, n_envs)
    t_serial_pool = time.perf_counter() - t0
    serial_rebuilds = [_count_rebuilds(env) for env in serial.envs]
    t0 = time.perf_counter()
    process = make_env_pool("process", make, n_envs, n_workers=n_workers)
    t_process_pool = time.perf_counter() - t0
    naive_env = ReplayingEnv(make_env(TASK, fast_step=False), s["prefixes"])
    naive_rebuilds = [_count_rebuilds(naive_env.env)]

    px = f"process x{n_workers}"
    paths = {  # name -> (pool, layout); None: naive
        "naive (serial, stock, replay, B=1)": None,
        "optimised serial": (serial, app_batches),
        f"optimised {px}": (process, app_batches),
        "optimised serial + model lanes": (serial, model_lanes),
        f"optimised {px} + model lanes": (process, model_lanes),
    }
    names = list(paths)
    naive_name = names[0]
    # the audit in slices of whole demos (contiguous in the app's job order), paths ABBA
    demo_names = [d.name for d in s["audit_demos"] if any(c.demo == d.name for c in kept)]
    n_slices = min(size["slices"], len(demo_names))
    groups = [set(g) for g in np.array_split(demo_names, n_slices)]
    runs: dict[str, list[dict]] = {n: [] for n in names}
    loads = []
    try:
        for r, group in enumerate(groups):
            slice_jobs = [j for j in jobs if j.meta["demo"] in group]
            slice_kept = [c for c in kept if c.demo in group]
            for name in _order(names, r):
                # every path starts cold: its envs (and the builder) hold a model of no demo
                builder.restore(neutral)
                if paths[name] is None:
                    naive_env.env.restore(neutral)
                else:
                    paths[name][0].start([Job({}, neutral, "none", 0.0, 0, 0)] * n_envs)
                counters = naive_rebuilds if paths[name] is None else serial_rebuilds
                before = (sum(c["n"] for c in counters), sum(c["s"] for c in counters))
                if paths[name] is None:
                    out = run_naive(naive_env, policy, slice_jobs)
                else:
                    pool, layout = paths[name]
                    out = run_optimised(
                        pool, policy, slice_jobs, builder, s["audit_demos"], slice_kept, layout
                    )
                if paths[name] is None or paths[name][0] is serial:
                    out["recompiles"] = (
                        sum(c["n"] for c in counters) - before[0],
                        sum(c["s"] for c in counters) - before[1],
                    )
                runs[name].append(out)
                loads.append(os.getloadavg()[0])
                print(f"slice {r}: {name}: {out['wall']:.1f} s", file=sys.stderr, flush=True)
        total = {n: _sum_runs(runs[n]) for n in names}
        reference = total[naive_name]["rows"]
        checks = {n: compare_rows(total[n]["rows"], reference) for n in names}
        # a job whose rows differ: rerun it naively with the batched float layout (padded)
        diff_jobs = sorted({k for n in names for k in checks[n]["differing"]})
        padded = None
        if diff_jobs:
            wanted = set(diff_jobs)
            sub = [j for j in jobs if (j.key["state_id"], j.sigma, j.key["seed_index"]) in wanted]
            redo = run_naive(naive_env, policy, sub, pad_to=n_envs)["rows"]
            opt = {_job_id(r): r for r in total[names[1]]["rows"]}
            padded = sum(_json(r) == _json(opt[_job_id(r)]) for r in redo)
    finally:
        serial.close()
        process.close()
        naive_env.close()
        builder.close()

    load_end = os.getloadavg()
    total_s = time.perf_counter() - t_start
    ref = total[naive_name]
    n_rows = len(jobs)
    steps = ref["env_steps"]
    prefix_steps = sum(len(s["prefixes"][id(j.start)][1]) for j in jobs)
    success = sum(bool(r["success"]) for r in ref["rows"])
    errors = sum(r["status"] != "ok" for r in ref["rows"])

    def verdict(name: str) -> str:
        if name == naive_name:
            return "reference"
        c = checks[name]
        if c["identical"]:
            return "yes"
        return f"NO: {len(c['differing'])}/{n_rows} rows ({c['fields']})"

    def recompiles(name: str) -> str:
        o = total[name]
        if "recompiles" in o:
            n, sec = o["recompiles"]
            return f"{n} ({sec:.1f} s)"
        return f"{o['expected_recompiles']} (in workers)"

    import robosuite

    command = "python benchmarks/audit_speed.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    lines = [
        f"## Paper-shaped audit: optimised vs naive (issue 9 item 6) ({started:%Y-%m-%d})",
        "",
        f"- command: `{command.strip()}`",
        f"- date: {started:%Y-%m-%d %H:%M %Z}; {cores} usable cores; load average "
        f"{load_start[0]:.1f} at start, {min(loads):.1f} to {max(loads):.1f} after each path, "
        f"{load_end[0]:.1f} at end; run took {total_s:.0f} s",
        f"- robosuite {robosuite.__version__}, mujoco {mujoco.__version__}, torch "
        f"{torch.__version__} (1 thread)",
        f"- audit: {TASK}, {len(kept)} verified states ({len(kept)}/{s['n_candidates']} "
        f"candidates kept; {len(kept) / PAPER_STATES:.0%} of the paper's {PAPER_STATES}) from "
        f"{len(s['audit_demos'])} scripted demos at phases {list(PHASES)}; robot_joint sigma "
        f"{list(SIGMAS)} rad x {N_SEEDS} seeds + clean = 13 rollouts per state, "
        f"{n_rows} rollouts, horizon remaining + {BUFFER_STEPS}; crest_mlp BC "
        f"{size['bc_steps']} steps on {size['train_demos']} other demos: {success}/{n_rows} "
        f"successes, {errors} errors; {steps} policy env steps + {prefix_steps} prefix-replay "
        f"steps (naive only)",
        f"- outside the paths' wall: demos {s['setup_s']['demos']:.0f} s, BC "
        f"{s['setup_s']['train']:.0f} s, `verified_set` {s['setup_s']['select']:.1f} s, pool "
        f"start-up serial {t_serial_pool:.1f} s / process {t_process_pool:.1f} s; "
        f"each path runs the audit in {n_slices} slice(s) of whole demos, paths in ABBA "
        "order per slice; times are the sums over slices",
        "",
        "| path | wall s | naive / path | policy env steps / s | state building s "
        "| stepping s | policy s | other s | recompiles | rows identical to naive |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        m = total[n]
        other = m["wall"] - m["build"] - m["step"] - m["policy"]
        lines.append(
            f"| {n} | {m['wall']:.1f} | {ref['wall'] / m['wall']:.2f} "
            f"| {steps / m['wall']:.0f} | {m['build']:.1f} | {m['step']:.1f} "
            f"| {m['policy']:.1f} | {other:.1f} | {recompiles(n)} | {verdict(n)} |"
        )
    fresh = all(o["fresh_equal"] for n in names[1:] for o in runs[n])
    lines += [
        "",
        f"- state building: optimised = `build_candidates` once per run "
        f"({total[names[1]]['build_once']:.1f} s) + every rollout's restore and perturbation "
        "(recompiles included); naive = every rollout's prefix replay (stock) and "
        "perturbation. Recompiles: restoring a snapshot of another demo's model (lift samples "
        "the cube size when the model is built); every path starts with envs holding a model "
        "of no demo; counted in this process, or for the workers the number the batch layout "
        "implies. Model lanes: the same jobs regrouped so env i keeps to one demo's model "
        "(`rollout.model_lanes`). A recompile here is MuJoCo's compile plus robosuite's "
        "`MjSim.free`, "
        f"which runs `gc.collect()`: {1e3 * sorted(gc_times)[1]:.0f} ms in this process "
        "(torch, lerobot and the demos loaded).",
        f"- policy calls: optimised {total[names[1]]['policy_calls']} (batches of {n_envs}), "
        f"naive {ref['policy_calls']} (batch of 1); for the process pool, stepping and state "
        "building are the parent's wall time of the scatter / gather.",
        f"- checks: every naive prefix replay landed on its snapshot bitwise: "
        f"{'yes' if naive_env.mismatches == 0 else f'NO ({naive_env.mismatches})'} "
        f"({naive_env.replays} replays); snapshots rebuilt per run equal the verified set's: "
        f"{'yes' if fresh else 'NO'}; crest_mlp actions batched (B={n_envs}) vs one env per "
        f"call on {min(n_envs, len(kept))} audit states: {rounding[0]}/{rounding[1]} entries "
        f"differ, max {rounding[2]:.1e}",
    ]
    if diff_jobs:
        lines.append(
            f"- differing jobs {len(diff_jobs)}; rerun naively with the policy called on the "
            f"row padded to {n_envs} (the batched float layout): {padded}/{len(diff_jobs)} then "
            "equal the optimised rows"
        )
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
