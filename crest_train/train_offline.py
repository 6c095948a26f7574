r"""Train a LeRobot policy offline (on a GPU box) from a LeRobotDataset our export wrote.

The optional GPU path of a vision policy: a run's collected data (a stage's
``checkpoints/<stage>.data.npz``, demos with images) is exported to a LeRobotDataset v3, trained
here on any machine, with no simulator (this module imports neither robosuite nor MuJoCo), and
the checkpoint is audited back in a run (``policy.checkpoint=<out>``)::

    python -m crest_train.datasets.export RUN/checkpoints/1_dart.data.npz --format lerobot \
        --out DATASET
    python -m crest_train.train_offline --dataset DATASET --policy crest_mlp \
        --overrides '{"hidden_dims": [256, 256], "chunk_size": 10, "n_action_steps": 10}' \
        --steps 20000 --batch-size 256 --device cuda --out CKPT [--seed 0] [--lr 1e-4] \
        [--inputs observation.state,observation.images.agentview] [--num-threads 4]

Dataset. A local LeRobotDataset v3 directory (``meta/info.json``, ``data/chunk-*/file-*.parquet``)
with PNG frames (our export's default: ``export_lerobot(use_videos=False)``; a dataset with MP4
features is refused). It is read with pyarrow from the parquet files: every 1-D float feature
(``observation.state`` (D,), ``observation.environment_state``, ``action`` (7,)) as float32
(N, D), every image feature ``observation.images.<camera>`` decoded from its PNG bytes to uint8
(N, H, W, 3), and ``episode_index`` / ``frame_index`` (N,) int64, rows ordered by the dataset's
``index``: the BC dataset format of ``crest_train.policies.bc``.

Training. The policy (``--policy``: ``crest_mlp``, ``act``, ``diffusion``; the type's preset of
``crest_train.policies.LEROBOT_PRESETS`` plus ``--overrides``, a JSON object of config fields)
reads ``--inputs`` (default: every ``observation.*`` feature of the dataset), is built with
normalisation stats computed from the data (``policies.stats.compute_stats``, as a run's BC
does) on ``--device``, and is trained by ``policies.bc.train_bc`` (LeRobot's loss and optimizer
preset; its preprocessor moves each sampled batch to the policy's device; batches drawn with a
``torch.Generator`` seeded with ``--seed``).

Output. ``--out`` (must not exist) holds the checkpoint in ``LeRobotPolicy.save``'s format
(``config.json``, ``model.safetensors``, the processors' files), which
``crest_train.policies.load_policy`` loads, and ``train_offline.json``: steps, batch size,
learning rate, seed, device, policy type, overrides, inputs, dataset path, frames, episodes,
the loss summary (``loss_first`` / ``loss_last``: mean of the first / last tenth of the steps,
``final_loss``, ``loss_min``) and the wall times (s). A ``meta/render.json`` in the dataset (how
its images were rendered) is copied beside the checkpoint as ``render.json``, so a run checks
its render flags when auditing it. Bad input exits with status 2 and one line ``error: ...``
naming the option, file or field.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

IMAGE_PREFIX = "observation.images."
ACTION_KEY = "action"
INDEX_KEYS = ("episode_index", "frame_index")
RECORD = "train_offline.json"
RENDER_RECORD = "render.json"


class OfflineError(Exception):
    """A one-line, user-facing error (names the option, file or field)."""


# ---------------------------------------------------------------------------------------------
# reading the dataset


def dataset_info(root: Path) -> dict:
    """``meta/info.json`` of the LeRobotDataset at ``root``.

    Raises:
        OfflineError: no such dataset, or the file is not readable JSON with ``features``.
    """
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise OfflineError(f"--dataset {root}: no LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise OfflineError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise OfflineError(f"{path}: features: expected an object of features")
    return info


def _float_column(table, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    column = table.column(key).combine_chunks()
    try:
        flat = column.flatten() if hasattr(column, "flatten") else column
        values = np.asarray(flat.to_numpy(zero_copy_only=False), dtype=np.float32)
        return values.reshape(len(table), *shape)
    except (ValueError, TypeError) as exc:
        raise OfflineError(f"{path}: feature {key!r}: not float {list(shape)} ({exc})") from None


def _image_column(table, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    from PIL import Image

    out = np.empty((len(table), *shape), dtype=np.uint8)
    for i, cell in enumerate(table.column(key).to_pylist()):
        data = (cell or {}).get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise OfflineError(f"{path}: feature {key!r} row {i}: no embedded PNG bytes")
        with Image.open(io.BytesIO(data)) as image:
            frame = np.asarray(image.convert("RGB"), dtype=np.uint8)
        if frame.shape != shape:
            raise OfflineError(f"{path}: feature {key!r} row {i}: {frame.shape}, info says {shape}")
        out[i] = frame
    return out


def read_lerobot_bc(root: str | Path, inputs: list[str] | None = None) -> dict[str, np.ndarray]:
    """A local LeRobotDataset (PNG frames) as a BC dataset (see the module docstring).

    Args:
        root: the dataset directory (``meta/info.json``, ``data/*/*.parquet``).
        inputs: the observation keys to read (default: every ``observation.*`` feature).

    Returns:
        ``inputs`` (float32 (N, D) or images uint8 (N, H, W, 3)), ``action`` float32 (N, A),
        ``episode_index`` / ``frame_index`` int64 (N,), ordered by the dataset's ``index``.

    Raises:
        OfflineError: no dataset or no data files; an input it lacks; a video feature; a
            feature whose values do not fit its declared dtype / shape.
    """
    import pyarrow.parquet as pq

    root = Path(root)
    features = dataset_info(root)["features"]
    observed = [k for k in features if k.startswith("observation.")]
    keys = list(inputs) if inputs else observed
    missing = [k for k in keys if k not in observed]
    if missing:
        raise OfflineError(
            f"--inputs: the dataset has no {', '.join(missing)}; it has {', '.join(observed)}"
        )
    for key in (ACTION_KEY, *INDEX_KEYS):
        if key not in features:
            raise OfflineError(f"{root}/meta/info.json: features: no {key!r}")
    files = sorted(root.glob("data/*/*.parquet"))
    if not files:
        raise OfflineError(f"--dataset {root}: no data files (data/*/*.parquet)")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (*keys, ACTION_KEY, *INDEX_KEYS, "index")}
    for path in files:
        table = pq.read_table(path, columns=list(parts))
        for key in (*keys, ACTION_KEY):
            spec = features[key]
            shape = tuple(int(s) for s in spec.get("shape", ()))
            dtype = spec.get("dtype")
            if dtype == "video":
                raise OfflineError(
                    f"--dataset {root}: feature {key!r} is stored as video; export with PNG "
                    "frames (export_lerobot's default, use_videos=False)"
                )
            if dtype == "image":
                parts[key].append(_image_column(table, key, shape, path))
            else:
                parts[key].append(_float_column(table, key, shape, path))
        for key in (*INDEX_KEYS, "index"):
            parts[key].append(np.asarray(table.column(key).to_numpy(), dtype=np.int64).reshape(-1))
    order = np.argsort(np.concatenate(parts.pop("index")), kind="stable")
    return {k: np.concatenate(v)[order] for k, v in parts.items()}


