"""A run's setup phases through the executor: candidates, verification, starts, oracles.

Each is a pure function of its item given an exact restore (a demo's prefix replay, one
candidate's expert suffix and zero-action control, one seeded reset, one oracle rollout), so
``executor.pool_map`` spreads the items over the pool's workers and the results are the
serial ones, in the serial order, whatever the pool (``serial`` runs them on the first env of
this process, as before). The worker functions are module-level so they pickle.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
from collections.abc import Sequence

from crest_train import faults
from crest_train.audit.executor import pool_map
from crest_train.audit.rollout import Job, run_open_loop
from crest_train.envs.base import SimEnv, SimState
from crest_train.states.candidates import Candidate, Verdict, judge
from crest_train.states.demo import Demo


def _quiet(env: SimEnv):
    """No camera renders inside (nobody reads these observations; the physics is the same)."""
    off = getattr(env, "without_images", None)
    return off() if off is not None else contextlib.nullcontext()


def _build(env: SimEnv, slot: dict, demo: Demo, phases, construction: str) -> list[Candidate]:
    from crest_train.states.injection import build_candidates_by

    with _quiet(env):
        return build_candidates_by(env, [demo], phases, construction, progress=False)


def _judge(env: SimEnv, slot: dict, item: tuple[Candidate, Demo], zero_steps: int) -> Verdict:
    cand, demo = item
    with _quiet(env):
        return judge(env, cand, demo, zero_steps)


def verified_set_on(
    pool,
    demos: Sequence[Demo],
    phases: Sequence[float],
    zero_steps: int,
    progress: bool = True,
    construction: str = "replay",
) -> tuple[list[Candidate], list[Verdict], list[Candidate]]:
    """``states.verified.verified_set`` with the demos and candidates spread over ``pool``.

    Worker ``w`` replays demo ``w`` (mod the workers) and then judges that demo's candidates
    (one model per worker and demo). Same candidates, verdicts and order as the serial path.

    Returns:
        (candidates, verdicts, verified candidates).
    """
    build = functools.partial(_build, phases=tuple(phases), construction=construction)
    per_demo = pool_map(pool, build, list(demos), 1, "prefix replay", progress)
    cands = [c for built in per_demo for c in built]
    by_name = {d.name: d for d in demos}
    verdicts = pool_map(
        pool,
        functools.partial(_judge, zero_steps=zero_steps),
        [(c, by_name[c.demo]) for c in cands],
        max(1, len(phases)),
        "validity",
        progress,
        on_result=lambda _: faults.point("verify.state"),
    )
    kept = [c for c, v in zip(cands, verdicts, strict=True) if v.verified]
    return cands, verdicts, kept


def _start(env: SimEnv, slot: dict, seed: int) -> tuple[int, SimState]:
    with _quiet(env):
        env.reset(seed=seed)
        return seed, env.snapshot()


def official_starts_on(pool, env0: SimEnv, n: int, seed0: int) -> list[tuple[int, SimState]]:
    """``states.verified.official_starts`` with the seeded resets spread over ``pool``.

    ``env0`` (an env of this process) checks the seeds against a LIBERO task's official
    initial states first.

    Returns:
        [(seed, snapshot)] for seeds ``seed0 .. seed0 + n - 1``.
    """
    from crest_train.states.verified import official_starts

    official_starts(env0, 0, seed0) if n == 0 else _check_seeds(env0, n, seed0)
    return pool_map(pool, _start, list(range(seed0, seed0 + n)), 4)


def _check_seeds(env0: SimEnv, n: int, seed0: int) -> None:
    """The seed check of ``official_starts`` (raises InputError), without the resets."""
    from crest_train.errors import InputError

    index = getattr(env0, "official_index", None)
    if index is not None and index(seed0) is not None and index(seed0 + n - 1) is None:
        raise InputError(
            f"audit.official_starts={n} from audit.official_seed={seed0}: {env0.task} has "
            f"{env0.n_init_states} official initial states"
        )


class _ClosedLoop:
    """A sized lazy action sequence: each action is ``fn(env)``, read when it is needed."""

    def __init__(self, env: SimEnv, fn, n: int):
        self.env, self.fn, self.n = env, fn, n

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        for _ in range(self.n):
            yield self.fn(self.env)


def _oracle(env: SimEnv, slot: dict, item: tuple[Job, Demo, int], kind: str) -> dict:
    """One oracle rollout: demo suffix open loop, or the tracking expert closed loop."""
    from crest_train.states.corrective import DemoTrackingExpert

    job, demo, k = item
    if kind == "oracle_suffix":
        return run_open_loop(env, job, demo.actions[k:])
    trackers = slot.setdefault("trackers", {})  # poses replayed once per demo per env
    key = (demo.name, hashlib.sha1(demo.actions.tobytes()).hexdigest())
    if key not in trackers:
        if len(trackers) >= 64:
            trackers.clear()
        trackers[key] = DemoTrackingExpert(demo)
    tracker = trackers[key]
    tracker.track(demo, k)
    return run_open_loop(env, job, _ClosedLoop(env, tracker.action, job.horizon))


def oracle_rows_on(
    pool, jobs: Sequence[Job], demos: dict, ks: dict, kind: str, progress: bool = True
) -> list[dict]:
    """The oracle's outcome dicts for ``jobs``, spread over ``pool`` (job order).

    Args:
        pool: an env pool or ``executor.InProcessEnvs``.
        jobs: oracle jobs (``auditor.oracle_jobs``).
        demos: demo name -> Demo.
        ks: state id -> (demo name, k).
        kind: ``oracle_suffix`` or ``oracle_tracking``.
        progress: show a progress bar.
    """
    items = []
    for j in jobs:
        name, k = ks[j.key["state_id"]]
        items.append((j, demos[name], k))
    per = max(1, len({(j.key.get("sigma"), j.key.get("seed_index")) for j in jobs}))
    fn = functools.partial(_oracle, kind=kind)
    return pool_map(pool, fn, items, per, kind.replace("_", " "), progress)
