"""Behaviour cloning for LeRobot policies: chunked batches and the training loop.

A BC dataset is a dict of numpy arrays, one row per frame, ordered by episode then frame:
``observation.state`` (N, 9), ``observation.environment_state`` (N, 10), ``action`` (N, 7) in
[-1, 1], optionally camera images ``observation.images.<camera>`` uint8 (N, H, W, 3) (top row
first), and optionally ``episode_index`` / ``frame_index`` (N,) int64. Windows (observation
history, action chunks) never cross an episode boundary: out-of-episode frames repeat the
episode's first/last frame and are flagged in ``<key>_is_pad``, as ``LeRobotDataset`` does.
Images stay uint8 in memory; only a sampled batch becomes float32 (B, 3, H, W) in [0, 1], as
LeRobot feeds images to policies.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from crest_train import faults
from crest_train.policies.stats import ACTION, IMAGE_PREFIX, compute_stats, image_keys

if TYPE_CHECKING:
    from crest_train.policies.lerobot_policy import LeRobotPolicy


def episode_bounds(data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """First and last row (inclusive) of each row's episode, both int64 (N,).

    Without ``episode_index`` the whole dataset is one episode. Raises ValueError if episodes
    are not contiguous or ``frame_index`` does not count up by one inside an episode.
    """
    n = len(data[ACTION])
    ep = np.asarray(data.get("episode_index", np.zeros(n, np.int64)))
    change = np.flatnonzero(np.diff(ep) != 0) + 1
    starts, ends = np.r_[0, change], np.r_[change, n] - 1
    if len(np.unique(ep)) != len(starts):
        raise ValueError("episode_index: episodes must be contiguous blocks of rows")
    run = np.repeat(np.arange(len(starts)), ends - starts + 1)
    if "frame_index" in data:
        fi = np.asarray(data["frame_index"])
        if np.any(np.diff(fi)[np.diff(ep) == 0] != 1):
            raise ValueError("frame_index: rows must be ordered by frame inside each episode")
    return starts[run], ends[run]


def window_index(
    start: np.ndarray, end: np.ndarray, deltas: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (N, T) of frames ``i + delta`` clamped to the episode, and their pad mask.

    Args:
        start: First row of each row's episode (N,).
        end: Last row (inclusive) of each row's episode (N,).
        deltas: Frame offsets, e.g. ``[0, ..., 19]`` for a 20-step chunk or ``[-1, 0]``.

    Returns:
        (index int64 (N, T), is_pad bool (N, T)).
    """
    want = np.arange(len(start))[:, None] + np.asarray(deltas, np.int64)[None, :]
    index = np.clip(want, start[:, None], end[:, None])
    return index, index != want


@dataclass
class WindowedData:
    """A BC dataset as torch tensors with precomputed observation / action windows.

    Attributes:
        tensors: Feature key -> float32 (N, D), or for an image key (``observation.images.*``)
            uint8 (N, H, W, 3), sharing the data's memory where it is contiguous uint8.
        windows: Feature key -> (index (N, T), is_pad (N, T)); keys without a window are
            sampled as single frames (B, D) / (B, 3, H, W).
    """

    tensors: dict[str, Tensor]
    windows: dict[str, tuple[Tensor, Tensor]]

    def __len__(self) -> int:
        return len(self.tensors[ACTION])

    def sample(self, rows: Tensor) -> dict[str, Tensor]:
        """A raw (unnormalised) batch for rows (B,) plus ``*_is_pad`` (B, T) for windowed keys.

        States and actions are float32 (B, D) or (B, T, D); images float32 (B, 3, H, W) or
        (B, T, 3, H, W) in [0, 1] (only the batch is converted from uint8).
        """
        batch = {}
        for key, values in self.tensors.items():
            if key not in self.windows:
                batch[key] = _model_images(values[rows]) if _is_image(key) else values[rows]
                continue
            index, pad = self.windows[key]
            picked = values[index[rows]]
            batch[key] = _model_images(picked) if _is_image(key) else picked
            batch[f"{key}_is_pad"] = pad[rows]
        if f"{ACTION}_is_pad" not in batch:
            batch[f"{ACTION}_is_pad"] = torch.zeros(len(rows), dtype=torch.bool)
        return batch


def _is_image(key: str) -> bool:
    return key.startswith(IMAGE_PREFIX)


def _model_images(images: Tensor) -> Tensor:
    """uint8 (..., H, W, 3) -> float32 (..., 3, H, W) in [0, 1] (LeRobot's image convention)."""
    return images.movedim(-1, -3).float().div_(255.0)


