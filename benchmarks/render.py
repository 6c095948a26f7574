"""Control-step cost of camera observations on a task, side by side in one run.

    .venv/bin/python benchmarks/render.py [--task lift] [--steps 20] [--rounds 3]
                                          [--sizes 84 128 224] [--record benchmarks/RESULTS.md]

``--task`` is any task name (``lift``, ``libero_object/0``: LIBERO's 128 / 256 px with
``--sizes 128 256``, needs the ``libero`` extra).

Configurations: no cameras, then agentview and agentview + wrist at each size (square images).
All envs are built first and reset to the same seed, so they follow the same trajectory; the
rounds interleave them (``--steps`` timed steps per env per round) so that load drift on a shared
box hits every configuration alike. A step is ``RobosuiteEnv.step`` (physics + observation with
its images). Reported: median and mean ms per step, the ratio of medians to the camera-free step,
and the median hard reset with a fresh seed (new model: a new GL context for camera envs).
``--record`` appends the printed section to a results file.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import statistics
import sys
import time

import numpy as np

from crest_train.tasks import make_env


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


def _configs(sizes: list[int]) -> list[tuple[str, tuple[str, ...], int | None]]:
    configs: list[tuple[str, tuple[str, ...], int | None]] = [("none", (), None)]
    for size in sizes:
        configs.append(("agentview", ("agentview",), size))
        configs.append(("agentview + wrist", ("agentview", "wrist"), size))
    return configs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="lift", help="task name (lift, libero_object/0, ...)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per env per round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    parser.add_argument("--sizes", type=int, nargs="+", default=[84, 128, 224], help="pixels")
    parser.add_argument("--resets", type=int, default=2, help="timed fresh-seed hard resets")
    parser.add_argument("--record", default=None, help="append the section to this file")
    args = parser.parse_args(argv)

    started = datetime.datetime.now().astimezone()
    load_start = os.getloadavg()
    configs = _configs(args.sizes)
    envs = []
    for _, cams, size in configs:
        kwargs = {"cameras": cams, "camera_size": size} if cams else {}
        envs.append(make_env(args.task, **kwargs))
    backend = os.environ.get("MUJOCO_GL", "unset")

    # fresh-seed hard resets (new model; camera envs make a new GL context on the first render)
    reset_ms: list[list[float]] = [[] for _ in configs]
    for i in range(args.resets):
        for j, env in enumerate(envs):
            t0 = time.perf_counter()
            env.reset(1000 + i)
            reset_ms[j].append(1e3 * (time.perf_counter() - t0))

    horizon = envs[0].horizon
    actions = _actions(horizon)
    for env in envs:
        env.reset(0)
        for a in actions[:3]:  # warm-up (first renders after a new context are slower)
            env.step(a)
    t_step = [3] * len(envs)
    step_ms: list[list[float]] = [[] for _ in configs]
    for _ in range(args.rounds):
        for j, env in enumerate(envs):
            for _ in range(args.steps):
                if t_step[j] >= horizon:  # never inside a timed step
                    env.reset(0)
                    t_step[j] = 0
                t0 = time.perf_counter()
                env.step(actions[t_step[j]])
                step_ms[j].append(1e3 * (time.perf_counter() - t0))
                t_step[j] += 1
    for env in envs:
        env.close()
    load_end = os.getloadavg()

    base = statistics.median(step_ms[0])
    command = "python benchmarks/render.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    import mujoco
    import robosuite

    lines = [
        f"## Rendering cost per control step, {args.task} ({started:%Y-%m-%d})",
        "",
        f"- command: `{command.strip()}`",
        f"- date: {started:%Y-%m-%d %H:%M %Z}; host: {cores} usable cores ({_cpu_model()}), "
        f"load average {load_start[0]:.1f} at start, {load_end[0]:.1f} at end",
        f"- MUJOCO_GL={backend}; robosuite {robosuite.__version__}, mujoco {mujoco.__version__}; "
        f"{args.rounds} interleaved rounds x {args.steps} steps per configuration",
        "",
        "| cameras | size (px) | ms/step median | ms/step mean | x no-camera step "
        "| render ms/step | hard reset ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for (name, _, size), times, resets in zip(configs, step_ms, reset_ms, strict=True):
        median = statistics.median(times)
        lines.append(
            f"| {name} | {size or '-'} | {median:.1f} | {statistics.fmean(times):.1f} "
            f"| {median / base:.1f} | {median - base:.1f} | {statistics.median(resets):.0f} |"
        )
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
