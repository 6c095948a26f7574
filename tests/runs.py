"""``python -m crest_train`` as a user runs it, in a fresh interpreter, on tiny budgets.

The shared override lists: ``TINY`` (the smoke experiment cut to one phase, two official
starts and a few episodes: the whole loop, stages included) and ``SMALL_AUDIT`` (an audit-only
run: two phases, one noise seed). Tests add their own overrides after these; Hydra keeps the
last value given for a key.
"""

import json
import os
import subprocess
import sys

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}

TINY = [
    "+experiment=smoke",
    "demos.n_train=3",
    "demos.n_audit=1",
    "audit.phases=[0.75]",
    "audit.official_starts=2",
    "audit.n_envs=2",
    "policy.bc_steps=50",
    "algo.n_episodes=3",
    "algo.finetune_steps=20",
    "wandb.mode=disabled",
    "progress=false",
]

SMALL_AUDIT = [
    "demos.n_train=4",
    "demos.n_audit=2",
    "policy.bc_steps=100",
    "audit.phases=[0.5,0.75]",
    "audit.sigmas=[0.03]",
    "audit.n_seeds=1",
    "audit.buffer_steps=15",
    "audit.official_starts=3",
    "audit.n_envs=2",
    "wandb.mode=disabled",
    "progress=false",
]


TINY_AUDIT = [
    "+experiment=audit",
    "audit=thin",
    "demos.n_train=1",
    "demos.n_audit=1",
    "audit.phases=[0.75]",
    "audit.sigmas=[0.03]",
    "audit.auc_upper=0.03",
    "audit.n_seeds=1",
    "audit.buffer_steps=3",
    "audit.official_starts=1",
    "audit.oracles=[]",
    "audit.n_envs=2",
    "wandb.mode=disabled",
    "progress=false",
]
"""The smallest audit-only run: one phase of one audit demo, one noise seed, one official start
(LIBERO tests: each rendered step costs ~70 ms per camera)."""


def crest_command(*overrides: str, flags=()) -> list[str]:
    """The command line of a run with these overrides (and Hydra ``flags`` such as ``-m``)."""
    return [sys.executable, "-m", "crest_train", *flags, *overrides]


def run_crest(*overrides: str, rc: int = 0, timeout: int = 900, flags=(), env=None):
    """Run it; assert its exit code is ``rc`` (stderr's tail in the message)."""
    proc = subprocess.run(
        crest_command(*overrides, flags=flags),
        capture_output=True,
        text=True,
        env=env or ENV,
        timeout=timeout,
    )
    assert proc.returncode == rc, proc.stderr[-3000:]
    return proc


def read_rows(path) -> list[dict]:
    """The rows of a ``rows.jsonl``."""
    return [json.loads(line) for line in open(path).read().splitlines()]
