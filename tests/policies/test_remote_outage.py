"""A policy server that dies mid-audit: retries with backoff, error rows naming it, a resume.

Fast tests drive the client against real HTTP (a closed port, a stub that 503s on demand); the
slow one kills a real ``crest-serve`` with SIGKILL while a real ``crest-train`` audit talks to
it, then restarts it and reruns the same command.
"""

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import json_numpy
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.responses import JSONResponse, Response

from crest_train.audit.rows import read_rows
from crest_train.policies.remote import (
    ActClient,
    RemotePolicy,
    RemotePolicyError,
    ServerUnavailable,
)
from crest_train.policies.serve import start_app
from tests import runs

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _obs() -> dict:
    return {"observation.state": np.zeros((1, 9), np.float32)}


def test_default_backoff_waits_about_30_s_in_all():
    client = ActClient("http://127.0.0.1:1")
    waits = [client.backoff_s * 2**k for k in range(client.tries - 1)]
    assert waits == [1.0, 2.0, 4.0, 8.0, 16.0] and sum(waits) == 31.0
    with pytest.raises(ValueError, match="backoff_s"):
        ActClient("http://127.0.0.1:1", backoff_s=-1)


def test_each_retry_logs_one_line_naming_the_url_then_the_request_fails(caplog):
    url = f"http://127.0.0.1:{_free_port()}"  # nothing listens there
    policy = RemotePolicy(url, tries=4, backoff_s=0.02, timeout_s=0.5)
    start = time.monotonic()
    logged = caplog.at_level(logging.WARNING, "crest_train.policies.remote")
    with logged, pytest.raises(ServerUnavailable) as err:
        policy.act(_obs())
    assert time.monotonic() - start >= 0.02 + 0.04 + 0.08
    lines = [r.getMessage() for r in caplog.records if r.name == "crest_train.policies.remote"]
    assert len(lines) == 3
    for k, line in enumerate(lines, 1):
        assert line.startswith(f"server at {url}: POST /act failed (ConnectError: ")
        assert line.endswith(f"; retry {k} of 3 in {0.02 * 2 ** (k - 1):.3g} s")
    msg = str(err.value)
    assert msg.startswith(f"server at {url} unreachable after 4 tries: ConnectError: ")
    assert "\n" not in msg and policy.requests == 0


def test_an_answer_resets_the_outage_count_and_too_many_in_a_row_stop():
    app = FastAPI()
    app.state.down = True

    @app.post("/act")
    async def act():
        if app.state.down:
            return JSONResponse({"detail": "restarting"}, status_code=503)
        return Response(json_numpy.dumps(np.zeros((1, 7), np.float32)))

    with start_app(app) as server:
        policy = RemotePolicy(server.url, tries=2, backoff_s=0.0, give_up_after=3)
        for outages in (1, 2):
            with pytest.raises(ServerUnavailable, match=r"after 2 tries: HTTP 503: "):
                policy.act(_obs())
            assert policy.client.outages == outages
        app.state.down = False  # back within the audit: the next request is served
        np.testing.assert_array_equal(policy.act(_obs()), np.zeros((1, 7), np.float32))
        assert policy.client.outages == 0
        app.state.down = True
        for _ in range(2):
            with pytest.raises(ServerUnavailable):
                policy.act(_obs())
        with pytest.raises(RemotePolicyError) as err:
            policy.act(_obs())
    assert not isinstance(err.value, ServerUnavailable)  # not recorded as rows: the run stops
    msg = str(err.value)
    assert msg.startswith(f"server at {server.url} unreachable after 2 tries: HTTP 503: ")
    assert "3 requests in a row unanswered, stopping (rerun the same command" in msg


# --------------------------------------------------------------------------- end to end

TRIES = 3
GIVE_UP = 3
AUDIT = [
    *runs.TINY_AUDIT,
    "audit.official_starts=4",  # 6 rollouts of one env each: batches left after the kill
    "audit.n_envs=1",
    "policy=remote",
    f"policy.tries={TRIES}",
    "policy.backoff_s=0.05",
    f"policy.give_up_after={GIVE_UP}",
]
ROLLOUT = ("kind", "state_id", "family", "sigma", "seed_index", "noise_seed", "horizon")


