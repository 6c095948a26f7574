"""Train an image policy by BC on scripted lift demos and measure its clean success.

``python -m scripts.train_vision_check --demos /tmp/lift40_img64.npz --preset crest_mlp_vision``

Records ``--n-demos`` expert demos with cameras (``agentview`` + ``wrist`` at ``--size`` px)
from seeds ``--demo-seed`` onward into ``--demos`` (an ``.npz`` BC dataset: images uint8
(N, H, W, 3)) unless the file exists, trains the ``conf/policy/<preset>.yaml`` policy (its
``type``, ``bc_steps``, ``batch_size``, ``lr`` and ``overrides``; ``--steps`` / ``--batch-size``
/ ``--set key=value`` override them) on ``observation.state`` + the images (no
``observation.environment_state``: the policy must find the cube in the images), then rolls it
out from ``env.reset(seed)`` for seeds ``--eval-seed``, ... (disjoint from the demo seeds),
``--n-envs`` envs in lockstep, each rendering its cameras only where the policy's
``needs_images()`` says the next ``act`` reads them. ``--state-baseline`` also trains and rolls
out the state default (``conf/policy/crest_mlp.yaml`` on state + environment state) on the same
demos and seeds. Prints one JSON line per policy: training time (s), steps, batch, final loss,
successes / episodes, renders.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

CAMERAS = ("agentview", "wrist")
STATE, ENV_STATE = "observation.state", "observation.environment_state"
CONF = Path(__file__).resolve().parents[1] / "crest_train" / "conf" / "policy"


def record(path: Path, n: int, seed: int, size: int) -> dict[str, np.ndarray]:
    """Record ``n`` lift demos with cameras and write their BC arrays (images uint8) to ``path``."""
    from crest_train.datasets.generate import generate_demos
    from crest_train.tasks import make_env, make_expert

    def env():
        return make_env("lift", cameras=CAMERAS, camera_size=size)

    t0 = time.time()
    demos = generate_demos(env, make_expert("lift"), n, seed, progress=True)
    keys = [STATE, ENV_STATE, *(f"observation.images.{c}" for c in CAMERAS)]
    data = {k: np.concatenate([d.obs[k] for d in demos]) for k in keys}
    data["action"] = np.concatenate([d.actions for d in demos]).astype(np.float32)
    data["episode_index"] = np.concatenate(
        [np.full(d.length, i, np.int64) for i, d in enumerate(demos)]
    )
    data["frame_index"] = np.concatenate([np.arange(d.length, dtype=np.int64) for d in demos])
    data["demo_seed"] = np.array([d.attrs["seed"] for d in demos], np.int64)
    np.savez(path, **data)
    print(f"recorded {n} demos, {len(data['action'])} frames in {time.time() - t0:.0f} s")
    return data


def preset(name: str) -> dict:
    """``conf/policy/<name>.yaml`` without its Hydra ``defaults``."""
    import yaml

    cfg = yaml.safe_load((CONF / f"{name}.yaml").read_text())
    cfg.pop("defaults", None)
    return cfg


def evaluate(policy, seeds: list[int], n_envs: int, cameras: tuple[str, ...], size: int) -> dict:
    """Clean success of ``policy`` from ``env.reset(seed)`` of each seed (lift's horizon).

    Envs whose next ``act`` does not read their images (``needs_images``) step without
    rendering and show zero images, as the audit's rollouts do.
    """
    from crest_train.tasks import make_env

    envs = [make_env("lift", cameras=cameras, camera_size=size) for _ in range(n_envs)]
    ask = getattr(policy, "needs_images", None)
    successes, steps, renders = [], [], 0
    for lo in range(0, len(seeds), n_envs):
        chunk = seeds[lo : lo + n_envs]
        batch_envs = envs[: len(chunk)]
        obs = [env.reset(seed=s) for env, s in zip(batch_envs, chunk, strict=True)]
        keys = list(obs[0])
        zeros = {k: np.zeros_like(v) for k, v in obs[0].items() if k.startswith("observation.i")}
        policy.reset(len(chunk))
        done = np.zeros(len(chunk), bool)
        won = np.zeros(len(chunk), bool)
        took = np.zeros(len(chunk), int)
        for t in range(batch_envs[0].horizon):
            batch = {k: np.stack([{**zeros, **o}[k] for o in obs]) for k in keys}
            actions = policy.act(batch)
            need = ask() if ask is not None else np.ones(len(chunk), bool)
            for i, env in enumerate(batch_envs):
                if done[i]:
                    continue
                obs[i] = env.step(actions[i], images=bool(need[i]))
                took[i] = t + 1
                if env.success():
                    won[i] = done[i] = True
            if done.all():
                break
        successes += won.tolist()
        steps += took.tolist()
        print(f"eval: {sum(successes)}/{len(successes)}", file=sys.stderr, flush=True)
    for env in envs:
        renders += env.renders
        env.close()
    return {
        "success": int(sum(successes)),
        "episodes": len(seeds),
        "rate": float(np.mean(successes)),
        "mean_steps": float(np.mean(steps)),
        "renders": renders,
        "failed_seeds": [s for s, w in zip(seeds, successes, strict=True) if not w],
    }


def train(
    name: str,
    data: dict,
    keys: list[str],
    overrides: dict,
    seed: int = 0,
    steps: int | None = None,
    batch_size: int | None = None,
    progress: bool = False,
) -> tuple:
    """Build and BC-train ``conf/policy/<name>.yaml`` on ``keys`` of ``data``.

    ``steps`` / ``batch_size`` override the preset's ``bc_steps`` / ``batch_size``; returns
    (policy, info dict).
    """
    import torch

    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    cfg = preset(name)
    steps = steps or cfg.get("bc_steps", 3000)
    batch_size = batch_size or cfg.get("batch_size", 256)
    bc = {k: data[k] for k in [*keys, "action", "episode_index", "frame_index"]}
    torch.set_num_threads(1)
    t0, c0 = time.time(), time.process_time()
    policy = POLICIES.make(
        cfg["type"], data=bc, seed=seed, **{**cfg.get("overrides", {}), **overrides}
    )
    losses = train_bc(
        policy,
        bc,
        steps=steps,
        batch_size=batch_size,
        seed=seed,
        lr=cfg.get("lr"),
        progress=progress,
    )
    wall, cpu = time.time() - t0, time.process_time() - c0
    info = {
        "preset": name,
        "inputs": keys,
        "overrides": {**cfg.get("overrides", {}), **overrides},
        "steps": steps,
        "batch_size": batch_size,
        "train_s": round(wall, 1),
        "train_cpu_s": round(cpu, 1),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "loss_first": round(float(np.mean(losses[:20])), 4),
        "loss_last": round(float(np.mean(losses[-100:])), 4),
        "params": sum(p.numel() for p in policy.model.parameters()),
        "frames": len(bc["action"]),
    }
    return policy, info


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv: list[str] | None = None) -> None:
    """CLI: record (once), train, evaluate; one JSON line per policy."""
    p = argparse.ArgumentParser(prog="python -m scripts.train_vision_check")
    p.add_argument("--demos", required=True, help=".npz BC dataset (recorded when absent)")
    p.add_argument("--n-demos", type=int, default=40)
    p.add_argument("--demo-seed", type=int, default=5000)
    p.add_argument("--size", type=int, default=64, help="image side, pixels")
    p.add_argument("--preset", default="crest_mlp_vision")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--set", nargs="*", default=[], help="config overrides key=value (JSON)")
    p.add_argument("--seed", type=int, default=0, help="weights and batch sampling seed")
    p.add_argument("--eval-seed", type=int, default=100000)
    p.add_argument("--eval-n", type=int, default=50)
    p.add_argument("--n-envs", type=int, default=10)
    p.add_argument("--state-baseline", action="store_true")
    p.add_argument("--save", default=None, help="checkpoint directory of the image policy")
    p.add_argument("--checkpoint", default=None, help="evaluate this saved policy, no training")
    p.add_argument("--progress", action="store_true")
    args = p.parse_args(argv)

    path = Path(args.demos)
    if path.exists():
        data = dict(np.load(path))
    else:
        data = record(path, args.n_demos, args.demo_seed, args.size)
    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_n))
    if set(seeds) & set(data.get("demo_seed", np.zeros(0)).tolist()):
        raise SystemExit("evaluation seeds overlap the demo seeds")
    overrides = {k: _value(v) for k, v in (s.split("=", 1) for s in args.set)}
    images = [f"observation.images.{c}" for c in CAMERAS]
    if args.checkpoint:
        from crest_train.policies.lerobot_policy import LeRobotPolicy

        policy, info = LeRobotPolicy.from_pretrained(args.checkpoint), {"ckpt": args.checkpoint}
    else:
        policy, info = train(
            args.preset,
            data,
            [STATE, *images],
            overrides,
            args.seed,
            args.steps,
            args.batch_size,
            args.progress,
        )
    if args.save:
        policy.save(args.save)
    print(json.dumps(info), flush=True)
    t0 = time.time()
    info.update(evaluate(policy, seeds, args.n_envs, CAMERAS, args.size))
    info["eval_s"] = round(time.time() - t0, 1)
    print(json.dumps(info), flush=True)
    if args.state_baseline:
        base, info = train("crest_mlp", data, [STATE, ENV_STATE], {}, args.seed)
        t0 = time.time()
        info.update(evaluate(base, seeds, args.n_envs, (), args.size))
        info["eval_s"] = round(time.time() - t0, 1)
        print(json.dumps(info), flush=True)


if __name__ == "__main__":
    main()
