"""``render.json`` beside a checkpoint trained on images: how its images were rendered.

A policy is audited under the render settings it was trained with (``task.render``); the
record says which they were (``crest_train.plugins`` checks it before a run).
"""

from __future__ import annotations

import json
from pathlib import Path

RENDER_RECORD = "render.json"
"""Beside a checkpoint trained here on images: the cameras, image size and render flags."""


def render_files(cameras, image_size: int, flags: dict) -> dict[str, str]:
    """``{"render.json": text}``: how the images a checkpoint was trained on were rendered.

    For the checkpoint's save (``policy.save(ckpt, extra_files=...)``), so the record is part
    of the same atomic write. Empty for a policy that reads no images (``cameras`` empty).
    """
    if not cameras:
        return {}
    record = {"cameras": list(cameras), "image_size": int(image_size), "render": dict(flags)}
    return {RENDER_RECORD: json.dumps(record, indent=1, sort_keys=True)}


def write_render_record(ckpt: Path, cameras, image_size: int, flags: dict) -> None:
    """Write :func:`render_files` into an existing directory ``ckpt`` (nothing without cameras)."""
    for name, text in render_files(cameras, image_size, flags).items():
        (Path(ckpt) / name).write_text(text)


def read_render_record(ckpt: str | Path) -> dict | None:
    """A checkpoint's ``render.json`` (None when it has none: trained elsewhere, or on states).

    Raises:
        InputError: the file exists and is not a JSON object with a ``render`` dict.
    """
    path = Path(ckpt) / RENDER_RECORD
    if not path.is_file():
        return None
    from crest_train.errors import InputError

    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(record, dict) or not isinstance(record.get("render"), dict):
        raise InputError(f"{path}: render: expected an object of render flags")
    return record
