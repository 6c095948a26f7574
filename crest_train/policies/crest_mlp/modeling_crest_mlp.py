"""``CrestMLPPolicy``: an MLP behaviour-cloning policy in LeRobot's ``PreTrainedPolicy`` form.

Batches are already normalised by the pre-processor; the policy sees and predicts normalised
values. State observations are ``(B, D)`` (one frame) or ``(B, n_obs_steps, D)``; images (VISUAL
features) ``(B, 3, H, W)`` or ``(B, n_obs_steps, 3, H, W)`` float in [0, 1]; actions are
predicted as ``(B, chunk_size, A)``. No layer couples the rows of a batch (GroupNorm, never
BatchNorm): row i's output depends on row i's inputs alone.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs import FeatureType
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from crest_train.policies.crest_mlp.configuration_crest_mlp import CrestMLPConfig

_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "silu": nn.SiLU, "tanh": nn.Tanh, "mish": nn.Mish}


def build_mlp(in_dim: int, out_dim: int, config: CrestMLPConfig) -> nn.Sequential:
    """Linear/[LayerNorm]/activation/[Dropout] per ``config.hidden_dims``, then a linear head."""
    layers: list[nn.Module] = []
    for width in config.hidden_dims:
        layers.append(nn.Linear(in_dim, width))
        if config.layer_norm:
            layers.append(nn.LayerNorm(width))
        layers.append(_ACTIVATIONS[config.activation]())
        if config.dropout > 0:
            layers.append(nn.Dropout(config.dropout))
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class SpatialSoftmax(nn.Module):
    """Soft-argmax keypoints of feature maps (Finn et al. 2016; robomimic's ``SpatialSoftmax``).

    A 1x1 conv maps (N, C, h, w) features to K heat maps; a softmax over each map's h * w cells
    gives a distribution whose expected (x, y), in [-1, 1] (x left to right, y top to bottom),
    is the keypoint.
    """

    def __init__(self, in_channels: int, height: int, width: int, keypoints: int):
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, keypoints, kernel_size=1)
        pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, width), np.linspace(-1.0, 1.0, height))
        grid = np.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=1)
        self.register_buffer("pos_grid", torch.from_numpy(grid).float(), persistent=False)

    def forward(self, features: Tensor) -> Tensor:
        """(N, C, h, w) feature maps -> (N, 2 * K) keypoint coordinates (x0, y0, x1, y1, ...)."""
        heat = self.keypoints(features)
        n, k = heat.shape[:2]
        attention = F.softmax(heat.reshape(n * k, -1), dim=-1)
        return (attention @ self.pos_grid).reshape(n, 2 * k)


class ImageEncoder(nn.Module):
    """Conv stack + pooling + linear: (N, 3, H, W) images in [0, 1] -> (N, image_feature_dim).

    Images are centred (``x - 0.5``) first; each 3x3 conv (padding 1) is followed by GroupNorm
    (when ``image_group_norm_groups > 0``) and ReLU; then ``image_pooling`` and a linear layer.
    """

    def __init__(self, shape: tuple[int, int, int], config: CrestMLPConfig):
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = shape[0]
        for out_ch, stride in zip(config.image_channels, config.image_strides, strict=True):
            layers.append(nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1))
            if config.image_group_norm_groups > 0:
                layers.append(nn.GroupNorm(config.image_group_norm_groups, out_ch))
            layers.append(nn.ReLU())
            in_ch = out_ch
        self.conv = nn.Sequential(*layers)
        height, width = shape[1], shape[2]
        for stride in config.image_strides:
            height, width = (height - 1) // stride + 1, (width - 1) // stride + 1
        if config.image_pooling == "spatial_softmax":
            self.pool: nn.Module = SpatialSoftmax(in_ch, height, width, config.image_keypoints)
            pooled = 2 * config.image_keypoints
        elif config.image_pooling == "avg":
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(1))
            pooled = in_ch
        else:
            self.pool = nn.Flatten(1)
            pooled = in_ch * height * width
        self.out = nn.Linear(pooled, config.image_feature_dim)

    def forward(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) float in [0, 1] -> (N, image_feature_dim)."""
        return self.out(self.pool(self.conv(images - 0.5)))


def random_shift(images: Tensor, pad: int) -> Tensor:
    """Each sample's frames shifted by one random offset in [-pad, pad] pixels (edges replicated).

    Args:
        images: (B, T, C, H, W) float; all T frames of a sample get the same shift.
        pad: Maximum shift, pixels (>= 1).

    Returns:
        (B, T, C, H, W), the same dtype; the (row, column) offsets, B x 2 integers in
        [0, 2 * pad], are drawn from torch's global RNG.
    """
    b, t, c, h, w = images.shape
    padded = F.pad(images.reshape(b, t * c, h, w), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2)).tolist()
    crops = [padded[i, :, y : y + h, x : x + w] for i, (y, x) in enumerate(offsets)]
    return torch.stack(crops).reshape(b, t, c, h, w)


