"""A remote policy overlapped with simulation vs lockstep, same rows (issue 20, item 6).

    uv run python benchmarks/remote_overlap.py [--quick] [--latency-s 0.05] [--concurrency 1]
        [--n-envs 8] [--max-in-flight 8] [--executor serial|process] [--workers 2]
        [--slices S] [--record benchmarks/results/remote_overlap.md]

The server stands in for a GPU VLA: the project's ``/act`` app (``policies.serve.make_app``)
in a process of its own, serving a ``crest_mlp`` behaviour-cloned briefly on scripted lift
demos (chunks of K = 8 actions, so each env asks every 8 steps), every request held
``--latency-s`` (default 50 ms) by a sleep plus the inference, at most ``--concurrency``
requests at once (default 1: one GPU answering one request at a time). The audit is a lift
audit of CREST's grid (the verified states of scripted audit demos at phases {0.5, 0.75}, the
clean rollout plus robot-joint sigma {0.01, 0.03, 0.1, 0.2} rad x 3 seeds; horizon = the
expert's remaining steps + 40; the app's model lanes) in ``--n-envs`` envs stepped in this
process (``--executor serial``, the default) or in ``--workers`` worker processes
(``process``: the overlapped loop then makes one pool call per control step among the envs
with actions, so envs at different steps step in different calls), through ``RemotePolicy``
(raw convention, ``--max-in-flight`` requests in flight):

- **lockstep**: one ``act`` per control step for the whole batch (``run_jobs(overlap=False)``):
  every step that asks waits for all its requests;
- **overlapped**: ``run_jobs``' default for a remote policy: envs with actions queued step
  while the others' requests are in flight.

Measured in ``--slices`` slices of whole states (2; ``--quick``: 1), each run twice per path
in ABBA order (lockstep, overlapped, overlapped, lockstep; BAAB for odd slices) so that load
drift on a shared box hits both alike, times summed: wall time; total simulation time (the
wall time of the envs' ``start`` / ``step`` calls); total server time (the server's own
clock: each request's sleep + inference, inside its concurrency slot) / concurrency. Target:
overlapped wall <= 1.2 x max(simulation, server / concurrency), the simulation time taken from
the lockstep runs, where nothing else runs while the envs step (in the overlapped runs the
HTTP threads share the interpreter and the server process the cores; that time is printed
too, with the ratio against it). Rows are compared per job as JSON with sorted keys across
all four runs of every slice. ``--quick``: 1 audit demo (26 jobs) instead of 2 (52 jobs).
``--record`` appends the printed section with the command, date, ``nproc`` and ``uptime``.

``--serve CHECKPOINT``: run only the server (what the benchmark starts in a subprocess);
prints its url, serves until stdin closes.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

torch.set_num_threads(1)

from crest_train.audit.auditor import AuditPlan, audit_jobs  # noqa: E402
from crest_train.audit.executor import make_env_pool  # noqa: E402
from crest_train.audit.rollout import model_lanes, run_jobs  # noqa: E402
from crest_train.policies.serve import PolicyService, make_app, start_app  # noqa: E402

TASK = "lift"
PHASES = (0.5, 0.75)
SIGMAS = (0.01, 0.03, 0.1, 0.2)
N_SEEDS = 3
BUFFER_STEPS = 40
ZERO_STEPS = 10
CHUNK = 8
QUICK = {"audit_demos": 1, "train_demos": 4, "bc_steps": 200, "slices": 1}
DEFAULT = {"audit_demos": 2, "train_demos": 4, "bc_steps": 200, "slices": 2}
TARGET = 1.2


# --------------------------------------------------------------------------- the server
class SleepingService(PolicyService):
    """The project's service with a fixed latency per request and bounded concurrency.

    Each request holds one of ``concurrency`` slots for ``latency_s`` (a sleep) plus the
    inference; ``busy_s`` sums the time requests held slots, ``requests`` counts them.
    """

    def __init__(self, policy, latency_s: float, concurrency: int):
        super().__init__(policy)
        self.latency_s = latency_s
        self.concurrency = concurrency
        self._slots = threading.Semaphore(concurrency)
        self._count = threading.Lock()
        self.busy_s = 0.0
        self.requests = 0

    def infer(self, obs, session, reset):
        with self._slots:
            t0 = time.perf_counter()
            time.sleep(self.latency_s)
            chunk = super().infer(obs, session, reset)
            held = time.perf_counter() - t0
        with self._count:
            self.busy_s += held
            self.requests += 1
        return chunk

    def stats(self) -> dict:
        """``GET /stats``: requests answered and the seconds they held slots."""
        with self._count:
            return {"requests": self.requests, "busy_s": self.busy_s}


def serve(checkpoint: str, latency_s: float, concurrency: int) -> int:
    """Serve ``checkpoint`` with the latency; print the url; run until stdin closes."""
    from crest_train.policies import load_policy

    service = SleepingService(load_policy(checkpoint), latency_s, concurrency)
    app = make_app(service)
    app.get("/stats")(service.stats)
    with start_app(app) as server:
        print(f"URL {server.url}", flush=True)
        sys.stdin.read()
    return 0


class Server:
    """The server in a subprocess (its own interpreter and core, as a GPU server would be)."""

    def __init__(self, checkpoint: str, latency_s: float, concurrency: int):
        cmd = [sys.executable, __file__, "--serve", checkpoint, "--latency-s", str(latency_s)]
        cmd += ["--concurrency", str(concurrency)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        said = []
        for line in self.proc.stdout:  # loaders print to stdout first
            said.append(line.decode().strip())
            if said[-1].startswith("URL "):
                self.url = said[-1].removeprefix("URL ")
                return
        self.proc.wait(30)
        raise RuntimeError(f"server did not start: {' / '.join(said)}")

    def stats(self) -> dict:
        import httpx

        return httpx.get(self.url + "/stats", timeout=10).json()

    def cpu_s(self) -> float:
        """CPU seconds the server process has used (user + system, all threads)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(30)


