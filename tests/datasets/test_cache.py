import os
import time

import h5py
import pytest

from crest_train.datasets import cache
from crest_train.datasets.robomimic_hdf5 import read_demos


def test_cache_hit_miss_and_corrupt(tmp_path, monkeypatch):
    path = cache.cached_demos("lift", 2, 0, cache_dir=tmp_path, progress=False)
    assert path.parent == tmp_path and path.exists()
    assert len(read_demos(path)) == 2
    mtime = path.stat().st_mtime_ns
    time.sleep(0.01)

    def boom(*args, **kwargs):
        raise AssertionError("regenerated on a cache hit")

    with monkeypatch.context() as m:
        m.setattr(cache, "_generate", boom)
        assert cache.cached_demos("lift", 2, 0, cache_dir=tmp_path, progress=False) == path
    assert path.stat().st_mtime_ns == mtime

    other = cache.cached_demos("lift", 1, 1, cache_dir=tmp_path, progress=False)
    assert other != path and other.exists()
    assert cache.cache_path("lift", 2, 1, tmp_path) != path
    assert cache.cache_path("stack", 2, 0, tmp_path) != path
    assert not list(tmp_path.glob("*.partial*"))

    path.write_bytes(b"not an hdf5 file")  # corrupt
    with pytest.warns(UserWarning, match=str(path.name)):
        again = cache.cached_demos("lift", 2, 0, cache_dir=tmp_path, progress=False)
    assert again == path and len(read_demos(path)) == 2

    with h5py.File(path, "a") as f:  # partial: a demo missing
        del f["data/demo_1"]
    with pytest.warns(UserWarning, match="1 demos, expected 2"):
        cache.cached_demos("lift", 2, 0, cache_dir=tmp_path, progress=False)
    assert cache.check_demo_file(path, 2) is None


def test_default_cache_dir_env(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.CACHE_ENV, os.fspath(tmp_path))
    assert cache.default_cache_dir() == tmp_path / "demos"
    monkeypatch.delenv(cache.CACHE_ENV)
    assert cache.default_cache_dir().parts[-2:] == ("crest_train", "demos")


def test_cache_holds_varied_demos_bitwise_equal_to_generated_ones(tmp_path):
    import numpy as np

    from crest_train.tasks import make_env

    path = cache.cached_demos("lift", 2, 0, cache_dir=tmp_path, progress=False, variation=True)
    assert "_varied_" in path.name
    assert path == cache.cache_path("lift", 2, 0, tmp_path, variation=True)
    assert path != cache.cache_path("lift", 2, 0, tmp_path)
    assert cache.code_hash("lift", variation=True) != cache.code_hash("lift")
    fresh = cache.scripted_demos(lambda: make_env("lift"), "lift", 2, 0, True, progress=False)
    plain = cache.scripted_demos(lambda: make_env("lift"), "lift", 1, 0, False, progress=False)
    cached = read_demos(path)
    assert len(cached) == 2
    for a, b in zip(cached, fresh, strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(cached[0].actions[:20], plain[0].actions[:20])