def _serve(port: int) -> subprocess.Popen:
    cmd = [str(BIN / "crest-serve"), "--policy", "zero", "--port", str(port)]
    server = subprocess.Popen(
        [*cmd, "--log-level", "warning"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=runs.ENV,
    )
    line = server.stdout.readline()
    assert line.startswith("serving zero"), line
    return server


def _audit(run_dir: Path, url: str) -> subprocess.Popen:
    cmd = runs.crest_command(f"hydra.run.dir={run_dir}", *AUDIT, f"policy.url={url}")
    pipe = subprocess.PIPE
    return subprocess.Popen(cmd, stdout=pipe, stderr=pipe, text=True, env=runs.ENV)


def _outcomes(rows: list[dict]) -> dict:
    out = {tuple(r[k] for k in ROLLOUT): (r["success"], r["steps"], r["status"]) for r in rows}
    assert len(out) == len(rows)  # one row per rollout
    return out


@pytest.mark.slow
def test_server_killed_mid_audit_gives_error_rows_naming_it_and_a_rerun_completes(tmp_path):
    port, clean_port = _free_port(), _free_port()
    url = f"http://127.0.0.1:{port}"
    servers = [_serve(port), _serve(clean_port)]
    try:
        clean = _audit(tmp_path / "clean", f"http://127.0.0.1:{clean_port}")
        run = _audit(tmp_path / "run", url)
        rows_file = tmp_path / "run" / "rows.jsonl"
        deadline = time.monotonic() + 300
        while not (rows_file.exists() and rows_file.stat().st_size):
            assert run.poll() is None, run.communicate()[1][-3000:]
            assert time.monotonic() < deadline
            time.sleep(0.02)
        os.kill(servers[0].pid, signal.SIGKILL)  # mid-audit: the first batch's row is written
        servers[0].wait()
        out, err = run.communicate(timeout=300)
        assert clean.wait(timeout=300) == 0, clean.communicate()[1][-3000:]

        assert run.returncode == 2, err[-3000:]
        last = err.strip().splitlines()[-1]
        assert last.startswith(f"crest_train: server at {url} unreachable after {TRIES} tries: ")
        assert f"{GIVE_UP} requests in a row unanswered, stopping (rerun the same command" in last
        pattern = rf"\[WARNING\] - server at {re.escape(url)}: POST /act failed \(.+\); retry"
        retries = re.findall(pattern, out)  # Hydra logs to stdout
        assert len(retries) == GIVE_UP * (TRIES - 1)  # one line per retry of each request
        written = [json.loads(x) for x in rows_file.read_text().splitlines()]
        errors = [r for r in written if r["status"] == "error"]
        assert len(errors) == GIVE_UP - 1  # recorded and gone on, then stopped
        for r in errors:
            assert r["transient"] is True
            assert re.fullmatch(
                rf"step \d+: server at {re.escape(url)} unreachable after {TRIES} tries: "
                r"ConnectError: \[Errno 111\] Connection refused",
                r["error"],
            ), r["error"]

        servers[0] = _serve(port)  # back on the same url: the same policy id and row keys
        rerun = _audit(tmp_path / "run", url)
        _, err = rerun.communicate(timeout=300)
        assert rerun.returncode == 0, err[-3000:]
    finally:
        for server in servers:
            server.kill()
            server.wait()
    resumed = read_rows(rows_file)
    assert len(resumed) == 6 and all(r["status"] == "ok" for r in resumed)
    assert {r["policy_id"] for r in resumed} == {f"remote@{url}"}
    assert _outcomes(resumed) == _outcomes(read_rows(tmp_path / "clean" / "rows.jsonl"))
    raw = rows_file.read_text().splitlines()
    assert len(raw) == 6 + GIVE_UP - 1  # append-only: the redone error rows stay in the file