# --------------------------------------------------------------------------- setup
def setup(size: dict, checkpoint: Path) -> dict:
    """Demos, a briefly trained chunking crest_mlp (saved to ``checkpoint``), the jobs."""
    from crest_train.datasets.generate import bc_arrays, generate_demos
    from crest_train.envs import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc
    from crest_train.states.candidates import subset_hash
    from crest_train.states.verified import verified_set
    from crest_train.tasks import make_env, make_expert

    make = functools.partial(make_env, TASK)
    t0 = time.perf_counter()
    audit = generate_demos(make, make_expert(TASK), size["audit_demos"], seed=0, progress=False)
    train = generate_demos(make, make_expert(TASK), size["train_demos"], seed=1000, progress=False)
    data = bc_arrays(train, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=0, chunk_size=CHUNK, n_action_steps=CHUNK)
    train_bc(policy, data, steps=size["bc_steps"], batch_size=64, progress=False)
    policy.save(checkpoint)
    env = make_env(TASK)
    _, _, kept = verified_set(env, audit, PHASES, ZERO_STEPS, progress=False)
    env.close()
    ids = subset_hash([c.state_id for c in kept])
    plan = AuditPlan(kept, "robot_joint", SIGMAS, N_SEEDS, BUFFER_STEPS, 0, ids)
    jobs = audit_jobs(plan, "bench", policy.policy_id)
    return {"jobs": jobs, "setup_s": time.perf_counter() - t0}


# --------------------------------------------------------------------------- one path
class TimedEnvs:
    """An env backend whose ``start`` / ``step`` calls are timed from here (the simulation).

    The envs' work: in this process (``serial``) or in worker processes (``process``),
    including the round trips to them.
    """

    def __init__(self, inner):
        self.inner = inner
        self.start_s = 0.0
        self.step_s = 0.0
        self.env_steps = 0

    def __len__(self) -> int:
        return len(self.inner)

    def start(self, jobs):
        t0 = time.perf_counter()
        out = self.inner.start(jobs)
        self.start_s += time.perf_counter() - t0
        return out

    def step(self, indices, actions, t, images=None):
        t0 = time.perf_counter()
        out = self.inner.step(indices, actions, t, images)
        self.step_s += time.perf_counter() - t0
        self.env_steps += len(indices)
        return out

    def close(self) -> None:
        self.inner.close()


