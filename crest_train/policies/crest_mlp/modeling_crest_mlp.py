"""``CrestMLPPolicy``: an MLP behaviour-cloning policy in LeRobot's ``PreTrainedPolicy`` form.

Batches are already normalised by the pre-processor; the policy sees and predicts normalised
values. Observations are ``(B, D)`` (one frame) or ``(B, n_obs_steps, D)``; actions are predicted
as ``(B, chunk_size, A)``.
"""

from __future__ import annotations

from collections import deque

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


class CrestMLPPolicy(PreTrainedPolicy):
    """MLP policy over STATE/ENV features with an optional action-chunk queue."""

    config_class = CrestMLPConfig
    name = "crest_mlp"

    def __init__(self, config: CrestMLPConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        inputs = config.input_features
        self.input_keys = sorted(
            k for k, ft in inputs.items() if ft.type in (FeatureType.STATE, FeatureType.ENV)
        )
        obs_dim = sum(int(inputs[k].shape[-1]) for k in self.input_keys)
        self.action_dim = int(config.action_feature.shape[-1])
        self.net = build_mlp(
            config.n_obs_steps * obs_dim, config.chunk_size * self.action_dim, config
        )
        self.reset()

    def get_optim_params(self) -> list[nn.Parameter]:
        """All trainable parameters (one group)."""
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Clear the observation history and the action queue (call at episode start)."""
        self._obs_queues = {k: deque(maxlen=self.config.n_obs_steps) for k in self.input_keys}
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    def _flat_obs(self, batch: dict[str, Tensor]) -> Tensor:
        """Concatenate inputs to (B, n_obs_steps * obs_dim)."""
        parts = []
        for key in self.input_keys:
            x = batch[key]
            x = x.unsqueeze(1) if x.ndim == 2 else x
            if x.shape[1] != self.config.n_obs_steps:
                raise ValueError(f"{key}: expected {self.config.n_obs_steps} frames, got {x.shape}")
            parts.append(x)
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
