"""wandb, offline by default (files under the run directory), ``wandb.mode=disabled`` for none."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path


def start_wandb(cfg, run_dir: Path):
    """A wandb run, or None when disabled."""
    if cfg.wandb.mode == "disabled":
        return None
    import wandb

    return wandb.init(
        project=cfg.wandb.project,
        mode=cfg.wandb.mode,
        dir=str(run_dir),
        config=asdict(cfg),
        name=cfg.name,
        reinit="finish_previous",
    )
