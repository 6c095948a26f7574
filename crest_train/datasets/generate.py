"""Scripted-expert demo generation (deterministic for a seed)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm.auto import tqdm

from crest_train.envs.base import SimEnv
from crest_train.states.demo import Demo

IMAGE_PREFIX = "observation.images."
"""Camera image keys: ``observation.images.<camera>``, uint8 (H, W, 3) per frame."""


def _obs_array(key: str, values: list) -> np.ndarray:
    """Stacked observations: images (``observation.images.*``) stay uint8, the rest float32."""
    arr = np.stack(values)
    return arr if key.startswith(IMAGE_PREFIX) else arr.astype(np.float32)


def record_expert_demo(
    env: SimEnv,
    expert,
    seed: int,
    name: str,
    max_steps: int | None = None,
    hold_steps: int = 0,
) -> Demo | None:
    """Roll the expert from ``env.reset(seed)`` until success (+ ``hold_steps``).

    Returns:
        The demo, or None when the expert did not succeed within ``max_steps`` (the env's
        horizon by default); failed attempts are never written as demos.
    """
    obs = env.reset(seed=seed)
    expert.reset()
    init = env.snapshot()
    states, actions, obs_seq = [], [], {k: [] for k in obs}
    max_steps = max_steps or env.horizon
    success_at = -1
    for t in range(max_steps):
        states.append(env.flat_state())
        for k, v in obs.items():
            obs_seq[k].append(v)
        action = np.asarray(expert.action(env), dtype=np.float64)
        actions.append(action)
        obs = env.step(action)
        if success_at < 0 and env.success():
            success_at = t
        if success_at >= 0 and t >= success_at + hold_steps:
            break
    if success_at < 0:
        return None
    n = len(actions)
    rewards = np.zeros(n)
    rewards[success_at:] = 1.0
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    return Demo(
        name=name,
        states=np.stack(states),
        actions=np.stack(actions),
        obs={k: _obs_array(k, v) for k, v in obs_seq.items()},
        model_file=init.model_xml,
        rewards=rewards,
        dones=dones,
        init_snapshot=init,
        attrs={"seed": seed},
    )


def generate_demos(
    make_env: Callable[[], SimEnv],
    expert,
    n: int,
    seed: int,
    max_attempts_factor: int = 3,
    progress: bool = True,
    expert_for_seed: Callable[[int], object] | None = None,
    pool=None,
) -> list[Demo]:
    """Record ``n`` successful expert demos from seeds ``seed, seed + 1, ...``.

    Seeds whose episode fails are skipped (their count is in each demo's ``seed`` gaps).
    ``expert_for_seed(s)``, when given, builds the expert for seed ``s`` (seeded per-demo
    variations); otherwise ``expert`` records every demo. With ``pool`` (an env pool whose
    envs ``make_env`` would build: the same observations) the episodes run in its workers,
    as many seeds per round as demos are missing, with the same demos: each is a function of
    its seed alone (``env.reset(seed)``, the expert reset), and the successes are kept in
    seed order; ``expert`` and ``expert_for_seed`` must then pickle.
    """
    if pool is not None:
        return _generate_on(pool, expert, n, seed, max_attempts_factor, progress, expert_for_seed)
    env = make_env()
    demos: list[Demo] = []
    s = seed
    bar = tqdm(total=n, desc="demos", disable=not progress)
    while len(demos) < n:
        if s - seed >= n * max_attempts_factor:
            raise RuntimeError(f"expert succeeded on only {len(demos)}/{s - seed} seeds")
        who = expert_for_seed(s) if expert_for_seed is not None else expert
        demo = record_expert_demo(env, who, s, f"demo_{len(demos)}")
        if demo is not None:
            demos.append(demo)
            bar.update(1)
        s += 1
    bar.close()
    env.close()
    return demos


def _record_seed(env: SimEnv, slot: dict, item: tuple) -> Demo | None:
    """One seed's episode beside an env (``pool.map``): ``item = (expert, factory, seed)``."""
    expert, expert_for_seed, seed = item
    who = expert_for_seed(seed) if expert_for_seed is not None else expert
    return record_expert_demo(env, who, seed, "demo")


def _generate_on(pool, expert, n, seed, max_attempts_factor, progress, expert_for_seed):
    """:func:`generate_demos` on an env pool: as many seeds per round as demos are missing."""
    from dataclasses import replace

    width = len(pool.heads())
    demos: list[Demo] = []
    s, last = seed, seed + n * max_attempts_factor
    bar = tqdm(total=n, desc="demos", disable=not progress)
    while len(demos) < n:
        if s >= last:
            raise RuntimeError(f"expert succeeded on only {len(demos)}/{s - seed} seeds")
        seeds = range(s, min(s + max(width, n - len(demos)), last))
        items = [(expert, expert_for_seed, k) for k in seeds]
        chunk = -(-len(items) // width)  # one round: every worker records its share in order
        for k, demo in zip(seeds, pool.map(_record_seed, items, chunk), strict=True):
            s = k + 1
            if demo is not None:
                demos.append(replace(demo, name=f"demo_{len(demos)}"))
                bar.update(1)
                if len(demos) == n:
                    break
    bar.close()
    return demos


def bc_arrays(demos: list[Demo], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Concatenate demos into a BC dataset (one row per frame, ordered by demo then frame).

    Keys: the obs ``keys``, state keys as float32 (N, D) and camera images
    (``observation.images.*``) as uint8 (N, H, W, 3); ``action`` (N, 7) float32 in [-1, 1];
    ``episode_index`` (the demo's position in ``demos``) and ``frame_index`` (N,) int64.

    Raises:
        ValueError: a demo lacks one of ``keys`` (names the key and the demo), or an image key
            is not (T, H, W, 3) uint8-valued.
    """
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    out.update(action=[], episode_index=[], frame_index=[])
    for i, d in enumerate(demos):
        for k in keys:
            if k not in d.obs:
                raise ValueError(
                    f"BC data: demo {d.name!r} has no observation key {k!r} "
                    f"(it has {', '.join(sorted(d.obs))})"
                )
            out[k].append(_bc_column(k, d.obs[k], d.name))
        out["action"].append(d.actions.astype(np.float32))
        out["episode_index"].append(np.full(d.length, i, dtype=np.int64))
        out["frame_index"].append(np.arange(d.length, dtype=np.int64))
    return {k: np.concatenate(v) for k, v in out.items()}


def _bc_column(key: str, values: np.ndarray, demo: str) -> np.ndarray:
    """One demo's frames of ``key``: images uint8 (T, H, W, 3), anything else float32."""
    if not key.startswith(IMAGE_PREFIX):
        return np.asarray(values).astype(np.float32)
    values = np.asarray(values)
    if values.ndim != 4 or values.shape[-1] != 3:
        raise ValueError(f"BC data: demo {demo!r} {key!r} must be (T, H, W, 3), got {values.shape}")
    if values.dtype != np.uint8:  # demo files may store images as float: exact integers only
        if not np.array_equal(values, np.clip(np.round(values), 0, 255)):
            raise ValueError(f"BC data: demo {demo!r} {key!r} holds non-uint8 values")
        values = values.astype(np.uint8)
    return values


def concat_bc(*parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Concatenate BC datasets, renumbering ``episode_index`` so episodes stay distinct.

    Every part must have the same keys; images (``observation.images.*``) stay uint8.

    Raises:
        ValueError: parts with different keys, or an image key that is uint8 in one part and
            not in another (concatenating would silently turn the images to float).
    """
    out: dict[str, list[np.ndarray]] = {k: [] for k in parts[0]}
    offset = 0
    for part in parts:
        if set(part) != set(out):
            raise ValueError(f"BC datasets have different keys: {sorted(part)} vs {sorted(out)}")
        for k, v in part.items():
            out[k].append(v + offset if k == "episode_index" else v)
        if part["episode_index"].size:
            offset += int(part["episode_index"].max()) + 1
    for k, values in out.items():
        if k.startswith(IMAGE_PREFIX) and len({np.asarray(v).dtype for v in values}) > 1:
            dtypes = sorted({str(np.asarray(v).dtype) for v in values})
            raise ValueError(f"BC datasets: {k!r} has dtypes {dtypes}; images must all be uint8")
    return {k: np.concatenate(v) for k, v in out.items()}
