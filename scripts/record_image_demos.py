"""Record scripted demos with camera images, for training an image policy elsewhere.

``python -m scripts.record_image_demos --task lift --n 40 --seed 5000 --size 64 --out demos.hdf5``

Writes a robomimic-format file (ours: exact initial snapshots included) whose demos carry
``obs/observation.images.<camera>`` (uint8 (T, H, W, 3), top row first) beside the state keys.
Export it with ``python -m crest_train.datasets.export <file> --format lerobot [--convention
lerobot_libero]`` and train with LeRobot's own ``lerobot-train``. Use demo seeds disjoint from
the audit's (a run's scripted demos use seeds ``demos.seed`` onward, 0 by default).
"""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> None:
    """CLI: record ``--n`` successful demos of ``--task`` from seeds ``--seed`` onward."""
    from crest_train.datasets.generate import generate_demos
    from crest_train.datasets.robomimic_hdf5 import write_demos
    from crest_train.tasks import make_env, make_expert

    p = argparse.ArgumentParser(prog="python -m scripts.record_image_demos")
    p.add_argument("--task", required=True)
    p.add_argument("--n", type=int, required=True, help="demos to record")
    p.add_argument("--seed", type=int, default=5000, help="first demo seed")
    p.add_argument("--size", type=int, default=64, help="image side, pixels")
    p.add_argument("--cameras", nargs="+", default=["agentview", "wrist"])
    p.add_argument("--out", required=True, help="the demo file to write (never overwritten)")
    args = p.parse_args(argv)

    def env():
        return make_env(args.task, cameras=tuple(args.cameras), camera_size=args.size)

    t0 = time.time()
    demos = generate_demos(env, make_expert(args.task), args.n, args.seed, progress=True)
    first = env()
    write_demos(args.out, first.env_args(), demos)
    first.close()
    frames, wall = sum(d.length for d in demos), time.time() - t0
    print(f"{args.task}: {len(demos)} demos, {frames} frames, {wall:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()
