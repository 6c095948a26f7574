"""``python -m crest_train +experiment=dart_recovery``: compose the config, hand it to the app."""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from crest_train.plugins import register_configs

register_configs()


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Entry point; returns the last stage's AUC (for Hydra sweepers)."""
    from crest_train.cli import run_from_hydra

    return run_from_hydra(cfg, " ".join(["python -m crest_train", *sys.argv[1:]]))


if __name__ == "__main__":
    main()
