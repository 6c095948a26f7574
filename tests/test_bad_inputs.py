"""Bad inputs to every console script: exit code, one last stderr line, nothing written lost.

Issue 19 item 7's table: each row is (id, a function that builds the argv and its files under
the case's own directory, the expected exit code, a regex the last stderr line must match).
The rule: ``crest-train`` prints ``crest_train: <message>`` naming the file, field or option
and exits 2 (Hydra's own composition errors exit 1 with Hydra's message); the other scripts
print ``error: <message>`` and exit 2 (argparse's usage errors: ``<prog>: error: ...``).
No row may print a Python traceback; a file a row marks as kept (the user's demo file, a
checkpoint, a finished run's rows) has the same bytes afterwards, and a path it marks as
absent (rows of a refused run, a marker a crafted checkpoint would create) does not exist.

Every row runs the real console script of the venv in a fresh process. The rows run together
(a few at a time, ``results``): most fail at config time (a few seconds: the process imports
and exits). The rows that need real artefacts (a demo file, a checkpoint, a finished run dir)
wait for one tiny audit-only run (``FIRST``: one audit state, one sigma, policy ``zero``) and
one untrained crest_mlp saved by ``SAVE_CHECKPOINT``, both made once per module. The rows
that build a simulator env (a bad ``demos.path`` is read after the first env is built) or wait
for the first run are marked ``slow``; ``-m 'not slow'`` runs the others.

The child processes cache their bytecode under the system temp dir (``PYTHONPYCACHEPREFIX``;
``PYTHONDONTWRITEBYTECODE`` dropped), so repeated imports of torch, robosuite and the package
cost no recompilation; the source tree and the venv get no ``__pycache__``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests import runs

BIN = Path(sys.executable).parent
ENV = {
    **{
        k: v
        for k, v in runs.ENV.items()
        if k not in ("PYTHONDONTWRITEBYTECODE", "CREST_SERVE_TOKEN")  # a token: no refusal
    },
    "PYTHONPYCACHEPREFIX": os.path.join(tempfile.gettempdir(), "crest_train_test_pycache"),
}
WORKERS = max(2, min(4, (os.cpu_count() or 2) + 1))
"""Rows run at once (the processes are mostly single-threaded: OMP_NUM_THREADS=1)."""

QUIET = ["wandb.mode=disabled", "progress=false"]
FIRST = [
    *runs.TINY_AUDIT,
    "policy=zero",
    "audit.official_starts=0",
    "audit.n_envs=1",
]
"""The cheapest run that writes rows: lift, one audit demo, one state, sigma 0.03, no oracle,
no official start, the zero policy (no training), one env."""

SAVE_CHECKPOINT = """
import sys
import numpy as np
from crest_train.policies import POLICIES
from crest_train.policies.checkpoint import check_checkpoint

rng = np.random.default_rng(0)
n = 200
data = {
    "observation.state": rng.normal(size=(n, 9)).astype(np.float32),
    "observation.environment_state": rng.normal(size=(n, 10)).astype(np.float32),
    "action": rng.uniform(-1, 1, size=(n, 7)).astype(np.float32),
    "episode_index": np.repeat(np.arange(10), 20).astype(np.int64),
    "frame_index": np.tile(np.arange(20), 10).astype(np.int64),
}
path = POLICIES.make("crest_mlp", data=data, hidden_dims=(8,)).save(sys.argv[1])
check_checkpoint(path)  # complete: what each row damages is what it refuses
"""
"""An untrained crest_mlp saved as LeRobot saves it (config, weights, processor files), checked
as a config's ``policy.checkpoint`` is."""

PRE, POST = "policy_preprocessor.json", "policy_postprocessor.json"


# ---------------------------------------------------------------------------------- the rows
@dataclass
class First:
    """The module's first run (what the ``needs="run"`` rows start from)."""

    run_dir: Path
    """Its directory (rows.jsonl, identity.json, config.json, demos.hdf5, ...)."""
    demos: Path
    """A copy of its demos.hdf5 (our robomimic file): demo_0 trains, demo_1 is audited."""


