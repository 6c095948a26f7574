"""wandb logging of a run's results: offline by default, ``wandb.mode=disabled`` for none.

Modes (``wandb.mode``): ``offline`` (the default) writes ``<run dir>/wandb/offline-run-*``
(upload later with ``wandb sync <that dir>``), its artifact staging in ``<run dir>/wandb``
too (``<sweep dir>/wandb`` in a multirun; ``WANDB_DATA_DIR`` if set); ``online`` uploads as it
goes; ``disabled`` writes nothing and never imports wandb.

**Runs and grouping.** One crest run (one Hydra job) is one wandb run per *chain* of stages:
``base`` (stage ``0_base``) and one per arm and training seed (stages ``1_dart``, ``2_dart``:
chain ``dart``; ``1_dart_s1``: chain ``dart_s1``). A job's chains share one ``group``:
``wandb.group`` if set, else ``<name>:<dir>``, ``dir`` the last two parts of the run dir or, in
a Hydra multirun (``-m algo=dart,dagger``), of the sweep dir, so every job of one sweep lands in
one group. ``job_type`` is the chain's arm (``base``, ``dart``, ``dart_twin``, ...): the
training seeds of an arm, and one arm across multirun jobs, share a job_type, so wandb's
"group by job_type" averages them. ``+experiment=compare_interventions`` trains every arm in one
process: one group, one run and one job_type per arm. Run names are ``<name>/<chain>``
(``<name>#<job num>/<chain>`` in a multirun). Each run's config is the resolved typed config,
the Hydra overrides, and ``chain``, ``arm``, ``train_seed``.

**When.** The first chain's run (``base``; for a re-audit, ``audit_stage``'s chain) starts with
the job (:func:`start_wandb`: config, console output and system metrics from the start, and a
failed job still leaves its run). After the app has written ``metrics.json``,
:meth:`WandbLog.log_run` reads the run dir (``metrics.json``, ``run_info.json``, the
checkpoints, plots, report and rows), logs every chain and finishes all runs: one hook after
the loop, nothing inside it.

**What every chain's run holds** (sigma in the audit's units, rates are fractions):

- history, one step per stage (step = round; 0 = the base, logged in every chain as the
  reference): ``auc``, ``r0``, ``official_start``, ``states``, ``auc_gain_prev``,
  ``auc_gain_base`` with ``auc_gain_base_low`` / ``_high`` (95% bootstrap), ``clean_held``
  (1/0: R_0 within ``clean_tol`` of the base), ``r0_drop_upper`` (one-sided 95% bound of the
  paired R_0 drop), ``clean_cond_gain`` with ``_low`` / ``_high`` (clean-conditioned AUC gain),
  ``radius``, ``gap``, ``gap_closed``; the summary holds the chain's last stage.
- table ``r_sigma`` (columns :data:`CURVE_COLUMNS`: Wilson 95% ``ci_low`` / ``ci_high``,
  state-clustered bootstrap ``boot_low`` / ``boot_high``) for the base and the chain's stages,
  and ``r_sigma_plot``, its line plot (one line per stage).
- tables ``stages`` (:data:`STAGE_COLUMNS`, one row per stage) and ``per_task`` (stage, task,
  auc, ``R_<sigma>``).
- summary ``metrics/<stage>/<path>``: every numeric leaf of the stage's ``metrics.json`` entry,
  and table ``tables/<stage>/<path>`` for every list of records in it, so keys added to
  ``metrics.json`` show up with no change here.
- artifact ``<name>-<stage>`` (type ``model``) per stage: its checkpoint dirs and sidecar files
  (``checkpoints/<stage>*``, ``tasks/<task>/checkpoints/<stage>*`` in a suite), referenced in
  place (``policy="immutable"``: not copied; checkpoints are never rewritten).

The first chain's run also holds the whole job: the ``stages`` and ``per_task`` tables over
every stage, the PNGs as images ``plots/<stem>``, and artifacts ``<name>-report`` (type
``report``: report.md, metrics.json, run_info.json, config.json), ``<name>-rows`` (``rows``:
rows.jsonl, verified.json) and ``<name>-plots`` (``plots``: the PNGs), copied into staging
(a rerun rewrites them).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import asdict
from pathlib import Path

CURVE_COLUMNS = ["stage", "sigma", "R", "ci_low", "ci_high", "boot_low", "boot_high", "k", "n"]
"""The ``r_sigma`` table: one row per (stage, sigma); R, k, n over the stage's audited states."""

