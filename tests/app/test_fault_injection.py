"""kill -9 at 10 seeded points of a run (issue 19 item 7): the resumed run ends as if never killed.

A chain of runs of ``runs.TINY`` (base BC, one DART stage, both audited) in one directory: each
is started with ``CREST_TRAIN_FAULT=<point>:<n>`` (``crest_train.faults``) and must die of
SIGKILL there; the next resumes where it died. The points are drawn with :data:`SEED` so that
every phase is hit at least once (demos, verification, BC, checkpoint save, audit, collection,
fine-tuning, the stage's data save, report) and are run in the order a run reaches them. A last
run without a fault finishes; its rows (0 lost, 0 duplicated) and metrics equal those of an
uninterrupted reference run, which runs beside the chain (the runs are single-threaded).

Counts are per process, so a point's count is what a run resumed from any earlier point of the
chain reaches: verification reruns every time and BC, collection and fine-tuning restart from
scratch (no checkpoint yet), so any step count is reached; ``audit.batch:1`` is the batch after
the ones already written; ``checkpoint.written:1`` is the first save of the run (the base's
before it exists, the stage's once a collection kill has passed the base's save).
"""

import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from crest_train.audit.rows import read_rows, row_key
from crest_train.faults import ENV_VAR
from crest_train.policies.checkpoint import check_checkpoint
from tests import runs

SEED = 1907
"""The seed of the draw (``numpy.random.default_rng``); its points are printed by the test."""
N_POINTS = 10
BASE_BATCHES, STAGE_BATCHES = 4, 3
"""Audit batches of ``runs.TINY``'s stages (``audit.n_envs=2``): 0_base 8 rows, 1_dart 6."""


class Fault(NamedTuple):
    """A kill point: its place in the run's order, its phase and ``CREST_TRAIN_FAULT`` parts."""

    order: int
    phase: str
    name: str
    count: int

    def spec(self) -> str:
        return f"{self.name}:{self.count}"

    def describe(self) -> str:
        stage = {3: " of 0_base", 4: " of 0_base", 8: " of 1_dart", 9: " of 1_dart"}
        return f"{self.spec()} ({self.phase}{stage.get(self.order, '')})"


CANDIDATES = [
    Fault(0, "demos", "demos.saved", 1),
    *(Fault(1, "verification", "verify.state", k) for k in range(1, 5)),  # 1 audit + 3 train
    *(Fault(2, "BC", "bc.step", k) for k in range(1, 51)),
    Fault(3, "checkpoint save", "checkpoint.written", 1),  # 0_base
    *(Fault(4, "audit", "audit.batch", 1) for _ in range(BASE_BATCHES - 1)),  # 0_base
    *(Fault(5, "collection", "collect.episode", k) for k in range(1, 4)),
    *(Fault(6, "fine-tuning", "finetune.step", k) for k in range(1, 21)),
    Fault(7, "stage save", "stage.saved", 1),
    Fault(8, "checkpoint save", "checkpoint.written", 1),  # 1_dart
    *(Fault(9, "audit", "audit.batch", 1) for _ in range(STAGE_BATCHES - 1)),  # 1_dart
    Fault(10, "report", "report.write", 1),
]


def draw(seed: int = SEED, n: int = N_POINTS) -> list[Fault]:
    """One candidate of every phase, the rest from the other candidates; in the run's order."""
    rng = np.random.default_rng(seed)
    phases = list(dict.fromkeys(c.phase for c in CANDIDATES))
    picked = []
    for phase in phases:
        of = [i for i, c in enumerate(CANDIDATES) if c.phase == phase]
        picked.append(of[rng.integers(len(of))])
    rest = [i for i in range(len(CANDIDATES)) if i not in picked]
    picked += [rest[i] for i in rng.choice(len(rest), n - len(picked), replace=False)]
    return sorted((CANDIDATES[i] for i in picked), key=lambda c: (c.order, c.count))


def test_draw_covers_every_phase_in_the_runs_order():
    faults = draw()
    assert len(faults) == N_POINTS
    assert {c.phase for c in faults} == {c.phase for c in CANDIDATES}
    assert faults == sorted(faults, key=lambda c: (c.order, c.count))
    # the counts rely on a collection kill before the stage's checkpoint and audit kills
    assert any(c.phase == "collection" for c in faults)
    assert sum(c.order == 4 for c in faults) < BASE_BATCHES
    assert sum(c.order == 9 for c in faults) < STAGE_BATCHES


def test_a_point_kills_on_its_nth_call_only():
    code = "from crest_train import faults\nfor i in range(3):\n    faults.point('a')\n    print(i)"
    for spec, rc, out in (("a:2", -9, "0\n"), ("b:1", 0, "0\n1\n2\n"), ("", 0, "0\n1\n2\n")):
        env = {**runs.ENV, ENV_VAR: spec}
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert (proc.returncode, proc.stdout) == (rc, out), (spec, proc.stderr)
    proc = subprocess.run(
        [sys.executable, "-c", code], env={**runs.ENV, ENV_VAR: "a"}, capture_output=True
    )
    assert proc.returncode == 1 and b"expected '<point name>:<n>'" in proc.stderr


