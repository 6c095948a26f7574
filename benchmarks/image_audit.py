"""What an image audit costs against a state audit of the same jobs, on a CPU (issue 17).

    .venv/bin/python benchmarks/image_audit.py [--quick] [--size 84] [--states 2] [--seeds 4]
                                               [--horizon 150] [--record benchmarks/RESULTS.md]

Measured in one process on lift, with the box's GL backend (``MUJOCO_GL``; on a GPU-less box
Mesa's software rasteriser llvmpipe, through EGL or OSMesa):

(a) **Per-camera render cost**: ``envs.cameras.render_rgb`` of agentview and of the wrist camera
    at 64 / 84 / 128 px under each renderer setting (robosuite's default look; reflections off;
    reflections and shadows off; all three off), one env, interleaved rounds, median ms per
    image, with a state-only ``observation()`` for reference.
(b) **Image audit vs state audit** of the SAME jobs (the same start states: lift resets of
    ``--states`` seeds, so distinct cube sizes, i.e. models, each perturbed with ``--seeds``
    robot-joint noise seeds at one sigma, as CREST audits a state; the same horizons; batches
    of ``--envs`` envs in model lanes, the audit's layout; serial executor): an untrained
    LeRobot ``crest_mlp`` with chunk_size = n_action_steps = K (8) over agentview + wrist + the
    state, against an untrained state ``crest_mlp`` with the same K. Untrained policies fail,
    so every rollout runs its full horizon in both audits (the table gives the control steps,
    to check). The image audit runs four ways: rendering every step or on query
    (``run_batch(render=...)``: only where ``needs_images`` says the next ``act`` reads the
    images), with robosuite's look or with reflections off. Ratios are wall time over the
    state audit's (the mean of one state run before and one after the image runs, both
    printed: their spread is the load drift). On-query rows are checked equal to every-step
    rows (every field).
(c) **Where the image audit's time goes**: the share of its wall time in ``render_rgb`` (timed
    around each call; in brackets the renders that made a sim's GL context, and their share)
    and in ``policy.act``; the rest is physics, observables and the loop.

Every audit starts with its envs on another model than the jobs' (outside its wall time), so
each pays the model rebuilds and, with cameras, the GL contexts of a real audit (a new sim per
model: its first render costs ~1 s or more on llvmpipe); both policies' first call is made
before any audit.
``--quick``: 1 state x 4 seeds, horizon 40, 2 rounds (a few minutes on a loaded 2-core box).
``--record`` appends the printed section to a results file.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import statistics
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

torch.set_num_threads(1)

import numpy as np  # noqa: E402

from crest_train.audit.rollout import Job, LocalEnvs, run_jobs  # noqa: E402
from crest_train.envs import cameras  # noqa: E402
from crest_train.policies.lerobot_policy import LeRobotPolicy  # noqa: E402
from crest_train.tasks import make_env  # noqa: E402

CAMERAS = ("agentview", "wrist")
SETTINGS = {
    "default (robosuite's look)": {},
    "reflections off": {"reflections": False},
    "reflections + shadows off": {"reflections": False, "shadows": False},
    "all off": {"reflections": False, "shadows": False, "skybox": False},
}
K = 8
SIGMA = 0.03
"""Robot-joint perturbation of every job, radians."""


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


# ----------------------------------------------------------------------------- (a) render cost
def render_costs(sizes: list[int], rounds: int, reps: int) -> tuple[dict, float]:
    """Median ms per image {(setting, camera, size): ms}, and a state-only observation's ms."""
    env = make_env("lift", cameras=CAMERAS, camera_size=max(sizes))
    env.reset(0)
    env.observation()  # the GL context
    ids = {c: env.sim.model.camera_name2id(cameras.robosuite_camera(c)) for c in CAMERAS}
    full = {name: cameras.render_settings(s) for name, s in SETTINGS.items()}
    times: dict = {}
    state_ms = []
    for _ in range(rounds):
        for name, settings in full.items():
            for camera, cid in ids.items():
                for size in sizes:
                    cameras.render_rgb(env.sim, cid, size, size, settings)  # warm
                    for _ in range(reps):
                        t0 = time.perf_counter()
                        cameras.render_rgb(env.sim, cid, size, size, settings)
                        times.setdefault((name, camera, size), []).append(
                            1e3 * (time.perf_counter() - t0)
                        )
        for _ in range(reps):
            t0 = time.perf_counter()
            env.observation(images=False)
            state_ms.append(1e3 * (time.perf_counter() - t0))
    env.close()
    return {k: statistics.median(v) for k, v in times.items()}, statistics.median(state_ms)


