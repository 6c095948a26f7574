"""No code from a checkpoint, complete-or-refused checkpoint dirs, atomic saves (#19 items 2, 5, 6).

The crafted checkpoint is a real saved crest_mlp whose processor JSON gains a step LeRobot's
loader would import and call (``subprocess.Popen`` of a command that creates a marker file);
a control shows LeRobot's own loader does run it, so the marker's absence after our refused
loads means something.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from crest_train.errors import InputError
from crest_train.policies import POLICIES, load_policy
from crest_train.policies.checkpoint import (
    CheckpointError,
    UntrustedCodeError,
    atomic_dir,
    check_checkpoint,
    check_processor_file,
)
from crest_train.policies.lerobot_policy import registered_steps
from crest_train.policies.serve import build_parser, start_server

PRE = "policy_preprocessor.json"
POST = "policy_postprocessor.json"
HARMLESS = "lerobot.processor.batch_processor.AddBatchDimensionProcessorStep"
"""The class LeRobot's ``to_batch_processor`` registers: a ``class`` step that runs no harm."""


@pytest.fixture(scope="module")
def saved(bc_data, tmp_path_factory):
    """A real, tiny saved crest_mlp checkpoint (untrained) and its policy."""
    policy = POLICIES.make("crest_mlp", data=bc_data, hidden_dims=(8,))
    path = policy.save(tmp_path_factory.mktemp("ckpt") / "mlp")
    return policy, path


def copy_of(saved, tmp_path, name="crafted") -> Path:
    out = tmp_path / name
    shutil.copytree(saved[1], out)
    return out


def edit_steps(path: Path, file: str, edit) -> Path:
    data = json.loads((path / file).read_text())
    edit(data["steps"])
    (path / file).write_text(json.dumps(data, indent=2))
    return path / file


def popen_step(marker: Path) -> dict:
    """A processor step LeRobot would import and call: it creates ``marker``."""
    code = f"open({str(marker)!r}, 'w').close()"
    return {"class": "subprocess.Popen", "config": {"args": [sys.executable, "-c", code]}}