def _env(cache: Path) -> dict:
    """``runs.ENV``; where bytecode is not written, written under ``cache`` (12 cold imports)."""
    env = dict(runs.ENV)
    if env.pop("PYTHONDONTWRITEBYTECODE", None):
        env["PYTHONPYCACHEPREFIX"] = str(cache)
    env.pop(ENV_VAR, None)
    return env


def _stage_rows(run_dir: Path, stage: str) -> int:
    return sum(r["stage"] == stage for r in read_rows(run_dir / "rows.jsonl"))


def _partials(ckpts: Path, name: str) -> list[Path]:
    return list(ckpts.glob(f".{name}.partial-*"))


def _check_died_in_phase(fault: Fault, run: Path, before: dict[str, int]) -> None:
    """What the kill left shows it died in its phase (and what it must leave there)."""
    ckpts = run / "checkpoints"
    base, dart = ckpts / "0_base", ckpts / "1_dart"
    if fault.order <= 3:
        assert (run / "demos.hdf5").exists() and not base.exists()
    if fault.order == 3:
        assert _partials(ckpts, "0_base"), "a kill mid-save leaves the temporary dir"
    if fault.order >= 4:
        assert base.exists()
    if fault.order == 4:
        assert before["0_base"] < _stage_rows(run, "0_base") < 2 * BASE_BATCHES
    if 5 <= fault.order <= 6:
        assert _stage_rows(run, "0_base") == 2 * BASE_BATCHES
        assert not ckpts.joinpath("1_dart.budget.json").exists() and not dart.exists()
    if fault.order == 7:
        assert ckpts.joinpath("1_dart.budget.json").exists()
        assert ckpts.joinpath("1_dart.data.npz").exists() and not dart.exists()
    if fault.order == 8:
        assert _partials(ckpts, "1_dart") and not dart.exists()
    if fault.order == 9:
        assert before["1_dart"] < _stage_rows(run, "1_dart") < 2 * STAGE_BATCHES
    if fault.order == 10:
        assert (run / "metrics.json").exists() and not (run / "report.md").exists()


def _metrics(run_dir: Path) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    m.pop("wall_time_s")  # the only clock-time field of metrics.json
    return m


def _outcomes(run_dir: Path) -> Counter:
    rows = read_rows(run_dir / "rows.jsonl")
    return Counter((row_key(r), r["success"], r["steps"], r["status"]) for r in rows)


@pytest.mark.slow
def test_killed_at_ten_points_resumes_to_the_uninterrupted_run(tmp_path):
    env = _env(tmp_path / "pycache")
    ref, run = tmp_path / "ref", tmp_path / "run"

    def command(run_dir: Path) -> list[str]:
        return runs.crest_command(*runs.TINY, f"hydra.run.dir={run_dir}")

    t0 = time.time()
    ref_log = tmp_path / "ref.stderr"
    with ref_log.open("w") as log:
        reference = subprocess.Popen(command(ref), env=env, stdout=log, stderr=log)
    try:
        faults = draw()
        print(f"seed {SEED}: " + ", ".join(c.describe() for c in faults))
        for fault in faults:
            before = {s: _stage_rows(run, s) for s in ("0_base", "1_dart")}
            t = time.time()
            proc = subprocess.run(
                command(run),
                env={**env, ENV_VAR: fault.spec()},
                capture_output=True,
                text=True,
                timeout=900,
            )
            assert proc.returncode == -9, f"{fault.spec()} not reached: {proc.stderr[-3000:]}"
            _check_died_in_phase(fault, run, before)
            print(f"  {fault.spec()}: killed after {time.time() - t:.0f} s")
        proc = subprocess.run(command(run), env=env, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert reference.wait(timeout=900) == 0, ref_log.read_text()[-3000:]
    finally:
        if reference.poll() is None:
            reference.kill()
            reference.wait()
    print(f"wall time {time.time() - t0:.0f} s")

    # 0 rows lost, 0 duplicated: the same outcomes under the same keys, no key twice in the file
    assert _outcomes(run) == _outcomes(ref)
    lines = (run / "rows.jsonl").read_text().splitlines()
    keys = [row_key(json.loads(line)) for line in lines]
    assert len(keys) == len(set(keys)) == len(read_rows(ref / "rows.jsonl"))
    assert _metrics(run) == _metrics(ref)
    budget = "checkpoints/1_dart.budget.json"
    assert json.loads((run / budget).read_text()) == json.loads((ref / budget).read_text())
    assert (run / "report.md").exists()
    # the killed saves' temporary dirs were swept by the saves that followed; the checkpoints
    # are complete (``rows.jsonl.torn`` may exist: a kill mid-append; none here cuts one)
    left = [p.name for p in run.rglob("*") if ".partial-" in p.name or ".old-" in p.name]
    assert left == []
    for name in ("0_base", "1_dart"):
        check_checkpoint(run / "checkpoints" / name)
