"""Glue between Hydra and the app: validate, set up logging, run, print where results are."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from omegaconf import DictConfig


def validated(cfg: DictConfig):
    """The composed config as typed objects; a bad value exits with a one-line error."""
    from crest_train.plugins import validated as check

    try:
        return check(cfg)
    except ValueError as exc:
        msg = str(exc).splitlines()[0]
        print(f"crest_train: {msg}", file=sys.stderr)
        raise SystemExit(2) from None


def run_from_hydra(cfg: DictConfig, command: str) -> float | None:
    """Run the configured experiment in Hydra's run directory."""
    from hydra.core.hydra_config import HydraConfig

    obj = validated(cfg)
    run_dir = _run_dir(obj, Path(HydraConfig.get().runtime.output_dir))
    os.environ.setdefault("WANDB_DIR", str(run_dir))
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(1)
    from crest_train.app import Runner
    from crest_train.errors import InputError
    from crest_train.logging_wandb import start_wandb

    wb = start_wandb(obj, run_dir, *_wandb_place(run_dir))
    try:
        metrics = Runner(obj, run_dir, command).run()
    except InputError as exc:
        print(f"crest_train: {str(exc).splitlines()[0]}", file=sys.stderr)
        raise SystemExit(2) from None
    if wb is not None:
        wb.log_run()
    last = metrics["per_stage"][metrics["stages"][-1]]
    print(f"report: {run_dir / 'report.md'}")
    return last.get("auc")


def _run_dir(obj, hydra_dir: Path) -> Path:
    """Where the run writes: Hydra's run dir, or its ``resume=new`` subdir (``provenance``).

    A run dir that holds a run of another config stops here (one line, exit 2), before
    anything is imported, read or written.
    """
    from crest_train.errors import InputError
    from crest_train.provenance import resolve_run_dir

    try:
        run_dir = resolve_run_dir(obj, hydra_dir)
    except InputError as exc:
        print(f"crest_train: {str(exc).splitlines()[0]}", file=sys.stderr)
        raise SystemExit(2) from None
    if run_dir != hydra_dir:
        run_dir.mkdir(parents=True, exist_ok=True)
        print(f"resume=new: this config runs in {run_dir}")
    return run_dir


def _wandb_place(run_dir: Path) -> tuple[Path, int | None, list[str]]:
    """What names this job's wandb group: (run or sweep dir, multirun job number, overrides)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    overrides = list(hc.overrides.task)
    if hc.mode == RunMode.MULTIRUN:
        return Path(hc.sweep.dir), hc.job.num, overrides
    return run_dir, None, overrides
