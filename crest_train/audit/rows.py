"""``rows.jsonl``: one JSON line per rollout, append-only; every statistic is computed from it.

A row's identity is its key (``ROW_KEY`` fields: what the job is, the noise seed and horizon it
ran with, the policy and the hash of the config that wrote it); a rerun skips jobs whose key is
already written, so an interrupted run resumes without losing or duplicating a rollout, and a
row of another config or policy is never taken for this run's.

An error row marked ``transient`` (a policy server that did not answer) is not a done rollout:
a rerun redoes it and appends the new row; :func:`read_rows` then leaves the old one out.

A run directory belongs to one config (``identity.json``, written by
``crest_train.provenance``); :func:`identity_rows` is what a report reads: the rows of the
directory's identity, one policy per stage.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

JOB_KEY = ("stage", "kind", "split", "state_id", "family", "sigma", "seed_index", "policy_id")
"""The fields of a job's own key (``audit.rollout.Job.key``)."""
ROLLOUT_KEY = (*JOB_KEY, "noise_seed", "horizon")
"""What a rollout is, whichever config asked for it: the job, its noise seed and its horizon
(control steps). Runs of different configs that share a rollout (a sweep's common base) agree
on it; ``crest_train.compare`` merges them on this key."""
ROW_KEY = (*ROLLOUT_KEY, "config_hash")
"""A row's identity: the rollout and the config (``provenance.config_hash``) that wrote it."""

IDENTITY_FILE = "identity.json"
"""The run directory's identity record (``crest_train.provenance``): its config and code family."""


def row_key(row: dict) -> tuple:
    """The identity of a row (:data:`ROW_KEY`)."""
    return tuple(row.get(k) for k in ROW_KEY)


def rollout_key(row: dict) -> tuple:
    """What rollout a row records (:data:`ROLLOUT_KEY`), whichever config wrote it."""
    return tuple(row.get(k) for k in ROLLOUT_KEY)


def job_row_key(job, common: dict, horizon: int | None = None) -> tuple:
    """The key of the row that ``job`` (an ``audit.rollout.Job``) writes with ``common`` fields.

    Args:
        job: the job (its ``key``, ``noise_seed`` and ``horizon``).
        common: the fields added to every row (``config_hash`` among them).
        horizon: the horizon the row will record when it is not ``job.horizon`` (the open-loop
            suffix oracle records the length of the demo's remaining actions).
    """
    h = job.horizon if horizon is None else horizon
    return row_key({**job.key, "noise_seed": job.noise_seed, "horizon": h, **common})


def run_config_hash(run_dir: str | Path) -> str | None:
    """The config hash a run directory's rows are written under (None: no ``identity.json``)."""
    path = Path(run_dir) / IDENTITY_FILE
    if not path.exists():
        return None
    return json.loads(path.read_text())["config_hash"]


def identity_rows(rows: list[dict], config_hash: str | None) -> list[dict]:
    """The rows a report of one run identity reads: its config's, one policy per stage.

    Rows of another ``config_hash`` (left by a run of another config before run identities
    were recorded) are dropped; rows without one are kept, and ``config_hash`` None keeps all
    (a merged comparison). Within one (stage, task, kind) the policy of the last row written
    keeps the stage's name; rows of an earlier policy (a checkpoint replaced under the same
    stage) are renamed ``<stage>@<policy_id>``, so no statistic pools two policies.

    Args:
        rows: the rows in file order.
        config_hash: the run's identity (:func:`run_config_hash`).
    """
    if config_hash is not None:
        rows = [r for r in rows if r.get("config_hash", config_hash) == config_hash]
    last = {(r.get("stage"), r.get("task"), r.get("kind")): r.get("policy_id") for r in rows}
    out = []
    for r in rows:
        pid = r.get("policy_id")
        if pid != last[(r.get("stage"), r.get("task"), r.get("kind"))]:
            r = {**r, "stage": f"{r.get('stage')}@{pid}"}
        out.append(r)
    return out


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
    return without_redone(rows)


def without_redone(rows: list[dict]) -> list[dict]:
    """``rows`` less the transient error rows a later row of the same key redid.

    A transient row (``transient: true``: the rollout was cut short by an unreachable policy
    server, not by anything of its own) stays in the file, append-only, and counts as an
    error until a rerun writes its rollout again.
    """
    later: set[tuple] = set()
    keep = []
    for r in reversed(rows):
        k = row_key(r)
        if r.get("transient") and k in later:
            continue
        later.add(k)
        keep.append(r)
    return keep[::-1]


class RowWriter:
    """Appends rows durably (flush + fsync per batch) and knows which keys exist."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_torn_tail()
        self.keys = {row_key(r) for r in read_rows(self.path) if not r.get("transient")}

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


def save_npz_atomic(path: str | Path, arrays: dict) -> None:
    """``np.savez(path, **arrays)`` through a temporary name and a rename.

    As :func:`write_atomic`: a killed save leaves the old file or none, never a torn one.
    """
    import numpy as np

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}.npz")
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and a rename.

    A reader (or a run killed mid-write) sees the old file or the new one, never a part: the
    temporary file (``.<name>.partial-<pid>``) is fsynced before ``os.replace`` and the
    directory after it.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        with tmp.open("wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
