"""Policies behind one protocol (``base.Policy``) and one registry (:data:`POLICIES`).

LeRobot is imported lazily (it takes ~20 s): nothing here imports it until a LeRobot-backed
policy is built.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from crest_train.policies.base import ObservationBatch, Policy
from crest_train.policies.zero import ZeroPolicy
from crest_train.registry import Registry

SMALL_ACT: dict[str, Any] = {
    "dim_model": 128,
    "n_heads": 4,
    "dim_feedforward": 512,
    "n_encoder_layers": 2,
    "n_decoder_layers": 1,
    "n_vae_encoder_layers": 2,
    "chunk_size": 20,
    "n_action_steps": 20,
    "optimizer_lr": 1e-4,
}
"""ACT small enough for CPU (~1 M parameters, ~160 ms/step at batch 64)."""

SMALL_DIFFUSION: dict[str, Any] = {
    "down_dims": (64, 128, 256),
    "horizon": 16,
    "n_action_steps": 8,
    "num_inference_steps": 10,
    "drop_n_last_frames": 7,
}
"""Diffusion Policy small enough for CPU (needs our ``diffusion`` extra: ``diffusers``)."""

REQUIRED_PACKAGES: dict[str, tuple[str, str]] = {
    "diffusion": (
        "diffusers",
        "uv sync --extra diffusion (or uv pip install 'lerobot[diffusion]')",
    ),
}
"""LeRobot policy type -> (a package it needs beyond our dependencies, how to install it)."""

LEROBOT_PRESETS: dict[str, dict[str, Any]] = {
    "crest_mlp": {},
    "act": SMALL_ACT,
    "diffusion": SMALL_DIFFUSION,
}
"""LeRobot policy type -> the config overrides a fresh policy of that type starts from."""

TRAINABLE = frozenset(LEROBOT_PRESETS)
"""The policy names BC and the stages can train (the LeRobot types)."""

POLICIES: Registry[Callable[..., Policy]] = Registry("policy")
"""Policy name -> factory; ``POLICIES.make(name, **kwargs)`` builds one.

``act``, ``crest_mlp``, ``diffusion``: fresh LeRobot policies built offline from ``data=`` (a BC
data dict or LeRobot dataset stats), ``seed``, ``device``; further kwargs override the preset.
A data dict's ``observation.images.<camera>`` (uint8 (N, H, W, 3)) become image inputs
(presets ``conf/policy/*_vision.yaml``). ``diffusion`` needs ``diffusers`` (one-line ImportError
naming ``lerobot[diffusion]`` without it).
``zero`` (``action_dim=7``); ``expert`` (``envs=``, ``task=``: the privileged scripted expert);
``openvla_oft_remote`` (``url=``, ``instruction=``: an OpenVLA-OFT server); ``remote``
(``url=``: a ``crest_train.policies.serve`` server). A miss raises ``ValueError("unknown
policy '<name>'; known: ...")``.
"""


def check_checkpoint(path: str | Path, *, trust_processor_code: bool = False) -> None:
    """Raise a one-line ``CheckpointError`` if ``path`` is not a complete checkpoint dir.

    Cheap (no torch or LeRobot import): ``checkpoint.check_checkpoint``, for config time.
    """
    from crest_train.policies.checkpoint import check_checkpoint as check

    check(path, trust_processor_code=trust_processor_code)


def require_packages(policy_type: str) -> None:
    """Raise a one-line ImportError naming the install command if ``policy_type`` lacks one.

    Raises:
        ImportError: ``policy 'diffusion' needs the 'diffusers' package, which is not installed:
            uv sync --extra diffusion (or uv pip install 'lerobot[diffusion]')``.
    """
    from importlib.util import find_spec

    if policy_type in REQUIRED_PACKAGES:
        package, install = REQUIRED_PACKAGES[policy_type]
        if find_spec(package) is None:
            raise ImportError(
                f"policy '{policy_type}' needs the '{package}' package, which is not installed: "
                f"{install}"
            )


def _lerobot_factory(policy_type: str) -> Callable[..., Policy]:
    def build(data: dict, seed: int = 0, device: str = "cpu", **overrides: Any) -> Policy:
        from crest_train.policies.lerobot_policy import LeRobotPolicy

        require_packages(policy_type)
        config = {**LEROBOT_PRESETS[policy_type], **overrides}
        return LeRobotPolicy.from_config(policy_type, data, seed=seed, device=device, **config)

    build.__doc__ = f"A fresh LeRobot '{policy_type}' policy (preset + overrides) for BC ``data``."
    return build


for _name in LEROBOT_PRESETS:
    POLICIES.register(_name, _lerobot_factory(_name))
POLICIES.register("zero", ZeroPolicy)


@POLICIES.register("expert")
def _expert(**kwargs: Any) -> Policy:
    """The task's scripted expert bound to ``envs=`` (``task=`` defaults to the envs' task)."""
    from crest_train.policies.expert_policy import make_expert_policy

    return make_expert_policy(**kwargs)


@POLICIES.register("openvla_oft_remote")
def _openvla_oft_remote(**kwargs: Any) -> Policy:
    """Client of an OpenVLA-OFT ``/act`` server (``url=``, ``instruction=``, LIBERO convention)."""
    from crest_train.policies.remote import OpenVLAOFTRemotePolicy

    return OpenVLAOFTRemotePolicy(**kwargs)


@POLICIES.register("remote")
def _remote(**kwargs: Any) -> Policy:
    """Client of a ``crest_train.policies.serve`` server (``url=``, raw convention)."""
    from crest_train.policies.remote import RemotePolicy

    return RemotePolicy(**kwargs)


def load_policy(
    path: str | Path, device: str | None = None, *, trust_processor_code: bool = False
) -> Policy:
    """A saved policy: ``ResidualPolicy`` if ``path/residual.json`` exists, else ``LeRobotPolicy``.

    A ``LeRobotPolicy`` directory may be ours or LeRobot's; a residual's base is loaded by this
    same function. The directory is checked before it is read (``checkpoint.check_checkpoint``).

    Args:
        path: the checkpoint directory.
        device: torch device (None: the checkpoint's).
        trust_processor_code: allow processor steps named by a ``"class"`` import path (code
            the checkpoint names runs); off by default, when such a checkpoint is refused.

    Raises:
        CheckpointError: incomplete or corrupt (one line naming the file).
        UntrustedCodeError: a processor step names code to import and trust was not given.
    """
    from functools import partial

    from crest_train.policies.checkpoint import check_checkpoint

    check_checkpoint(path, trust_processor_code=trust_processor_code)
    if (Path(path) / "residual.json").exists():
        from crest_train.policies.residual import ResidualPolicy

        base = partial(load_policy, trust_processor_code=trust_processor_code)
        return ResidualPolicy.load(path, device=device, load_base=base)
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    return LeRobotPolicy.from_pretrained(
        path, device=device, trust_processor_code=trust_processor_code
    )


__all__ = [
    "LEROBOT_PRESETS",
    "POLICIES",
    "REQUIRED_PACKAGES",
    "ObservationBatch",
    "Policy",
    "SMALL_ACT",
    "SMALL_DIFFUSION",
    "TRAINABLE",
    "ZeroPolicy",
    "check_checkpoint",
    "load_policy",
    "require_packages",
]
