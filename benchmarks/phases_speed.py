"""Every phase on the env pool (#20 items 1-2): serial vs 1 and N worker processes, one run.

    OMP_NUM_THREADS=1 uv run python benchmarks/phases_speed.py [--quick] [--workers N]
                                      [--record benchmarks/RESULTS.md]

On lift with scripted demos (the demo cache), each phase a run steps envs in is timed on
``serial`` (this process: the first env for the setup phases, ``n_envs`` envs for the rest),
then on a process pool of 1 and of N workers (``audit.executor=process``), and its results are
checked equal across the three (verdicts, snapshots, oracle rows, stage data, bitwise):

- **verification**: prefix replay of every demo to every phase and each candidate's expert
  suffix + zero-action control (``audit.phases.verified_set_on``), both splits' worth;
- **official starts**: seeded resets (``official_starts_on``);
- **oracles**: the perturbed demo-suffix and tracking oracles from every audit state;
- **DART collection**: ``n_episodes`` perturbed-reset episodes, the expert labelling in the
  workers (``algos.resets.ResetStage.collect`` on the pool);
- **DAgger collection**: the same with a BC learner acting here on the batch each step.

Pools are built before their timer starts (a run builds one per task, once) and each phase runs
once on a pool warmed by the previous phase (compiled models cached per worker, as in a run).
Speedup = serial / pool; per-core efficiency = speedup / N (the issue's target: >= 90%).
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _demos(n: int):
    from crest_train.config import DemoConfig
    from crest_train.datasets.prepare import prepare_demos
    from crest_train.taskrun import make_task_env

    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"phases_speed_{n}"
    tmp.mkdir(exist_ok=True)
    make = functools.partial(make_task_env, "lift", 0)
    train, audit = prepare_demos(DemoConfig(n_train=n, n_audit=1), "lift", make, tmp, 0, False)
    return train, audit


def _same(a, b) -> bool:
    import json

    if isinstance(a, dict) and "action" in a:
        return sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
    return json.dumps(a, sort_keys=True, default=repr) == json.dumps(
        b, sort_keys=True, default=repr
    )


def _phases(demos, args):
    """name -> fn(pool) -> comparable result."""
    from crest_train.algos import ALGOS
    from crest_train.algos.base import StageContext
    from crest_train.algos.dagger import DaggerConfig
    from crest_train.algos.dart import DartConfig
    from crest_train.audit.auditor import AuditPlan, oracle_jobs
    from crest_train.audit.phases import official_starts_on, oracle_rows_on, verified_set_on
    from crest_train.datasets.generate import bc_arrays
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc
    from crest_train.taskrun import make_task_env
    from crest_train.tasks import make_expert

    phases = [0.0, 0.25, 0.5, 0.75]
    env0 = make_task_env("lift", 0)
    state = {}

    def verification(pool):
        cands, verdicts, kept = verified_set_on(pool, demos, phases, 10, False)
        state["kept"] = kept
        return [(c.state_id, c.state.flat.tolist()) for c in cands], [repr(v) for v in verdicts]

    def starts(pool):
        return [
            (s, st.flat.tolist()) for s, st in official_starts_on(pool, env0, args.starts, 100_000)
        ]

    def oracles(pool):
        kept = state["kept"][: args.oracle_states]
        plan = AuditPlan(kept, "robot_joint", [0.01, 0.03], 2, 20, 0, "h")
        jobs = oracle_jobs(plan, "oracle_tracking") + oracle_jobs(plan, "oracle_suffix")
        ks = {c.state_id: (c.demo, c.k) for c in kept}
        by_name = {d.name: d for d in demos}
        out = []
        for kind in ("oracle_suffix", "oracle_tracking"):
            js = [j for j in jobs if j.key["kind"] == kind]
            out += oracle_rows_on(pool, js, by_name, ks, kind, False)
        return out

    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=200, batch_size=64, seed=0, progress=False)

    def ctx(pool):
        return StageContext(
            policy=policy,
            resets=state["kept"],
            make_env=functools.partial(make_task_env, "lift", 0),
            expert=make_expert("lift"),
            demo_data=data,
            seed=0,
            progress=False,
            pool=pool,
        )

    def dart(pool):
        cfg = DartConfig(n_episodes=args.episodes, reset_sigmas=[0.01, 0.03])
        return ALGOS.make("dart", cfg).collect(ctx(pool))[0]

    def dagger(pool):
        cfg = DaggerConfig(n_episodes=args.episodes, reset_sigmas=[0.01, 0.03], beta=0.5)
        return ALGOS.make("dagger", cfg).collect(ctx(pool))[0]

    return {
        "verification": verification,
        "official starts": starts,
        "oracles": oracles,
        "DART collection": dart,
        "DAgger collection": dagger,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke of the benchmark)")
    p.add_argument("--workers", type=int, default=0, help="N (0: the machine's cores)")
    p.add_argument("--record", help="append the printed section to this file")
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    from crest_train.audit.executor import EnvPool, InProcessEnvs, machine_cores
    from crest_train.taskrun import make_task_env

    n = a.workers or machine_cores()
    a.demos, a.episodes, a.starts, a.oracle_states, a.n_envs = (
        (4, 8, 8, 4, 8) if a.quick else (16, 48, 24, 16, 8)
    )
    train, _ = _demos(a.demos)
    fns = _phases(train, a)
    make = functools.partial(make_task_env, "lift", 0)
    local = InProcessEnvs([make() for _ in range(a.n_envs)], owns=True)
    setup_local = InProcessEnvs(local.envs[:1])
    times: dict[str, dict[str, float]] = {k: {} for k in fns}
    results: dict[str, dict[str, object]] = {k: {} for k in fns}
    pools = {"serial": None, "1 worker": (1,), f"{n} workers": (n,)}
    for label, spec in pools.items():
        pool = local if spec is None else EnvPool(make, a.n_envs, spec[0])
        try:
            for name, fn in fns.items():
                use = (
                    setup_local
                    if spec is None and name in ("verification", "official starts", "oracles")
                    else pool
                )
                t0 = time.perf_counter()
                results[name][label] = fn(use)
                times[name][label] = time.perf_counter() - t0
        finally:
            if spec is not None:
                pool.close()
    local.close()
    load = os.getloadavg()
    quick = " --quick" if a.quick else ""
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    lines = [
        f"## phases_speed ({time.strftime('%Y-%m-%d %H:%M')}, {machine_cores()} cores, "
        f"load {load[0]:.1f}, {head.stdout.strip()})",
        "",
        f"`OMP_NUM_THREADS=1 uv run python benchmarks/phases_speed.py{quick}`: lift, "
        f"{a.demos} demos x 4 phases, {a.starts} official starts, oracles from "
        f"{a.oracle_states} states x 2 sigmas x 2 seeds, {a.episodes} collection episodes, "
        f"n_envs {a.n_envs}.",
        "",
        f"| phase | serial s | 1 worker s | {n} workers s | speedup vs serial | per core | equal |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in fns:
        t = times[name]
        s, w1, wn = t["serial"], t["1 worker"], t[f"{n} workers"]
        r = results[name]
        equal = all(_same(r["serial"], r[k]) for k in r)
        lines.append(
            f"| {name} | {s:.1f} | {w1:.1f} | {wn:.1f} | {s / wn:.2f}x | {s / wn / n:.0%} | "
            f"{'yes' if equal else 'NO'} |"
        )
    total = {k: sum(times[p][k] for p in fns) for k in pools}
    lines.append(
        f"| all | {total['serial']:.1f} | {total['1 worker']:.1f} | {total[f'{n} workers']:.1f} | "
        f"{total['serial'] / total[f'{n} workers']:.2f}x | "
        f"{total['serial'] / total[f'{n} workers'] / n:.0%} | |"
    )
    text = "\n".join(lines) + "\n"
    print(text)
    if a.record:
        with open(a.record, "a") as f:
            f.write("\n" + text)
    sys.exit(0 if all("NO" not in line for line in lines) else 1)


if __name__ == "__main__":
    main()
