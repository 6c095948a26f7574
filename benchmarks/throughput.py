"""Rollout throughput on robosuite, side by side in one run (issue 9), as markdown tables.

    .venv/bin/python benchmarks/throughput.py [--quick] [--tasks lift libero_object/0 ...]
                                              [--record benchmarks/RESULTS.md]

Sections (every ratio is measured in this run, configurations interleaved round by round,
alternating their order, ABBA, so that load drift on a shared box hits them alike; medians):

(a, b) Control-step cost per task: ``RobosuiteEnv.step`` stock (``fast_step=False``) and fast
    (the default), against the raw physics floor (``mujoco.mj_step`` x substeps on a copy of the
    same model and state). Both envs step the same actions from the same restored state; the
    bitwise check compares MuJoCo's integration state, the observation and ``success`` after
    every step.
(c) Building mid-task states at the paper's phase mix {0.25, 0.5, 0.75} of scripted lift demos
    (``generate_demos``): ``env.restore(snapshot)`` against prefix replay
    (``env.restore(initial)`` + the demo's first k actions), fast and stock stepping; both
    give the bitwise same state (checked).
(d) The same rollout jobs (lift, unperturbed seeded starts, a ``crest_mlp`` policy) through
    ``make_env_pool``: serial, 1 worker process and N worker processes; the rows are checked
    equal across executors; pool start-up is reported apart.
(e) ``crest_mlp`` inference batched (one ``act`` on B envs) against per env (B ``act`` calls on
    one env each), and the policy's share of the serial rollout wall time of (d).

``--quick`` shrinks every section (about a minute); the default takes about five minutes on
two cores. ``--record`` appends the printed section to a results file.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import platform
import shlex
import statistics
import sys
import time

import torch

torch.set_num_threads(1)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from crest_train.audit.auditor import official_start_jobs  # noqa: E402
from crest_train.audit.executor import make_env_pool  # noqa: E402
from crest_train.audit.rollout import run_jobs, stack_obs  # noqa: E402
from crest_train.datasets.generate import bc_arrays, generate_demos  # noqa: E402
from crest_train.envs import ENV_STATE_KEY, STATE_KEY  # noqa: E402
from crest_train.tasks import make_env, make_expert  # noqa: E402

BUILTIN_TASKS = ("lift", "stack", "pick_place_can", "door")
LIBERO_TASKS = ("libero_object/0", "libero_10/0")
"""Added to (a, b) by default when the ``libero`` extra is installed."""


def default_tasks() -> list[str]:
    """The built-in tasks, plus ``LIBERO_TASKS`` when LIBERO imports."""
    import importlib.util

    return [*BUILTIN_TASKS, *(LIBERO_TASKS if importlib.util.find_spec("libero") else ())]


PHASES = (0.25, 0.5, 0.75)

QUICK = {
    "rounds": 2,
    "steps": 25,
    "demos": 2,
    "build_reps": 1,
    "pool_envs": 4,
    "pool_jobs": 4,
    "pool_horizon": 30,
    "pool_rounds": 1,
    "infer_reps": 50,
}
DEFAULT = {
    "rounds": 4,
    "steps": 60,
    "demos": 4,
    "build_reps": 2,
    "pool_envs": 8,
    "pool_jobs": 8,
    "pool_horizon": 80,
    "pool_rounds": 3,
    "infer_reps": 200,
}


def _actions(n: int, seed: int = 0) -> np.ndarray:
    """Random arm deltas in the workspace with the gripper toggling every 7 steps."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(n, 7))
    actions[:, :3] *= 0.6
    actions[:, 6] = np.where((np.arange(n) // 7) % 2 == 0, 1.0, -1.0)
    return actions


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _order(configs: list, round_index: int) -> list:
    """ABBA: every other round runs the configurations in reverse."""
    return configs if round_index % 2 == 0 else configs[::-1]


def _integration_state(env) -> np.ndarray:
    model, data = env._mj()
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


def _ms(times: list[float]) -> float:
    return 1e3 * statistics.median(times)


# --------------------------------------------------------------------------- (a, b) step cost
def step_cost(task: str, rounds: int, steps: int) -> dict:
    """Per-step times of stock, fast and the physics floor on ``task``, plus the bitwise check.

    Interleaved step by step: each action is timed on the stock env, the fast env and the
    floor (``mj_step`` x substeps on a copy of the fast env's state), in ABBA order.
    """
    fast, stock = make_env(task), make_env(task, fast_step=False)
    fast.reset(0)
    start = fast.snapshot()
    model, _ = fast._mj()
    n_sub = fast._n_substeps()
    floor_data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    actions = _actions(steps * rounds + 10, seed=1)
    times: dict[str, list[float]] = {"stock": [], "fast": [], "floor": []}
    checked, first_diff = 0, None
    for env in (fast, stock):  # warm-up (numba dispatch, first allocations)
        env.restore(start)
        for a in actions[:5]:
            env.step(a)
    for r in range(rounds):
        # every round times a new stretch of actions from the same start, in both envs
        obs = {"fast": fast.restore(start), "stock": stock.restore(start)}
        for t, a in enumerate(actions[r * steps : (r + 1) * steps]):
            mujoco.mj_getState(model, fast._mj()[1], state, spec)
            mujoco.mj_setState(model, floor_data, state, spec)
            for name in _order(["stock", "fast", "floor"], t):
                if name == "floor":
                    t0 = time.perf_counter()
                    for _ in range(n_sub):
                        mujoco.mj_step(model, floor_data)
                    times["floor"].append(time.perf_counter() - t0)
                    continue
                env = fast if name == "fast" else stock
                t0 = time.perf_counter()
                obs[name] = env.step(a)
                times[name].append(time.perf_counter() - t0)
            checked += 1
            same = (
                np.array_equal(_integration_state(fast), _integration_state(stock))
                and obs["fast"].keys() == obs["stock"].keys()
                and all(np.array_equal(obs["fast"][k], obs["stock"][k]) for k in obs["fast"])
                and fast.success() == stock.success()
            )
            if first_diff is None and not same:
                first_diff = (r, t)
    fast.close()
    stock.close()
    return {
        "task": task,
        "substeps": n_sub,
        "stock": _ms(times["stock"]),
        "fast": _ms(times["fast"]),
        "floor": _ms(times["floor"]),
        "checked": checked,
        "first_diff": first_diff,
    }


# --------------------------------------------------------------------------- (c) state building
def state_building(n_demos: int, reps: int) -> dict:
    """Mid-task states of lift demos: snapshot restore vs prefix replay (fast and stock)."""
    demos = generate_demos(
        lambda: make_env("lift"), make_expert("lift"), n_demos, seed=0, progress=False
    )
    fast, stock = make_env("lift"), make_env("lift", fast_step=False)
    times: dict[tuple[float, str], list[float]] = {}
    steps_per_phase: dict[float, list[int]] = {p: [] for p in PHASES}
    all_equal = True
    recompile: list[float] = []
    for demo in demos:
        init = demo.init_snapshot
        targets = []
        # this demo's model is compiled once here: timed apart (restore with a recompile)
        needs_compile = fast.model_xml() != init.model_xml
        t0 = time.perf_counter()
        fast.restore(init)
        if needs_compile:
            recompile.append(time.perf_counter() - t0)
        stock.restore(init)
        for phase in PHASES:
            k = int(round(phase * demo.length))
            fast.restore(init)
            for a in demo.actions[:k]:
                fast.step(a)
            targets.append((phase, k, fast.snapshot(), fast.observation()))
        for phase, k, _, _ in targets:
            steps_per_phase[phase].append(k)
        for rep in range(reps):
            for phase, k, snap, _ in targets:
                for method in _order(["restore", "replay_fast", "replay_stock"], rep + k):
                    env = stock if method == "replay_stock" else fast
                    t0 = time.perf_counter()
                    if method == "restore":
                        obs = env.restore(snap)
                    else:
                        env.restore(init)
                        for a in demo.actions[:k]:
                            obs = env.step(a)
                    times.setdefault((phase, method), []).append(time.perf_counter() - t0)
                    ref = targets[PHASES.index(phase)][3]
                    same = np.array_equal(_integration_state(env), snap.mujoco) and all(
                        np.array_equal(obs[key], ref[key]) for key in ref
                    )
                    all_equal &= same
    fast.close()
    stock.close()
    return {
        "demo_lengths": [d.length for d in demos],
        "steps": {p: statistics.median(v) for p, v in steps_per_phase.items()},
        "ms": {key: _ms(v) for key, v in times.items()},
        "all_equal": all_equal,
        "recompile_ms": _ms(recompile) if recompile else float("nan"),
        "demos": demos,
    }


# --------------------------------------------------------------------------- (d, e) pools, policy
class TimedPolicy:
    """Delegates to a policy and sums the wall time of its ``act`` calls."""

    def __init__(self, policy):
        self.policy = policy
        self.act_s = 0.0
        self.calls = 0

    def reset(self, n_envs: int = 1) -> None:
        self.policy.reset(n_envs)

    def act(self, obs):
        t0 = time.perf_counter()
        out = self.policy.act(obs)
        self.act_s += time.perf_counter() - t0
        self.calls += 1
        return out

    def __getattr__(self, name):
        return getattr(self.policy, name)


def _row_key(row: dict) -> tuple:
    return (row["state_id"], bool(row["success"]), int(row["steps"]), row["status"])


def pools(policy, n_envs: int, n_jobs: int, horizon: int, rounds: int, n_workers: int) -> dict:
    """The same jobs through serial, 1-process and N-process pools (lift)."""
    env = make_env("lift")
    starts = []
    for seed in range(500, 500 + n_jobs):
        env.reset(seed)
        starts.append((seed, env.snapshot()))
    env.close()
    jobs = official_start_jobs(starts, "lift", horizon, "bench", "bench")
    factory = functools.partial(make_env, "lift", horizon=horizon)
    configs = [("serial", "serial", 1), ("process x1", "process", 1)]
    if n_workers > 1:
        configs.append((f"process x{n_workers}", "process", n_workers))
    startup, backends = {}, {}
    for name, executor, workers in configs:
        t0 = time.perf_counter()
        backends[name] = make_env_pool(executor, factory, n_envs, n_workers=workers)
        startup[name] = time.perf_counter() - t0
    cold: dict[str, float] = {}
    wall: dict[str, list[float]] = {name: [] for name, _, _ in configs}
    policy_share: dict[str, list[float]] = {name: [] for name, _, _ in configs}
    rows: dict[str, list[tuple]] = {}
    try:
        for r in range(rounds + 1):  # round 0: cold (each env compiles its jobs' models)
            for name, _, _ in _order(configs, r):
                timed = TimedPolicy(policy)
                t0 = time.perf_counter()
                out = list(run_jobs(backends[name], timed, jobs, progress=False))
                elapsed = time.perf_counter() - t0
                rows.setdefault(name, sorted(_row_key(o) for o in out))
                if r == 0:
                    cold[name] = elapsed
                    continue
                wall[name].append(elapsed)
                policy_share[name].append(timed.act_s / elapsed)
    finally:
        for backend in backends.values():
            backend.close()
    reference = rows["serial"]
    env_steps = sum(k[2] for k in reference)
    return {
        "configs": [c[0] for c in configs],
        "startup_s": startup,
        "cold_s": cold,
        "wall_s": {k: statistics.median(v) for k, v in wall.items()},
        "policy_share": {k: statistics.median(v) for k, v in policy_share.items()},
        "rows_equal": all(v == reference for v in rows.values()),
        "env_steps": env_steps,
        "n_envs": n_envs,
        "n_jobs": n_jobs,
        "horizon": horizon,
    }


def inference(policy, obs_pool: list[dict], batch_sizes: list[int], reps: int) -> list[dict]:
    """``act`` on B envs at once vs B single-env ``act`` calls (same observations)."""
    out = []
    for b in batch_sizes:
        obs = [obs_pool[i % len(obs_pool)] for i in range(b)]
        batch = stack_obs(obs)
        singles = [stack_obs([o]) for o in obs]
        times: dict[str, list[float]] = {"batched": [], "per_env": []}
        for r in range(reps):
            for method in _order(["batched", "per_env"], r):
                if method == "batched":
                    policy.reset(b)
                    t0 = time.perf_counter()
                    policy.act(batch)
                else:
                    policy.reset(1)
                    t0 = time.perf_counter()
                    for single in singles:
                        policy.act(single)
                times[method].append(time.perf_counter() - t0)
        out.append({"B": b, "batched": _ms(times["batched"]), "per_env": _ms(times["per_env"])})
    return out


# --------------------------------------------------------------------------- report
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="about a minute: small sizes")
    parser.add_argument("--tasks", nargs="+", default=default_tasks(), help="for (a, b)")
    parser.add_argument("--workers", type=int, default=None, help="N of (d); default: cores")
    parser.add_argument("--record", default=None, help="append the section to this file")
    args = parser.parse_args(argv)
    size = QUICK if args.quick else DEFAULT
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n_workers = args.workers or cores

    started = datetime.datetime.now().astimezone()
    load_start = os.getloadavg()
    t_start = time.perf_counter()

    costs = [step_cost(task, size["rounds"], size["steps"]) for task in args.tasks]
    build = state_building(size["demos"], size["build_reps"])
    from crest_train.policies import POLICIES

    data = bc_arrays(build["demos"], (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    pool = pools(
        policy,
        size["pool_envs"],
        size["pool_jobs"],
        size["pool_horizon"],
        size["pool_rounds"],
        n_workers,
    )
    obs_pool = [{k: v[t] for k, v in d.obs.items()} for d in build["demos"] for t in (0, 20)]
    infer = inference(policy, obs_pool, [1, size["pool_envs"], 32], size["infer_reps"])

    load_end = os.getloadavg()
    total_s = time.perf_counter() - t_start
    import robosuite

    command = "python benchmarks/throughput.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    lines = [
        f"## Rollout throughput: step cost, state building, workers, policy ({started:%Y-%m-%d})",
        "",
        f"- command: `{command.strip()}`",
        f"- date: {started:%Y-%m-%d %H:%M %Z}; host: {cores} usable cores ({_cpu_model()}), "
        f"load average {load_start[0]:.1f} at start, {load_end[0]:.1f} at end; "
        f"run took {total_s:.0f} s",
        f"- robosuite {robosuite.__version__}, mujoco {mujoco.__version__}, torch "
        f"{torch.__version__} (1 thread)",
        "",
        f"(a, b) control step (20 Hz, {costs[0]['substeps']} substeps), {size['rounds']} "
        f"interleaved rounds x {size['steps']} steps; floor = `mj_step` x substeps, same model",
        "",
        "| task | floor ms | stock ms | fast ms | stock / floor | fast / floor | fast / stock "
        "| bitwise (steps checked) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in costs:
        verdict = "yes" if c["first_diff"] is None else f"NO (round, step {c['first_diff']})"
        lines.append(
            f"| {c['task']} | {c['floor']:.2f} | {c['stock']:.2f} | {c['fast']:.2f} "
            f"| {c['stock'] / c['floor']:.1f} | {c['fast'] / c['floor']:.1f} "
            f"| {c['fast'] / c['stock']:.2f} | {verdict} ({c['checked']}) |"
        )
    ms = build["ms"]
    lines += [
        "",
        f"(c) mid-task states of {len(build['demo_lengths'])} scripted lift demos (lengths "
        f"{build['demo_lengths']}), {size['build_reps']} reps; the demo's model already "
        f"loaded (a restore that recompiles, another demo's model loaded: "
        f"{build['recompile_ms']:.0f} ms); same state from every method: "
        f"{'yes' if build['all_equal'] else 'NO'}",
        "",
        "| phase | prefix steps | restore ms | replay fast ms | replay stock ms "
        "| replay fast / restore | replay stock / restore |",
        "|---|---|---|---|---|---|---|",
    ]
    mix = {m: statistics.fmean(ms[(p, m)] for p in PHASES) for m in ("restore", "replay_fast")}
    mix["replay_stock"] = statistics.fmean(ms[(p, "replay_stock")] for p in PHASES)
    for p in PHASES:
        r, f_, s_ = ms[(p, "restore")], ms[(p, "replay_fast")], ms[(p, "replay_stock")]
        lines.append(
            f"| {p} | {build['steps'][p]:.0f} | {r:.2f} | {f_:.1f} | {s_:.1f} "
            f"| {f_ / r:.0f} | {s_ / r:.0f} |"
        )
    lines.append(
        f"| mix (mean) | - | {mix['restore']:.2f} | {mix['replay_fast']:.1f} "
        f"| {mix['replay_stock']:.1f} | {mix['replay_fast'] / mix['restore']:.0f} "
        f"| {mix['replay_stock'] / mix['restore']:.0f} |"
    )
    serial = pool["wall_s"]["serial"]
    lines += [
        "",
        f"(d) {pool['n_jobs']} lift rollouts (seeded starts, horizon {pool['horizon']}, "
        f"{pool['env_steps']} env steps, untrained crest_mlp), {pool['n_envs']} envs per "
        f"batch; a cold round (every restore of a new seed's snapshot recompiles the model: lift "
        f"samples the cube size at build), then {size['pool_rounds']} interleaved warm rounds "
        f"(each env gets the same jobs: no recompile); rows equal across executors: "
        f"{'yes' if pool['rows_equal'] else 'NO'}",
        "",
        "| executor | pool start-up s | cold round s | warm round s | warm env steps / s "
        "| warm x serial | policy share of warm wall |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in pool["configs"]:
        w = pool["wall_s"][name]
        lines.append(
            f"| {name} | {pool['startup_s'][name]:.1f} | {pool['cold_s'][name]:.2f} | {w:.2f} "
            f"| {pool['env_steps'] / w:.0f} | {serial / w:.2f} "
            f"| {100 * pool['policy_share'][name]:.0f}% |"
        )
    lines += [
        "",
        f"(e) crest_mlp `act` (hidden {tuple(policy.config.hidden_dims)}, CPU, 1 thread), "
        f"{size['infer_reps']} interleaved reps",
        "",
        "| B envs | batched ms | per-env ms (B calls) | per-env / batched |",
        "|---|---|---|---|",
    ]
    for row in infer:
        lines.append(
            f"| {row['B']} | {row['batched']:.2f} | {row['per_env']:.2f} "
            f"| {row['per_env'] / row['batched']:.1f} |"
        )
    lines += [
        "",
        "Not measured: the paper-shaped audit against a naive one (issue 9, item 6).",
    ]
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