def wait_for(path: Path, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            return True
        time.sleep(0.05)
    return path.exists()


def test_crafted_checkpoint_runs_nothing_through_loader_server_or_cli(saved, tmp_path):
    crafted = copy_of(saved, tmp_path)
    marker = tmp_path / "pwned"
    pre = edit_steps(crafted, PRE, lambda steps: steps.insert(0, popen_step(marker)))
    # control: LeRobot's own loader runs the step's command
    from lerobot.processor import PolicyProcessorPipeline

    control = tmp_path / "control"
    shutil.copytree(crafted, control)
    control_marker = tmp_path / "control_pwned"
    edit_steps(control, PRE, lambda steps: steps.__setitem__(0, popen_step(control_marker)))
    t0 = time.monotonic()
    with pytest.raises(Exception):  # noqa: B017  (a Popen is no ProcessorStep: it fails after)
        PolicyProcessorPipeline.from_pretrained(str(control), config_filename=PRE)
    assert wait_for(control_marker, 20), "the crafted step is not live: the test proves nothing"
    grace = max(2.0, 4 * (time.monotonic() - t0))

    # our loaders refuse it before LeRobot reads it, naming the file and the class
    from crest_train.policies.lerobot_policy import LeRobotPolicy

    expected = f"{pre}: refusing processor step 0 with class 'subprocess.Popen'"
    for load in (
        lambda: load_policy(str(crafted)),
        lambda: LeRobotPolicy.from_pretrained(crafted),
        lambda: start_server(str(crafted)),
    ):
        with pytest.raises(UntrustedCodeError) as err:
            load()
        msg = str(err.value)
        assert msg.startswith(expected) and "\n" not in msg
        assert "trust_processor_code=True" in msg
    assert isinstance(err.value, InputError)  # the CLI's one-line exit-2 error
    # the server's CLI: exit 2, one line on stderr, before any policy is built
    out = subprocess.run(
        [sys.executable, "-m", "crest_train.policies.serve", "--policy", str(crafted)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines() == [f"error: {expected}" + msg[len(expected) :]]
    assert not wait_for(marker, grace)
    assert not marker.exists()


def test_class_step_loads_with_the_trust_flag(saved, tmp_path, bc_data):
    policy, _ = saved
    crafted = copy_of(saved, tmp_path)

    def to_class(steps):
        assert steps[1]["registry_name"] == "to_batch_processor"
        steps[1] = {"class": HARMLESS, "config": {}}

    pre = edit_steps(crafted, PRE, to_class)
    with pytest.raises(UntrustedCodeError, match=f"^{pre}: refusing processor step 1 with class"):
        load_policy(str(crafted))
    loaded = load_policy(str(crafted), trust_processor_code=True)
    assert loaded.policy_id == policy.policy_id
    obs = {k: bc_data[k][:2] for k in ("observation.state", "observation.environment_state")}
    policy.reset(2)
    loaded.reset(2)
    np.testing.assert_array_equal(loaded.act(obs), policy.act(obs))
    with start_server(str(crafted), trust_processor_code=True) as server:
        assert server.service.policy_id == policy.policy_id
    args = build_parser().parse_args(["--policy", "x", "--trust-processor-code"])
    assert (
        args.trust_processor_code
        and not build_parser().parse_args(["--policy", "x"]).trust_processor_code
    )


def test_registered_names_only_and_no_remote_tokenizer_code(saved, tmp_path):
    registry = registered_steps()
    assert {"normalizer_processor", "device_processor", "to_batch_processor"} <= set(registry)
    crafted = copy_of(saved, tmp_path)
    edit_steps(crafted, PRE, lambda s: s[0].__setitem__("registry_name", "nope"))
    check_checkpoint(crafted)  # structurally fine; the name is looked up only with the registry
    with pytest.raises(CheckpointError, match=r"step 0: 'nope' is not a registered .*known: "):
        check_checkpoint(crafted, registry=registry)
    with pytest.raises(CheckpointError, match="'nope' is not a registered processor step"):
        load_policy(str(crafted))
    # registry_name wins over class in LeRobot's loader: such a step imports nothing
    file = tmp_path / PRE
    file.write_text(
        json.dumps({"steps": [{"registry_name": "to_batch_processor", "class": "os.system"}]})
    )
    check_processor_file(file, registry=registry)
    # a registered step that would load a tokenizer with trust_remote_code (its default)
    tok = {"registry_name": "action_tokenizer_processor", "config": {"action_tokenizer_name": "x"}}
    file.write_text(json.dumps({"steps": [tok]}))
    with pytest.raises(UntrustedCodeError, match="'action_tokenizer_processor' would load"):
        check_processor_file(file, registry=registry)
    check_processor_file(file, registry=registry, trust_processor_code=True)
    tok["config"]["trust_remote_code"] = False
    file.write_text(json.dumps({"steps": [tok]}))
    check_processor_file(file, registry=registry)


def test_check_checkpoint_names_what_is_missing_or_corrupt(saved, tmp_path):
    check_checkpoint(saved[1])
    cases = []

    def case(name, mutate, pattern):
        path = copy_of(saved, tmp_path, name)
        mutate(path)
        cases.append((path, pattern))

    case("gone", lambda p: shutil.rmtree(p), r"no such checkpoint directory")
    only_config = r"model\.safetensors: missing; .* is not a complete checkpoint"
    case(
        "only_config",
        lambda p: [f.unlink() for f in p.iterdir() if f.name != "config.json"],
        only_config,
    )
    case("no_config", lambda p: (p / "config.json").unlink(), r"config\.json: missing")
    case("no_post", lambda p: (p / POST).unlink(), r"policy_postprocessor\.json: missing")
    case(
        "no_state",
        lambda p: next(p.glob("policy_preprocessor_step_*.safetensors")).unlink(),
        rf"preprocessor_step_3_normalizer_processor\.safetensors: missing \(named by {PRE}\)",
    )
    case("bad_json", lambda p: (p / PRE).write_text("{"), rf"{PRE}: unreadable JSON")
    case(
        "no_features",
        lambda p: (p / "config.json").write_text(json.dumps({"type": "crest_mlp"})),
        r"config\.json: no 'input_features' field",
    )
    case(
        "no_steps",
        lambda p: (p / POST).write_text(json.dumps({"name": "x"})),
        rf"{POST}: no 'steps' list",
    )

    def truncate(p):
        f = p / "model.safetensors"
        f.write_bytes(f.read_bytes()[:-10])

    case(
        "truncated", truncate, r"model\.safetensors: corrupt safetensors file: the header describes"
    )

    def garbage(p):
        f = p / "model.safetensors"
        raw = bytearray(f.read_bytes())
        raw[8:20] = b"\xff" * 12
        f.write_bytes(bytes(raw))

    case("garbage_header", garbage, r"model\.safetensors: corrupt safetensors header \(not JSON\)")

    def huge_length(p):
        f = p / "model.safetensors"
        f.write_bytes((2**40).to_bytes(8, "little") + f.read_bytes()[8:])

    case("huge_length", huge_length, r"corrupt safetensors header \(declares 1099511627776")
    assert len(cases) == 11
    for path, pattern in cases:
        with pytest.raises(CheckpointError, match=pattern) as err:
            check_checkpoint(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    # the loader reports the same one line, before LeRobot reads anything
    with pytest.raises(CheckpointError, match=only_config):
        load_policy(str(cases[1][0]))


def test_save_is_atomic_and_a_failed_save_leaves_the_old_checkpoint(saved, tmp_path, bc_data):
    policy, _ = saved
    path = tmp_path / "ckpt"

    def boom(*args, **kwargs):
        raise OSError("disk full")

    post = policy.postprocessor
    real = post.save_pretrained
    post.save_pretrained = boom  # model and preprocessor are written, then the save dies
    try:
        with pytest.raises(OSError, match="disk full"):
            policy.save(path)
        assert not path.exists() and list(tmp_path.iterdir()) == []
        post.save_pretrained = real
        policy.save(path, extra_files={"render.json": "{}"})
        check_checkpoint(path)
        assert (path / "render.json").read_text() == "{}"
        other = POLICIES.make("crest_mlp", data=bc_data, hidden_dims=(8,), seed=1)
        other.postprocessor.save_pretrained = boom
        with pytest.raises(OSError, match="disk full"):
            other.save(path)  # replacing an existing checkpoint fails: the old one stays
    finally:
        post.save_pretrained = real
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    assert load_policy(str(path)).policy_id == policy.policy_id


def test_residual_save_is_atomic_and_checked(saved, tmp_path, bc_data):
    from crest_train.policies.residual import ResidualNet, ResidualPolicy

    base = saved[0]
    res = ResidualPolicy(base, ResidualNet(19, 7, hidden=8), scale=0.1)
    path = res.save(tmp_path / "res")
    check_checkpoint(path)
    assert sorted(p.name for p in path.iterdir()) == [
        "base",
        "residual.json",
        "residual.safetensors",
    ]
    assert load_policy(str(path)).policy_id == res.policy_id
    shutil.rmtree(path / "base")
    with pytest.raises(CheckpointError, match=r"res/base: no such checkpoint directory"):
        check_checkpoint(path)
    meta = json.loads((path / "residual.json").read_text())
    (path / "residual.json").write_text(json.dumps({**meta, "base": "../elsewhere"}))
    with pytest.raises(CheckpointError, match="'base' must name a directory inside"):
        load_policy(str(path))


KILLED_WRITER = """
import os, signal, sys
from crest_train.policies.checkpoint import atomic_dir
with atomic_dir(sys.argv[1]) as tmp:
    (tmp / "config.json").write_text("{}")
    os.kill(os.getpid(), signal.SIGKILL)  # killed mid-save
"""


def test_a_killed_save_leaves_no_checkpoint_and_its_leftover_is_swept(tmp_path):
    path = tmp_path / "ckpt"
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path)], timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not path.exists()
    leftovers = [p.name for p in tmp_path.iterdir()]
    assert len(leftovers) == 1 and leftovers[0].startswith(".ckpt.partial-")
    with atomic_dir(path) as tmp:  # the next save sweeps the dead writer's leftover
        (tmp / "a").write_text("1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    assert (path / "a").read_text() == "1"
