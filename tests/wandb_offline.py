"""Read an offline wandb run back from the files wandb-core wrote, with no wandb service.

An offline run is ``<dir>/wandb/offline-run-<time>-<id>/``: ``run-<id>.wandb`` holds every
record (run, config, history, summary, artifact manifests) as ``wandb.proto`` ``Record``
messages in the LevelDB log format (a 7-byte file header ``":W&B", 0xBEE1, 0``; 32 KiB blocks;
each chunk a 7-byte header ``crc32(type + data), length, type`` with type 1 full, 2 first,
3 middle, 4 last); a logged table's rows are ``files/<path>`` JSON. wandb 0.31 ships no Python
reader of it (``sdk/internal/datastore.py`` is gone), so this is the reader.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

BLOCK = 32768
HEADER = 7


def _chunks(data: bytes):
    ident, magic, version = struct.unpack("<4sHB", data[:HEADER])
    assert (ident, magic, version) == (b":W&B", 0xBEE1, 0), (ident, magic, version)
    pos, parts = HEADER, []
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # block trailer padding
            pos += left
            continue
        crc, n, kind = struct.unpack("<IHB", data[pos : pos + HEADER])
        if kind == 0:  # zero padding to the block's end
            pos += left
            continue
        chunk = data[pos + HEADER : pos + HEADER + n]
        assert zlib.crc32(chunk, zlib.crc32(bytes([kind]))) == crc, f"bad checksum at {pos}"
        pos += HEADER + n
        if kind == 1:
            yield chunk
        elif kind == 2:
            parts = [chunk]
        elif kind == 3:
            parts.append(chunk)
        elif kind == 4:
            yield b"".join([*parts, chunk])


def _put(d: dict, item) -> None:
    """Set a config/summary/history item (``key`` or ``nested_key`` path) into ``d``."""
    path = list(item.nested_key) or [item.key]
    for k in path[:-1]:
        d = d.setdefault(k, {})
    d[path[-1]] = json.loads(item.value_json)


@dataclass
class OfflineRun:
    """What one offline run recorded."""

    dir: Path
    name: str = ""
    group: str = ""
    job_type: str = ""
    config: dict = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    artifacts: list[dict] = field(default_factory=list)
    """Each ``{"name", "type", "files": {path in artifact: local path}, "metadata"}``."""
    exit_code: int | None = None

    def table(self, key: str) -> dict:
        """The last logged table under ``key``: ``{"columns": [...], "data": [[...]]}``."""
        ref = self.summary[key]
        assert ref["_type"] == "table-file", ref
        return json.loads((self.dir / "files" / ref["path"]).read_text())

    def rows(self, key: str) -> list[dict]:
        """The table under ``key`` as one dict per row."""
        t = self.table(key)
        return [dict(zip(t["columns"], r, strict=True)) for r in t["data"]]

    def artifact(self, type_: str) -> dict:
        """The one artifact of this type."""
        found = [a for a in self.artifacts if a["type"] == type_]
        assert len(found) == 1, [(a["name"], a["type"]) for a in self.artifacts]
        return found[0]


def read_offline_run(run_dir: Path) -> OfflineRun:
    """Parse ``run-*.wandb`` in an ``offline-run-*`` directory."""
    from wandb.proto import wandb_internal_pb2 as pb

    (log,) = Path(run_dir).glob("run-*.wandb")
    out = OfflineRun(Path(run_dir))
    for raw in _chunks(log.read_bytes()):
        rec = pb.Record()
        rec.ParseFromString(raw)
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            out.name, out.group, out.job_type = (
                rec.run.display_name,
                rec.run.run_group,
                rec.run.job_type,
            )
            for item in rec.run.config.update:
                _put(out.config, item)
        elif kind == "config":
            for item in rec.config.update:
                _put(out.config, item)
        elif kind == "history":
            row: dict = {}
            for item in rec.history.item:
                _put(row, item)
            out.history.append(row)
        elif kind == "summary":
            for item in rec.summary.update:
                _put(out.summary, item)
        elif kind == "artifact":
            a = rec.artifact
            out.artifacts.append(
                {
                    "name": a.name,
                    "type": a.type,
                    "files": {c.path: c.local_path for c in a.manifest.contents},
                    "metadata": json.loads(a.metadata or "{}"),
                }
            )
        elif kind == "exit":
            out.exit_code = rec.exit.exit_code
    return out


def offline_runs(root: Path) -> dict[str, OfflineRun]:
    """Every offline run under ``root/wandb``, by wandb run name."""
    runs = [read_offline_run(d) for d in sorted(Path(root).glob("wandb/offline-run-*"))]
    return {r.name: r for r in runs}


def check_run_logged(run_dir: Path) -> dict[str, OfflineRun]:
    """Assert the offline wandb runs under ``run_dir`` hold what the run dir's files say.

    One wandb run per chain (named ``<name>/<chain>``, one group, job_type = the arm), each
    with the resolved config (``config.json``), its history per stage, the ``r_sigma`` curve
    table and its line plot, the ``stages`` and ``per_task`` tables, and its stages' ``model``
    artifacts; the first chain also with the ``report``, ``rows`` and ``plots`` artifacts.
    Returns the runs by name.
    """
    import pytest

    from crest_train.logging_wandb import chain_of

    run_dir = Path(run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    info = json.loads((run_dir / "run_info.json").read_text())
    saved = json.loads((run_dir / "config.json").read_text())
    saved.pop("algo_class")
    stages, per = metrics["stages"], metrics["per_stage"]
    chains = list(dict.fromkeys(chain_of(s) for s in stages))
    runs = offline_runs(run_dir)
    assert sorted(runs) == sorted(f"{saved['name']}/{c}" for c in chains), sorted(runs)
    assert len({r.group for r in runs.values()}) == 1 and runs[next(iter(runs))].group
    for chain in chains:
        run = runs[f"{saved['name']}/{chain}"]
        own = [s for s in stages if chain_of(s) == chain]
        assert run.exit_code == 0
        assert run.job_type == info.get("arms", {}).get(own[0], "base")
        cfg = {k: v for k, v in run.config.items() if not k.startswith("_")}
        extra = {k: cfg.pop(k) for k in ("chain", "arm", "train_seed", "hydra_overrides")}
        assert cfg.pop("wandb")["mode"] == "offline"  # the run dir may have been made without
        assert cfg == {k: v for k, v in saved.items() if k != "wandb"}
        assert extra["chain"] == chain and extra["arm"] == run.job_type
        shown = stages if chain == chains[0] else list(dict.fromkeys(["0_base", *own]))
        shown = [s for s in shown if s in per]

        curve = run.rows("r_sigma")
        assert len(curve) == sum(len(per[s]["r_sigma"]) for s in shown) > 0
        for r in curve:
            want = {float(k): v for k, v in per[r["stage"]]["r_sigma"].items()}[r["sigma"]]
            assert (r["k"], r["n"]) == (want["k"], want["n"])
            assert [r["R"], r["ci_low"], r["ci_high"]] == pytest.approx(
                [want["rate"], *want["wilson"]]
            )
        plot = run.config["_wandb"]["visualize"]["r_sigma_plot"]["panel_config"]
        assert plot["fieldSettings"] == {"x": "sigma", "y": "R", "stroke": "stage"}

        tasks = run.rows("per_task")
        assert len(tasks) == sum(len(per[s]["per_task"]["per_task"]) for s in shown) > 0
        for r in tasks:
            want = per[r["stage"]]["per_task"]["per_task"][r["task"]]
            assert r["auc"] == pytest.approx(want["auc"])
            assert all(r[f"R_{sig}"] == pytest.approx(v) for sig, v in want["rates"].items())
        table = run.rows("stages")
        assert [r["stage"] for r in table] == shown
        assert all(r["auc"] == pytest.approx(per[r["stage"]]["auc"]) for r in table)

        history = {h["stage"]: h for h in run.history if "stage" in h}
        assert set(own) <= set(history)
        for s in own:
            assert history[s]["auc"] == pytest.approx(per[s]["auc"])
            assert history[s]["r0"] == pytest.approx(per[s]["r_sigma"]["0"]["rate"])
            if s != "0_base":
                assert history[s]["auc_gain_base"] == pytest.approx(per[s]["auc_gain_base"])
                assert history[s]["clean_held"] == int(per[s]["clean_held"])
            assert run.summary[f"metrics/{s}/auc"] == pytest.approx(per[s]["auc"])

        models = {a["name"]: a for a in run.artifacts if a["type"] == "model"}
        assert sorted(models) == sorted(f"{saved['name']}-{s}" for s in own)
        for s in own:
            files = models[f"{saved['name']}-{s}"]["files"]
            assert files[f"checkpoints/{s}/model.safetensors"] == str(
                run_dir / "checkpoints" / s / "model.safetensors"
            )
    first = runs[f"{saved['name']}/{chains[0]}"]
    pngs = {p.name for p in run_dir.glob("*.png")}
    assert len(pngs) >= 3
    want_files = {
        "report": {"report.md", "metrics.json", "run_info.json", "config.json"},
        "rows": {"rows.jsonl", "verified.json"},
        "plots": pngs,
    }
    for kind, names in want_files.items():
        art = first.artifact(kind)
        assert set(art["files"]) == names, (kind, art["files"])
        for local in art["files"].values():  # staged copies, under the run dir
            assert Path(local).is_relative_to(run_dir / "wandb"), local
    assert {f"plots/{Path(n).stem}" for n in pngs} <= set(first.summary)
    assert [r["stage"] for r in first.rows("stages")] == stages
    return runs