# ----------------------------------------------------------------------------- (b) audits
class _Timed:
    """Accumulates seconds spent in ``envs.cameras.render_rgb`` and in ``policy.act``."""

    def __init__(self):
        self.render_s = 0.0
        self.renders = 0
        self.contexts = 0
        self.context_s = 0.0
        self._orig = cameras.render_rgb

    def __enter__(self):
        def timed(sim, *args, **kwargs):
            new = sim._render_context_offscreen is None  # this render makes the GL context
            t0 = time.perf_counter()
            try:
                return self._orig(sim, *args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self.render_s += dt
                self.renders += 1
                if new:
                    self.contexts += 1
                    self.context_s += dt

        cameras.render_rgb = timed  # robosuite_env calls it through the module
        return self

    def __exit__(self, *exc):
        cameras.render_rgb = self._orig


class _ActTimer:
    """The policy, with the seconds spent in ``act`` counted (``needs_images`` passed on)."""

    def __init__(self, inner, say: bool):
        self.inner, self.policy_id, self.act_s = inner, inner.policy_id, 0.0
        if say:
            self.needs_images = inner.needs_images

    def reset(self, n_envs: int = 1) -> None:
        self.inner.reset(n_envs)

    def act(self, obs):
        t0 = time.perf_counter()
        try:
            return self.inner.act(obs)
        finally:
            self.act_s += time.perf_counter() - t0


def _data(size: int, frames: int = 24) -> dict[str, np.ndarray]:
    """BC-shaped data of rendered lift frames (random moves, random labels): the policies' stats."""
    env = make_env("lift", cameras=CAMERAS, camera_size=size)
    rng = np.random.default_rng(5)
    obs = [env.reset(1)]
    obs += [env.step(a) for a in rng.uniform(-0.6, 0.6, size=(frames - 1, 7))]
    env.close()
    data = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    data["action"] = rng.uniform(-1.0, 1.0, size=(frames, 7)).astype(np.float32)
    return data


def _jobs(states: int, seeds: int, horizon: int) -> list[Job]:
    """``seeds`` perturbed rollouts of each of ``states`` lift starts (a model each)."""
    env = make_env("lift")
    jobs = []
    for s in range(states):
        env.reset(100 + s)  # a new seed: a new cube size, a new model
        start = env.snapshot()
        for k in range(seeds):
            key = {"state_id": f"lift/seed{100 + s}", "sigma": SIGMA, "seed_idx": k}
            jobs.append(Job(key, start, "robot_joint", SIGMA, 1000 * s + k, horizon))
    env.close()
    return jobs


PARK_SEED = 999
"""Every audit starts with its envs on this seed's model (none of the jobs'), so each pays the
same model rebuilds and GL contexts, whatever ran before it."""


def audit(envs, policy, jobs, render: str, say: bool) -> dict:
    """Wall time of one audit of ``jobs`` and where it went."""
    for env in envs:  # outside the wall time
        env.reset(PARK_SEED)
    timed_policy = _ActTimer(policy, say)
    backend = LocalEnvs(envs)
    with _Timed() as timer:
        t0 = time.perf_counter()
        rows = list(
            run_jobs(backend, timed_policy, jobs, progress=False, lanes=True, render=render)
        )
        wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "render_s": timer.render_s,
        "contexts": timer.contexts,
        "context_s": timer.context_s,
        "renders": timer.renders,
        "act_s": timed_policy.act_s,
        "steps": sum(r["steps"] for r in rows),
        "successes": sum(bool(r["success"]) for r in rows),
        "errors": sum(r["status"] != "ok" for r in rows),
        "rows": rows,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="1 state x 4 seeds, horizon 40, 2 rounds"
    )
    parser.add_argument("--size", type=int, default=84, help="audit image size, pixels")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 84, 128], help="(a) sizes")
    parser.add_argument("--states", type=int, default=2, help="start states (models)")
    parser.add_argument("--seeds", type=int, default=4, help="perturbation seeds per state")
    parser.add_argument("--envs", type=int, default=4, help="envs per lockstep batch")
    parser.add_argument("--horizon", type=int, default=150, help="control steps per rollout")
    parser.add_argument("--rounds", type=int, default=3, help="(a) interleaved rounds")
    parser.add_argument("--record", default=None, help="append the section to this file")
    args = parser.parse_args(argv)
    if args.quick:
        args.states, args.seeds, args.horizon, args.rounds = 1, 4, 40, 2

    started = datetime.datetime.now().astimezone()
    load_start = os.getloadavg()
    t_all = time.perf_counter()

    costs, state_obs_ms = render_costs(args.sizes, args.rounds, reps=3)

    data = _data(args.size)
    state_data = {k: v for k, v in data.items() if not k.startswith(cameras.IMAGE_KEY_PREFIX)}
    image_policy = LeRobotPolicy.from_config(
        "crest_mlp", data, seed=0, chunk_size=K, n_action_steps=K
    )
    state_policy = LeRobotPolicy.from_config(
        "crest_mlp", state_data, seed=0, chunk_size=K, n_action_steps=K
    )
    assert all(cameras.image_key(c) in image_policy.config.input_features for c in CAMERAS)
    jobs = _jobs(args.states, args.seeds, args.horizon)
    n_envs = min(args.envs, len(jobs))
    batch = {k: v[:n_envs] for k, v in data.items() if k.startswith("observation.")}
    for policy in (image_policy, state_policy):  # first calls (torch warm-up) outside the runs
        policy.reset(n_envs)
        policy.act(batch)
    state_envs = [make_env("lift") for _ in range(n_envs)]
    image_envs = {
        name: [
            make_env("lift", cameras=CAMERAS, camera_size=args.size, render=SETTINGS[name])
            for _ in range(n_envs)
        ]
        for name in ("default (robosuite's look)", "reflections off")
    }
    runs: dict[str, dict] = {}
    runs["state 1"] = audit(state_envs, state_policy, jobs, "every_step", say=True)
    for name, envs in image_envs.items():
        runs[f"{name}, every step"] = audit(envs, image_policy, jobs, "every_step", say=False)
        runs[f"{name}, on query"] = audit(envs, image_policy, jobs, "on_query", say=True)
    runs["state 2"] = audit(state_envs, state_policy, jobs, "every_step", say=True)
    for envs in (state_envs, *image_envs.values()):
        for env in envs:
            env.close()
    load_end = os.getloadavg()
    total_s = time.perf_counter() - t_all

    state_s = statistics.fmean([runs["state 1"]["wall_s"], runs["state 2"]["wall_s"]])
    same = {
        name: json.dumps(runs[f"{name}, on query"]["rows"], sort_keys=True)
        == json.dumps(runs[f"{name}, every step"]["rows"], sort_keys=True)
        for name in image_envs
    }

    command = "python benchmarks/image_audit.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    import mujoco
    import robosuite

    lines = [
        f"## Image audit cost (issue 17) ({started:%Y-%m-%d})",
        "",
        f"- command: `{command.strip()}`",
        f"- date: {started:%Y-%m-%d %H:%M %Z}; host: {cores} usable cores ({_cpu_model()}), "
        f"load average {load_start[0]:.1f} at start, {load_end[0]:.1f} at end; "
        f"{total_s / 60:.1f} min in all",
        f"- MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}, "
        f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'unset')}; robosuite "
        f"{robosuite.__version__}, mujoco {mujoco.__version__}, torch 1 thread",
        "",
        f"(a) Per-camera render cost, ms per image (median of {args.rounds} interleaved rounds x "
        f"3); a state-only observation (`observation(images=False)`) is {state_obs_ms:.1f} ms",
        "",
        "| setting | camera | " + " | ".join(f"{s} px" for s in args.sizes) + " |",
        "|---|---|" + "---|" * len(args.sizes),
    ]
    for name in SETTINGS:
        for camera in CAMERAS:
            cells = " | ".join(f"{costs[(name, camera, s)]:.1f}" for s in args.sizes)
            lines.append(f"| {name} | {camera} | {cells} |")
    lines += [
        "",
        f"(b, c) The same {len(jobs)} jobs (lift: {args.states} start states, each its own "
        f"model, x {args.seeds} robot_joint noise seeds at sigma {SIGMA} rad; horizon "
        f"{args.horizon}), {n_envs} envs per batch in model lanes, "
        f"serial; untrained `crest_mlp`, chunk_size = n_action_steps = {K}: images "
        f"(agentview + wrist, {args.size} px) + state vs state only. Ratio: wall time over the "
        f"state audit's ({state_s:.1f} s, the mean of the two state runs).",
        "",
        "| audit | wall s | x state audit | renders | render share (GL contexts) "
        "| policy share | steps | successes | errors |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, run in runs.items():
        ratio = run["wall_s"] / state_s
        lines.append(
            f"| {name} | {run['wall_s']:.1f} | {ratio:.2f} | {run['renders']} "
            f"| {100 * run['render_s'] / run['wall_s']:.0f}% "
            f"({run['contexts']}: {100 * run['context_s'] / run['wall_s']:.0f}%) "
            f"| {100 * run['act_s'] / run['wall_s']:.0f}% | {run['steps']} "
            f"| {run['successes']} | {run['errors']} |"
        )
    lines += [
        "",
        "- on-query rows equal to every-step rows (every field): "
        + ", ".join(f"{name}: {'yes' if ok else 'NO'}" for name, ok in same.items()),
        f"- target (issue 17): image audit <= 3x the state audit with K = {K}: "
        + ", ".join(
            f"{name}: {runs[name]['wall_s'] / state_s:.2f}x"
            f" ({'met' if runs[name]['wall_s'] / state_s <= 3 else 'not met'})"
            for name in runs
            if "on query" in name
        ),
    ]
    section = "\n".join(lines) + "\n"
    print(section)
    if args.record:
        with open(args.record, "a") as f:
            f.write("\n" + section)
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
