"""``crest-train +experiment=dart_recovery`` (``python -m crest_train``): compose, hand it on.

The config is composed and validated, then handed to the app (``cli.run_from_hydra``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from crest_train.plugins import register_configs

register_configs()

CONF = str(Path(__file__).resolve().parent / "conf")
"""The config tree, by absolute path: ``python -m crest_train`` and the ``crest-train`` command
(where Hydra would otherwise look for a ``crest_train.conf`` package) read the same files."""


@hydra.main(config_path=CONF, config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Entry point; returns the last stage's AUC (for Hydra sweepers)."""
    from crest_train.cli import run_from_hydra

    command = "crest-train" if Path(sys.argv[0]).name == "crest-train" else "python -m crest_train"
    return run_from_hydra(cfg, " ".join([command, *sys.argv[1:]]))


if __name__ == "__main__":
    main()