@dataclass
class Run:
    """One row's command and what it must leave alone."""

    argv: list[str]
    names: dict[str, Path] = field(default_factory=dict)
    """``%name%`` in the row's pattern stands for this path (regex-escaped)."""
    kept: list[Path] = field(default_factory=list)
    """Files or directories whose bytes must not change."""
    absent: list[Path] = field(default_factory=list)
    """Paths that must not exist afterwards."""


def train(tmp: Path, *overrides: str, run_dir: Path | None = None) -> Run:
    """``crest-train`` with ``overrides`` in a fresh run dir (it must write no rows)."""
    run_dir = run_dir or tmp / "run"
    argv = [str(BIN / "crest-train"), *QUIET, *overrides, f"hydra.run.dir={run_dir}"]
    return Run(argv, {"run": run_dir}, absent=[run_dir / "rows.jsonl"])


def config(*overrides: str) -> Callable:
    return lambda tmp, _: train(tmp, *overrides)


def audit_with_demos(tmp: Path, path: Path) -> Run:
    """An audit-only run of the demo file ``path`` (kept: a user's file is never written)."""
    run = train(
        tmp,
        "+experiment=audit",
        "policy=zero",
        "demos.n_train=1",
        "demos.n_audit=1",
        "audit.n_envs=1",
        f"demos.path={path}",
    )
    run.names["file"] = path
    run.kept.append(path)
    return run


def demo_file(edit: Callable) -> Callable:
    """A row auditing the first run's demos.hdf5 after ``edit(h5py.File)``."""

    def build(tmp: Path, first: First) -> Run:
        path = tmp / "demos.hdf5"
        shutil.copyfile(first.demos, path)
        with h5py.File(path, "a") as f:
            edit(f)
        return audit_with_demos(tmp, path)

    return build


def _set(key: str, index: tuple, value: float) -> Callable:
    def edit(f):
        f[key][index] = value

    return edit


def _delete(*keys: str) -> Callable:
    def edit(f):
        for key in keys:
            del f[key]

    return edit


def not_hdf5(tmp: Path, _) -> Run:
    path = tmp / "demos.hdf5"
    path.write_bytes(b"this is no HDF5 file\n" * 4)
    return audit_with_demos(tmp, path)


def checkpoint(mutate: Callable | None, *extra: str) -> Callable:
    """An audit of a copy of the checkpoint after ``mutate(dir, tmp)`` (kept: no file changes)."""

    def build(tmp: Path, good: Path) -> Run:
        path = tmp / "ckpt"
        shutil.copytree(good, path)
        if mutate is not None:
            mutate(path, tmp)
        run = train(tmp, "+experiment=audit", f"policy.checkpoint={path}", *extra)
        run.names["ckpt"] = path
        if path.exists():
            run.kept.append(path)
        return run

    return build


def _only_config(path: Path, tmp) -> None:
    for f in path.iterdir():
        if f.name != "config.json":
            f.unlink()


def _empty(path: Path, tmp) -> None:
    shutil.rmtree(path)
    path.mkdir()


def _gone(path: Path, tmp) -> None:
    shutil.rmtree(path)


def _truncate_weights(path: Path, tmp) -> None:
    f = path / "model.safetensors"
    f.write_bytes(f.read_bytes()[:-10])


def _unlink(name: str) -> Callable:
    return lambda path, tmp: (path / name).unlink()