def make_windowed_data(
    data: dict[str, np.ndarray],
    obs_keys: list[str],
    obs_deltas: list[int] | None,
    action_deltas: list[int] | None,
) -> WindowedData:
    """Tensors for ``obs_keys`` + ``action`` and their windows from the config's delta indices.

    Image keys (``observation.images.*``) must be uint8 (N, H, W, 3) and stay uint8 (no copy
    when contiguous); the other keys become float32 tensors.

    Raises:
        KeyError: a key is missing from ``data``.
        ValueError: an image array is not uint8 (N, H, W, 3).
    """
    missing = [k for k in [*obs_keys, ACTION] if k not in data]
    if missing:
        raise KeyError(f"BC data lacks {missing}; has {sorted(data)}")
    images = set(image_keys({k: data[k] for k in obs_keys if _is_image(k)}))
    start, end = episode_bounds(data)
    tensors = {
        k: torch.from_numpy(np.ascontiguousarray(data[k]))
        if k in images
        else torch.as_tensor(np.asarray(data[k], np.float32))
        for k in [*obs_keys, ACTION]
    }
    windows = {}
    for keys, deltas in ((obs_keys, obs_deltas), ([ACTION], action_deltas)):
        if deltas is None:
            continue
        index, pad = window_index(start, end, list(deltas))
        for key in keys:
            windows[key] = (torch.as_tensor(index), torch.as_tensor(pad))
    return WindowedData(tensors, windows)


def policy_windowed_data(policy: LeRobotPolicy, data: dict[str, np.ndarray]) -> WindowedData:
    """``make_windowed_data`` with the policy's input keys and delta indices."""
    cfg = policy.config
    return make_windowed_data(
        data, list(cfg.input_features), cfg.observation_delta_indices, cfg.action_delta_indices
    )


def _make_optimizer(policy: LeRobotPolicy, lr: float | None, steps: int):
    preset = policy.config.get_optimizer_preset()
    if lr is not None:
        preset = dataclasses.replace(preset, lr=lr)
    optimizer = preset.build(policy.model.get_optim_params())
    sched_preset = policy.config.get_scheduler_preset()
    scheduler = sched_preset.build(optimizer, steps) if sched_preset is not None else None
    return optimizer, scheduler, float(getattr(preset, "grad_clip_norm", 0.0))


def _train_step(model, batch, optimizer, scheduler, clip: float, where: str = "bc") -> float:
    """One optimizer step on ``batch``; its loss (before the step).

    Raises:
        NonFiniteLossError: the loss is NaN or infinite (``where`` names the stage and step);
            raised before the step changes any weight.
    """
    loss, _ = model.forward(batch)
    value = float(loss.detach())
    if not math.isfinite(value):
        from crest_train.errors import NonFiniteLossError

        raise NonFiniteLossError(
            f"{where}: non-finite training loss ({value}); stopped (check the data for "
            "NaN / inf and lower the learning rate)"
        )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    return value


def train_bc(
    policy: LeRobotPolicy,
    data: dict[str, np.ndarray],
    steps: int,
    batch_size: int = 256,
    seed: int = 0,
    lr: float | None = None,
    progress: bool = True,
    update_stats: bool = False,
    num_threads: int | None = 1,
    stage: str = "bc",
) -> list[float]:
    """Behaviour-clone ``data`` into ``policy`` in place with LeRobot's loss and optimizer preset.

    Batches are drawn uniformly with replacement by a ``torch.Generator`` seeded with ``seed``;
    dropout / VAE noise use torch's global RNG, seeded with ``seed`` inside a forked RNG state, so
    the same policy weights + data + seed give bitwise the same weights. The optimizer starts
    fresh on every call.

    Args:
        policy: The policy to train (fresh or already trained: fine-tuning).
        data: BC dataset (see module docstring).
        steps: Optimizer steps.
        batch_size: Frames per step.
        seed: Seed of batch sampling and of training noise.
        lr: Learning rate overriding the config's optimizer preset.
        progress: Show a tqdm bar.
        update_stats: Replace the policy's normalisation stats by ``compute_stats(data)`` first;
            by default a trained policy keeps the stats it was trained with.
        num_threads: ``torch.set_num_threads`` value (None leaves it alone).
        stage: what is trained, for the error message (``0_base``, ``1_dart``, ...).

    Returns:
        The training loss of every step (normalised-action units), length ``steps``.

    Raises:
        NonFiniteLossError: a step's loss is NaN or infinite (one line naming ``stage`` and
            the step); the policy keeps the weights of the step before.
    """
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    if update_stats:
        policy.set_stats(compute_stats(data))
    windowed = policy_windowed_data(policy, data)
    optimizer, scheduler, clip = _make_optimizer(policy, lr, steps)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    policy.model.train()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for i in tqdm(range(steps), disable=not progress, desc=f"bc {policy.config.type}"):
            rows = torch.randint(len(windowed), (batch_size,), generator=generator)
            batch = policy.preprocessor(windowed.sample(rows))
            where = f"{stage} ({policy.config.type}): step {i + 1} of {steps}"
            losses.append(_train_step(policy.model, batch, optimizer, scheduler, clip, where))
            faults.point("finetune.step" if stage.endswith("fine-tuning") else "bc.step")
    policy.model.eval()
    policy.reset(policy.n_envs)
    return losses
