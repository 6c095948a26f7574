"""Config of the ``crest_mlp`` policy: a state-only MLP with optional action chunking."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

ACTIVATIONS = ("relu", "gelu", "silu", "tanh", "mish")
LOSSES = ("mse", "l1")


def _default_normalization() -> dict[str, NormalizationMode]:
    # ENV is listed on purpose: LeRobot's defaults omit it, which leaves
    # observation.environment_state unnormalised.
    return {
        "STATE": NormalizationMode.MEAN_STD,
        "ENV": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MIN_MAX,
    }


@PreTrainedConfig.register_subclass("crest_mlp")
@dataclass
class CrestMLPConfig(PreTrainedConfig):
    """MLP from flattened (normalised) state features to a chunk of normalised actions.

    Args:
        n_obs_steps: Observation frames fed to the MLP (current and ``n_obs_steps - 1`` past
            frames, concatenated).
        chunk_size: Actions predicted per forward pass.
        n_action_steps: Actions of each predicted chunk executed before predicting again
            (``<= chunk_size``).
        normalization_mapping: FeatureType name -> NormalizationMode; includes ``ENV``.
        hidden_dims: Widths of the hidden layers.
        activation: One of ``relu``, ``gelu``, ``silu``, ``tanh``, ``mish``.
        dropout: Dropout probability after each hidden activation (a fraction).
        layer_norm: Whether to apply LayerNorm before each hidden activation.
        loss: ``mse`` or ``l1`` on normalised actions, masked by ``action_is_pad``.
        optimizer_lr: AdamW learning rate.
        optimizer_weight_decay: AdamW decoupled weight decay.
        optimizer_grad_clip_norm: Gradient-norm clip used by trainers (0 disables).
    """

    n_obs_steps: int = 1
    chunk_size: int = 1
    n_action_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=_default_normalization
    )
    hidden_dims: tuple[int, ...] = (512, 512, 512)
    activation: str = "relu"
    dropout: float = 0.0
    layer_norm: bool = False
    loss: str = "mse"
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.hidden_dims = tuple(int(d) for d in self.hidden_dims)
        self._validate_sizes()
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation: {self.activation!r} not in {ACTIVATIONS}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: {self.loss!r} not in {LOSSES}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: must be in [0, 1), got {self.dropout}")

    def _validate_sizes(self) -> None:
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps: must be >= 1, got {self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps: must be in [1, chunk_size={self.chunk_size}], "
                f"got {self.n_action_steps}"
            )
        if any(d < 1 for d in self.hidden_dims):
            raise ValueError(f"hidden_dims: all widths must be >= 1, got {self.hidden_dims}")

    def get_optimizer_preset(self) -> AdamWConfig:
        """AdamW with this config's lr, weight decay and gradient clip."""
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        """No learning-rate schedule."""
        return None

    def validate_features(self) -> None:
        """Require state/env inputs only and an ``action`` output."""
        inputs = self.input_features or {}
        bad = [k for k, ft in inputs.items() if ft.type not in (FeatureType.STATE, FeatureType.ENV)]
        if bad or not inputs:
            raise ValueError(f"crest_mlp takes only STATE/ENV inputs (>= 1); got {inputs}")
        if self.action_feature is None:
            raise ValueError("crest_mlp needs an 'action' output feature of type ACTION")

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """Frame offsets of the observation window, None for a single frame."""
        if self.n_obs_steps == 1:
            return None
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        """Frame offsets of the action chunk: 0 .. chunk_size - 1."""
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        """No rewards are used."""
        return None
