"""Camera images for demos recorded without cameras: each frame restored, rendered, cached.

A run's scripted demos are recorded state-only (``datasets.prepare``: the expert reads no
images, and a render costs tens of milliseconds per camera per frame on a CPU box). A policy
that reads images is trained on the same demos with images added afterwards:
``with_images(demos, make_env)`` puts an env that renders the policy's cameras in every frame's
state and renders them.

How a frame's state is made. Per demo: ``states.replay.start_demo`` (the demo's exact initial
snapshot when it has one and it holds the demo's ``model_file``, which brings the compiled model
and the placements written into the model at reset, else the demo's ``model_file`` compiled as
stock robosuite plays it back), then
per frame ``env.reset_to_flat(states[t])`` (the demo's flat ``[time, qpos, qvel]``, model kept;
``model_file`` for demos without a snapshot) and its observation's images. An image depends
only on the kinematics that ``mj_forward`` derives from ``qpos`` and the model (no controller,
warm start or velocity enters a render), so the images are those the env renders live while
the expert records the demo in it: ``tests/datasets/test_demo_images.py`` checks that bitwise
on lift (max pixel difference 0 for agentview and wrist). Images are only comparable within one
GL backend on one machine (``envs.cameras``).

Cache. ``demo_images_cached(demos, make_env, path, key)`` keeps every demo's images in one HDF5
file at ``path``: ``images/<i>/<image key>`` uint8 (T, H, W, 3) datasets (LZF-compressed), and
in the file attribute ``key`` the JSON of the caller's ``key`` (cameras, image size, render
flags, ...), the demos' names, lengths and a digest of their states, actions and model, and the
renderer (``MUJOCO_GL``, MuJoCo's version). It is reused only when that JSON matches exactly;
otherwise the images are rendered again and the file replaced. The file is written under a
hidden temporary name and renamed into place, so a killed run never leaves a half file; a file
that does not open (a copy cut short, a disk filled) is a miss, and the temporary files of
killed writers are removed by the next write (``drop_dead_partials``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from crest_train.envs.base import SimEnv
from crest_train.states.demo import Demo
from crest_train.states.replay import start_demo

IMAGE_PREFIX = "observation.images."
"""Camera image keys: ``observation.images.<camera>``."""

CACHE_VERSION = 1
"""Layout version of the cache file (part of its key)."""


def image_keys_of(env: SimEnv) -> tuple[str, ...]:
    """The image keys ``env`` renders, in camera order (``RobosuiteEnv.image_keys``).

    Raises:
        ValueError: the env renders no camera.
    """
    keys = tuple(getattr(env, "image_keys", ()) or ())
    if not keys:
        raise ValueError(
            f"demo images: make_env() built {env!r}, which renders no camera (build it with "
            "cameras=(...), e.g. make_env(task, cameras=('agentview', 'wrist')))"
        )
    return keys


def render_demo(env: SimEnv, demo: Demo, keys: Sequence[str] | None = None) -> Demo:
    """A copy of ``demo`` whose obs also hold ``env``'s camera images of every frame.

    Args:
        env: an env of the demo's task rendering cameras (``RobosuiteEnv(cameras=...)``).
        demo: the demo; ``states`` (T, 1 + nq + nv) are rendered, nothing is stepped.
        keys: the image keys to keep (default: every camera of ``env``).

    Returns:
        The demo with ``obs[<image key>]`` uint8 (T, H, W, 3) added (replacing any it had);
        states, actions and the other obs are the same arrays.

    Raises:
        ValueError: ``env`` renders no camera or not one of ``keys``, or a state does not fit
            the demo's model.
    """
    keys = tuple(keys) if keys is not None else image_keys_of(env)
    snap = demo.init_snapshot
    if snap is not None and demo.model_file and snap.model_xml != demo.model_file:
        demo_start = replace(demo, init_snapshot=None)  # the model is the demo's model_file
    else:
        demo_start = demo
    cameras = getattr(env, "cameras", ())
    env.cameras = ()  # the start only compiles the model and places it: no render
    try:
        start_demo(env, demo_start)
    finally:
        env.cameras = cameras
    model = None if demo_start.init_snapshot is not None else (demo.model_file or None)
    frames: dict[str, np.ndarray] = {}
    for t in range(demo.length):
        obs = env.reset_to_flat(np.asarray(demo.states[t], dtype=np.float64), model)
        for k in keys:
            if k not in obs:
                raise ValueError(f"demo images: {env!r} renders no {k!r} (demo {demo.name!r})")
            image = np.asarray(obs[k])
            if k not in frames:
                frames[k] = np.empty((demo.length, *image.shape), dtype=np.uint8)
            frames[k][t] = image
    return replace(demo, obs={**demo.obs, **frames})


def with_images(
    demos: Sequence[Demo], make_env: Callable[[], SimEnv], progress: bool = True
) -> list[Demo]:
    """``demos`` with the camera images of ``make_env()``'s env (see the module docstring).

    Args:
        demos: demos of one task (their ``states``, ``model_file`` and ``init_snapshot``).
        make_env: builds an env of the task rendering the cameras wanted (closed afterwards).
        progress: show a progress bar (one step per demo).

    Returns:
        New ``Demo``s, one per demo, with ``observation.images.<camera>`` uint8 (T, H, W, 3)
        added to a copy of their obs.

    Raises:
        ValueError: the env renders no camera.
    """
    env = make_env()
    try:
        keys = image_keys_of(env)
        return [
            render_demo(env, d, keys)
            for d in tqdm(demos, desc="demo images", disable=not progress or not demos)
        ]
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------
# cache


def _demo_digest(demo: Demo) -> str:
    """sha256 (16 hex) of a demo's states, actions and model XML."""
    h = hashlib.sha256()
    for arr in (demo.states, demo.actions):
        arr = np.ascontiguousarray(arr)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())
    h.update((demo.model_file or "").encode())
    if demo.init_snapshot is not None:
        h.update(np.ascontiguousarray(demo.init_snapshot.mujoco).tobytes())
    return h.hexdigest()[:16]


