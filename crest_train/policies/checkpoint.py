"""Checkpoint directories: checked before anything reads them, written atomically.

A LeRobot checkpoint is ``config.json``, ``model.safetensors``, ``policy_preprocessor.json``,
``policy_postprocessor.json`` and the processors' ``*.safetensors`` state files; ours may also be
a residual directory (``residual.json``, ``residual.safetensors``, ``base/``).

**No code from data.** LeRobot's processor loader (``DataProcessorPipeline.from_pretrained``)
resolves each step of a processor JSON by its ``"registry_name"`` (``ProcessorStepRegistry``)
or else *imports* the ``"class"`` path the file names and calls it with the file's ``"config"``
(a step ``{"class": "subprocess.Popen", "config": {"args": [...]}}`` runs a command). So before
LeRobot opens a checkpoint, :func:`check_checkpoint` parses both JSON files itself and accepts
only registered steps; a ``"class"`` step (one without ``"registry_name"``, which LeRobot would
prefer) is refused with one line naming the file and the class unless the caller passes
``trust_processor_code=True``. So is a registered step that would load a Hugging Face
tokenizer with ``trust_remote_code`` (LeRobot's ``action_tokenizer_processor`` defaults to it).

**Complete or absent.** :func:`check_checkpoint` also reports a missing file, a missing config
field and a corrupt safetensors header (read cheaply: the 8-byte length, the JSON header and the
file size, no tensor data) as a one-line :class:`CheckpointError`; :func:`atomic_dir` is what
every policy ``save`` writes through (a temporary sibling renamed into place), so a killed save
leaves no half directory at the checkpoint's path.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import MISSING, fields, is_dataclass
from pathlib import Path
from typing import Any

from crest_train import faults
from crest_train.errors import InputError

CONFIG = "config.json"
WEIGHTS = "model.safetensors"
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
RESIDUAL_MARKER = "residual.json"
RESIDUAL_WEIGHTS = "residual.safetensors"
RESIDUAL_FIELDS = ("base", "obs_keys", "obs_dim", "action_dim", "hidden", "scale")
TRUST_HINT = (
    "pass trust_processor_code=True (crest-serve --trust-processor-code, "
    "policy.trust_processor_code=true) only for a checkpoint whose code you trust"
)
MAX_HEADER_BYTES = 100 * 2**20
"""safetensors' own limit on the JSON header (100 MB)."""
SAFETENSORS_ITEMSIZE = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E5M2": 1,
    "F8_E4M3": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}


class CheckpointError(InputError):
    """A checkpoint directory that is incomplete or corrupt (one line naming the file)."""


class UntrustedCodeError(CheckpointError):
    """A checkpoint whose processor files name code to import, refused without trust."""


# ---------------------------------------------------------------------------------------------
# checks


