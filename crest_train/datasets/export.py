"""CLI: export demos or a stage's aggregated data to a LeRobotDataset v3 or LIBERO HDF5.

Usage::

    python -m crest_train.datasets.export SOURCE --format lerobot|libero --out OUT
        [--convention crest|lerobot_libero] [--drop observation.environment_state]

SOURCE is one of

* a robomimic demo file (``demos.hdf5``): exported to OUT (a dataset directory for
  ``lerobot``, an ``.hdf5`` file for ``libero``);
* a run directory: its ``demos.hdf5`` (single-task run) is exported to OUT as above; a suite
  run's ``tasks/<task>/demos.hdf5`` go to ``OUT/<task>`` (lerobot) or
  ``OUT/<instruction>_demo.hdf5`` (libero, LIBERO's one-file-per-task naming);
* a stage's collected data (``checkpoints/<stage>.data.npz``, BC format: DART / DAgger rounds),
  ``lerobot`` only (it holds no simulator states, which LIBERO files need). Its camera images
  (``observation.images.<camera>`` uint8 (N, H, W, 3), when the stage's policy reads images)
  are written as PNG frames, and the stage checkpoint's ``render.json`` (cameras, image size,
  render flags) is copied to the dataset's ``meta/render.json``
  (``python -m crest_train.train_offline`` carries it to the checkpoint it trains).

The language instruction defaults to the task's (its plugin's ``Task.instruction``); for an
``.npz`` it is read from the run's ``demos.hdf5`` next to ``checkpoints/`` when there is one.
Nothing is ever overwritten. LeRobot runs offline (``HF_HUB_OFFLINE=1`` unless set).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from crest_train.policies.render_record import RENDER_RECORD

FORMATS = ("lerobot", "libero")


class ExportError(Exception):
    """A one-line, user-facing export error."""


def find_sources(source: Path) -> list[tuple[str | None, Path]]:
    """``(task or None, file)`` pairs to export from SOURCE (see the module doc).

    Raises:
        ExportError: SOURCE does not exist, or a directory holds no demo file.
    """
    if not source.exists():
        raise ExportError(f"{source}: no such file or directory")
    if source.is_file():
        return [(None, source)]
    if (source / "demos.hdf5").is_file():
        return [(None, source / "demos.hdf5")]
    root = source / "tasks"
    tasks = sorted(p for p in root.glob("**/demos.hdf5") if p.is_file())  # LIBERO: <suite>/<i>
    if not tasks:
        raise ExportError(f"{source}: run directory has no demos.hdf5 nor tasks/<task>/demos.hdf5")
    return [(p.parent.relative_to(root).as_posix(), p) for p in tasks]


def _instruction_for(path: Path, given: str | None) -> str:
    from crest_train.datasets.export_lerobot import default_instruction
    from crest_train.datasets.robomimic_hdf5 import read_env_args

    if given:
        return given
    demos = path if path.suffix != ".npz" else path.parent.parent / "demos.hdf5"
    if not demos.is_file():
        raise ExportError(f"{path}: cannot infer the task; pass --task-description")
    env_args = read_env_args(demos)
    language = (env_args.get("libero") or {}).get("language")  # a LIBERO task's own
    return language or default_instruction(str(env_args.get("env_name", "")))


def _copy_render_record(npz: Path, dataset: Path) -> None:
    """The stage checkpoint's ``render.json`` (how its images were rendered) into ``meta/``.

    ``checkpoints/<stage>.data.npz`` -> ``checkpoints/<stage>/render.json``, when the stage's
    policy read images; ``train_offline`` copies it beside the checkpoint it trains.
    """
    import shutil

    record = npz.with_name(npz.name.removesuffix(".data.npz")) / RENDER_RECORD
    if npz.name.endswith(".data.npz") and record.is_file():
        shutil.copyfile(record, dataset / "meta" / RENDER_RECORD)


def export_one(path: Path, fmt: str, out: Path, args: argparse.Namespace) -> Path:
    """Export one demo file or ``.npz`` to ``out`` in format ``fmt``."""
    import numpy as np

    from crest_train.datasets.robomimic_hdf5 import read_demos, read_env_args

    instruction = _instruction_for(path, args.task_description)
    if path.suffix == ".npz":
        if fmt != "lerobot":
            raise ExportError(f"{path}: BC data has no simulator states; only --format lerobot")
        from crest_train.datasets.export_lerobot import export_lerobot

        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}  # camera images stay uint8 (N, H, W, 3)
        written = export_lerobot(data, out, args.repo_id, args.fps, instruction)
        _copy_render_record(path, written)
        return written
    demos = read_demos(path)
    for key in args.drop or ():
        for d in demos:
            if d.obs.pop(key, None) is None:
                raise ExportError(f"{path}: --drop {key}: data/{d.name}/obs has no '{key}'")
    if fmt == "lerobot":
        from crest_train.datasets.export_lerobot import export_lerobot

        return export_lerobot(
            demos, out, args.repo_id, args.fps, instruction, convention=args.convention
        )
    from crest_train.datasets.export_libero import export_libero

    return export_libero(
        demos,
        out,
        read_env_args(path),
        bddl_file_name=args.bddl_file_name,
        language_instruction=instruction,
    )


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status (2 on a user error)."""
    p = argparse.ArgumentParser(
        prog="python -m crest_train.datasets.export",
        description="Export demos / aggregated stage data to LeRobotDataset v3 or LIBERO HDF5.",
    )
    p.add_argument("source", type=Path, help="demos.hdf5, a stage's .data.npz, or a run dir")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", required=True, type=Path, help="output path (never overwritten)")
    p.add_argument("--repo-id", default="crest_train/export", help="LeRobot repo id (a label)")
    p.add_argument("--fps", type=int, default=20, help="control frequency, Hz (default 20)")
    p.add_argument("--task-description", default=None, help="language instruction")
    p.add_argument("--bddl-file-name", default=None, help="LIBERO: the task's BDDL file")
    p.add_argument(
        "--convention",
        default="crest",
        choices=("crest", "lerobot_libero"),
        help="lerobot: observation keys and layout (lerobot_libero: LeRobot's LIBERO env's)",
    )
    p.add_argument(
        "--drop",
        action="append",
        metavar="KEY",
        help="leave out an observation key (e.g. observation.environment_state, so a policy "
        "trained on the export reads only images and proprioception); repeatable",
    )
    args = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        sources = find_sources(args.source)
        for task, path in sources:
            out = args.out
            if task is not None:
                name = task
                if args.format == "libero":
                    from crest_train.datasets.export_libero import libero_file_name

                    name = libero_file_name(_instruction_for(path, args.task_description))
                out = args.out / name
            written = export_one(path, args.format, out, args)
            print(f"{path} -> {written}")
    except (ExportError, OSError, KeyError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if str(args.source) not in msg:  # h5py's and numpy's messages name no file
            msg = f"{args.source}: {msg}"
        print(f"error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