# ---------------------------------------------------------------------------------------------
# training


def _loss_summary(losses: list[float]) -> dict[str, float]:
    k = max(1, len(losses) // 10)
    return {
        "final_loss": float(losses[-1]),
        "loss_first": float(np.mean(losses[:k])),
        "loss_last": float(np.mean(losses[-k:])),
        "loss_min": float(np.min(losses)),
    }


def _check_device(device: str) -> None:
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise OfflineError(f"--device {device}: torch sees no CUDA device (use --device cpu)")


def train_offline(
    dataset: str | Path,
    policy_type: str,
    out: str | Path,
    steps: int,
    batch_size: int = 256,
    device: str = "cpu",
    seed: int = 0,
    lr: float | None = None,
    overrides: dict | None = None,
    inputs: list[str] | None = None,
    num_threads: int | None = 1,
    progress: bool = True,
) -> dict:
    """Train ``policy_type`` on the dataset at ``dataset``; write the checkpoint at ``out``.

    Args:
        dataset: a local LeRobotDataset directory written by ``datasets.export_lerobot``.
        policy_type: a trainable LeRobot type (``crest_train.policies.TRAINABLE``).
        out: the checkpoint directory to create (must not exist).
        steps: optimizer steps (>= 1).
        batch_size: frames per step (>= 1).
        device: torch device of the model and of every batch (``cpu``, ``cuda``, ``cuda:1``).
        seed: seed of the weight initialisation, batch sampling and training noise.
        lr: learning rate overriding the policy config's optimizer preset (None: the preset's).
        overrides: config fields on top of the type's preset (``LEROBOT_PRESETS``).
        inputs: the observation keys the policy reads (default: every ``observation.*``).
        num_threads: ``torch.set_num_threads`` (None leaves it alone).
        progress: show a progress bar.

    Returns:
        The ``train_offline.json`` record (also written into ``out``).

    Raises:
        OfflineError: a bad dataset, option or override (one line naming it).
    """
    from crest_train.policies import POLICIES, TRAINABLE
    from crest_train.policies.bc import train_bc

    t0 = time.time()
    dataset, out = Path(dataset), Path(out)
    if policy_type not in TRAINABLE:
        raise OfflineError(
            f"--policy {policy_type!r}: not trainable here; known: {sorted(TRAINABLE)}"
        )
    if steps < 1 or batch_size < 1:
        raise OfflineError(f"--steps / --batch-size: must be >= 1, got {steps} / {batch_size}")
    if out.exists():
        raise OfflineError(f"--out {out}: exists; refusing to overwrite it")
    _check_device(device)
    data = read_lerobot_bc(dataset, inputs)
    render = _render_record(dataset, data)
    read_s = time.time() - t0
    try:
        policy = POLICIES.make(
            policy_type, data=data, seed=seed, device=device, **(overrides or {})
        )
    except (TypeError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise OfflineError(f"--overrides: {policy_type} rejected them ({msg})") from None
    t1 = time.time()
    losses = train_bc(
        policy,
        data,
        steps=steps,
        batch_size=batch_size,
        seed=seed,
        lr=lr,
        progress=progress,
        num_threads=num_threads,
    )
    train_s = time.time() - t1
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    record = {
        "dataset": str(dataset.resolve()),
        "policy": policy_type,
        "overrides": overrides or {},
        "inputs": [k for k in data if k.startswith("observation.")],
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "device": device,
        "frames": int(data[ACTION_KEY].shape[0]),
        "episodes": int(len(np.unique(data["episode_index"]))),
        **_loss_summary(losses),
        "read_time_s": read_s,
        "train_time_s": train_s,
        "policy_id": policy.policy_id,
    }
    try:
        policy.save(tmp)
        if render is not None:
            (tmp / RENDER_RECORD).write_text(json.dumps(render, indent=1, sort_keys=True))
        record["time_s"] = time.time() - t0
        (tmp / RECORD).write_text(json.dumps(record, indent=1))
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return record


def _render_record(dataset: Path, data: dict[str, np.ndarray]) -> dict | None:
    """The dataset's ``meta/render.json`` if the policy trains on images, else None.

    Read before training, so a malformed one is an OfflineError naming the file.
    """
    from crest_train.errors import InputError
    from crest_train.policies.render_record import read_render_record

    if not any(key.startswith(IMAGE_PREFIX) for key in data):
        return None
    try:
        return read_render_record(dataset / "meta")
    except InputError as exc:
        raise OfflineError(str(exc)) from None


def _overrides(text: str | None) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise OfflineError(f"--overrides: not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise OfflineError(f"--overrides: expected a JSON object, got {type(value).__name__}")
    return value


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status (2 on a user error)."""
    p = argparse.ArgumentParser(
        prog="python -m crest_train.train_offline",
        description="Train a LeRobot policy from an exported LeRobotDataset (no simulator).",
    )
    p.add_argument("--dataset", required=True, type=Path, help="LeRobotDataset directory")
    p.add_argument("--policy", default="crest_mlp", help="LeRobot policy type (crest_mlp, act)")
    p.add_argument("--overrides", default=None, help="JSON object of policy config fields")
    p.add_argument("--steps", required=True, type=int, help="optimizer steps")
    p.add_argument("--batch-size", type=int, default=256, help="frames per step")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
    p.add_argument("--out", required=True, type=Path, help="checkpoint dir (never overwritten)")
    p.add_argument("--seed", type=int, default=0, help="seed of init, batches and noise")
    p.add_argument("--lr", type=float, default=None, help="learning rate (default: preset's)")
    p.add_argument(
        "--inputs",
        default=None,
        help="comma-separated observation keys the policy reads (default: all in the dataset)",
    )
    p.add_argument("--num-threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        inputs = [k.strip() for k in args.inputs.split(",") if k.strip()] if args.inputs else None
        record = train_offline(
            args.dataset,
            args.policy,
            args.out,
            steps=args.steps,
            batch_size=args.batch_size,
            device=args.device,
            seed=args.seed,
            lr=args.lr,
            overrides=_overrides(args.overrides),
            inputs=inputs,
            num_threads=args.num_threads,
            progress=not args.no_progress,
        )
    except (OfflineError, OSError, ImportError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"error: {msg}", file=sys.stderr)
        return 2
    print(
        f"{args.dataset} -> {args.out}: {record['steps']} steps on {record['device']}, "
        f"loss {record['loss_first']:.4g} -> {record['loss_last']:.4g}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
