"""Config of the ``crest_mlp`` policy: an MLP over state (and optional image) features."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

ACTIVATIONS = ("relu", "gelu", "silu", "tanh", "mish")
LOSSES = ("mse", "l1")
IMAGE_POOLINGS = ("spatial_softmax", "avg", "flatten")


def _default_normalization() -> dict[str, NormalizationMode]:
    # ENV is listed on purpose: LeRobot's defaults omit it, which leaves
    # observation.environment_state unnormalised. VISUAL stays IDENTITY: images reach the model
    # as LeRobot feeds them, (B, 3, H, W) float in [0, 1]; the encoder centres them itself.
    return {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.MEAN_STD,
        "ENV": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MIN_MAX,
    }


@PreTrainedConfig.register_subclass("crest_mlp")
@dataclass
class CrestMLPConfig(PreTrainedConfig):
    """MLP from flattened (normalised) state features and image features to an action chunk.

    Inputs are STATE/ENV features (D,) and, optionally, VISUAL features (3, H, W) (LeRobot's
    image convention: float in [0, 1], top row first). Each camera has its own small conv
    encoder (or one shared by all cameras, ``image_shared_encoder``): ``len(image_channels)``
    3x3 conv layers (padding 1, strides ``image_strides``), each followed by an optional
    GroupNorm (``image_group_norm_groups``) and ReLU, then ``image_pooling``:
    ``spatial_softmax`` (a 1x1 conv to ``image_keypoints`` heat maps whose soft-argmax (x, y)
    in [-1, 1] give 2 * ``image_keypoints`` features, robomimic / diffusion_policy style),
    ``avg`` (global average pool, ``image_channels[-1]`` features) or ``flatten`` (the whole
    final feature map, C x h x w features, DrQ / SAC-AE style), then a linear layer to
    ``image_feature_dim`` features. Per-camera encoders are the default because the cameras see
    different things (the scene from afar, the gripper's close-up). The default encoder on a
    64 x 64 image: 32 x 32 x 16, 16 x 16 x 32, 8 x 8 x 32 flattened (2048) -> 64 features; on 40
    lift demos it beat the spatial softmax (49/50 vs 37/50 clean successes, whose misses
    stopped short of cubes far from the demos' mean position). The image features of every
    frame are concatenated after that frame's state features and the whole window is flattened
    into the MLP. A config without VISUAL inputs builds exactly the state-only MLP (the same
    weights from the same seed).

    Args:
        n_obs_steps: Observation frames fed to the MLP (current and ``n_obs_steps - 1`` past
            frames, concatenated).
        chunk_size: Actions predicted per forward pass.
        n_action_steps: Actions of each predicted chunk executed before predicting again
            (``<= chunk_size``).
        normalization_mapping: FeatureType name -> NormalizationMode; includes ``ENV``;
            ``VISUAL`` is IDENTITY (MEAN_STD works too, with per-channel (3, 1, 1) stats).
        hidden_dims: Widths of the hidden layers.
        activation: One of ``relu``, ``gelu``, ``silu``, ``tanh``, ``mish``.
        dropout: Dropout probability after each hidden activation (a fraction).
        layer_norm: Whether to apply LayerNorm before each hidden activation.
        loss: ``mse`` or ``l1`` on normalised actions, masked by ``action_is_pad``.
        image_channels: Output channels of each conv layer of an image encoder (>= 1 layer).
        image_strides: Stride of each conv layer (same length as ``image_channels``; each >= 1).
        image_group_norm_groups: GroupNorm groups after each conv (must divide every
            ``image_channels`` entry); 0 (the default) disables it: torch's CPU GroupNorm
            about doubles a training step. GroupNorm is per sample: a batch row's output never
            depends on the other rows.
        image_pooling: ``spatial_softmax``, ``avg`` or ``flatten``.
        image_keypoints: Keypoints of the spatial softmax (>= 1; unused by the other poolings).
        image_feature_dim: Features per camera (and frame) after the encoder's linear layer.
        image_shared_encoder: One encoder for all cameras (they must have the same shape)
            instead of one per camera.
        image_random_shift: Training-only augmentation: each sample's images are padded by this
            many pixels (edge replicated) and cropped back at a random offset (DrQ / robomimic
            style; one shift per sample and camera, the same for all its frames), drawn from torch's
            global RNG. 0 disables it; evaluation never shifts.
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
    image_channels: tuple[int, ...] = (16, 32, 32)
    image_strides: tuple[int, ...] = (2, 2, 2)
    image_group_norm_groups: int = 0
    image_pooling: str = "flatten"
    image_keypoints: int = 32
    image_feature_dim: int = 64
    image_shared_encoder: bool = False
    image_random_shift: int = 0
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.hidden_dims = tuple(int(d) for d in self.hidden_dims)
        self.image_channels = tuple(int(c) for c in self.image_channels)
        self.image_strides = tuple(int(s) for s in self.image_strides)
        self._validate_sizes()
        self._validate_image_encoder()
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

    def _validate_image_encoder(self) -> None:
        channels, strides = self.image_channels, self.image_strides
        if not channels or any(c < 1 for c in channels):
            raise ValueError(f"image_channels: need >= 1 layer, all >= 1, got {channels}")
        if len(strides) != len(channels) or any(s < 1 for s in strides):
            raise ValueError(
                f"image_strides: need one stride >= 1 per conv layer ({len(channels)}), "
                f"got {strides}"
            )
        groups = self.image_group_norm_groups
        if groups < 0 or (groups > 0 and any(c % groups for c in channels)):
            raise ValueError(
                f"image_group_norm_groups: must be 0 or divide every image_channels entry "
                f"{channels}, got {groups}"
            )
        if self.image_pooling not in IMAGE_POOLINGS:
            raise ValueError(f"image_pooling: {self.image_pooling!r} not in {IMAGE_POOLINGS}")
        if self.image_keypoints < 1:
            raise ValueError(f"image_keypoints: must be >= 1, got {self.image_keypoints}")
        if self.image_feature_dim < 1:
            raise ValueError(f"image_feature_dim: must be >= 1, got {self.image_feature_dim}")
        if self.image_random_shift < 0:
            raise ValueError(f"image_random_shift: must be >= 0, got {self.image_random_shift}")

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
        """Require STATE/ENV/VISUAL inputs (>= 1 STATE or ENV) and an ``action`` output.

        VISUAL features must be (3, H, W); with ``image_shared_encoder`` all of one shape.
        """
        inputs = self.input_features or {}
        allowed = (FeatureType.STATE, FeatureType.ENV, FeatureType.VISUAL)
        bad = [k for k, ft in inputs.items() if ft.type not in allowed]
        vector = [k for k, ft in inputs.items() if ft.type in (FeatureType.STATE, FeatureType.ENV)]
        if bad or not vector:
            raise ValueError(
                f"crest_mlp takes STATE/ENV inputs (>= 1) and optional VISUAL ones; got {inputs}"
            )
        images = {k: tuple(ft.shape) for k, ft in inputs.items() if ft.type is FeatureType.VISUAL}
        odd = {k: s for k, s in images.items() if len(s) != 3 or s[0] != 3}
        if odd:
            raise ValueError(f"crest_mlp VISUAL inputs must be (3, H, W); got {odd}")
        if self.image_shared_encoder and len(set(images.values())) > 1:
            raise ValueError(
                f"image_shared_encoder needs cameras of one shape; got {images} "
                "(set image_shared_encoder=false)"
            )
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