class CrestMLPPolicy(PreTrainedPolicy):
    """MLP policy over STATE/ENV (and VISUAL) features with an optional action-chunk queue."""

    config_class = CrestMLPConfig
    name = "crest_mlp"

    def __init__(self, config: CrestMLPConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        inputs = config.input_features
        self.state_keys = sorted(
            k for k, ft in inputs.items() if ft.type in (FeatureType.STATE, FeatureType.ENV)
        )
        self.image_keys = sorted(k for k, ft in inputs.items() if ft.type is FeatureType.VISUAL)
        self.input_keys = self.state_keys + self.image_keys
        obs_dim = sum(int(inputs[k].shape[-1]) for k in self.state_keys)
        obs_dim += len(self.image_keys) * config.image_feature_dim if self.image_keys else 0
        self.action_dim = int(config.action_feature.shape[-1])
        # Built first, so a state-only config draws exactly the weights it always drew.
        self.net = build_mlp(
            config.n_obs_steps * obs_dim, config.chunk_size * self.action_dim, config
        )
        self.image_encoders = nn.ModuleDict()
        if self.image_keys and config.image_shared_encoder:
            self.image_encoders["shared"] = ImageEncoder(
                tuple(inputs[self.image_keys[0]].shape), config
            )
        elif self.image_keys:
            for i, key in enumerate(self.image_keys):
                self.image_encoders[str(i)] = ImageEncoder(tuple(inputs[key].shape), config)
        self.reset()

    def get_optim_params(self) -> list[nn.Parameter]:
        """All trainable parameters (one group)."""
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Clear the observation history and the action queue (call at episode start)."""
        self._obs_queues = {k: deque(maxlen=self.config.n_obs_steps) for k in self.input_keys}
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    def _encoder(self, index: int) -> ImageEncoder:
        return self.image_encoders["shared" if self.config.image_shared_encoder else str(index)]

    def _frames(self, key: str, x: Tensor, frame_ndim: int) -> Tensor:
        """``x`` as (B, n_obs_steps, *frame) (a single frame gains the time axis)."""
        x = x.unsqueeze(1) if x.ndim == frame_ndim + 1 else x
        if x.ndim != frame_ndim + 2 or x.shape[1] != self.config.n_obs_steps:
            raise ValueError(f"{key}: expected {self.config.n_obs_steps} frames, got {x.shape}")
        return x

    def _flat_obs(self, batch: dict[str, Tensor]) -> Tensor:
        """Concatenate inputs to (B, n_obs_steps * obs_dim): per frame, states then cameras."""
        parts = [self._frames(k, batch[k], 1) for k in self.state_keys]
        if self.image_keys:
            images = [self._frames(k, batch[k], 3) for k in self.image_keys]
            if self.training and self.config.image_random_shift > 0:
                images = [random_shift(x, self.config.image_random_shift) for x in images]
            for i, x in enumerate(images):
                b, t = x.shape[:2]
                parts.append(self._encoder(i)(x.flatten(0, 1)).view(b, t, -1))
        return torch.cat(parts, dim=-1).flatten(1)

    def _predict(self, batch: dict[str, Tensor]) -> Tensor:
        out = self.net(self._flat_obs(batch))
        return out.view(out.shape[0], self.config.chunk_size, self.action_dim)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised action chunk (B, chunk_size, A) for normalised observations."""
        self.eval()
        return self._predict(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One normalised action (B, A); predicts a new chunk when the queue is empty.

        Like LeRobot's policies, the queue is shared by the whole batch: all B environments must
        start their episodes together (``reset()``).
        """
        self.eval()
        for key in self.input_keys:
            queue = self._obs_queues[key]
            while len(queue) < queue.maxlen - 1:
                queue.append(batch[key])
            queue.append(batch[key])
        if not self._action_queue:
            stacked = {k: torch.stack(list(q), dim=1) for k, q in self._obs_queues.items()}
            chunk = self.predict_action_chunk(stacked)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Masked MSE / L1 between predicted and target normalised actions.

        Args:
            batch: Normalised observations; ``action`` (B, A) or (B, chunk_size, A); optional
                ``action_is_pad`` (B,) or (B, chunk_size) bool, True where the target is padding.

        Returns:
            (loss, {"<loss>_loss": float}).
        """
        pred = self._predict(batch)
        target = batch[ACTION]
        target = target.unsqueeze(1) if target.ndim == 2 else target
        err_fn = F.mse_loss if self.config.loss == "mse" else F.l1_loss
        err = err_fn(pred, target, reduction="none")
        pad = batch.get("action_is_pad")
        valid = torch.ones(err.shape[:2], dtype=torch.bool, device=err.device)
        if pad is not None:
            valid = ~pad.reshape(err.shape[:2])
        mask = valid.unsqueeze(-1).to(err.dtype)
        loss = (err * mask).sum() / (mask.sum() * err.shape[-1]).clamp_min(1)
        return loss, {f"{self.config.loss}_loss": loss.item()}
