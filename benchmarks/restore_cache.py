"""Restores cycling over demos' models: recompile every switch vs compiled models cached (#20.5).

    OMP_NUM_THREADS=1 uv run python benchmarks/restore_cache.py [--demos K] [--restores N]
                                      [--rounds R] [--cameras] [--no-torch]

Lift samples its cube size when the model is built, so every scripted demo has its own model
XML. The mid-task snapshots (tau 0.5, ``build_candidates``) of K scripted lift demos are
restored N times in turn (demo 0, 1, ..., K-1, 0, ...) by one fresh env per configuration:

- **recompile**: ``model_cache_size = 0``, the old path: robosuite's ``reset_from_xml_string``
  on every switch (compile, and ``MjSim.free`` of the old sim with its full ``gc.collect()``).
- **cached, cold**: the defaults, the process's shared compiled models cleared first: the first
  restore of each XML compiles, later ones switch to the env's own sim.
- **cached, warm**: the defaults, another env having compiled the K models: the first restore
  of each XML copies the shared compiled model (``mj_copyModel``), later ones switch.

R rounds in ABBA order (load drift hits all alike), medians. "first K" is the restores that
compile or copy, "later" the switches to a kept sim. Every restore's observation is checked
equal (bitwise) across the configurations. torch (and LeRobot's policies, when installed) is
imported first unless ``--no-torch``, as in an audit: a full collection's cost grows with the
heap. RSS: one env restoring the K models (its sims plus the shared models), then the shared
models dropped.
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import time

import numpy as np

from crest_train.datasets.generate import generate_demos
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.envs.robosuite_env import clear_shared_models
from crest_train.states.candidates import build_candidates
from crest_train.tasks import make_env, make_expert


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _heavy_imports() -> list[str]:
    loaded = []
    try:
        import torch

        torch.set_num_threads(1)
        loaded.append("torch")
        import lerobot.policies  # noqa: F401

        loaded.append("lerobot.policies")
    except ImportError:
        pass
    return loaded


def _run(states, n: int, config: str, env_kw: dict) -> tuple[list[float], list[dict]]:
    """Per-restore seconds and observations of N restores cycling over ``states``."""
    if config == "cached, cold":
        clear_shared_models()
    elif config == "cached, warm":
        other = make_env("lift", **env_kw)
        for state in states:
            other.restore(state)
        other.close()
    env = make_env("lift", **env_kw)
    if config == "recompile":
        env.model_cache_size = 0
    times, obs = [], []
    for i in range(n):
        t0 = time.perf_counter()
        obs.append(env.restore(states[i % len(states)]))
        times.append(time.perf_counter() - t0)
    env.close()
    return times, obs


def _same(a: list[dict], b: list[dict]) -> bool:
    keys = [k for k in a[0] if k in (STATE_KEY, ENV_STATE_KEY) or k.startswith("observation.")]
    return all(np.array_equal(x[k], y[k]) for x, y in zip(a, b, strict=True) for k in keys)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demos", type=int, default=4, help="K demos (models) to cycle over")
    parser.add_argument("--restores", type=int, default=40, help="N restores per round")
    parser.add_argument("--rounds", type=int, default=2, help="ABBA rounds (2: A B B A)")
    parser.add_argument("--cameras", action="store_true", help="agentview + wrist, 128 px")
    parser.add_argument("--no-torch", action="store_true", help="skip torch / LeRobot imports")
    args = parser.parse_args(argv)
    loaded = [] if args.no_torch else _heavy_imports()
    env_kw = {"cameras": ("agentview", "wrist")} if args.cameras else {}

    demos = generate_demos(
        lambda: make_env("lift"), make_expert("lift"), args.demos, seed=3, progress=False
    )
    env = make_env("lift")
    states = [c.state for c in build_candidates(env, demos, [0.5], progress=False)]
    env.close()
    assert len({s.model_xml for s in states}) == args.demos

    t0 = time.perf_counter()
    gc.collect()
    collect_ms = 1e3 * (time.perf_counter() - t0)

    configs = ["recompile", "cached, cold", "cached, warm"]
    times: dict[str, list[list[float]]] = {name: [] for name in configs}
    obs: dict[str, list[dict]] = {}
    for r in range(args.rounds):
        for name in configs if r % 2 == 0 else reversed(configs):
            dt, got = _run(states, args.restores, name, env_kw)
            times[name].append(dt)
            assert _same(obs.setdefault(name, got), got), f"{name}: rounds differ"
    for name in configs[1:]:
        assert _same(obs["recompile"], obs[name]), f"{name} differs from recompiles"

    clear_shared_models()
    gc.collect()
    rss0 = _rss_mib()
    env = make_env("lift", **env_kw)
    env.restore(states[0])
    gc.collect()
    rss1 = _rss_mib()
    for s in states[1:]:
        env.restore(s)
    gc.collect()
    rss_k = _rss_mib()
    clear_shared_models()
    gc.collect()
    rss_env = _rss_mib()
    env.close()

    k, n = args.demos, args.restores
    per_model = (rss_k - rss1) / max(1, k - 1)
    med = {name: statistics.median(sum(t) for t in times[name]) for name in configs}
    print(
        f"lift, {k} demos' mid-task snapshots restored {n} times in turn, {args.rounds} rounds "
        f"ABBA, cameras={bool(args.cameras)}, imports={loaded or 'none'}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load "
        f"{os.getloadavg()[0]:.1f}, one gc.collect() here: {collect_ms:.0f} ms"
    )
    print("| path | total s | ms / restore | first K: ms each | later: ms each |")
    print("|---|---|---|---|---|")
    for name in configs:
        first = statistics.median(1e3 * x for t in times[name] for x in t[:k])
        later = statistics.median(1e3 * x for t in times[name] for x in t[k:])
        print(
            f"| {name} | {med[name]:.2f} | {1e3 * med[name] / n:.1f} | {first:.1f} | {later:.1f} |"
        )
    print(
        f"recompile / cached: cold {med['recompile'] / med['cached, cold']:.1f}x, warm "
        f"{med['recompile'] / med['cached, warm']:.1f}x (observations bitwise equal). RSS: "
        f"env + 1 model {rss1 - rss0:.0f} MiB; each further model {per_model:.0f} MiB"
        f" (env's sim + shared copy); the {k} shared models {rss_k - rss_env:.0f} MiB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
