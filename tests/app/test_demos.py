"""Where a run's demos come from: the demo cache, a fresh generation, or a user's file."""

import os
from pathlib import Path

import numpy as np
import pytest

from crest_train.config import Config, DemoConfig, TaskConfig
from crest_train.datasets.prepare import prepare_demos
from crest_train.taskrun import make_task_env


def _cfg(task="lift", **demos) -> Config:
    return Config(task=TaskConfig(task), demos=DemoConfig(n_train=1, n_audit=1, **demos))


def _prepare(cfg, run_dir: Path):
    run_dir.mkdir()
    task = cfg.task.name
    make_env = lambda: make_task_env(task, cfg.task.horizon)  # noqa: E731
    return prepare_demos(cfg.demos, task, make_env, run_dir, cfg.task.horizon, progress=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo_runs")
    cached = _prepare(_cfg(), root / "cached")
    cache_files = list((Path(os.environ["CREST_TRAIN_CACHE"]) / "demos").glob("lift_n2_seed0_*"))
    fresh = _prepare(_cfg(cache=False), root / "fresh")
    return root, cached, fresh, cache_files


def test_cached_demos_equal_freshly_generated_ones(runs):
    _, cached, fresh, cache_files = runs
    assert len(cache_files) == 1
    for a, b in zip(cached[0] + cached[1], fresh[0] + fresh[1], strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)


def test_second_run_copies_the_cache_without_regenerating(runs):
    root, _, _, (cache_file,) = runs
    before = cache_file.stat().st_mtime_ns
    _prepare(_cfg(), root / "again")
    assert cache_file.stat().st_mtime_ns == before
    assert (root / "again" / "demos.hdf5").read_bytes() == cache_file.read_bytes()


def test_a_user_demo_file_is_read_and_checked(runs, tmp_path):
    root = runs[0]
    path = str(root / "fresh" / "demos.hdf5")
    train, audit = _prepare(_cfg(path=path), tmp_path / "own")
    assert [d.name for d in train + audit] == ["demo_0", "demo_1"]
    assert not (tmp_path / "own" / "demos.hdf5").exists()  # the user's file is not copied
    with pytest.raises(ValueError, match=r"demos.hdf5: demos of task 'lift', but task.name"):
        _prepare(_cfg("stack", path=path), tmp_path / "wrong_task")
    too_many = Config(task=TaskConfig("lift"), demos=DemoConfig(n_train=2, n_audit=1, path=path))
    with pytest.raises(ValueError, match=r"has 2 demos, config asks for .* = 3"):
        _prepare(too_many, tmp_path / "too_many")


def test_varied_demos_differ_from_the_default_and_repeat_per_seed(runs, tmp_path):
    _, cached, _, _ = runs
    a = _prepare(_cfg(variation=True), tmp_path / "varied_a")
    b = _prepare(_cfg(variation=True), tmp_path / "varied_b")
    for x, y in zip(a[0] + a[1], b[0] + b[1], strict=True):
        np.testing.assert_array_equal(x.actions, y.actions)  # seeded: same seed, same demo
    assert not np.array_equal(a[0][0].actions[:20], cached[0][0].actions[:20])
