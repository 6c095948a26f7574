"""Is the faster OSC path (``envs.fast_osc``, ``task.fast_osc``) safe to default? (issue 20 item 4)

    .venv/bin/python benchmarks/osc_agreement.py [--quick] [--tasks lift door ...] [--seed 0]
                                                 [--record benchmarks/results/osc_agreement.md]

The fused path changes floating-point rounding only; it becomes the default only where both
(a) and (b) hold. Everything is drawn from ``--seed`` (recorded in the section) and compared
against the exact fast step (``fast_step``, bitwise the stock loop):

(a) Per-step agreement: states along scripted-expert demos of every task (random steps of
    the demos, each perturbed by ``robot_joint`` noise of a random sigma in ``STATE_SIGMAS``,
    then one control step with a random action), restored into an exact and a fused env.
    Reported: the largest |qpos| and |qvel| difference after the step, target <= 1e-9 (qpos),
    and how many states are within it; beside it the exact path's own sensitivity to rounding
    (the exact step again from the same state, every arm joint velocity one ulp up): where contacts
    amplify a last-bit difference (a Newton solve that stops one iteration apart), no
    rounding-only path can agree to 1e-9, and the baseline shows those states.
(b) Paired rollouts: the scripted expert closed loop (``ScriptedPolicy``, through the audit's
    ``run_jobs``) from mid-task demo states (phases 0.25 / 0.5 / 0.75) perturbed by
    ``robot_joint`` noise (``ROLLOUT_SIGMAS``), horizon = the demo's remaining steps + 40 (the
    audit's ``remaining`` rule), the same jobs on exact and fused envs. Reported: the fraction
    of pairs with the same outcome (success and status; target >= 98%) and the exact McNemar
    p-value on the discordant pairs (target p > 0.05), pooled and per task.
(c) Control-step cost: stock (``fast_step=False``), fast and fused ``RobosuiteEnv.step``
    against the physics floor (``mj_step`` x substeps on a copy of the fast env's state), the
    configurations interleaved step by step in ABBA order as ``benchmarks/throughput.py`` does
    (its helpers). Target: fused (or fast, where the fused path does not apply) <= 2.5x floor.

``--quick`` shrinks every section (a minute or two); the default takes about 15 minutes on
two cores. ``--record`` appends the printed section to a file.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import math
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

STATE_SIGMAS = (0.0, 0.01, 0.03, 0.1)
"""``robot_joint`` sigmas (rad) of the (a) states (one drawn per state)."""
ROLLOUT_SIGMAS = (0.03, 0.1, 0.2)
"""``robot_joint`` sigmas (rad) of the (b) rollouts (cycled over the jobs)."""
PHASES = (0.25, 0.5, 0.75)
BUFFER_STEPS = 40
"""(b) horizon: the demo's remaining steps + this (``audit.buffer_steps``'s default)."""
QPOS_TARGET = 1e-9
EQUAL_TARGET = 0.98
P_TARGET = 0.05

DEFAULT = {
    "demos": 6,
    "libero_demos": 2,
    "states": 170,
    "libero_states": 160,
    "pairs": 50,
    "libero_pairs": 25,
    "rounds": 4,
    "steps": 60,
    "envs": 2,
}
"""Sizes: demos per task, (a) states per task, (b) pairs per task, (c) rounds x steps, (b) envs
per path (the rollout batch)."""
QUICK = {
    "demos": 2,
    "libero_demos": 1,
    "states": 20,
    "libero_states": 10,
    "pairs": 6,
    "libero_pairs": 3,
    "rounds": 2,
    "steps": 25,
    "envs": 2,
}


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of ``b`` and ``c`` discordant pairs.

    Under the null each discordant pair goes either way with probability 1/2:
    ``p = min(1, 2 * P[X <= min(b, c)])``, ``X ~ Binomial(b + c, 1/2)``; 1.0 when there is no
    discordant pair.

    Args:
        b: pairs where only the first path succeeded.
        c: pairs where only the second path succeeded.
    """
    if b < 0 or c < 0:
        raise ValueError(f"counts must be >= 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def _is_libero(task: str) -> bool:
    return task.startswith("libero_")


def _throughput():
    """``benchmarks/throughput.py`` as a module (its measurement helpers)."""
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    import throughput

    return throughput


# --------------------------------------------------------------------------- demo states
def demo_states(task: str, n_demos: int, seed: int) -> list[dict]:
    """Scripted demos of ``task`` and the snapshot at each of their steps (exact fast env).

    Returns:
        One dict per demo: ``demo`` (the ``Demo``) and ``snaps`` (one ``SimState`` per step,
        before that step's action).
    """
    from crest_train.datasets.generate import generate_demos
    from crest_train.tasks import make_env, make_expert

    demos = generate_demos(
        functools.partial(make_env, task), make_expert(task), n_demos, seed, progress=False
    )
    env = make_env(task)
    out = []
    for demo in demos:
        env.restore(demo.init_snapshot)
        snaps = []
        for action in demo.actions:
            snaps.append(env.snapshot())
            env.step(action)
        out.append({"demo": demo, "snaps": snaps})
    env.close()
    return out


def applies(env) -> bool:
    """Whether ``env`` (a ``RobosuiteEnv``) steps the fused way (``fast_step.fused_supported``)."""
    from crest_train.envs import fast_step

    return bool(env.fast_step and env.fast_osc and fast_step.fused_supported(env.env))


def _fused_counts(env) -> tuple[int, int]:
    """Substeps ``env`` ran fused and substeps the fused solve declined, so far."""
    stepper = env._fast_stepper
    return stepper.fused_substeps, stepper.declined_substeps


# --------------------------------------------------------------------------- (a) agreement
def step_agreement(task: str, demos: list[dict], n_states: int, seed: int) -> dict:
    """One control step, exact vs fused, from ``n_states`` perturbed demo states of ``task``."""
    from crest_train.states.perturbations import PERTURBATIONS
    from crest_train.tasks import make_env

    rng = np.random.default_rng([seed, 1])
    pool = [(d, t) for d in range(len(demos)) for t in range(len(demos[d]["snaps"]))]
    picks = sorted(rng.choice(len(pool), size=min(n_states, len(pool)), replace=False))
    exact, fused, nudged = make_env(task), make_env(task, fast_osc=True), make_env(task)
    perturb = PERTURBATIONS.get("robot_joint")
    qpos_diff, qvel_diff, ulp_diff = [], [], []
    try:
        for j, p in enumerate(picks):
            d, t = pool[p]
            exact.restore(demos[d]["snaps"][t])
            sigma = float(rng.choice(STATE_SIGMAS))
            perturb(exact, sigma, np.random.default_rng([seed, 2, j]))
            start = exact.snapshot()
            fused.restore(start)
            nudged.restore(start)
            arm = np.asarray(nudged.robot.controller.qvel_index)
            qvel = nudged.sim.data.qvel  # the exact path's own sensitivity to a last bit:
            qvel[arm] = np.nextafter(qvel[arm], np.inf)  # every arm joint velocity, 1 ulp up
            action = rng.uniform(-1.0, 1.0, size=7)
            action[6] = rng.choice([-1.0, 1.0])
            for env in (exact, fused, nudged):
                env.step(action)
            qpos_diff.append(float(np.max(np.abs(exact.qpos() - fused.qpos()))))
            qvel_diff.append(float(np.max(np.abs(exact.sim.data.qvel - fused.sim.data.qvel))))
            ulp_diff.append(float(np.max(np.abs(exact.qpos() - nudged.qpos()))))
        n_fused, n_declined = _fused_counts(fused)
        fits = applies(fused)
    finally:
        for env in (exact, fused, nudged):
            env.close()
    return {
        "task": task,
        "states": len(picks),
        "applies": fits,
        "max_qpos": max(qpos_diff),
        "median_qpos": statistics.median(qpos_diff),
        "within": sum(x <= QPOS_TARGET for x in qpos_diff),
        "max_qvel": max(qvel_diff),
        "max_ulp": max(ulp_diff),
        "ulp_within": sum(x <= QPOS_TARGET for x in ulp_diff),
        "both_above": sum(
            x > QPOS_TARGET and y > QPOS_TARGET for x, y in zip(qpos_diff, ulp_diff, strict=True)
        ),
        "fused": n_fused,
        "declined": n_declined,
    }


# --------------------------------------------------------------------------- (b) paired rollouts
def paired_rollouts(task: str, demos: list[dict], n_pairs: int, n_envs: int, seed: int) -> dict:
    """The same expert rollout jobs on exact and fused envs; paired outcomes of ``task``."""
    from crest_train.audit.rollout import Job, run_jobs
    from crest_train.policies.scripted import ScriptedPolicy
    from crest_train.tasks import make_env, make_expert

    starts = []
    for d, entry in enumerate(demos):
        length = entry["demo"].length
        for phase in PHASES:
            t = int(round(phase * length))
            starts.append((d, phase, t, entry["snaps"][t], length - t))
    jobs = []
    for j in range(n_pairs):
        d, phase, t, snap, remaining = starts[j % len(starts)]
        sigma = ROLLOUT_SIGMAS[(j // len(starts)) % len(ROLLOUT_SIGMAS)]
        key = {"task": task, "demo": d, "phase": phase, "sigma": sigma, "pair": j}
        jobs.append(
            Job(key, snap, "robot_joint", sigma, seed * 1_000_003 + j, remaining + BUFFER_STEPS)
        )
    outcomes, wall = {}, {}
    for name, kwargs in (("exact", {}), ("fused", {"fast_osc": True})):
        envs = [make_env(task, **kwargs) for _ in range(n_envs)]
        policy = ScriptedPolicy(functools.partial(make_expert, task), envs, "scripted_expert")
        t0 = time.perf_counter()
        rows = list(run_jobs(envs, policy, jobs, progress=False))
        wall[name] = time.perf_counter() - t0
        outcomes[name] = {r["pair"]: r for r in rows}
        if name == "fused":
            counts = [_fused_counts(e) for e in envs]
        for env in envs:
            env.close()
    pairs = [(outcomes["exact"][j], outcomes["fused"][j]) for j in range(n_pairs)]
    equal = sum(a["success"] == b["success"] and a["status"] == b["status"] for a, b in pairs)
    same_steps = sum(a["steps"] == b["steps"] for a, b in pairs)
    b = sum(a["success"] and not f["success"] for a, f in pairs)
    c = sum(f["success"] and not a["success"] for a, f in pairs)
    return {
        "task": task,
        "pairs": n_pairs,
        "equal": equal,
        "same_steps": same_steps,
        "b": b,
        "c": c,
        "exact_success": sum(a["success"] for a, _ in pairs),
        "fused_success": sum(f["success"] for _, f in pairs),
        "errors": sum(a["status"] != "ok" or f["status"] != "ok" for a, f in pairs),
        "env_steps": sum(a["steps"] + f["steps"] for a, f in pairs),
        "wall": wall,
        "fused": sum(x for x, _ in counts),
        "declined": sum(y for _, y in counts),
    }


# --------------------------------------------------------------------------- (c) step cost
def step_cost(task: str, rounds: int, steps: int) -> dict:
    """Per-step times of stock, fast, fused and the floor on ``task`` (throughput's method).

    Interleaved step by step in ABBA order; every env steps the same actions from the same
    start each round; the floor runs ``mj_step`` x substeps on a copy of the fast env's state.
    Also checked: fast is bitwise stock at every step (as ``throughput.step_cost``), and the
    largest |qpos| drift of fused from fast over the timed stretch.
    """
    import mujoco

    from crest_train.tasks import make_env

    tp = _throughput()
    envs = {
        "stock": make_env(task, fast_step=False),
        "fast": make_env(task),
        "fused": make_env(task, fast_osc=True),
    }
    fast = envs["fast"]
    fast.reset(0)
    start = fast.snapshot()
    model, _ = fast._mj()
    n_sub = fast._n_substeps()
    floor_data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    actions = tp._actions(steps * rounds + 10, seed=1)
    times: dict[str, list[float]] = {"stock": [], "fast": [], "fused": [], "floor": []}
    cpu: dict[str, list[float]] = {name: [] for name in times}
    first_diff, checked, drift = None, 0, 0.0
    for env in envs.values():  # warm-up (numba dispatch and compile, first allocations)
        env.restore(start)
        for a in actions[:5]:
            env.step(a)
    for r in range(rounds):
        obs = {name: env.restore(start) for name, env in envs.items()}
        for t, a in enumerate(actions[r * steps : (r + 1) * steps]):
            mujoco.mj_getState(model, fast._mj()[1], state, spec)
            mujoco.mj_setState(model, floor_data, state, spec)
            for name in tp._order(["stock", "fast", "fused", "floor"], t):
                c0, t0 = time.thread_time(), time.perf_counter()
                if name == "floor":
                    for _ in range(n_sub):
                        mujoco.mj_step(model, floor_data)
                else:
                    obs[name] = envs[name].step(a)
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.thread_time() - c0)
            checked += 1
            same = np.array_equal(
                tp._integration_state(fast), tp._integration_state(envs["stock"])
            ) and all(np.array_equal(obs["fast"][k], obs["stock"][k]) for k in obs["fast"])
            if first_diff is None and not same:
                first_diff = (r, t)
            drift = max(drift, float(np.max(np.abs(fast.qpos() - envs["fused"].qpos()))))
    fits = applies(envs["fused"])
    for env in envs.values():
        env.close()
    return {
        "task": task,
        "substeps": n_sub,
        "applies": fits,
        **{name: tp._ms(v) for name, v in times.items()},
        "cpu": {name: tp._ms(v) for name, v in cpu.items()},
        "checked": checked,
        "first_diff": first_diff,
        "drift": drift,
    }


# --------------------------------------------------------------------------- report
def _load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _fmt(x: float) -> str:
    return "0" if x == 0 else f"{x:.1e}"


def main(argv: list[str] | None = None) -> int:
    tp = _throughput()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (a minute or two)")
    parser.add_argument("--tasks", nargs="+", default=tp.default_tasks())
    parser.add_argument("--seed", type=int, default=0, help="root of every draw")
    parser.add_argument("--sections", default="abc", help="which of a, b, c to run")
    parser.add_argument("--record", default=None, help="append the section to this file")
    args = parser.parse_args(argv)
    size = QUICK if args.quick else DEFAULT
    started = datetime.datetime.now().astimezone()
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_THREAD_LIMIT")}
    nproc = subprocess.run(["nproc"], capture_output=True, text=True, env=env).stdout.strip()
    load_start = _load()
    t_start = time.perf_counter()

    agree, paired, costs = [], [], []
    for task in args.tasks:
        lib = _is_libero(task)
        if "a" in args.sections or "b" in args.sections:
            demos = demo_states(task, size["libero_demos" if lib else "demos"], args.seed)
        if "a" in args.sections:
            n = size["libero_states" if lib else "states"]
            agree.append(step_agreement(task, demos, n, args.seed))
            print(f"[a] {agree[-1]}", file=sys.stderr, flush=True)
        if "b" in args.sections:
            n = size["libero_pairs" if lib else "pairs"]
            paired.append(paired_rollouts(task, demos, n, size["envs"], args.seed))
            print(f"[b] {paired[-1]}", file=sys.stderr, flush=True)
        if "c" in args.sections:
            costs.append(step_cost(task, size["rounds"], size["steps"]))
            print(f"[c] {costs[-1]}", file=sys.stderr, flush=True)

    total_s = time.perf_counter() - t_start
    load_end = _load()
    import mujoco
    import numba
    import robosuite

    command = "python benchmarks/osc_agreement.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    lines = [
        f"## Faster OSC path: agreement, paired outcomes, step cost ({started:%Y-%m-%d})",
        "",
        f"- command: `{command.strip()}`",
        f"- date: {started:%Y-%m-%d %H:%M %Z}; `nproc`: {nproc}; host: {tp._cpu_model()}; "
        f"run took {total_s:.0f} s",
        f"- `uptime` at start: `{load_start}`",
        f"- `uptime` at end: `{load_end}`",
        f"- robosuite {robosuite.__version__}, mujoco {mujoco.__version__}, numba "
        f"{numba.__version__}; seed {args.seed}",
        "",
    ]
    verdict_a = verdict_b = None
    if agree:
        lines += [
            f"(a) one control step from perturbed demo states (random demo steps, `robot_joint` "
            f"sigma drawn from {list(STATE_SIGMAS)} rad, a random action), exact fast step vs "
            f"fused OSC; target max |qpos diff| <= {QPOS_TARGET:g}",
            "",
            "| task | fused path applies | states | max abs qpos diff | median | states "
            "within target | max abs qvel diff | baseline: exact, arm qvel + 1 ulp: max abs "
            "qpos diff | baseline within target | above target in both | substeps fused / "
            "declined |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for a in agree:
            lines.append(
                f"| {a['task']} | {'yes' if a['applies'] else 'no'} | {a['states']} "
                f"| {_fmt(a['max_qpos'])} | {_fmt(a['median_qpos'])} | {a['within']} "
                f"| {_fmt(a['max_qvel'])} | {_fmt(a['max_ulp'])} | {a['ulp_within']} "
                f"| {a['both_above']} | {a['fused']} / {a['declined']} |"
            )
        n_states = sum(a["states"] for a in agree)
        worst = max(a["max_qpos"] for a in agree if a["applies"]) if agree else float("nan")
        verdict_a = all(a["max_qpos"] <= QPOS_TARGET for a in agree if a["applies"])
        within = sum(a["within"] for a in agree)
        ulp_within = sum(a["ulp_within"] for a in agree)
        lines += [
            "",
            f"{n_states} states in all; worst max |qpos diff| {_fmt(worst)}; {within} states "
            f"within {QPOS_TARGET:g} (the 1-ulp baseline: {ulp_within}): (a) "
            f"{'holds' if verdict_a else 'does NOT hold'}.",
            "",
        ]
    if paired:
        lines += [
            f"(b) scripted expert closed loop from mid-task demo states (phases {list(PHASES)}), "
            f"`robot_joint` sigma cycled over {list(ROLLOUT_SIGMAS)} rad, horizon = remaining "
            f"+ {BUFFER_STEPS}; the same jobs on exact and fused envs; exact McNemar on the "
            "discordant pairs (b: only exact succeeds, c: only fused succeeds)",
            "",
            "| task | pairs | exact successes | fused successes | equal outcomes | same length "
            "| b | c | McNemar p | errors | env steps | wall exact / fused s | substeps "
            "fused / declined |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for p in paired:
            lines.append(
                f"| {p['task']} | {p['pairs']} | {p['exact_success']} | {p['fused_success']} "
                f"| {p['equal']} ({100 * p['equal'] / p['pairs']:.1f}%) | {p['same_steps']} "
                f"| {p['b']} | {p['c']} | {mcnemar_exact_p(p['b'], p['c']):.3g} | {p['errors']} "
                f"| {p['env_steps']} | {p['wall']['exact']:.0f} / {p['wall']['fused']:.0f} "
                f"| {p['fused']} / {p['declined']} |"
            )
        n = sum(p["pairs"] for p in paired)
        eq = sum(p["equal"] for p in paired)
        b, c = sum(p["b"] for p in paired), sum(p["c"] for p in paired)
        pval = mcnemar_exact_p(b, c)
        verdict_b = n >= 200 and eq / n >= EQUAL_TARGET and pval > P_TARGET
        lines += [
            f"| all | {n} | {sum(p['exact_success'] for p in paired)} "
            f"| {sum(p['fused_success'] for p in paired)} | {eq} ({100 * eq / n:.1f}%) "
            f"| {sum(p['same_steps'] for p in paired)} | {b} | {c} | {pval:.3g} "
            f"| {sum(p['errors'] for p in paired)} | {sum(p['env_steps'] for p in paired)} | - "
            "| - |",
            "",
            f"(b) {'holds' if verdict_b else 'does NOT hold'} (targets: >= 200 pairs, >= "
            f"{100 * EQUAL_TARGET:.0f}% equal, McNemar p > {P_TARGET}).",
            "",
        ]
    if costs:
        lines += [
            f"(c) control step (20 Hz, {costs[0]['substeps']} substeps), {size['rounds']} "
            f"interleaved rounds x {size['steps']} steps (ABBA); floor = `mj_step` x substeps, "
            "same model; target <= 2.5x floor",
            "",
            "| task | floor ms | stock ms | fast ms | fused ms | stock / floor | fast / floor "
            "| fused / floor | fused / fast | fast bitwise stock (steps) | fused drift from fast, "
            "max abs qpos |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in costs:
            verdict = "yes" if c["first_diff"] is None else f"NO (round, step {c['first_diff']})"
            lines.append(
                f"| {c['task']} | {c['floor']:.2f} | {c['stock']:.2f} | {c['fast']:.2f} "
                f"| {c['fused']:.2f} | {c['stock'] / c['floor']:.1f} "
                f"| {c['fast'] / c['floor']:.1f} | {c['fused'] / c['floor']:.1f} "
                f"| {c['fused'] / c['fast']:.2f} "
                f"| {verdict} ({c['checked']}) | {_fmt(c['drift'])} |"
            )
        lines += [
            "",
            "(c') the same steps timed in CPU time of this thread (`time.thread_time`), which "
            "leaves out the time the process waited for a core on a shared box",
            "",
            "| task | floor ms | stock ms | fast ms | fused ms | stock / floor | fast / floor "
            "| fused / floor | fused / fast |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for c in costs:
            u = c["cpu"]
            lines.append(
                f"| {c['task']} | {u['floor']:.2f} | {u['stock']:.2f} | {u['fast']:.2f} "
                f"| {u['fused']:.2f} | {u['stock'] / u['floor']:.1f} "
                f"| {u['fast'] / u['floor']:.1f} | {u['fused'] / u['floor']:.1f} "
                f"| {u['fused'] / u['fast']:.2f} |"
            )
        lines.append("")
    if verdict_a is not None and verdict_b is not None:
        lines.append(
            "Default: both (a) and (b) hold, the fused path qualifies."
            if verdict_a and verdict_b
            else "Default: (a) and (b) do not both hold; the fused path stays opt-in."
        )
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        Path(args.record).parent.mkdir(parents=True, exist_ok=True)
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