SCALARS = [
    "states",
    "official_start",
    "r0",
    "auc",
    "auc_gain_prev",
    "auc_gain_base",
    "auc_gain_base_low",
    "auc_gain_base_high",
    "clean_held",
    "r0_drop_upper",
    "clean_cond_gain",
    "clean_cond_gain_low",
    "clean_cond_gain_high",
    "radius",
    "gap",
    "gap_closed",
]
"""A stage's scalars, logged as history (see :func:`stage_scalars`)."""

STAGE_COLUMNS = ["stage", "chain", "arm", "parent", *SCALARS]

_USER_DATA_DIR = os.environ.get("WANDB_DATA_DIR")


def chain_of(stage: str) -> str:
    """``0_base`` -> ``base``; ``<i>_<chain>`` -> ``<chain>`` (``1_dart_s1`` -> ``dart_s1``)."""
    head, _, rest = stage.partition("_")
    return rest if head.isdigit() and rest else stage


def _num(x):
    """A finite number (bools as 1/0), else None."""
    if isinstance(x, bool):
        return int(x)
    if isinstance(x, (int, float)) and math.isfinite(x):
        return x
    return None


def stage_scalars(m: dict) -> dict:
    """The :data:`SCALARS` of one stage's ``metrics.json`` entry (missing or NaN ones left out)."""
    rs = m.get("r_sigma", {})
    ci = m.get("auc_gain_ci") or {}
    ev = m.get("clean_evidence") or {}
    drop, cond = ev.get("drop") or {}, ev.get("conditioned") or {}
    out = {
        "states": m.get("states"),
        "official_start": (m.get("official_start") or {}).get("rate"),
        "r0": rs.get("0", {}).get("rate"),
        "auc": m.get("auc"),
        "auc_gain_prev": m.get("auc_gain_prev"),
        "auc_gain_base": m.get("auc_gain_base"),
        "auc_gain_base_low": ci.get("low") if ci.get("n") else None,
        "auc_gain_base_high": ci.get("high") if ci.get("n") else None,
        "clean_held": m.get("clean_held"),
        "r0_drop_upper": drop.get("upper"),
        "clean_cond_gain": cond.get("estimate"),
        "clean_cond_gain_low": cond.get("low"),
        "clean_cond_gain_high": cond.get("high"),
        "radius": m.get("radius"),
        "gap": m.get("gap"),
        "gap_closed": m.get("gap_closed"),
    }
    return {k: _num(v) for k, v in out.items() if _num(v) is not None}


def curve_rows(stage: str, m: dict) -> list[list]:
    """The stage's R_sigma curve as :data:`CURVE_COLUMNS` rows, sigma ascending."""
    boot = (m.get("bootstrap") or {}).get("per_sigma") or {}
    rows = []
    for sig, r in sorted(m.get("r_sigma", {}).items(), key=lambda kv: float(kv[0])):
        lo, hi = r.get("wilson") or (None, None)
        b = (boot.get(sig) or {}).get("state_clustered") or {}
        vals = [r.get("rate"), lo, hi, b.get("low"), b.get("high"), r.get("k"), r.get("n")]
        rows.append([stage, float(sig), *(_num(v) for v in vals)])
    return rows


def per_task_rows(stages: list[str], per_stage: dict) -> tuple[list[str], list[list]]:
    """Columns and rows of the per-task table: stage, task, auc, ``R_<sigma>`` per sigma."""
    per = {s: (per_stage[s].get("per_task") or {}).get("per_task") or {} for s in stages}
    sigmas = {sig for p in per.values() for t in p.values() for sig in t["rates"]}
    sigmas = sorted(sigmas, key=float)
    rows = [
        [s, task, _num(t.get("auc")), *(_num(t["rates"].get(sig)) for sig in sigmas)]
        for s in stages
        for task, t in sorted(per[s].items())
    ]
    return ["stage", "task", "auc", *(f"R_{sig}" for sig in sigmas)], rows


