r"""Train a LeRobot policy offline (on a GPU box) from a local LeRobotDataset.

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
with PNG frames (our export's default: ``export_lerobot(use_videos=False)``) or MP4 frames
(LeRobot's own default, as ``lerobot-record`` writes: ``videos/<key>/chunk-*/file-*.mp4``, several
episodes per file). It is read with pyarrow from the parquet files: every 1-D float feature
(``observation.state`` (D,), ``observation.environment_state``, ``action`` (7,)) as float32
(N, D), every image feature ``observation.images.<camera>`` decoded from its PNG bytes to uint8
(N, H, W, 3), and ``episode_index`` / ``frame_index`` (N,) int64, rows ordered by the dataset's
``index``: the BC dataset format of ``crest_train.policies.bc``. A video feature (``dtype`` video)
is decoded with PyAV to uint8 (N, H, W, 3) too, each needed MP4 file once, front to back: a row
gets the frame whose time (``pts * time_base``) is nearest to its episode's
``videos/<key>/from_timestamp`` (``meta/episodes/*/*.parquet``) plus the row's ``timestamp``,
within LeRobot's ``tolerance_s`` (1e-4 s), as ``LeRobotDataset`` itself reads it; a row with no
frame that near is an error naming the file, feature and row. Depth videos are refused.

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
TIMESTAMP_KEY = "timestamp"
VIDEO_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s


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


def _index_column(table, key: str) -> np.ndarray:
    return np.asarray(table.column(key).to_numpy(), dtype=np.int64).reshape(-1)


def _read_rows(files: list[Path], keys: list[str], features: dict) -> dict[str, np.ndarray]:
    """Columns ``keys`` of every data file, concatenated in file order (N rows).

    Index keys (``episode_index``, ``frame_index``, ``index``) come back int64 (N,), ``timestamp``
    float64 (N,), image features uint8 (N, H, W, 3), the others float32 (N, D).
    """
    import pyarrow.parquet as pq

    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for path in files:
        table = pq.read_table(path, columns=keys)
        for key in keys:
            shape = tuple(int(s) for s in features[key].get("shape", ()))
            if key in (*INDEX_KEYS, "index"):
                parts[key].append(_index_column(table, key))
            elif key == TIMESTAMP_KEY:
                parts[key].append(_float_column(table, key, (), path).astype(np.float64))
            elif features[key].get("dtype") == "image":
                parts[key].append(_image_column(table, key, shape, path))
            else:
                parts[key].append(_float_column(table, key, shape, path))
    return {k: np.concatenate(v) for k, v in parts.items()}


def read_lerobot_bc(root: str | Path, inputs: list[str] | None = None) -> dict[str, np.ndarray]:
    """A local LeRobotDataset (PNG or MP4 frames) as a BC dataset (see the module docstring).

    Float and PNG features are read from the data parquet files; a video feature is decoded
    from its MP4 files (``_video_column``: each file once, front to back), each row getting the
    frame at its episode's ``from_timestamp`` + its ``timestamp``, as LeRobot's reader does.

    Args:
        root: the dataset directory (``meta/info.json``, ``data/*/*.parquet``; for video
            features ``meta/episodes/*/*.parquet`` and the ``video_path`` files).
        inputs: the observation keys to read (default: every ``observation.*`` feature).

    Returns:
        ``inputs`` (float32 (N, D) or images uint8 (N, H, W, 3)), ``action`` float32 (N, A),
        ``episode_index`` / ``frame_index`` int64 (N,), ordered by the dataset's ``index``.

    Raises:
        OfflineError: no dataset or no data files; an input it lacks; a feature whose values do
            not fit its declared dtype / shape; a video that is missing, undecodable, a depth
            map, or has no frame within ``VIDEO_TOLERANCE_S`` of a row's time.
    """
    root = Path(root)
    info = dataset_info(root)
    features = info["features"]
    observed = [k for k in features if k.startswith("observation.")]
    keys = list(inputs) if inputs else observed
    missing = [k for k in keys if k not in observed]
    if missing:
        raise OfflineError(
            f"--inputs: the dataset has no {', '.join(missing)}; it has {', '.join(observed)}"
        )
    videos = [k for k in keys if features[k].get("dtype") == "video"]
    for key in (ACTION_KEY, *INDEX_KEYS, *([TIMESTAMP_KEY] if videos else [])):
        if key not in features:
            raise OfflineError(f"{root}/meta/info.json: features: no {key!r}")
    files = sorted(root.glob("data/*/*.parquet"))
    if not files:
        raise OfflineError(f"--dataset {root}: no data files (data/*/*.parquet)")
    columns = [k for k in keys if k not in videos] + [ACTION_KEY, *INDEX_KEYS, "index"]
    rows = _read_rows(files, columns + ([TIMESTAMP_KEY] if videos else []), features)
    for key in videos:
        rows[key] = _video_column(root, info, key, rows)
    order = np.argsort(rows["index"], kind="stable")
    return {k: rows[k][order] for k in (*keys, ACTION_KEY, *INDEX_KEYS)}


# ---------------------------------------------------------------------------------------------
# video features (LeRobot's layout: ``info["video_path"]``, several episodes per MP4 file)


def _episode_videos(root: Path, info: dict, key: str) -> dict[int, tuple[Path, float]]:
    """Episode index -> (its MP4 file of ``key``, its ``from_timestamp`` in that file, s).

    Read from ``meta/episodes/*/*.parquet`` (``videos/<key>/{chunk,file}_index``,
    ``videos/<key>/from_timestamp``); the file is ``info["video_path"]`` formatted with them.
    """
    import pyarrow.parquet as pq

    template = info.get("video_path")
    if not isinstance(template, str):
        raise OfflineError(f"{root}/meta/info.json: video_path: missing; {key!r} is a video")
    files = sorted(root.glob("meta/episodes/*/*.parquet"))
    if not files:
        raise OfflineError(f"--dataset {root}: no episode files (meta/episodes/*/*.parquet)")
    cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
    where: dict[int, tuple[Path, float]] = {}
    for path in files:
        absent = [c for c in ["episode_index", *cols] if c not in pq.read_schema(path).names]
        if absent:
            raise OfflineError(f"{path}: no column {absent[0]!r}")
        table = pq.read_table(path, columns=["episode_index", *cols]).to_pydict()
        for ep, chunk, file, start in zip(*table.values(), strict=True):
            name = template.format(video_key=key, chunk_index=chunk, file_index=file)
            where[int(ep)] = (root / name, float(start))
    return where


