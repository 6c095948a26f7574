"""``audit.executor=ray`` on a real two-node Ray cluster: the serial run's rows, an actor killed.

Two ``ray start`` processes (a head and a second node on this machine, 2 CPUs each, in a
private temp dir) form the cluster. The tiny loop (``runs.TINY``: base BC, audit, one DART
stage, re-audit) runs through the CLI twice, at the same time: serial, and with its audit envs
in two Ray actors on that cluster (``audit.ray_address=<head>``). Once the Ray run has written
its first policy rows, the test SIGKILLs the actor on the second node. The Ray run must then
restart its actors once and end with the serial run's rows (every field, each key once) and
stage data, and the GCS actor table must show actors on both nodes, before the kill and after
the restart (``SPREAD``).
"""

import contextlib
import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from crest_train.audit.rows import row_key
from tests import runs

ray = pytest.importorskip("ray")

pytestmark = pytest.mark.slow

RAY_START = [
    os.path.join(os.path.dirname(sys.executable), "ray"),
    "start",
    "--num-cpus=2",  # two 1-CPU actors could share a node: SPREAD must put them on both
    f"--object-store-memory={80 * 2**20}",
    "--disable-usage-stats",
]
TIMEOUT_S = 900


def _ray_start(args: list[str], temp_dir: str, groups: list[int]) -> tuple[int, str]:
    """``ray start`` in a session of its own (the daemons it leaves share its process group)."""
    proc = subprocess.Popen(
        [*RAY_START, f"--temp-dir={temp_dir}", *args],
        cwd=temp_dir,
        env={**runs.ENV, "RAY_ADDRESS": ""},
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    groups.append(proc.pid)
    out, _ = proc.communicate(timeout=300)
    return proc.returncode, out


def _alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


def _stop(groups: list[int]) -> None:
    """End every process of ``groups``: SIGTERM, then SIGKILL what is left after 10 s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for g in filter(_alive, groups):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(g, sig)
        deadline = time.time() + 10
        while time.time() < deadline and any(map(_alive, groups)):
            time.sleep(0.5)
    groups.clear()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """A head node and a second node (two ``ray start``); stopped even when the test fails.

    Both keep their sessions in a private temp dir, so no other ``ray.init()`` on this machine
    finds them (``ray start`` writes the address ``ray.init()`` connects to there). A start
    that times out (a loaded machine: Ray gives each node 30 s) is cleaned up and retried.
    """
    temp_dir = tempfile.mkdtemp(prefix="crest_ray_")  # short: unix socket paths live in it
    groups: list[int] = []
    try:
        for _ in range(3):
            port = _free_port()
            address = f"{ray.util.get_node_ip_address()}:{port}"
            rc, out = _ray_start(
                ["--head", f"--port={port}", "--include-dashboard=false"], temp_dir, groups
            )
            if rc == 0:
                rc, out = _ray_start([f"--address={address}"], temp_dir, groups)
            if rc == 0:
                break
            _stop(groups)
        else:
            pytest.fail(f"no Ray cluster in 3 tries; the last `ray start` said:\n{out[-3000:]}")
        with pytest.MonkeyPatch.context() as mp:  # this driver ships nothing either
            mp.setattr(ray._private.ray_constants, "RAY_ENABLE_UV_RUN_RUNTIME_ENV", False)
            ray.init(address=address)
        deadline = time.time() + 60
        while len(nodes := [n for n in ray.nodes() if n["Alive"]]) < 2 and time.time() < deadline:
            time.sleep(0.5)
        assert len(nodes) == 2, nodes
        head = [n["NodeID"] for n in nodes if "node:__internal_head__" in n["Resources"]]
        second = [n["NodeID"] for n in nodes if n["NodeID"] not in head]
        yield address, head[0], second[0]
    finally:
        ray.shutdown()
        _stop(groups)
        shutil.rmtree(temp_dir, ignore_errors=True)


def _env_actors() -> list[dict]:
    """Every ``WorkerEnvs`` actor of the cluster, dead ones too (GCS actor table; no dashboard)."""
    from ray._private import state

    return [a for a in state.actors().values() if a["ActorClassName"] == "WorkerEnvs"]


def _policy_rows(path) -> list[dict]:
    """The complete, non-oracle rows of a rows file being written."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().split("\n")[:-1]:  # the last piece may be half a line
        rows.append(json.loads(line))
    return [r for r in rows if not r["kind"].startswith("oracle_")]


def _launch(run_dir, *overrides) -> subprocess.Popen:
    """Start a tiny-loop run into ``run_dir`` (its stderr in ``<run_dir>.stderr``)."""
    cmd = runs.crest_command(
        *runs.TINY, "audit.official_starts=1", *overrides, f"hydra.run.dir={run_dir}"
    )
    with open(run_dir.parent / f"{run_dir.name}.stderr", "w") as err:  # the child keeps its copy
        return subprocess.Popen(
            cmd, env=runs.ENV, cwd=run_dir.parent, stdout=subprocess.DEVNULL, stderr=err
        )


def _kill_second_node_actor(proc, rows_path, second: str) -> tuple[int, list[dict]]:
    """Once ``rows_path`` holds policy rows, SIGKILL the live actor on node ``second``."""
    deadline = time.time() + TIMEOUT_S
    while time.time() < deadline and proc.poll() is None:
        if _policy_rows(rows_path):
            alive = [a for a in _env_actors() if a["State"] == "ALIVE"]
            target = [a for a in alive if a["Address"]["NodeID"] == second]
            assert len(alive) == 2 and len(target) == 1, alive
            os.kill(target[0]["Pid"], signal.SIGKILL)
            return target[0]["Pid"], alive
        time.sleep(0.1)
    raise AssertionError(f"the Ray run ended (rc {proc.poll()}) before its first policy rows")


def _by_key(rows: list[dict]) -> dict:
    return {json.dumps(row_key(r), sort_keys=True): r for r in rows}


def test_two_node_cluster_gives_serial_rows_with_an_actor_killed(cluster, tmp_path):
    address, head, second = cluster
    started = time.time()
    serial_dir, ray_dir = tmp_path / "serial", tmp_path / "ray"
    serial = _launch(serial_dir, "audit.executor=serial")
    on_ray = _launch(
        ray_dir, "audit.executor=ray", f"audit.ray_address={address}", "audit.n_workers=2"
    )
    try:
        killed_pid, alive_at_kill = _kill_second_node_actor(on_ray, ray_dir / "rows.jsonl", second)
        assert on_ray.wait(timeout=TIMEOUT_S) == 0, (tmp_path / "ray.stderr").read_text()[-3000:]
        assert serial.wait(timeout=TIMEOUT_S) == 0, (tmp_path / "serial.stderr").read_text()[-3000:]
    finally:
        for proc in (serial, on_ray):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    print(f"two runs on the cluster: {time.time() - started:.0f} s")

    # the actors sat on both nodes, before the kill and after the restart
    actors = _env_actors()
    assert {a["Address"]["NodeID"] for a in alive_at_kill} == {head, second}
    rebuilt = [a for a in actors if a["ActorID"] not in {b["ActorID"] for b in alive_at_kill}]
    assert len(rebuilt) == 2 and {a["Address"]["NodeID"] for a in rebuilt} == {head, second}
    assert killed_pid not in {a["Pid"] for a in rebuilt}

    # the death was seen and retried once, in one line naming the executor (the run's log)
    log = (ray_dir / "__main__.log").read_text()
    lines = [s for s in log.splitlines() if "restart 1 of 3" in s]
    assert len(lines) == 1 and "ray executor: env actor " in lines[0], lines
    assert "restart 2 of 3" not in log
    # the actors ran their nodes' own venv: nothing shipped (Ray's `uv run` hook is off)
    assert "Pushing file package" not in (tmp_path / "ray.stderr").read_text()

    # no row lost or duplicated, every field as serial; the DART stage's data too
    ray_rows, serial_rows = (
        runs.read_rows(ray_dir / "rows.jsonl"),
        runs.read_rows(serial_dir / "rows.jsonl"),
    )
    assert len(_by_key(ray_rows)) == len(ray_rows)
    assert _by_key(ray_rows) == _by_key(serial_rows)
    assert {r["stage"] for r in ray_rows} >= {"0_base", "1_dart"}
    assert len({r["steps"] for r in ray_rows}) > 1  # real rollouts
    a, b = (np.load(d / "checkpoints" / "1_dart.data.npz") for d in (ray_dir, serial_dir))
    assert sorted(a.files) == sorted(b.files) and a.files
    for k in a.files:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k


def _phases(demos, policy, data):
    """name -> fn(pool) -> a comparable result: every phase a run steps envs in (#20 item 1)."""
    from crest_train.algos import ALGOS
    from crest_train.algos.base import StageContext
    from crest_train.algos.dagger import DaggerConfig
    from crest_train.algos.dart import DartConfig
    from crest_train.algos.filtered_bc import FilteredBCConfig
    from crest_train.algos.residual_rl import ResidualRLConfig
    from crest_train.audit.auditor import AuditPlan, oracle_jobs
    from crest_train.audit.phases import official_starts_on, oracle_rows_on, verified_set_on
    from crest_train.audit.policy_states import harvest
    from crest_train.tasks import make_env, make_expert

    env0, kept = make_env("lift"), []

    def verification(pool):
        cands, verdicts, k = verified_set_on(pool, demos, [0.5, 0.75], 10, False)
        kept[:] = k
        return [(c.state_id, c.state.flat.tolist()) for c in cands], [repr(v) for v in verdicts]

    def starts(pool):
        return [(s, st.flat.tolist()) for s, st in official_starts_on(pool, env0, 3, 100_000)]

    def oracles(pool):
        plan = AuditPlan(kept[:2], "robot_joint", [0.03], 1, 10, 0, "h")
        ks, by_name = {c.state_id: (c.demo, c.k) for c in kept}, {d.name: d for d in demos}
        out = []
        for kind in ("oracle_suffix", "oracle_tracking"):
            out += oracle_rows_on(pool, oracle_jobs(plan, kind), by_name, ks, kind, False)
        return out

    def reached(pool):
        got = harvest(pool, policy, official_starts_on(pool, env0, 3, 100_000), [0.5], 40)
        return [(c.state_id, c.k, c.state.flat.tolist()) for c in got]

    def ctx(pool):
        return StageContext(
            policy=policy,
            resets=kept,
            make_env=functools.partial(make_env, "lift"),
            expert=make_expert("lift"),
            demo_data=data,
            seed=7,
            progress=False,
            pool=pool,
        )

    def collect(name, cfg):
        def run(pool):
            data, budget = ALGOS.make(name, cfg).collect(ctx(pool))
            return budget, {k: v.tolist() for k, v in data.items()}

        return run

    def residual(pool):
        cfg = ResidualRLConfig(
            reset_sigmas=[0.03], buffer_steps=5, rl_frames=60, rl_frames_per_batch=30,
            ppo_epochs=1, ppo_minibatch=30, curriculum_threshold=0.0,
        )  # fmt: skip
        out = ALGOS.make("residual_rl", cfg).train(ctx(pool))
        weights = {k: v.tolist() for k, v in out.policy.net.state_dict().items()}
        return out.budget, out.info["losses"], weights

    small = {"n_episodes": 3, "reset_sigmas": [0.03], "buffer_steps": 5}
    return {
        "verification": verification,
        "official starts": starts,
        "oracles": oracles,
        "policy-reached harvest": reached,
        "DART": collect("dart", DartConfig(**small, action_noise=0.1)),
        "DAgger": collect("dagger", DaggerConfig(**small, beta=0.5)),
        "filtered BC": collect("filtered_bc", FilteredBCConfig(**small)),
        "residual RL": residual,
    }


def test_every_phase_on_the_cluster_gives_this_process_results(cluster):
    """Verification, official starts, both oracles, the policy-reached harvest and every
    stage's collection (DART, DAgger, filtered BC, residual RL's PPO) on env actors spread over
    both nodes equal the same phases on envs in this process, bitwise."""
    from crest_train.audit.executor import InProcessEnvs, RayEnvPool
    from crest_train.datasets.generate import bc_arrays, generate_demos
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc
    from crest_train.tasks import make_env, make_expert

    demos = generate_demos(
        lambda: make_env("lift"), make_expert("lift"), 2, seed=21, progress=False
    )
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0)
    train_bc(policy, data, steps=100, batch_size=64, seed=0, progress=False)
    phases = _phases(demos, policy, data)
    here = InProcessEnvs([make_env("lift") for _ in range(3)], owns=True)
    on_ray = RayEnvPool(functools.partial(make_env, "lift"), 3, 2)
    mine, theirs = {}, {}
    try:
        nodes = {a["Address"]["NodeID"] for a in _env_actors() if a["State"] == "ALIVE"}
        for name, fn in phases.items():  # each phase on both before the next (same policy)
            mine[name], theirs[name] = fn(here), fn(on_ray)
    finally:
        here.close()
        on_ray.close()
    assert nodes == {cluster[1], cluster[2]}
    for name in phases:
        assert json.dumps(theirs[name], default=repr) == json.dumps(mine[name], default=repr), name
    assert mine["verification"][0] and mine["oracles"] and mine["DART"][1]["action"]
