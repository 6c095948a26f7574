"""``python -m crest_train.datasets.replay <file>``: replay a robomimic demo file open-loop."""

from __future__ import annotations

from crest_train.states.replay import replay_demo


def main(argv: list[str] | None = None) -> int:
    """CLI: replay every demo of a robomimic file and print its deviation and success."""
    import argparse
    import sys

    from crest_train.datasets.robomimic_hdf5 import demo_names, read_demo, read_env_args
    from crest_train.tasks import env_from_env_args

    p = argparse.ArgumentParser(
        prog="python -m crest_train.datasets.replay",
        description="Replay a robomimic-format demo file open-loop from each demo's first state.",
    )
    p.add_argument("file", help="robomimic-format HDF5 demo file")
    p.add_argument("--demos", nargs="*", help="demo names (default: all)")
    args = p.parse_args(argv)
    try:
        env = env_from_env_args(read_env_args(args.file))
        names = args.demos or demo_names(args.file)
        print("demo\tsteps\tmax_state_deviation\treplay_success\tsuccess_step")
        n_ok = 0
        for name in names:
            r = replay_demo(env, read_demo(args.file, name))
            n_ok += r.success
            print(
                f"{name}\t{r.deviation.size}\t{r.max_deviation:.3e}\t{r.success}\t{r.success_step}"
            )
        print(f"{n_ok}/{len(names)} demos succeed on replay")
    except (OSError, KeyError, ValueError) as exc:
        print(f"error: {args.file}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
