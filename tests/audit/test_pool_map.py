"""``pool_map`` on worker processes: chunks go to the first free worker, results in item order.

Envs without a simulator (``SimpleNamespace`` with ``close``): the items are pure functions, so
what a worker ran must not show in the results. Uneven item times (a worker with a long item
takes fewer chunks) keep the item order; ``on_result`` sees every result once, in item order;
the first error in item order is raised; a worker that dies mid-map is restarted and the
unfinished chunks rerun.
"""

import functools
import os
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from crest_train.audit.executor import EnvPool, InProcessEnvs, WorkerDied, pool_map

_FakeEnv = functools.partial(SimpleNamespace, close=int)


def _square(env, slot, item):
    """``item = (x, seconds)``: x squared after sleeping, and the worker's pid."""
    x, seconds = item
    time.sleep(seconds)
    return x * x, os.getpid()


def _raise_at(env, slot, x):
    if x in (3, 7):
        raise (ValueError if x == 3 else KeyError)(f"item {x}")
    return x


def _die_once(env, slot, item):
    """Exit the worker the first time item ``k`` runs (a flag file says it did)."""
    x, flag = item
    if x == 5 and not Path(flag).exists():
        Path(flag).touch()
        os._exit(1)
    return x + 100


def _die_always(env, slot, x):
    if x == 1:
        os._exit(1)
    return x


@pytest.fixture(scope="module")
def pool():
    p = EnvPool(_FakeEnv, 2, 2)
    yield p
    p.close()


@pytest.mark.parametrize("chunk", [1, 3])
def test_uneven_items_come_back_in_item_order(pool, chunk):
    times = [0.3 if i == 0 else 0.01 for i in range(12)]  # worker 0 starts with a long item
    seen: list = []
    out = pool_map(pool, _square, list(enumerate(times)), chunk, on_result=seen.append)
    assert [r[0] for r in out] == [i * i for i in range(12)]
    assert seen == out
    assert len({pid for _, pid in out}) == 2  # both workers took chunks
    local = InProcessEnvs([_FakeEnv()])
    assert [r[0] for r in pool_map(local, _square, list(enumerate(times)), chunk)] == [
        r[0] for r in out
    ]


def test_the_first_error_in_item_order_is_raised(pool):
    with pytest.raises(ValueError, match="item 3"):
        pool_map(pool, _raise_at, list(range(10)), 1)
    assert pool_map(pool, _raise_at, [0, 1, 2], 1) == [0, 1, 2]  # the pipes stayed in step


def test_a_worker_dying_mid_map_is_restarted_and_its_chunk_rerun(pool, tmp_path, caplog):
    flag = tmp_path / "died"
    seen: list = []
    out = pool_map(pool, _die_once, [(x, str(flag)) for x in range(10)], 2, on_result=seen.append)
    assert flag.exists() and "restart 1 of 3" in caplog.text
    assert out == seen == [x + 100 for x in range(10)]


def test_a_worker_that_keeps_dying_stops_after_the_bound():
    p = EnvPool(_FakeEnv, 2, 2)
    try:
        with pytest.raises(WorkerDied, match="gave up after 1 restarts"):
            pool_map(p, _die_always, [0, 1, 2], 1, max_restarts=1)
    finally:
        p.close()