def check_checkpoint(
    path: str | Path,
    *,
    trust_processor_code: bool = False,
    registry: Mapping[str, type] | None = None,
) -> None:
    """Raise a one-line error if ``path`` is not a complete, loadable-looking checkpoint.

    Cheap (imports neither torch nor LeRobot; reads JSON files and safetensors headers only),
    so it can run when a config is composed. Checks: the directory exists; a residual dir has a
    ``residual.json`` object with its fields, a valid ``residual.safetensors`` and a complete
    ``base/``; a LeRobot dir has ``config.json`` (an object with ``type``, ``input_features``,
    ``output_features``), a valid ``model.safetensors``, both processor JSON files (objects
    with a ``steps`` list), each step's ``state_file`` present and valid, and no step that
    names code to import (see the module docstring) unless ``trust_processor_code``.

    Args:
        path: the checkpoint directory.
        trust_processor_code: allow processor steps given by a ``"class"`` import path (and
            registered steps that load remote tokenizer code).
        registry: LeRobot's ``ProcessorStepRegistry._registry`` (name -> class); when given,
            every ``registry_name`` must be in it (``LeRobotPolicy.from_pretrained`` passes it).

    Raises:
        CheckpointError: a missing file or field, unreadable JSON, a corrupt safetensors file.
        UntrustedCodeError: a processor step names code to import and trust was not given.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    if (path / RESIDUAL_MARKER).is_file():
        _check_residual(path, trust_processor_code, registry)
        return
    config = _read_json(_required(path, CONFIG))
    for name in ("type", "input_features", "output_features"):
        if name not in config:
            raise CheckpointError(f"{path / CONFIG}: no '{name}' field (not a LeRobot policy)")
    if not isinstance(config["type"], str) or not config["type"]:
        raise CheckpointError(f"{path / CONFIG}: 'type' must be a policy type name")
    for name in ("input_features", "output_features"):
        if not isinstance(config[name], dict):
            raise CheckpointError(f"{path / CONFIG}: '{name}' must be a mapping")
    check_safetensors(_required(path, WEIGHTS))
    for name in PROCESSOR_FILES:
        check_processor_file(
            _required(path, name), trust_processor_code=trust_processor_code, registry=registry
        )


def check_processor_file(
    file: str | Path,
    *,
    trust_processor_code: bool = False,
    registry: Mapping[str, type] | None = None,
) -> None:
    """Check one processor JSON (``policy_preprocessor.json``) before LeRobot reads it.

    Each step must be an object with a string ``registry_name`` (LeRobot resolves it in
    ``ProcessorStepRegistry`` and ignores any ``class``) or, only with
    ``trust_processor_code``, a string ``class`` import path; its ``state_file``, if any, must
    be a valid safetensors file beside the JSON.

    Args:
        file: the JSON file.
        trust_processor_code: allow ``class`` steps and remote tokenizer code.
        registry: name -> class of the registered steps (None: names are not looked up).

    Raises:
        CheckpointError: unreadable, not a pipeline, an unknown ``registry_name``, a bad
            ``state_file``.
        UntrustedCodeError: a ``class`` step, or a step that loads remote code, without trust.
    """
    file = Path(file)
    data = _read_json(file)
    steps = data.get("steps")
    if not isinstance(steps, list):
        raise CheckpointError(f"{file}: no 'steps' list (not a LeRobot processor pipeline)")
    for i, step in enumerate(steps):
        where = f"{file}: step {i}"
        if not isinstance(step, dict):
            raise CheckpointError(f"{where} is not an object")
        config = step.get("config", {})
        if not isinstance(config, dict):
            raise CheckpointError(f"{where}: 'config' must be an object")
        name = step.get("registry_name")
        if name is not None:
            if not isinstance(name, str):
                raise CheckpointError(f"{where}: 'registry_name' must be a string")
            if registry is not None:
                if name not in registry:
                    raise CheckpointError(
                        f"{where}: '{name}' is not a registered processor step; "
                        f"known: {', '.join(sorted(registry))}"
                    )
                if not trust_processor_code and _loads_remote_code(registry[name], config):
                    raise UntrustedCodeError(
                        f"{where}: '{name}' would load tokenizer code with trust_remote_code; "
                        f'set "trust_remote_code": false in its config or {TRUST_HINT}'
                    )
        elif "class" in step:
            target = step["class"]
            if not isinstance(target, str):
                raise CheckpointError(f"{where}: 'class' must be a string")
            if not trust_processor_code:
                raise UntrustedCodeError(
                    f"{file}: refusing processor step {i} with class '{target}': a checkpoint "
                    f"may name only registered steps (registry_name), not code to import; "
                    f"{TRUST_HINT}"
                )
        else:
            raise CheckpointError(f"{where} has neither 'registry_name' nor 'class'")
        if "state_file" in step:
            state = step["state_file"]
            if not isinstance(state, str) or Path(state).name != state or state in ("", ".."):
                raise CheckpointError(f"{where}: 'state_file' must be a file name beside it")
            check_safetensors(_required(file.parent, state, by=file.name))


def _loads_remote_code(step_class: type, config: Mapping[str, Any]) -> bool:
    """Whether a registered step, built from ``config``, runs ``trust_remote_code`` loaders."""
    if "trust_remote_code" in config:
        return config["trust_remote_code"] is not False
    if not is_dataclass(step_class):
        return False
    for f in fields(step_class):
        if f.name == "trust_remote_code":
            return f.default is not MISSING and bool(f.default)
    return False


def check_safetensors(file: str | Path) -> None:
    """Raise a one-line error if ``file``'s safetensors header is corrupt (reads only it).

    Checks the 8-byte little-endian header length against the file size, that the header is a
    JSON object of ``{dtype, shape, data_offsets}`` entries whose byte counts match their
    shapes, and that the data they describe is exactly the rest of the file.

    Raises:
        CheckpointError: truncated, corrupt or inconsistent (names the file).
    """
    file = Path(file)
    size = file.stat().st_size
    if size < 8:
        raise CheckpointError(f"{file}: corrupt safetensors file ({size} bytes, no header)")
    with open(file, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        if n < 2 or n > min(size - 8, MAX_HEADER_BYTES):
            raise CheckpointError(
                f"{file}: corrupt safetensors header (declares {n} header bytes in a file of "
                f"{size})"
            )
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise CheckpointError(f"{file}: corrupt safetensors header (not JSON)") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{file}: corrupt safetensors header (not a JSON object)")
    end = 0
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        problem = _entry_problem(entry)
        if problem:
            raise CheckpointError(f"{file}: corrupt safetensors header: tensor '{name}' {problem}")
        end = max(end, entry["data_offsets"][1])
    if 8 + n + end != size:
        raise CheckpointError(
            f"{file}: corrupt safetensors file: the header describes {end} data bytes, the file "
            f"holds {size - 8 - n} (truncated or padded)"
        )


def _entry_problem(entry: Any) -> str | None:
    if not isinstance(entry, dict):
        return "is not an object"
    dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
    if not isinstance(dtype, str):
        return "has no dtype"
    if not (isinstance(shape, list) and all(_count(s) for s in shape)):
        return f"has a bad shape {shape!r}"
    if not (isinstance(offsets, list) and len(offsets) == 2 and all(_count(o) for o in offsets)):
        return f"has bad data_offsets {offsets!r}"
    start, stop = offsets
    if stop < start:
        return f"has bad data_offsets {offsets!r}"
    itemsize = SAFETENSORS_ITEMSIZE.get(dtype)
    if itemsize is not None:
        count = 1
        for s in shape:
            count *= s
        if count * itemsize != stop - start:
            return f"of shape {shape} {dtype} spans {stop - start} bytes"
    return None


def _count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _check_residual(
    path: Path, trust_processor_code: bool, registry: Mapping[str, type] | None
) -> None:
    marker = path / RESIDUAL_MARKER
    meta = _read_json(marker)
    for name in RESIDUAL_FIELDS:
        if name not in meta:
            raise CheckpointError(f"{marker}: no '{name}' field")
    base = meta["base"]
    if not isinstance(base, str) or not base or Path(base).name != base or base == "..":
        raise CheckpointError(f"{marker}: 'base' must name a directory inside {path}")
    check_safetensors(_required(path, RESIDUAL_WEIGHTS))
    check_checkpoint(path / base, trust_processor_code=trust_processor_code, registry=registry)


def _required(folder: Path, name: str, by: str | None = None) -> Path:
    file = folder / name
    if not file.is_file():
        named = f" (named by {by})" if by else ""
        raise CheckpointError(f"{file}: missing{named}; {folder} is not a complete checkpoint")
    return file


def _read_json(file: Path) -> dict:
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(f"{file}: unreadable JSON ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{file}: not a JSON object")
    return data


# ---------------------------------------------------------------------------------------------
# atomic writes


PARTIAL = ".partial-"
"""Temporary siblings are ``.<name>.partial-<pid>-<hex>``; the old dir while replacing one,
``.<name>.old-<pid>-<hex>``."""


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Write a directory under a temporary sibling name, renamed to ``path`` on success.

    Yields the empty temporary directory. On a clean exit its files are fsynced and it is
    renamed to ``path`` (an existing ``path`` is moved aside first and removed after), so
    ``path`` is either absent, the old directory or the complete new one; on an exception the
    temporary directory is removed. Leftovers of killed writers (siblings whose process is
    gone) are removed first.

    Args:
        path: the directory to create or replace.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep_leftovers(path)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp = path.with_name(f".{path.name}{PARTIAL}{tag}")
    tmp.mkdir()
    try:
        yield tmp
        _fsync_tree(tmp)
        faults.point("checkpoint.written")
        if path.exists():
            old = path.with_name(f".{path.name}.old-{tag}")
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_files(folder: Path, files: Mapping[str, str | bytes] | None) -> None:
    """Write ``name -> text or bytes`` into ``folder`` (a save's extra files)."""
    for name, content in (files or {}).items():
        if Path(name).name != name:
            raise ValueError(f"extra file {name!r} must be a plain file name")
        target = folder / name
        if isinstance(content, bytes):
            target.write_bytes(content)
        else:
            target.write_text(content)


def _sweep_leftovers(path: Path) -> None:
    for prefix in (f".{path.name}{PARTIAL}", f".{path.name}.old-"):
        for stale in path.parent.glob(prefix + "*"):
            pid = stale.name[len(prefix) :].split("-", 1)[0]
            if pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(stale, ignore_errors=True)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync_tree(root: Path) -> None:
    for folder, _, names in os.walk(root):
        for name in names:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(folder))


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
