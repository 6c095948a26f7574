"""Pre/post-processors of ``crest_mlp``: LeRobot's default pipeline (normalise, device)."""

from __future__ import annotations

import logging
from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_pre_post_processors,
)

from crest_train.policies.crest_mlp.configuration_crest_mlp import CrestMLPConfig

logger = logging.getLogger(__name__)


def make_crest_mlp_pre_post_processors(
    config: CrestMLPConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> batch -> device -> normalise, and unnormalise -> cpu.

    Args:
        config: The policy config (features, normalisation mapping, device).
        dataset_stats: Feature name -> {"mean", "std", "min", "max", ...}; None means identity
            normalisation (logged as a warning, since it silently changes the inputs).

    Returns:
        The (preprocessor, postprocessor) pair, found by LeRobot's ``make_pre_post_processors``.
    """
    if not dataset_stats:
        logger.warning("crest_mlp processors built without dataset_stats: identity normalisation")
    return make_default_pre_post_processors(config, dataset_stats)
