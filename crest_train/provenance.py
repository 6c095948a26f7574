"""What every row carries about where it came from: the code version and the config's hash."""

from __future__ import annotations

import hashlib
import json
import subprocess
from dataclasses import asdict
from pathlib import Path

from crest_train.config import Config, RenderConfig

ROW_NEUTRAL = ("progress", "wandb", "arms", "train_seeds")
"""Top-level config fields that cannot change a row: progress bars, wandb logging, the list
of arms and the number of training seeds (they decide which chains run; each chain's rows
depend on ``algo``'s shared fields, the arm's name and its training seed, which rows carry as
their stage)."""


def code_version() -> str:
    """Package version plus the git commit when run from a checkout."""
    from crest_train import __version__

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5
        ).stdout.strip()

    try:
        sha = git("rev-parse", "--short", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if sha else False
    except (OSError, subprocess.SubprocessError):
        sha, dirty = "", False
    if not sha:
        return __version__
    return f"{__version__}+{sha}" + (".dirty" if dirty else "")


def config_hash(cfg: Config) -> str:
    """12 hex digits of the resolved config (JSON, sorted keys), less the row-neutral fields.

    Left out: :data:`ROW_NEUTRAL`, and where and how rollouts step (``audit.executor``,
    ``n_workers``, ``ray_address``, ``task.fast_step``: bitwise the stock result), so adding an
    arm to a finished comparison keeps the identity of the rows already written.
    """
    fields = {k: v for k, v in asdict(cfg).items() if k not in ROW_NEUTRAL}
    fields["task"] = {k: v for k, v in fields["task"].items() if k != "fast_step"}
    # fields added after rows were first written are left out at their defaults, so a run
    # that does not use them keeps its earlier hash
    if fields["task"].get("render") == asdict(RenderConfig()):
        del fields["task"]["render"]
    if fields["policy"].get("inputs") is None:
        fields["policy"].pop("inputs", None)
    fields["audit"] = {
        k: v
        for k, v in fields["audit"].items()
        if k not in ("executor", "n_workers", "ray_address")
    }
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def render_provenance(cfg: Config, cameras: bool) -> dict:
    """The row field ``render`` (the renderer flags) when the run renders cameras, else ``{}``.

    State-only runs add nothing, so their rows stay as they were.
    """
    return {"render": cfg.task.render.flags()} if cameras else {}


def save_config(cfg: Config, path: Path) -> None:
    """The resolved config as JSON (``config.json`` in the run dir; the report reads its bounds)."""
    record = {**asdict(cfg), "algo_class": type(cfg.algo).__name__}
    path.write_text(json.dumps(record, indent=1, sort_keys=True))
