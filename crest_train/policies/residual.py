"""``ResidualPolicy``: a frozen base policy plus a small learned residual on its actions.

The executed action is ``clip(base(obs) + scale * residual(obs), -1, 1)``; the residual is an
MLP over the concatenated observation arrays (fixed key order), normalised by stored stats. At
deployment the residual's mean is used, so the policy is deterministic given a deterministic
base. Saved as ``<dir>/base`` (the base's own checkpoint), ``<dir>/residual.safetensors`` (the
residual's weights) and ``<dir>/residual.json`` (marker: dims, scale, obs key order).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from crest_train.policies.base import ObservationBatch, Policy

OBS_KEYS = ("observation.state", "observation.environment_state")
"""Observation arrays the residual reads, concatenated in this order."""

MARKER = "residual.json"
WEIGHTS = "residual.safetensors"
FORMAT = "crest_residual/1"


def concat_obs(obs: ObservationBatch, keys: tuple[str, ...] = OBS_KEYS) -> np.ndarray:
    """The residual's input: ``obs[k]`` for k in ``keys`` concatenated on the last axis.

    Args:
        obs: Feature name -> array (..., D_k).
        keys: Key order.

    Returns:
        float32 (..., sum D_k).
    """
    return np.concatenate([np.asarray(obs[k], np.float32) for k in keys], axis=-1)


class ResidualNet(nn.Module):
    """MLP ``obs (B, D) -> (loc (B, A), scale (B, A))`` of a Gaussian over residual actions.

    The observation is standardised with stored ``obs_mean`` / ``obs_std`` (buffers, (D,)).
    ``loc``'s last layer starts at zero, so a fresh net's residual mean is exactly 0; ``scale``
    is ``exp(log_std)``, state independent, residual units (multiplied by the policy's scale
    before it reaches the env).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int = 7,
        hidden: int = 64,
        init_std: float = 0.5,
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
    ):
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden = obs_dim, action_dim, hidden
        mean = np.zeros(obs_dim) if obs_mean is None else obs_mean
        std = np.ones(obs_dim) if obs_std is None else obs_std
        self.register_buffer("obs_mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("obs_std", torch.as_tensor(std, dtype=torch.float32).clone())
        self.trunk = mlp_trunk(obs_dim, hidden)
        self.loc = nn.Linear(hidden, action_dim)
        nn.init.zeros_(self.loc.weight)
        nn.init.zeros_(self.loc.bias)
        self.log_std = nn.Parameter(torch.full((action_dim,), math.log(init_std)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(loc, scale), each (..., A), for observations (..., D)."""
        h = self.trunk((obs - self.obs_mean) / self.obs_std)
        loc = self.loc(h)
        return loc, self.log_std.exp().expand_as(loc)


def mlp_trunk(in_dim: int, hidden: int) -> nn.Sequential:
    """Two tanh layers ``in_dim -> hidden -> hidden``."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh())


class ResidualPolicy:
    """The Policy protocol for ``base`` + ``scale`` x the residual net's mean.

    Attributes:
        base: The frozen base policy (a ``LeRobotPolicy``); never trained here.
        net: The ``ResidualNet``.
        scale: Residual action units -> env action units (float).
        obs_keys: Observation arrays the net reads, in order.
    """

    def __init__(self, base, net: ResidualNet, scale: float, obs_keys=OBS_KEYS):
        self.base = base
        self.net = net
        self.scale = float(scale)
        self.obs_keys = tuple(obs_keys)
        self.n_envs = 1

    @property
    def policy_id(self) -> str:
        """``<base policy_id>+res-<sha256 of the residual's state and scale, 12 hex>``."""
        digest = hashlib.sha256(repr(self.scale).encode())
        for name, tensor in sorted(self.net.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        return f"{self.base.policy_id}+res-{digest.hexdigest()[:12]}"

    def reset(self, n_envs: int = 1) -> None:
        """Start ``n_envs`` fresh episodes (the base's queues; the residual is stateless)."""
        self.n_envs = n_envs
        self.base.reset(n_envs)

    def reset_envs(self, env_ids) -> None:
        """Start fresh episodes in some environments only (delegated to the base)."""
        self.base.reset_envs(env_ids)

    def needs_images(self) -> np.ndarray:
        """Whether the next ``act`` reads each env's images: the base's answer, bool (n_envs,).

        The residual net reads only ``obs_keys`` (state arrays, never images), so images are
        read exactly where the base reads them; a base without ``needs_images`` reads them
        every step (all True).
        """
        if any(key.startswith("observation.images.") for key in self.obs_keys):
            return np.ones(self.n_envs, dtype=bool)
        ask = getattr(self.base, "needs_images", None)
        return np.ones(self.n_envs, dtype=bool) if ask is None else np.asarray(ask(), dtype=bool)

    def residual(self, obs: ObservationBatch) -> np.ndarray:
        """The residual net's mean (B, A), residual units (not yet scaled)."""
        x = torch.as_tensor(concat_obs(obs, self.obs_keys))
        with torch.no_grad():
            loc, _ = self.net(x)
        return loc.numpy()

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """``clip(base + scale * residual mean, -1, 1)``, float32 (B, A)."""
        base = np.asarray(self.base.act(obs), np.float32)
        out = base + np.float32(self.scale) * self.residual(obs)
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    # persistence ------------------------------------------------------------------------------

    def marker(self) -> dict:
        """The ``residual.json`` content."""
        net = self.net
        return {
            "format": FORMAT,
            "base": "base",
            "obs_keys": list(self.obs_keys),
            "obs_dim": net.obs_dim,
            "action_dim": net.action_dim,
            "hidden": net.hidden,
            "scale": self.scale,
        }

    def save(self, path: str | Path, extra_files: dict[str, str | bytes] | None = None) -> Path:
        """Write ``path/base`` (the base's checkpoint), the residual's weights and marker.

        Atomic (``checkpoint.atomic_dir``): a killed save leaves no partial ``path``;
        ``extra_files`` (name -> text or bytes) are written inside the same atomic write.
        """
        from safetensors.torch import save_file

        from crest_train.policies.checkpoint import atomic_dir, write_files

        path = Path(path)
        with atomic_dir(path) as tmp:
            self.base.save(tmp / "base")
            state = {k: v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
            save_file(state, str(tmp / WEIGHTS))
            (tmp / MARKER).write_text(json.dumps(self.marker(), indent=2))
            write_files(tmp, extra_files)
        return path

    @classmethod
    def load(
        cls, path: str | Path, device: str | None = None, *, load_base: Callable[..., Policy]
    ) -> ResidualPolicy:
        """Load a directory written by :meth:`save`.

        Args:
            path: the directory.
            device: torch device of the base (None: the base's default).
            load_base: ``(path, device=) -> Policy`` that loads ``path/base``
                (``crest_train.policies.load_policy``, which dispatches on the format).
        """
        from safetensors.torch import load_file

        path = Path(path)
        meta = json.loads((path / MARKER).read_text())
        net = ResidualNet(meta["obs_dim"], meta["action_dim"], meta["hidden"])
        net.load_state_dict(load_file(str(path / WEIGHTS)))
        base = load_base(str(path / meta["base"]), device=device)
        return cls(base, net, meta["scale"], tuple(meta["obs_keys"]))