def _unlink_state(path: Path, tmp) -> None:
    next(path.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")).unlink()


def _popen_step(path: Path, tmp: Path) -> None:
    """A processor step LeRobot's loader would import and call: ``touch <tmp>/pwned``."""
    data = json.loads((path / PRE).read_text())
    step = {"class": "subprocess.Popen", "config": {"args": ["touch", str(tmp / "pwned")]}}
    data["steps"].insert(0, step)
    (path / PRE).write_text(json.dumps(data, indent=2))


def crafted(build: Callable) -> Callable:
    """``build`` (a checkpoint row) whose checkpoint holds ``_popen_step``: no ``pwned``."""

    def wrapped(tmp: Path, good: Path) -> Run:
        run = build(tmp, good)
        run.names["pre"] = run.names["ckpt"] / PRE
        run.absent.append(tmp / "pwned")
        return run

    return wrapped


def rerun_other_config(tmp: Path, first: First) -> Run:
    """The first run's command again in its own run dir, ``audit.buffer_steps`` 3 -> 4."""
    run = train(tmp, *FIRST, "audit.buffer_steps=4", run_dir=first.run_dir)
    run.absent = [first.run_dir / "identities"]
    names = ["rows.jsonl", "identity.json", "config.json", "verified.json", "run_info.json"]
    run.kept = [first.run_dir / n for n in names] + [first.run_dir / "demos.hdf5"]
    return run


def serve(*args: str) -> Callable:
    return lambda tmp, _: Run([str(BIN / "crest-serve"), "--port", "0", *args])


def serve_checkpoint(mutate: Callable) -> Callable:
    def build(tmp: Path, good: Path) -> Run:
        path = tmp / "ckpt"
        shutil.copytree(good, path)
        mutate(path, tmp)
        run = Run([str(BIN / "crest-serve"), "--port", "0", "--policy", str(path)])
        run.names.update(ckpt=path, pre=path / PRE)
        run.kept.append(path)
        return run

    return build


def report_empty(tmp: Path, _) -> Run:
    (tmp / "run").mkdir()
    run = Run([str(BIN / "crest-report"), str(tmp / "run")], {"run": tmp / "run"})
    run.absent += [tmp / "run" / "report.md", tmp / "run" / "metrics.json"]
    return run


def report_no_rows(tmp: Path, _) -> Run:
    run = report_empty(tmp, None)
    (tmp / "run" / "rows.jsonl").write_text("")
    run.kept.append(tmp / "run" / "rows.jsonl")
    run.absent.append(tmp / "run" / "metrics.json")
    return run


def compare_no_runs(tmp: Path, _) -> Run:
    (tmp / "runs").mkdir()
    run = Run([str(BIN / "crest-compare"), str(tmp / "runs")], {"runs": tmp / "runs"})
    run.absent.append(tmp / "runs" / "compare")
    return run


def replay_not_hdf5(tmp: Path, _) -> Run:
    run = not_hdf5(tmp, None)
    file = run.names["file"]
    return Run([str(BIN / "crest-replay"), str(file)], {"file": file}, kept=[file])


def export_not_hdf5(tmp: Path, _) -> Run:
    run = not_hdf5(tmp, None)
    file = run.names["file"]
    argv = [str(BIN / "crest-export"), "--format", "libero", "--out", str(tmp / "out"), str(file)]
    return Run(argv, {"file": file}, kept=[file], absent=[tmp / "out"])


def offline_no_dataset(tmp: Path, _) -> Run:
    argv = [
        str(BIN / "crest-train-offline"),
        "--dataset",
        str(tmp / "nodata"),
        "--steps",
        "1",
        "--out",
        str(tmp / "out"),
        "--no-progress",
    ]
    return Run(argv, {"data": tmp / "nodata"}, absent=[tmp / "out"])


ERR = "crest_train: config error: "
CKPT = ERR + "policy.checkpoint: "
HYDRA_LAST = r"^Set the environment variable HYDRA_FULL_ERROR=1 for a complete stack trace\.$"


def row(id_, build, rc, pattern, *, needs=None, also=None, slow=False, xfail=None):
    """One table row.

    Args:
        needs: ``"ckpt"`` (the module's checkpoint) or ``"run"`` (its first run and demo
            file, ``First``): what ``build`` is given besides its directory; None: nothing.
        also: a regex stderr must hold somewhere (Hydra's own message, above its last line).
        slow: the row builds a simulator env or waits for the first run (``slow`` mark).
        xfail: the defect the row shows (strict: it must fail until the code is fixed).
    """
    marks = [pytest.mark.xfail(strict=True, reason=xfail)] if xfail else []
    if slow or needs == "run":
        marks.append(pytest.mark.slow)
    return pytest.param(id_, build, rc, pattern, needs, also, id=id_, marks=marks)


CASES = [
    # --- config values (crest-train; Hydra composes, our checks name the field)
    row(
        "unknown_task",
        config("task.name=juggle"),
        2,
        ERR + r"task: unknown task 'juggle'; known: .*\blift\b",
    ),
    row(
        "unknown_task_group",
        config("task=juggle"),
        1,
        HYDRA_LAST,
        also=r"Could not find 'task/juggle'",
    ),
    row(
        "unknown_policy",
        config("policy.type=nope"),
        2,
        ERR + r"policy: unknown policy 'nope'; known: .*crest_mlp",
    ),
    row(
        "unknown_algo",
        config("algo.name=nope"),
        2,
        ERR + r"algo: unknown algo 'nope'; known: .*dart",
    ),
    row(
        "unknown_arm",
        config("arms=[{algo:dart},{algo:nope}]"),
        2,
        ERR + r"arms: unknown arms 'nope'; known: .*dagger",
    ),
    row(
        "arm_override_field",
        config("arms=[{algo:dart,overrides:{beta:0.5}}]"),
        2,
        ERR + r"arms\.dart\.overrides: dart has no field 'beta'$",
    ),
    row(
        "field_of_other_algo",
        config("algo.beta=0.5"),
        1,
        HYDRA_LAST,
        also=r"Could not override 'algo\.beta'",
    ),
    row(
        "unknown_field",
        config("+audit.nosuchfield=1"),
        2,
        ERR + r"audit\.nosuchfield: unknown field; known: .*auc_upper",
    ),
    row("negative_stages", config("stages=-1"), 2, ERR + r"stages: must be >= 0, got -1$"),
    row("zero_train_seeds", config("train_seeds=0"), 2, ERR + r"train_seeds: must be >= 1, got 0$"),
    row(
        "bogus_resume",
        config("resume=bogus"),
        2,
        ERR + r"resume: must be check, new or force, got 'bogus'$",
    ),
    row("zero_tries", config("policy.tries=0"), 2, ERR + r"policy\.tries: must be >= 1, got 0$"),
    row(
        "negative_sigma",
        config("audit.sigmas=[-0.03,0.03]"),
        2,
        ERR + r"audit\.sigmas: must be > 0 \(0 is always added\), got \[-0\.03, 0\.03\]$",
    ),
    row(
        "empty_sigmas",
        config("audit.sigmas=[]"),
        2,
        ERR + r"audit\.sigmas: must contain audit\.auc_upper=0\.03 for the AUC, got \[\]$",
    ),
    row(
        "phase_past_one",
        config("audit.phases=[1.5]"),
        2,
        ERR + r"audit\.phases: need 0 <= tau < 1, got \[1\.5\]$",
    ),
    row(
        "bad_inputs_key",
        config("policy.inputs=[observation.nope]"),
        2,
        ERR + r"policy\.inputs: unknown observation key\(s\) \['observation\.nope'\]; known: ",
    ),
    row(
        "remote_without_url",
        config("+experiment=audit", "policy=remote", "policy.url=null"),
        2,
        ERR + r"policy\.url: policy 'remote' needs policy\.url$",
    ),
    # --- demo files (demos.path=)
    row(
        "demos_missing_file",
        config("demos.path=/nonexistent/demos.hdf5"),
        2,
        ERR + r"demos\.path: no file at '/nonexistent/demos\.hdf5'$",
    ),
    row(
        "demos_not_hdf5",
        not_hdf5,
        2,
        r"^crest_train: %file%: .*(file signature not found|Unable)",
        slow=True,
    ),
    row(
        "demos_audit_action_nan",
        demo_file(_set("data/demo_1/actions", (3, 2), np.nan)),
        2,
        r"^crest_train: %file%: data/demo_1/actions\[3, 2\] is nan$",
        needs="run",
    ),
    row(
        "demos_train_state_nan",
        demo_file(_set("data/demo_0/obs/observation.state", (4, 1), np.nan)),
        2,
        r"^crest_train: %file%: data/demo_0/obs/observation\.state\[4, 1\] is nan$",
        needs="run",
    ),
    row(
        "demos_no_obs_group",
        demo_file(_delete("data/demo_0/obs")),
        2,
        r"^crest_train: %file%: data/demo_0 has no 'obs' group",
        needs="run",
    ),
    row(
        "demos_empty_data_group",
        demo_file(_delete("data/demo_0", "data/demo_1")),
        2,
        r"^crest_train: %file%: has 0 demos, config asks for demos\.n_train \+ demos\.n_audit = 2$",
        needs="run",
    ),
    # --- checkpoints (policy.checkpoint=; checked at config time, before torch or LeRobot)
    row(
        "ckpt_missing_dir",
        checkpoint(_gone),
        2,
        CKPT + r"no checkpoint directory at '%ckpt%'$",
        needs="ckpt",
    ),
    row(
        "ckpt_empty_dir",
        checkpoint(_empty),
        2,
        CKPT + r"%ckpt%/config\.json: missing; %ckpt% is not a complete checkpoint$",
        needs="ckpt",
    ),
    row(
        "ckpt_only_config",
        checkpoint(_only_config),
        2,
        CKPT + r"%ckpt%/model\.safetensors: missing; %ckpt% is not a complete checkpoint$",
        needs="ckpt",
    ),
    row(
        "ckpt_corrupt_weights",
        checkpoint(_truncate_weights),
        2,
        CKPT + r"%ckpt%/model\.safetensors: corrupt safetensors file",
        needs="ckpt",
    ),
    row(
        "ckpt_popen_step",
        crafted(checkpoint(_popen_step)),
        2,
        CKPT + r"%pre%: refusing processor step 0 with class 'subprocess\.Popen'.*"
        r"trust_processor_code=True",
        needs="ckpt",
    ),
    row(
        "ckpt_no_postprocessor",
        checkpoint(_unlink(POST)),
        2,
        CKPT + rf"%ckpt%/{POST}: missing; %ckpt% is not a complete checkpoint$",
        needs="ckpt",
    ),
    row(
        "ckpt_no_processor_state",
        checkpoint(_unlink_state),
        2,
        CKPT + rf"%ckpt%/policy_preprocessor_step_\d+_normalizer_processor\.safetensors: "
        rf"missing \(named by {PRE}\)",
        needs="ckpt",
    ),
    # --- a rerun of another config in a finished run's directory
    row(
        "rerun_other_config",
        rerun_other_config,
        2,
        r"^crest_train: %run% holds a run of another config: audit\.buffer_steps 3 -> 4; "
        r"pass resume=new .* or resume=force",
        needs="run",
    ),
    # --- crest-serve
    row(
        "serve_open_host_no_token",
        serve("--policy", "zero", "--host", "0.0.0.0"),
        2,
        r"^error: refusing to serve on 0\.0\.0\.0 without a token: pass --token",
    ),
    row(
        "serve_unknown_policy",
        serve("--policy", "/nonexistent/ckpt"),
        2,
        r"^error: --policy '/nonexistent/ckpt' is neither a checkpoint directory nor a "
        r"registry name \(known: .*zero",
    ),
    row(
        "serve_empty_checkpoint",
        serve_checkpoint(_empty),
        2,
        r"^error: %ckpt%/config\.json: missing; %ckpt% is not a complete checkpoint$",
        needs="ckpt",
    ),
    row(
        "serve_popen_step",
        crafted(serve_checkpoint(_popen_step)),
        2,
        r"^error: %pre%: refusing processor step 0 with class 'subprocess\.Popen'",
        needs="ckpt",
    ),
    # --- crest-report, crest-compare and the other scripts
    row("report_empty_dir", report_empty, 2, r"^error: %run%/rows\.jsonl: no rows to report on$"),
    row(
        "report_no_rows",
        report_no_rows,
        2,
        r"^error: %run%/rows\.jsonl: no rows to report on$",
    ),
    row(
        "compare_no_runs",
        compare_no_runs,
        2,
        r"^error: no run directories \(rows\.jsonl \+ run_info\.json\) in .*%runs%",
    ),
    row(
        "compare_no_args",
        lambda tmp, _: Run([str(BIN / "crest-compare")]),
        2,
        r": error: the following arguments are required: paths$",
    ),
    row("replay_not_hdf5", replay_not_hdf5, 2, r"^error: %file%: .*file signature not found"),
    row(
        "export_not_hdf5",
        export_not_hdf5,
        2,
        r"^error: %file%: .*file signature not found",
    ),
    row(
        "offline_no_dataset",
        offline_no_dataset,
        2,
        r"^error: --dataset %data%: no LeRobot dataset \(no meta/info\.json\)$",
    ),
]


# ------------------------------------------------------------------------------ the runner
def _digest(path: Path) -> str:
    """The bytes of a file, or of every file under a directory (names included)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(path)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


@dataclass
class Outcome:
    run: Run
    before: dict[Path, str]
    proc: subprocess.CompletedProcess | None = None
    error: str = ""


def _execute(run: Run) -> Outcome:
    out = Outcome(run, {p: _digest(p) for p in run.kept})
    try:
        out.proc = subprocess.run(
            run.argv,
            capture_output=True,
            text=True,
            env=ENV,
            timeout=600,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired as exc:
        out.error = f"timed out after {exc.timeout} s"
    return out


def _save_checkpoint(path: Path) -> Path:
    """The module's good checkpoint (``SAVE_CHECKPOINT``)."""
    save = subprocess.run(
        [sys.executable, "-c", SAVE_CHECKPOINT, str(path)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
        stdin=subprocess.DEVNULL,
    )
    assert save.returncode == 0, save.stderr[-3000:]
    return path


def _first_run(root: Path) -> First:
    """The module's first run (``FIRST``): its rows written, its demo file copied aside."""
    run_dir = root / "first"
    cmd = [str(BIN / "crest-train"), *FIRST, f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env=ENV, timeout=900, stdin=subprocess.DEVNULL
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert runs.read_rows(run_dir / "rows.jsonl")
    demos = root / "demos.hdf5"
    shutil.copyfile(run_dir / "demos.hdf5", demos)
    with h5py.File(demos, "r") as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1"]
    return First(run_dir, demos)


MAKERS = {"ckpt": lambda root: _save_checkpoint(root / "ckpt"), "run": _first_run}
"""What a row's ``needs`` names, made once in the module's directory."""


@pytest.fixture(scope="module")
def results(request, tmp_path_factory) -> dict[str, Outcome]:
    """Every selected row's outcome, the rows run ``WORKERS`` at a time.

    The artefacts the selected rows need are made first (side by side); a row that needs one
    starts when it is made, the others at once.
    """
    selected = _selected(request)
    root = tmp_path_factory.mktemp("bad_inputs")
    with ThreadPoolExecutor(WORKERS) as pool:
        needed = {p["needs"] for p in selected.values()} - {None}
        made = {need: pool.submit(MAKERS[need], root) for need in sorted(needed)}
        futures = {}
        for need in [None, *sorted(needed)]:
            art = None if need is None else made[need].result()
            for id_, p in selected.items():
                if p["needs"] == need:
                    futures[id_] = pool.submit(_execute, p["build"](_dir(root, id_), art))
        out = {id_: fut.result() for id_, fut in futures.items()}
    time.sleep(0.5)  # a command a crafted checkpoint started would have touched its marker
    return out


def _selected(request) -> dict[str, dict]:
    """The rows of this module pytest selected (``-k``, ``-m``): id -> the row's parameters."""
    out = {}
    for item in request.session.items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        if item.module is request.module and "id_" in params:
            out[params["id_"]] = params
    return out


def _dir(root: Path, id_: str) -> Path:
    path = root / id_
    path.mkdir()
    return path


@pytest.mark.parametrize("id_, build, rc, pattern, needs, also", CASES)
def test_bad_input_exits_with_one_line(results, id_, build, rc, pattern, needs, also):
    outcome = results[id_]
    run, proc = outcome.run, outcome.proc
    assert proc is not None, f"{' '.join(run.argv)}: {outcome.error}"
    stderr = proc.stderr
    command = " ".join(run.argv)
    assert proc.returncode == rc, f"{command}\n{stderr[-3000:]}"
    assert "Traceback" not in stderr, f"{command}\n{stderr[-3000:]}"
    lines = stderr.strip().splitlines()
    assert lines, command
    last = lines[-1]
    for name, path in run.names.items():
        pattern = pattern.replace(f"%{name}%", re.escape(str(path)))
    assert re.search(pattern, last), f"{command}\nlast line: {last}\npattern: {pattern}"
    if rc == 2 and last.startswith("crest_train: "):  # one line of ours, the last
        ours = [line for line in lines if line.startswith("crest_train: ")]
        assert ours == [last], f"{command}\n{stderr[-3000:]}"
    if also is not None:
        assert re.search(also, stderr), f"{command}\n{stderr[-3000:]}"
    for path, digest in outcome.before.items():
        assert path.exists() and _digest(path) == digest, f"{path} changed: {command}"
    for path in run.absent:
        assert not path.exists(), f"{path} exists after: {command}"


def test_the_table_is_long_enough():
    assert len(CASES) >= 25
    assert len({c.values[0] for c in CASES}) == len(CASES)
