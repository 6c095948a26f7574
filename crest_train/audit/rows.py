"""``rows.jsonl``: one JSON line per rollout, append-only; every statistic is computed from it.

A row's identity is its key (``ROW_KEY`` fields); a rerun skips jobs whose key is already
written, so an interrupted run resumes without losing or duplicating a rollout.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

ROW_KEY = ("stage", "kind", "split", "state_id", "family", "sigma", "seed_index", "policy_id")


def row_key(row: dict) -> tuple:
    """The identity of a row."""
    return tuple(row.get(k) for k in ROW_KEY)


def read_rows(path: str | Path) -> list[dict]:
    """All rows of a rows file ([] if it does not exist yet).

    Raises:
        ValueError: naming the file and line if a line is not valid JSON (a torn last line,
            left by a killed run, is ignored).
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}:{i + 1}: not a JSON row ({exc.msg})") from exc
    return rows


class RowWriter:
    """Appends rows durably (flush + fsync per batch) and knows which keys exist."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_torn_tail()
        self.keys = {row_key(r) for r in read_rows(self.path)}

    def _repair_torn_tail(self) -> None:
        """Cut a torn last line, keeping its bytes aside.

        A torn line is a killed run's partial write, never a complete row; its bytes go in
        ``<rows>.torn`` so nothing is silently dropped.
        """
        if not (self.path.exists() and self.path.stat().st_size):
            return
        data = self.path.read_bytes()
        if data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        with self.path.with_suffix(self.path.suffix + ".torn").open("ab") as f:
            f.write(data[cut:] + b"\n")
        with self.path.open("r+b") as f:
            f.truncate(cut)

    def has(self, key: tuple) -> bool:
        """Whether a row with this key is already written."""
        return key in self.keys

    def append(self, rows: Iterable[dict]) -> int:
        """Append new rows (skipping known keys) durably; returns how many were written.

        The batch goes out in one ``write`` and is flushed and fsynced before this returns (the
        directory too, when the file is new), so a batch is on disk once ``append`` returns; a
        kill mid-write leaves at most a torn last line, cut on the next open.
        """
        lines: list[str] = []
        keys: set[tuple] = set()
        for row in rows:
            k = row_key(row)
            if k in self.keys or k in keys:
                continue
            lines.append(json.dumps(row, sort_keys=True) + "\n")
            keys.add(k)
        new = not self.path.exists()
        with self.path.open("ab") as f:
            if lines:
                f.write("".join(lines).encode())
            f.flush()
            os.fsync(f.fileno())
        if new:
            _fsync_dir(self.path.parent)
        self.keys.update(keys)
        return len(lines)


def _fsync_dir(path: Path) -> None:
    """Make a new file's directory entry durable (fsync the directory; no-op if unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
