"""``python -m crest_train.datasets.replay <file>``: replay a demo file open-loop, per demo.

The env is the one the file records (``prepare.make_file_env``: robomimic's ``env_args``,
robosuite's ``env`` / ``env_info``, LIBERO's BDDL file), each demo starts as the run's
preparation starts it (``states.replay.start_demo``: our exact snapshot, else stock robosuite's
playback start) and prints its max state deviation from the recorded states and whether the
task predicate fired. ``--stock`` adds robosuite's own playback
(``playback_demonstrations_from_hdf5.py``) on a raw robosuite env built from the file's env info.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crest_train.errors import InputError

_RAW_FLAGS = {
    "has_renderer": False,
    "has_offscreen_renderer": False,
    "use_camera_obs": False,
    "ignore_done": True,
}


def stock_env(env_args: dict):
    """A raw robosuite env of robomimic ``env_args``, as robosuite's playback script makes it.

    ``robosuite.make(env_name, **env_kwargs)`` with the renderers and camera observations off,
    ``ignore_done`` on and, where the file does not record them, the script's
    ``reward_shaping=True``, ``control_freq=20``.
    """
    import robosuite

    kwargs = {"reward_shaping": True, "control_freq": 20, **env_args.get("env_kwargs", {})}
    kwargs.pop("env_name", None)
    return robosuite.make(env_args["env_name"], **{**kwargs, **_RAW_FLAGS})


def stock_replay(raw, demo) -> tuple[float, bool, int]:
    """Stock robosuite playback of ``demo`` in ``raw`` (a ``stock_env``), with ``env.step``.

    ``reset()``, ``reset_from_xml_string(edit_model_xml(model_file))``, ``sim.reset()``,
    ``set_state_from_flattened(states[0])``, ``sim.forward()``, then the recorded actions.

    Returns:
        (max-abs deviation of the state before each action from ``states[t]``, whether
        ``_check_success`` held after some action, the first such step (1-based) or -1).
    """
    raw.reset()
    raw.reset_from_xml_string(raw.edit_model_xml(demo.model_file))
    raw.sim.reset()
    raw.sim.set_state_from_flattened(demo.states[0])
    raw.sim.forward()
    dev, success_step = 0.0, -1
    for t, action in enumerate(demo.actions):
        flat = np.asarray(raw.sim.get_state().flatten())
        n = min(flat.size, demo.states.shape[1])
        dev = max(dev, float(np.max(np.abs(flat[:n] - demo.states[t, :n]))))
        raw.step(action)
        if success_step < 0 and raw._check_success():
            success_step = t + 1
    return dev, success_step >= 0, success_step


def _rows(path: Path, names: list[str] | None, stock: bool) -> list[tuple]:
    """(name, steps, deviation, success, success step[, stock dev, stock success]) per demo."""
    from crest_train.datasets.libero_hdf5 import is_libero_file, read_libero_demos
    from crest_train.datasets.prepare import check_file_env, make_file_env, start_checked
    from crest_train.datasets.robomimic_hdf5 import read_demos
    from crest_train.states.replay import replay_demo

    env_args = check_file_env(path)
    env = make_file_env(path)
    rows = []
    try:
        if is_libero_file(path):
            if stock:
                raise InputError(f"{path}: --stock replays robosuite files only, not LIBERO's")
            for d in read_libero_demos(path, env, names):
                dev = d.attrs.get("replay_max_deviation", float("nan"))
                ok, step = d.attrs["replay_success"], d.attrs["replay_success_step"]
                rows.append((d.name, d.length, dev, ok, step))
            return rows
        raw = stock_env(env_args) if stock else None
        for d in read_demos(path, names):
            r = replay_demo(env, d, started=start_checked(env, path, d))
            row = (d.name, d.length, r.max_deviation, r.success, r.success_step)
            rows.append(row + (stock_replay(raw, d)[:2] if raw is not None else ()))
        if raw is not None:
            raw.close()
    finally:
        env.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    """CLI: replay every demo of a demo file and print its deviation and success."""
    import argparse
    import sys

    p = argparse.ArgumentParser(
        prog="python -m crest_train.datasets.replay",
        description="Replay a demo file open-loop from each demo's first state, in its env.",
    )
    p.add_argument("file", help="robomimic, robosuite-collection or LIBERO HDF5 demo file")
    p.add_argument("--demos", nargs="*", help="demo names (default: all)")
    p.add_argument("--stock", action="store_true", help="also replay with stock robosuite")
    args = p.parse_args(argv)
    try:
        rows = _rows(Path(args.file), args.demos or None, args.stock)
    except (OSError, KeyError, ValueError) as exc:
        msg = str(exc).splitlines()[0]
        print(f"error: {msg if args.file in msg else f'{args.file}: {msg}'}", file=sys.stderr)
        return 2
    head = "demo\tsteps\tmax_state_deviation\treplay_success\tsuccess_step"
    print(head + ("\tstock_max_state_deviation\tstock_success" if args.stock else ""))
    for name, steps, dev, ok, step, *stock in rows:
        extra = f"\t{stock[0]:.3e}\t{stock[1]}" if stock else ""
        print(f"{name}\t{steps}\t{dev:.3e}\t{ok}\t{step}{extra}")
    print(f"{sum(r[3] for r in rows)}/{len(rows)} demos succeed on replay")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