def _leaves(d, prefix: str):
    """(path, number) for every finite numeric leaf of nested dicts and lists."""
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else ()
    for k, v in items:
        path = f"{prefix}/{k}"
        if isinstance(v, (dict, list)):
            yield from _leaves(v, path)
        elif _num(v) is not None:
            yield path, _num(v)


def _record_lists(d, prefix: str):
    """(path, records) for every non-empty list of dicts in nested dicts."""
    for k, v in d.items() if isinstance(d, dict) else ():
        path = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            yield path, v
        elif isinstance(v, dict):
            yield from _record_lists(v, path)


def _cell(x):
    if isinstance(x, (str, type(None))):
        return x
    return _num(x) if isinstance(x, (int, float)) else json.dumps(x)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


class WandbLog:
    """The wandb runs of one crest run: the first chain's run from the start, the rest at the end.

    Args:
        cfg: the validated :class:`~crest_train.config.Config`.
        run_dir: the crest run directory (metrics.json, checkpoints, ...).
        where: the directory that names the group (the run dir, or a multirun's sweep dir).
        job: the Hydra multirun job number, None for a single run.
        overrides: the Hydra overrides of this job (logged in the config).
    """

    def __init__(self, cfg, run_dir: Path, where: Path, job: int | None, overrides: list[str]):
        import wandb

        self.wandb, self.cfg, self.run_dir = wandb, cfg, Path(run_dir)
        self.group = cfg.wandb.group or f"{cfg.name}:{'/'.join(Path(where).resolve().parts[-2:])}"
        self.prefix = cfg.name if job is None else f"{cfg.name}#{job}"
        self.overrides = list(overrides)
        # artifact staging: one place per process (wandb reads its env once), the group's dir
        os.environ["WANDB_DATA_DIR"] = _USER_DATA_DIR or str(Path(where) / "wandb")
        stage = cfg.audit_stage
        arm = "base" if stage == "0_base" else stage.split("_", 1)[-1]
        self.runs = {chain_of(stage): self._init(chain_of(stage), arm, 0)}

    def _init(self, chain: str, arm: str, train_seed: int):
        config = {
            **asdict(self.cfg),
            "chain": chain,
            "arm": arm,
            "train_seed": train_seed,
            "hydra_overrides": self.overrides,
        }
        return self.wandb.init(
            project=self.cfg.wandb.project,
            mode=self.cfg.wandb.mode,
            dir=str(self.run_dir),
            config=config,
            name=f"{self.prefix}/{chain}",
            group=self.group,
            job_type=arm,
            reinit="create_new",
        )

    def log_run(self) -> None:
        """Log the finished run dir's results to every chain's run, then finish them all."""
        metrics = json.loads((self.run_dir / "metrics.json").read_text())
        info = json.loads((self.run_dir / "run_info.json").read_text())
        stages, per = metrics["stages"], metrics["per_stage"]
        arms = {s: info.get("arms", {}).get(s, "base") for s in stages}
        chains = list(dict.fromkeys(chain_of(s) for s in stages))
        first = next(iter(self.runs))
        for chain in chains:
            if chain not in self.runs:
                s = next(s for s in stages if chain_of(s) == chain)
                seed = info.get("train_seeds", {}).get(s, 0)
                self.runs[chain] = self._init(chain, arms[s], seed)
        base = [s for s in stages if s == "0_base"]
        steps = {}
        for chain, run in self.runs.items():
            own = [s for s in stages if chain_of(s) == chain]
            mine = list(dict.fromkeys(base + own))
            shown = stages if chain == first else mine
            steps[chain] = self._log_chain(run, mine, shown, metrics, info, arms)
            for s in own:
                self._log_checkpoints(run, s, per[s], arms[s])
        self._log_job(self.runs[first], metrics, steps[first])
        for run in self.runs.values():
            run.finish()

    def _log_chain(self, run, mine, stages, metrics: dict, info: dict, arms: dict) -> int:
        """History per stage of ``mine``; curve, stage and per-task tables over ``stages``.

        Returns the last history step.
        """
        wb, per = self.wandb, metrics["per_stage"]
        step = 0
        for s in mine:  # the base and the chain's rounds: steps 0, 1, 2, ...
            step = 0 if s == "0_base" else int(s.split("_", 1)[0])
            run.log({**stage_scalars(per[s]), "stage": s}, step=step)
        curve = wb.Table(
            columns=CURVE_COLUMNS,
            data=[r for s in stages for r in curve_rows(s, per[s])],
            allow_mixed_types=True,
        )
        cols, rows = per_task_rows(stages, per)
        parents = info.get("parents", {})
        srows = [[s, chain_of(s), arms[s], parents.get(s)] for s in stages]
        srows = [r + [stage_scalars(per[r[0]]).get(k) for k in SCALARS] for r in srows]
        title = f"R_sigma, {', '.join(stages)}"
        run.log(
            {
                "r_sigma": curve,
                "r_sigma_plot": wb.plot.line(curve, "sigma", "R", stroke="stage", title=title),
                "stages": wb.Table(columns=STAGE_COLUMNS, data=srows, allow_mixed_types=True),
                "per_task": wb.Table(columns=cols, data=rows, allow_mixed_types=True),
            },
            step=step,
        )
        extra = {}
        for s in stages:
            run.summary.update(dict(_leaves(per[s], f"metrics/{s}")))
            for path, recs in _record_lists(per[s], f"tables/{s}"):
                columns = list(dict.fromkeys(k for r in recs for k in r))
                data = [[_cell(r.get(c)) for c in columns] for r in recs]
                extra[path] = wb.Table(columns=columns, data=data, allow_mixed_types=True)
        if extra:
            run.log(extra, step=step)
        return step

    def _log_checkpoints(self, run, stage: str, m: dict, arm: str) -> None:
        """The stage's checkpoint dirs and sidecars as one ``model`` artifact, not copied."""
        d = self.run_dir
        found = sorted([*d.glob(f"checkpoints/{stage}*"), *d.glob(f"tasks/*/checkpoints/{stage}*")])
        found = [p for p in found if p.name == stage or p.name.startswith(f"{stage}.")]
        if not found:  # a policy from elsewhere (policy.checkpoint, policy.url): nothing saved
            return
        meta = {"stage": stage, "arm": arm, **stage_scalars(m)}
        art = self.wandb.Artifact(_safe(f"{self.cfg.name}-{stage}"), type="model", metadata=meta)
        for p in found:
            rel = str(p.relative_to(d))
            if p.is_dir():
                art.add_dir(str(p), name=rel, policy="immutable")
            else:
                art.add_file(str(p), name=rel, policy="immutable")
        run.log_artifact(art, aliases=["latest", _safe(stage)])

    def _log_job(self, run, metrics: dict, step: int) -> None:
        """The whole job's files: report, rows and plots as artifacts, the PNGs as images."""
        d, name = self.run_dir, self.cfg.name
        pngs = sorted(d.glob("*.png"))
        groups = {
            "report": ["report.md", "metrics.json", "run_info.json", "config.json"],
            "rows": ["rows.jsonl", "verified.json"],
            "plots": [p.name for p in pngs],
        }
        for kind, names in groups.items():
            files = [d / n for n in names if (d / n).exists()]
            if files:
                art = self.wandb.Artifact(_safe(f"{name}-{kind}"), type=kind)
                for f in files:
                    art.add_file(str(f), name=f.name)
                run.log_artifact(art)
        if pngs:
            run.log({f"plots/{p.stem}": self.wandb.Image(str(p)) for p in pngs}, step=step)
        top = {k: v for k, v in metrics.items() if k not in ("per_stage", "stages")}
        run.summary.update(dict(_leaves(top, "metrics")))


def start_wandb(
    cfg, run_dir: Path, where: Path | None = None, job: int | None = None, overrides=()
) -> WandbLog | None:
    """The job's wandb runs (the first started now), or None when ``wandb.mode=disabled``.

    ``where`` names the group (default: ``run_dir``); ``job`` is the multirun job number.
    """
    if cfg.wandb.mode == "disabled":
        return None
    return WandbLog(cfg, run_dir, where or run_dir, job, list(overrides))