def _cpu_s() -> float:
    """CPU seconds this process has used (user + system, all threads)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def run_path(envs, server: Server, jobs, overlap: bool, max_in_flight: int) -> dict:
    from crest_train.policies.remote import RemotePolicy

    backend = TimedEnvs(envs)
    before, cpu, server_cpu = server.stats(), _cpu_s(), server.cpu_s()
    policy = RemotePolicy(server.url, n_envs=len(envs), max_workers=max_in_flight)
    t0 = time.perf_counter()
    rows = list(run_jobs(backend, policy, jobs, progress=False, lanes=True, overlap=overlap))
    wall = time.perf_counter() - t0
    policy.close()
    after, cpu, server_cpu = server.stats(), _cpu_s() - cpu, server.cpu_s() - server_cpu
    return {
        "rows": rows,
        "wall": wall,
        "sim": backend.start_s + backend.step_s,
        "start": backend.start_s,
        "env_steps": backend.env_steps,
        "requests": after["requests"] - before["requests"],
        "busy": after["busy_s"] - before["busy_s"],
        "cpu": cpu,
        "server_cpu": server_cpu,
    }


def slices(jobs, n: int) -> list[list]:
    """The jobs (``audit_jobs`` order: state-major) in ``n`` contiguous slices of whole states."""
    states = list(dict.fromkeys(j.key["state_id"] for j in jobs))
    per = -(-len(states) // n)
    groups = [set(states[i : i + per]) for i in range(0, len(states), per)]
    return [[j for j in jobs if j.key["state_id"] in g] for g in groups]


def _where(args) -> str:
    if args.executor == "serial":
        return "stepped in this process"
    return f"stepped in {args.workers} worker processes"


def _json(row: dict) -> str:
    return json.dumps(row, sort_keys=True)


# --------------------------------------------------------------------------- report
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1 audit demo (26 jobs)")
    parser.add_argument("--latency-s", type=float, default=0.05, help="server time per request")
    parser.add_argument("--concurrency", type=int, default=1, help="requests served at once")
    parser.add_argument("--n-envs", type=int, default=8, help="envs stepped together")
    parser.add_argument("--max-in-flight", type=int, default=8, help="client requests at once")
    parser.add_argument("--executor", default="serial", choices=("serial", "process"))
    parser.add_argument("--workers", type=int, default=2, help="process workers")
    parser.add_argument("--slices", type=int, default=None, help="ABBA slices (2; quick 1)")
    parser.add_argument("--record", default=None, help="append the section to this file")
    parser.add_argument("--serve", default=None, metavar="CHECKPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        return serve(args.serve, args.latency_s, args.concurrency)
    from crest_train.tasks import make_env

    started = datetime.datetime.now().astimezone()
    uptime_start = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    quiet = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}  # nproc obeys it
    nproc = subprocess.run(["nproc"], capture_output=True, text=True, env=quiet).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="remote_overlap_") as tmp:
        size = QUICK if args.quick else DEFAULT
        s = setup(size, Path(tmp) / "policy")
        jobs = s["jobs"]
        server = Server(str(Path(tmp) / "policy"), args.latency_s, args.concurrency)
        make = functools.partial(make_env, TASK)
        envs = make_env_pool(args.executor, make, args.n_envs, args.workers)
        parts = slices(jobs, args.slices or size["slices"])
        for part in parts:  # warm every env's model cache: the first path pays no compiles
            for batch in model_lanes(part, len(envs)):
                envs.start(batch)
        try:  # runs[path][repetition]: one run per slice
            runs = {"lockstep": [[], []], "overlapped": [[], []]}
            for k, part in enumerate(parts):
                order = ["lockstep", "overlapped", "overlapped", "lockstep"]
                seen = {"lockstep": 0, "overlapped": 0}
                for name in order if k % 2 == 0 else order[::-1]:
                    run = run_path(envs, server, part, name == "overlapped", args.max_in_flight)
                    runs[name][seen[name]].append(run)
                    seen[name] += 1
        finally:
            envs.close()
            server.close()
    uptime_end = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()

    every = [
        [_json(r) for run in rep for r in run["rows"]] for path in runs.values() for rep in path
    ]
    identical = all(rows == every[0] for rows in every)
    differing = sum(a != b for rows in every[1:] for a, b in zip(every[0], rows, strict=True))
    tot = {
        name: {
            k: sum(run[k] for rep in path for run in rep)
            for k in ("wall", "sim", "start", "requests", "busy", "cpu", "server_cpu")
        }
        for name, path in runs.items()
    }
    lock, over = tot["lockstep"], tot["overlapped"]
    server_per_slot = over["busy"] / args.concurrency
    bound = max(lock["sim"], server_per_slot)
    ratio = over["wall"] / bound
    rows = [r for run in runs["lockstep"][0] for r in run["rows"]]
    steps = sum(r["steps"] for r in rows)
    ok = sum(r["success"] for r in rows)

    cmd = "uv run python benchmarks/remote_overlap.py " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    lines = [
        f"## remote_overlap: {started:%Y-%m-%d %H:%M %Z}",
        "",
        f"`{cmd.strip()}`",
        "",
        f"- nproc {nproc}; uptime at start: `{uptime_start}`; at end: `{uptime_end}`",
        f"- lift audit: {len(rows)} jobs ({steps} env steps, {ok} successes per run), "
        f"n_envs {args.n_envs} ({_where(args)}), crest_mlp K = {CHUNK} behind a server of "
        f"{1000 * args.latency_s:.0f} ms per request, concurrency {args.concurrency}, "
        f"client max_in_flight {args.max_in_flight}; {len(parts)} slice(s) of whole states, "
        "each run twice per path (ABBA, then BAAB), times summed",
        f"- setup (demos, BC, verified states; not timed below): {s['setup_s']:.1f} s; every "
        "job started once before the paths (untimed), so neither pays the model compiles",
        "",
        "| | lockstep | overlapped |",
        "|---|---|---|",
        f"| wall | {lock['wall']:.1f} s | {over['wall']:.1f} s |",
        f"| simulation (envs' start + step) | {lock['sim']:.1f} s | {over['sim']:.1f} s |",
        f"| of which start (restore, perturb) | {lock['start']:.1f} s | {over['start']:.1f} s |",
        f"| CPU of this process (envs, client) | {lock['cpu']:.1f} s | {over['cpu']:.1f} s |",
        f"| CPU of the server process | {lock['server_cpu']:.1f} s | {over['server_cpu']:.1f} s |",
        f"| requests | {lock['requests']} | {over['requests']} |",
        f"| server time (sleep + inference) | {lock['busy']:.1f} s | {over['busy']:.1f} s |",
        f"| server time / concurrency | {lock['busy'] / args.concurrency:.1f} s "
        f"| {server_per_slot:.1f} s |",
        f"| wall / max(simulation, server / concurrency) | {lock['wall'] / bound:.2f} "
        f"| **{ratio:.2f}** |",
        f"| the same, with this path's own simulation time | {lock['wall'] / bound:.2f} "
        f"| {over['wall'] / max(over['sim'], server_per_slot):.2f} |",
        "",
        f"- overlapped vs lockstep wall: {lock['wall'] / over['wall']:.2f}x faster",
        f"- target overlapped wall <= {TARGET} x max({lock['sim']:.1f} s simulation (lockstep "
        f"runs), {server_per_slot:.1f} s server / concurrency) = {TARGET * bound:.1f} s: "
        f"{'met' if ratio <= TARGET else 'MISSED'} ({ratio:.2f})",
        f"- rows identical across the 4 runs (JSON, sorted keys): {identical}"
        + ("" if identical else f" ({differing} rows differ)"),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.record:
        path = Path(args.record)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as f:
            f.write(text + "\n")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
