"""LeRobot's own CLI trains ``--policy.type=crest_mlp`` with no manual import (the plugin).

The default scripted lift demos are exported with our exporter (the ``crest-export`` CLI's
``main``) to a LeRobotDataset; the installed ``lerobot-train`` trains ``crest_mlp`` on it for 3
steps offline in a fresh interpreter, which finds the type only through the installed
``lerobot_policy_crest_mlp`` distribution (``register_third_party_plugins``); our loader then
loads its ``pretrained_model`` and rolls it out in a lift env.
"""

import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from crest_train.datasets import export
from crest_train.datasets.cache import cached_demos

BIN = os.path.dirname(sys.executable)
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def test_the_plugin_distribution_is_what_lerobot_looks_for():
    # register_third_party_plugins imports each distribution named lerobot_policy_* by its name
    dist = importlib.metadata.distribution("lerobot_policy_crest_mlp")
    assert dist.metadata["Name"].startswith("lerobot_policy_")
    spec = importlib.util.find_spec(dist.metadata["Name"])
    assert spec is not None and "crest_train.policies.crest_mlp" in spec.loader.get_source(
        spec.name
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot_cli") / "lift"
    demos = cached_demos("lift", 2, 0, progress=False)
    assert export.main([str(demos), "--format", "lerobot", "--out", str(root)]) == 0
    return root


@pytest.mark.slow
def test_lerobot_train_crest_mlp_then_our_loader(dataset, tmp_path):
    out = tmp_path / "train"
    argv = [
        os.path.join(BIN, "lerobot-train"),
        "--policy.type=crest_mlp",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=crest_train/export",
        f"--dataset.root={dataset}",
        "--steps=3",
        "--batch_size=8",
        "--num_workers=0",
        "--save_freq=3",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    home = {"HF_LEROBOT_HOME": str(tmp_path / "lerobot_home")}
    proc = subprocess.run(argv, capture_output=True, text=True, env={**ENV, **home}, timeout=600)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file()
    assert json.loads((ckpt / "config.json").read_text())["type"] == "crest_mlp"

    from crest_train.audit.rollout import Job, run_batch, stack_obs
    from crest_train.policies import load_policy
    from crest_train.tasks import make_env

    policy = load_policy(str(ckpt))
    assert set(policy.config.input_features) == {
        "observation.state",
        "observation.environment_state",
    }
    env = make_env("lift")
    obs = env.reset(seed=5)
    policy.reset(2)
    actions = policy.act(stack_obs([obs, obs]))
    assert actions.shape == (2, 7) and np.all(np.isfinite(actions))
    job = Job({"state_id": "lerobot_cli"}, env.snapshot(), "none", 0.0, 0, horizon=5)
    (outcome,) = run_batch([env], policy, [job])
    assert outcome["status"] == "ok" and outcome["steps"] == 5, outcome
    env.close()