def _renderer() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    try:
        mujoco = version("mujoco")
    except PackageNotFoundError:
        mujoco = None
    return {"MUJOCO_GL": os.environ.get("MUJOCO_GL"), "mujoco": mujoco}


def cache_key(demos: Sequence[Demo], key: dict) -> str:
    """The JSON the cache file must carry to be reused (see the module docstring).

    Raises:
        ValueError: ``key`` is not a JSON-serialisable dict.
    """
    if not isinstance(key, dict):
        raise ValueError(f"demo images cache: key must be a dict, got {type(key).__name__}")
    full = {
        "version": CACHE_VERSION,
        "key": key,
        "renderer": _renderer(),
        "demos": [[d.name, d.length, _demo_digest(d)] for d in demos],
    }
    try:
        return json.dumps(full, sort_keys=True)
    except TypeError as err:
        raise ValueError(f"demo images cache: key is not JSON-serialisable ({err})") from None


def read_cached_images(
    path: str | Path, demos: Sequence[Demo], key: dict
) -> list[dict[str, np.ndarray]] | None:
    """Each demo's images from the cache file at ``path``, or None when it cannot be reused.

    None when the file is missing or unreadable, its key differs from ``cache_key(demos,
    key)``, or an image's frame count differs from its demo's length.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        return None
    want = cache_key(demos, key)
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("key") != want:
                return None
            out = []
            for i, demo in enumerate(demos):
                group = f[f"images/{i}"]
                images = {k: group[k][()] for k in group}
                if not images or any(
                    v.dtype != np.uint8 or v.ndim != 4 or len(v) != demo.length
                    for v in images.values()
                ):
                    return None
                out.append(images)
    except (OSError, KeyError):
        return None
    return out


def write_cached_images(path: str | Path, demos: Sequence[Demo], key: dict) -> Path:
    """Write the image keys of ``demos`` (each with the same image keys) to ``path``.

    Written to a hidden temporary file in the same directory, then renamed over ``path``.

    Raises:
        ValueError: a demo has no image or other image keys than the first.
    """
    import h5py

    path = Path(path)
    want = cache_key(demos, key)
    keys = [sorted(k for k in d.obs if k.startswith(IMAGE_PREFIX)) for d in demos]
    for d, k in zip(demos, keys, strict=True):
        if not k or k != keys[0]:
            raise ValueError(
                f"demo images cache: demo {d.name!r} has image keys {k}, expected {keys[0]}"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    drop_dead_partials(path)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            for i, d in enumerate(demos):
                group = f.create_group(f"images/{i}")
                group.attrs["name"] = d.name
                for k in keys[i]:
                    image = np.asarray(d.obs[k], dtype=np.uint8)
                    group.create_dataset(
                        k, data=image, chunks=(1, *image.shape[1:]), compression="lzf"
                    )
            f.attrs["key"] = want
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def drop_dead_partials(path: str | Path) -> list[Path]:
    """Remove the temporary files that killed writers of ``path`` left; returns them.

    A writer's temporary file is ``.<name>.partial-<pid>``; one whose process is gone is
    removed, a live writer's is kept.
    """
    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f".{path.name}.partial-*"):
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def demo_images_cached(
    demos: Sequence[Demo],
    make_env: Callable[[], SimEnv],
    path: str | Path,
    key: dict,
    progress: bool = True,
) -> list[Demo]:
    """``with_images(demos, make_env)``, read from the cache file at ``path`` when it matches.

    Args:
        demos: the demos (their names, lengths, states, actions and model enter the key).
        make_env: builds the env rendering the cameras (only called on a cache miss).
        path: the cache file (HDF5), e.g. ``<task dir>/demo_images.hdf5``.
        key: what else the images depend on, JSON-serialisable: at least the cameras, image
            size and render flags (``{"cameras": [...], "image_size": 128, "render": {...}}``).
        progress: show a progress bar while rendering.

    Returns:
        The demos with ``observation.images.<camera>`` uint8 (T, H, W, 3) added.

    Raises:
        ValueError: ``key`` is not a JSON-serialisable dict; the env renders no camera.
    """
    cached = read_cached_images(path, demos, key)
    if cached is not None:
        return [
            replace(d, obs={**d.obs, **images}) for d, images in zip(demos, cached, strict=True)
        ]
    rendered = with_images(demos, make_env, progress)
    if rendered:
        write_cached_images(path, rendered, key)
    return rendered
