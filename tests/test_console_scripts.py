"""The console commands of ``[project.scripts]``, run as installed, in fresh interpreters."""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import crest_train

ROOT = Path(crest_train.__file__).parent
SCRIPTS = tomllib.loads((ROOT.parent / "pyproject.toml").read_text())["project"]["scripts"]
BIN = Path(sys.executable).parent

TELLING = {
    "crest-train": "experiment: audit, compare_interventions",  # Hydra's help: the groups
    "crest-serve": "--policy",
    "crest-report": "run_dir",
    "crest-export": "--format",
    "crest-replay": "--stock",
    "crest-compare": "--clean-tol",
    "crest-train-offline": "--dataset",
    "crest-cache": "--tasks",
}
"""Command -> a word its ``--help`` prints that no other command's does."""


def _has_main_guard(path: Path) -> bool:
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            return True
    return False


def test_every_python_m_module_has_a_command():
    mains = {
        ".".join(("crest_train", *p.relative_to(ROOT).with_suffix("").parts))
        for p in ROOT.rglob("*.py")
        if _has_main_guard(p)
    }
    assert len(mains) == 8, sorted(mains)
    assert {target.split(":")[0] for target in SCRIPTS.values()} == mains
    assert all(target.endswith(":main") for target in SCRIPTS.values())
    assert set(SCRIPTS) == set(TELLING)


@pytest.mark.parametrize("name", sorted(TELLING))
def test_command_answers_help(name):
    proc = subprocess.run([str(BIN / name), "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert TELLING[name] in proc.stdout, proc.stdout[:2000]
    if name != "crest-train":
        assert proc.stdout.startswith("usage:")


def test_crest_train_and_python_m_compose_the_same_config():
    command = subprocess.run(
        [str(BIN / "crest-train"), "--cfg", "job", "policy=act"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    module = subprocess.run(
        [sys.executable, "-m", "crest_train", "--cfg", "job", "policy=act"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert command.returncode == module.returncode == 0, command.stderr[-2000:]
    assert "type: act" in command.stdout
    assert command.stdout == module.stdout
