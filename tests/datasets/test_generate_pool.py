"""Scripted demos generated in env workers equal the ones generated in this process, bitwise.

``generate_demos(pool=...)`` runs each seed's episode beside an env of a process pool (seeds
spread over two workers, each env recording several seeds in another order than serial), so
a demo must be a function of its seed alone. Default and seeded varied experts (the varied
factory has to pickle), on lift (whose model is rebuilt per seed: cube size drawn at reset).
"""

import functools
import pickle

import pytest

from crest_train.audit.executor import make_env_pool
from crest_train.datasets.cache import scripted_demos
from crest_train.tasks import make_env


def _bytes(demos) -> list[bytes]:
    return [pickle.dumps(d) for d in demos]


@pytest.mark.slow
def test_pooled_demos_are_the_serial_demos():
    make = functools.partial(make_env, "lift")
    pool = make_env_pool("process", make, n_envs=2, n_workers=2)
    try:
        for varied in (False, True):
            serial = scripted_demos(make, "lift", 3, 0, varied, progress=False)
            pooled = scripted_demos(make, "lift", 3, 0, varied, progress=False, pool=pool)
            assert [d.name for d in pooled] == ["demo_0", "demo_1", "demo_2"]
            assert [d.attrs["seed"] for d in pooled] == [d.attrs["seed"] for d in serial]
            assert _bytes(pooled) == _bytes(serial), f"varied={varied}"
    finally:
        pool.close()
