"""Export demos or aggregated BC data (DART / DAgger rounds) to a LeRobotDataset v3.

Source: a list of ``Demo`` (robomimic files) or a BC dataset dict (``bc_arrays`` / a stage's
``<stage>.data.npz``: obs keys (N, D), ``action`` (N, 7), ``episode_index`` (N,); episodes are
the contiguous runs of equal ``episode_index``, renumbered 0..E-1 in order of appearance).

Features written (LeRobot names, so ``dataset_to_policy_features`` types them):
``observation.state`` (9: eef pos 3, eef quat xyzw 4, gripper qpos 2),
``observation.environment_state`` (task-dependent), any other 2-D float ``observation.*`` key,
``action`` (7, OSC_POSE delta + gripper, [-1, 1]), images for every HWC uint8
``observation.images.*`` key (PNG frames in the parquet files by default, MP4 with
``use_videos=True``), and for demos ``next.reward`` / ``next.done``. Every frame carries a
``task`` string (the language instruction). Simulator states (``Demo.states``) are not
exported: the LIBERO export keeps them.

Conventions (``convention=``, ``policies.conventions``). ``"crest"`` (the default) writes the
features above. ``"lerobot_libero"`` writes a dataset in LeRobot's LIBERO layout, the one its
LIBERO env shows a policy at eval time, so a LeRobot policy trained on it with LeRobot's own
tools is audited as it is (``policy.obs_convention`` detected from its input features):
``observation.images.image`` (agentview) and ``observation.images.image2`` (wrist) turned 180
degrees (our image mirrored left to right: ``conventions.turned``), ``observation.state`` (8:
eef pos 3, axis-angle 3, gripper qpos 2; ``conventions.lerobot_state``), ``action``, and no
``observation.environment_state``. Its images come from demos recorded with cameras
(``make_env(task, cameras=("agentview", "wrist"), camera_size=N)``: ``Demo.obs`` holds
``observation.images.agentview`` / ``wrist``), never re-rendered or resized here: the policy
must be trained on images rendered at the size its audit renders (a resize would change the
pixels), so a given ``image_size`` is checked against the recorded one.

The dataset is built in a hidden sibling directory and renamed into place, so a killed export
never leaves a half dataset at ``root``; an existing ``root`` is never overwritten. Loading it
back (``LeRobotDataset(repo_id, root=root)``) needs no network: ``open_lerobot`` checks the
files exist first, since LeRobot silently falls back to the Hugging Face Hub otherwise.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from crest_train.policies import conventions
from crest_train.policies.conventions import LEROBOT_STATE_NAMES
from crest_train.states.demo import Demo

STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
DEFAULT_REPO_ID = "crest_train/export"
VIDEO_BACKEND = "pyav"
"""Video decoder named to LeRobot, so it does not probe torchcodec (which needs a system FFmpeg
and logs a long traceback when it has none); PyAV ships its own FFmpeg."""

EXPORT_CONVENTIONS = ("crest", "lerobot_libero")
"""Conventions a LeRobotDataset can be written in (OFT trains from LIBERO HDF5 / RLDS:
``export_libero``)."""

STATE_NAMES = [
    "eef_pos_x",
    "eef_pos_y",
    "eef_pos_z",
    "eef_quat_x",
    "eef_quat_y",
    "eef_quat_z",
    "eef_quat_w",
    "gripper_qpos_0",
    "gripper_qpos_1",
]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


def default_instruction(task: str) -> str:
    """The default instruction of a task name (``lift``) or robosuite env name (``Lift``).

    The task plugin's ``Task.instruction`` (robosuite tasks carry none); else the name with
    spaces for underscores.
    """
    from crest_train.tasks import TASKS, task_for_env_name

    try:
        plugin = task_for_env_name(task)
    except ValueError:
        plugin = TASKS.find(task)
    if plugin is not None and plugin.instruction:
        return plugin.instruction
    return task.replace("_", " ")


def episodes_of(data_or_demos: Sequence[Demo] | dict[str, np.ndarray]) -> list[dict]:
    """The source split into episodes: each a dict of per-frame arrays (T, ...).

    Demo episodes hold every obs key, ``action`` and ``next.reward`` / ``next.done``; BC-dict
    episodes hold the dict's ``observation.*`` keys and ``action``.

    Raises:
        ValueError: a BC dict without ``action``, with rows of unequal length, or whose
            ``episode_index`` blocks are not contiguous.
    """
    if isinstance(data_or_demos, dict):
        return _bc_episodes(data_or_demos)
    out = []
    for d in data_or_demos:
        ep = {k: np.asarray(v) for k, v in d.obs.items()}
        ep[ACTION_KEY] = np.asarray(d.actions)
        ep["next.reward"] = np.asarray(d.rewards, dtype=np.float32).reshape(-1, 1)
        ep["next.done"] = np.asarray(d.dones).astype(bool).reshape(-1, 1)
        _check_lengths(ep, d.name)
        out.append(ep)
    return out


def _bc_episodes(data: dict[str, np.ndarray]) -> list[dict]:
    if ACTION_KEY not in data:
        raise ValueError(f"BC data has no '{ACTION_KEY}' key; has {sorted(data)}")
    n = len(data[ACTION_KEY])
    keys = [k for k in data if k.startswith("observation.") or k == ACTION_KEY]
    for k in keys:
        if len(data[k]) != n:
            raise ValueError(f"BC data: '{k}' has {len(data[k])} rows, '{ACTION_KEY}' has {n}")
    ep = np.asarray(data.get("episode_index", np.zeros(n, np.int64)))
    starts = np.r_[0, np.flatnonzero(np.diff(ep) != 0) + 1]
    if len(np.unique(ep)) != len(starts):
        raise ValueError("BC data: episode_index must form contiguous blocks of rows")
    ends = np.r_[starts[1:], n]
    return [{k: np.asarray(data[k][a:b]) for k in keys} for a, b in zip(starts, ends, strict=True)]


def _check_lengths(ep: dict, name: str) -> None:
    n = len(ep[ACTION_KEY])
    bad = {k: len(v) for k, v in ep.items() if len(v) != n}
    if bad:
        raise ValueError(f"{name}: per-frame arrays of unequal length ({n} actions): {bad}")


def as_image(key: str, value: np.ndarray) -> np.ndarray:
    """Frames (T, H, W, 3) as uint8.

    Float frames holding integers in [0, 255] (demo files store every obs key as float32) are
    cast; anything else is refused.

    Raises:
        ValueError: not (T, H, W, 3), or float values that are not such integers.
    """
    value = np.asarray(value)
    if value.ndim != 4 or value.shape[-1] != 3:
        raise ValueError(f"image '{key}' must be (T, H, W, 3), got shape {value.shape}")
    if value.dtype == np.uint8:
        return value
    ok = np.issubdtype(value.dtype, np.number) and np.all(
        (value >= 0) & (value <= 255) & (value == np.round(value))
    )
    if not ok:
        raise ValueError(f"image '{key}' must hold uint8 values, got {value.dtype}")
    return value.astype(np.uint8)


def lerobot_features(episode: dict, use_videos: bool = False) -> dict[str, dict]:
    """LeRobot ``features`` (dtype, shape, names) of an episode dict from ``episodes_of``.

    Raises:
        ValueError: an ``observation.images.*`` key that is not (T, H, W, 3) uint8 (see
            ``as_image``), or a non-image key that is not 2-D.
    """
    features = {}
    for key, value in episode.items():
        if key.startswith(IMAGE_PREFIX):
            value = as_image(key, value)
            features[key] = {
                "dtype": "video" if use_videos else "image",
                "shape": tuple(int(s) for s in value.shape[1:]),
                "names": ["height", "width", "channels"],
            }
            continue
        if value.ndim != 2:
            raise ValueError(f"feature '{key}' must be (T, D), got shape {value.shape}")
        dim = int(value.shape[1])
        names = None
        if key == STATE_KEY and dim == len(STATE_NAMES):
            names = list(STATE_NAMES)
        elif key == STATE_KEY and dim == len(LEROBOT_STATE_NAMES):
            names = list(LEROBOT_STATE_NAMES)
        elif key == ACTION_KEY and dim == len(ACTION_NAMES):
            names = list(ACTION_NAMES)
        dtype = "bool" if value.dtype == bool else "float32"
        features[key] = {"dtype": dtype, "shape": (dim,), "names": names}
    return features


def in_convention(
    episode: dict,
    convention: str = "crest",
    cameras: Sequence[str] | None = None,
    image_size: int | None = None,
    name: str = "episode",
) -> dict:
    """An episode dict (``episodes_of``) with its observations in ``convention``.

    ``"crest"``: unchanged. ``"lerobot_libero"``: the convention's image keys (turned), 8-D
    state, ``action`` / ``next.*`` kept, every other ``observation.*`` key dropped.

    Args:
        episode: per-frame arrays (T, ...): our ``observation.*`` keys, ``action``, ...
        convention: ``crest`` or ``lerobot_libero``.
        cameras: the cameras to write (our names); None: the convention's (agentview, wrist).
        image_size: the side the images must have, pixels (None: as recorded).
        name: the episode's name, for errors.

    Raises:
        ValueError: another convention; a camera the episode was not recorded with, or
            recorded at another size (names the key).
    """
    if convention not in EXPORT_CONVENTIONS:
        raise ValueError(
            f"convention: a LeRobotDataset is written in {' or '.join(EXPORT_CONVENTIONS)}, "
            f"not {convention!r} (OpenVLA-OFT trains from LIBERO HDF5: export_libero)"
        )
    if convention == "crest":
        return episode
    conv = conventions.get(convention)
    cams = conv.cameras if cameras is None else tuple(cameras)
    obs = {}
    for camera in cams:
        if camera not in conv.image_keys:
            raise ValueError(f"{convention} has no camera {camera!r}; it has {conv.cameras}")
        key = IMAGE_PREFIX + camera
        if key not in episode:
            raise ValueError(f"{name}: no '{key}' (record the demos with cameras={conv.cameras!r})")
        image = as_image(key, episode[key])
        if image_size is not None and image.shape[1:3] != (image_size, image_size):
            raise ValueError(
                f"{name}: '{key}' was recorded at {image.shape[1]}x{image.shape[2]}, not "
                f"{image_size}x{image_size} (record the demos at that camera_size)"
            )
        obs[key] = image
    if STATE_KEY not in episode:
        raise ValueError(f"{name}: no '{STATE_KEY}'")
    obs[STATE_KEY] = episode[STATE_KEY]
    mapped = conv.map(obs)
    out = {k: v for k, v in mapped.items() if k.startswith("observation.")}
    out.update({k: v for k, v in episode.items() if not k.startswith("observation.")})
    return out


def _task_strings(task_description, data_or_demos, n_episodes: int) -> list[str]:
    if task_description is None:
        tasks = {
            d.init_snapshot.task
            for d in (data_or_demos if not isinstance(data_or_demos, dict) else [])
            if d.init_snapshot is not None
        }
        if len(tasks) != 1:
            raise ValueError(
                "task_description is required (it cannot be inferred from a BC dict or from "
                "demos without a recorded task)"
            )
        task_description = default_instruction(tasks.pop())
    if isinstance(task_description, str):
        return [task_description] * n_episodes
    out = [str(t) for t in task_description]
    if len(out) != n_episodes:
        raise ValueError(f"task_description: {len(out)} strings for {n_episodes} episodes")
    return out


def export_lerobot(
    data_or_demos: Sequence[Demo] | dict[str, np.ndarray],
    root: str | Path,
    repo_id: str = DEFAULT_REPO_ID,
    fps: int = 20,
    task_description: str | Sequence[str] | None = None,
    *,
    robot_type: str = "panda",
    use_videos: bool = False,
    convention: str = "crest",
    cameras: Sequence[str] | None = None,
    image_size: int | None = None,
) -> Path:
    """Write a LeRobotDataset v3 at ``root``.

    Args:
        data_or_demos: demos (``read_demos``) or a BC dataset dict (aggregated stage data).
        root: dataset directory to create; must not exist.
        repo_id: LeRobot repo id recorded with the dataset (a label: nothing is pushed).
        fps: control frequency, Hz (robosuite tasks here run at 20 Hz).
        task_description: language instruction of every frame, or one per source episode;
            ``None`` uses ``default_instruction`` of the demos' task (required for a BC dict).
            Empty episodes are skipped.
        robot_type: stored in ``meta/info.json``.
        use_videos: store images as MP4 (lossy, needs a video decoder to read back) instead of
            PNG frames (lossless, the default).
        convention: ``"crest"`` (our keys) or ``"lerobot_libero"`` (LeRobot's LIBERO keys,
            turned images, 8-D state; see the module docstring and ``in_convention``).
        cameras: the convention's cameras to write (our names); None: all it reads.
        image_size: the side the recorded images must have (checked, never resized).

    Returns:
        ``root``.

    Raises:
        FileExistsError: ``root`` exists.
        ValueError: no episodes, or episodes with different feature sets / shapes; a
            convention's camera missing from the demos or recorded at another size.
    """
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root}: exists; refusing to overwrite it")
    names = [d.name for d in data_or_demos] if not isinstance(data_or_demos, dict) else None
    episodes = [
        in_convention(ep, convention, cameras, image_size, names[i] if names else f"episode {i}")
        for i, ep in enumerate(episodes_of(data_or_demos))
    ]
    tasks = _task_strings(task_description, data_or_demos, len(episodes))
    kept = [(ep, task) for ep, task in zip(episodes, tasks, strict=True) if len(ep[ACTION_KEY])]
    if not kept:
        raise ValueError(f"{root}: nothing to export (no non-empty episode)")
    features = lerobot_features(kept[0][0], use_videos)
    for i, (ep, _) in enumerate(kept[1:], start=1):
        if lerobot_features(ep, use_videos) != features:
            raise ValueError(f"episode {i} has other features than episode 0")

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.utils import SuppressProgressBars

    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)  # left by a killed export in a process of this id
    try:
        with SuppressProgressBars():  # datasets' per-episode "Map" bars
            ds = LeRobotDataset.create(
                repo_id=repo_id,
                fps=fps,
                features=features,
                root=tmp,
                robot_type=robot_type,
                use_videos=use_videos,
                video_backend=VIDEO_BACKEND,
            )
            for ep, task in kept:
                _add_episode(ds, ep, features, task)
            ds.finalize()
        if root.exists():  # appeared while we wrote
            raise FileExistsError(f"{root}: exists; refusing to overwrite it")
        tmp.rename(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def _add_episode(ds, ep: dict, features: dict, task: str) -> None:
    cast = {}
    for k, v in ep.items():
        dtype = features[k]["dtype"]
        if dtype in ("image", "video"):
            cast[k] = as_image(k, v)
        else:
            cast[k] = v if dtype == "bool" else v.astype(np.float32)
    for t in range(len(ep[ACTION_KEY])):
        frame = {k: v[t] for k, v in cast.items()}
        frame["task"] = task
        ds.add_frame(frame)
    ds.save_episode()


def open_lerobot(root: str | Path, repo_id: str = DEFAULT_REPO_ID, **kwargs):
    """``LeRobotDataset(repo_id, root=root, **kwargs)`` of a local dataset, never the Hub.

    LeRobot creates a missing ``root`` and downloads from the Hub when the local files are
    missing; this checks ``meta/info.json`` and the data files are there first. Videos (if
    any) decode with PyAV unless ``video_backend`` is given.

    Raises:
        FileNotFoundError: ``root`` holds no LeRobot dataset.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file() or not any(root.glob("data/*/*.parquet")):
        raise FileNotFoundError(f"{root}: no LeRobot dataset (meta/info.json, data/*/*.parquet)")
    kwargs.setdefault("video_backend", VIDEO_BACKEND)
    return LeRobotDataset(repo_id, root=root, **kwargs)