def _video_column(root: Path, info: dict, key: str, rows: dict[str, np.ndarray]) -> np.ndarray:
    """Video feature ``key`` of the (N) ``rows`` as uint8 (N, H, W, 3).

    Row i's frame is the one of its episode's file nearest in time to the episode's
    ``from_timestamp`` + ``rows["timestamp"][i]``, within ``VIDEO_TOLERANCE_S``.
    """
    spec = info["features"][key]
    if (spec.get("info") or {}).get("is_depth_map"):
        raise OfflineError(
            f"{root}/meta/info.json: feature {key!r} is a depth video; not supported "
            "(leave it out of --inputs)"
        )
    shape = tuple(int(s) for s in spec.get("shape", ()))
    where = _episode_videos(root, info, key)
    episodes, inverse = np.unique(rows["episode_index"], return_inverse=True)
    unknown = [int(e) for e in episodes if int(e) not in where]
    if unknown:
        raise OfflineError(f"{root}/meta/episodes: feature {key!r}: no episode {unknown[0]}")
    names = sorted({where[int(e)][0] for e in episodes})
    file_of = np.array([names.index(where[int(e)][0]) for e in episodes])[inverse]
    query = np.array([where[int(e)][1] for e in episodes])[inverse] + rows[TIMESTAMP_KEY]
    out = np.empty((len(query), *shape), dtype=np.uint8)
    for f, path in enumerate(names):
        sel = np.flatnonzero(file_of == f)
        out[sel], gap = _decode_at(path, key, query[sel], shape)
        bad = np.flatnonzero(~(gap < VIDEO_TOLERANCE_S))
        if bad.size:
            i = sel[bad[0]]
            raise OfflineError(
                f"{path}: feature {key!r} row index {rows['index'][i]} (episode "
                f"{rows['episode_index'][i]}, timestamp {rows[TIMESTAMP_KEY][i]:.6g} s): no frame "
                f"within tolerance_s={VIDEO_TOLERANCE_S:g} of {query[i]:.6g} s"
            )
    return out


def _video_frames(path: Path, key: str):
    """Yield (time s, ``av.VideoFrame``) of MP4 ``path``'s first video stream, decoded in order.

    A frame's time is ``pts * time_base``, as in LeRobot's ``decode_video_frames_pyav``.
    """
    import av

    if not path.is_file():
        raise OfflineError(f"{path}: no such video file (feature {key!r})")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise OfflineError(f"{path}: no video stream (feature {key!r})")
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                if frame.pts is not None:
                    yield float(frame.pts * stream.time_base), frame
    except av.FFmpegError as exc:
        raise OfflineError(f"{path}: feature {key!r}: not a readable video ({exc})") from None


def _decode_at(
    path: Path, key: str, times: np.ndarray, shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """The frames of MP4 ``path`` nearest to ``times`` (n,) s: uint8 (n, H, W, 3), gaps (n,) s.

    Decodes the file once, front to back, stopping past the last time; only frames within
    ``VIDEO_TOLERANCE_S`` of a time are converted to RGB. A time with no such frame keeps gap
    inf and a black frame (the caller names the row).
    """
    order = np.argsort(times, kind="stable")
    sorted_times = times[order]
    frames = np.zeros((len(times), *shape), dtype=np.uint8)
    gap = np.full(len(times), np.inf)
    for t, frame in _video_frames(path, key):
        lo, hi = np.searchsorted(sorted_times, [t - VIDEO_TOLERANCE_S, t + VIDEO_TOLERANCE_S])
        near = order[lo:hi][np.abs(sorted_times[lo:hi] - t) < gap[order[lo:hi]]]
        if near.size:
            if (frame.height, frame.width, 3) != shape:
                raise OfflineError(
                    f"{path}: feature {key!r}: frames are {frame.height}x{frame.width}, info "
                    f"says {list(shape)}"
                )
            frames[near] = frame.to_ndarray(format="rgb24")
            gap[near] = np.abs(times[near] - t)
        if t > sorted_times[-1] + VIDEO_TOLERANCE_S:
            break
    return frames, gap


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
        dataset: a local LeRobotDataset directory (``datasets.export_lerobot``'s or LeRobot's).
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
        description="Train a LeRobot policy from a local LeRobotDataset (no simulator).",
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
