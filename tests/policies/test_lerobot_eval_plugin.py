"""LeRobot's own ``lerobot-eval`` evaluates a crest_mlp checkpoint on our tasks (the plugin).

A tiny crest_mlp is trained on the cached scripted lift demos through our API and saved in
LeRobot's ``pretrained_model`` layout (config, weights, both processors). The installed
``lerobot-eval`` then runs it with ``--env.type=crest`` in a fresh interpreter, which finds both
the policy type and the env type only through the ``lerobot_policy_crest_mlp`` distribution.
In-process, LeRobot's own ``make_env`` + ``rollout`` are checked against our env at the border:
the observation LeRobot hands the policy is our ``observation.state`` /
``observation.environment_state`` of the same seed, step by step, and the action it computes is
the one our loader computes from our observation.
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY

BIN = os.path.dirname(sys.executable)
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
SEED = 1000
"""lerobot-eval's default ``--seed``: its first episode resets with this seed."""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from crest_train.datasets.cache import cached_demos
    from crest_train.datasets.generate import bc_arrays
    from crest_train.datasets.robomimic_hdf5 import read_demos
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    demos = read_demos(cached_demos("lift", 2, 0, progress=False))
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, hidden_dims=(32, 32))
    train_bc(policy, data, steps=10, batch_size=32, progress=False)
    path = tmp_path_factory.mktemp("lerobot_eval") / "pretrained_model"
    policy.save(path)
    return path


def test_crest_env_config_is_registered_with_our_dims():
    import lerobot_policy_crest_mlp  # noqa: F401  (what register_third_party_plugins imports)
    from lerobot.envs.factory import make_env_config
    from lerobot.envs.utils import env_to_policy_features

    cfg = make_env_config("crest", task="stack", cameras=["agentview"], camera_size=32)
    assert cfg.type == "crest" and cfg.gym_id == "crest_train/Stack-v0"
    assert cfg.gym_kwargs["max_episode_steps"] == cfg.gym_kwargs["horizon"] > 0
    features = env_to_policy_features(cfg)
    assert {k: tuple(v.shape) for k, v in features.items()} == {
        "action": (7,),
        "observation.state": (9,),
        "observation.environment_state": (23,),
        "observation.images.agentview": (3, 32, 32),
    }
    with pytest.raises(ValueError, match="unknown crest task 'nope'; known: door, lift"):
        make_env_config("crest", task="nope")


def test_lerobot_rollout_sees_our_observation_and_our_action(checkpoint):
    import lerobot_policy_crest_mlp  # noqa: F401
    from lerobot.configs import PreTrainedConfig
    from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    from crest_train.audit.rollout import stack_obs
    from crest_train.policies import load_policy
    from crest_train.tasks import make_env as make_our_env

    steps = 3
    env_cfg = make_env_config("crest", task="lift", episode_length=steps, render_mode=None)
    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy_cfg.pretrained_path = checkpoint
    policy = make_policy(policy_cfg, env_cfg=env_cfg)
    pre, post = make_pre_post_processors(policy_cfg, pretrained_path=str(checkpoint))
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy_cfg)
    assert len(env_pre.steps) == 0  # what preprocess_observation makes is what the policy gets
    vec = make_env(env_cfg, n_envs=1)["crest"][0]
    data = rollout(
        vec, policy, env_pre, env_post, pre, post, seeds=[SEED], return_observations=True
    )
    vec.close()
    seen = data["observation"]
    assert data["action"].shape == (1, steps, 7) and seen[STATE_KEY].shape == (1, steps + 1, 9)
    assert data["done"][0].tolist() == [False] * (steps - 1) + [True]

    ours = make_our_env("lift")
    obs = ours.reset(seed=SEED)
    our_policy = load_policy(str(checkpoint))
    our_policy.reset(1)
    for t in range(steps):  # index `steps` is the autoreset start of the next episode
        np.testing.assert_array_equal(seen[STATE_KEY][0, t].numpy(), obs[STATE_KEY])
        np.testing.assert_array_equal(seen[ENV_STATE_KEY][0, t].numpy(), obs[ENV_STATE_KEY])
        action = data["action"][0, t].numpy()
        np.testing.assert_allclose(
            np.clip(action, -1, 1), our_policy.act(stack_obs([obs]))[0], atol=1e-6
        )
        obs = ours.step(action.astype(np.float64))
    ours.close()


def test_lerobot_rollout_reads_our_success():
    """The scripted expert, driven through LeRobot's ``rollout``, succeeds as LeRobot reads it."""
    import lerobot_policy_crest_mlp  # noqa: F401
    import torch
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.scripts.lerobot_eval import rollout

    from crest_train.tasks import make_expert

    env_cfg = make_env_config("crest", task="lift", render_mode=None)
    vec = make_env(env_cfg, n_envs=1)["crest"][0]
    sim_env = vec.envs[0].unwrapped.sim_env

    class Expert(torch.nn.Module):  # rollout needs an nn.Module with reset / select_action
        def reset(self):
            self.expert = make_expert("lift")

        def select_action(self, batch):
            return torch.as_tensor(self.expert.action(sim_env), dtype=torch.float32)[None]

    def same(x):
        return x

    data = rollout(vec, Expert(), same, same, same, same, seeds=[SEED])
    vec.close()
    success, reward, done = data["success"][0], data["reward"][0], data["done"][0]
    last = int(done.to(int).argmax())
    assert done[-1] and last == len(done) - 1 < env_cfg.max_episode_steps  # ended by success
    assert success[last] and not success[:last].any()
    assert reward[last] == 1.0 and reward.sum() == 1.0


@pytest.mark.slow
@pytest.mark.usefixtures("offscreen_gl")
def test_lerobot_eval_crest_mlp_on_crest_lift(checkpoint, tmp_path):
    out = tmp_path / "eval"
    argv = [
        os.path.join(BIN, "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=crest",
        "--env.task=lift",
        "--env.episode_length=10",
        "--env.render_size=64",
        "--eval.n_episodes=2",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    proc = subprocess.run(argv, capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    assert "Imported third-party plugin: lerobot_policy_crest_mlp" in proc.stdout + proc.stderr
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    (task,) = info["per_task"]
    metrics = task["metrics"]
    assert task["task_group"] == "crest" and len(metrics["successes"]) == 2
    assert all(isinstance(s, bool) for s in metrics["successes"])
    assert len(metrics["sum_rewards"]) == 2
    assert all(math.isfinite(r) and 0.0 <= r <= 1.0 for r in metrics["sum_rewards"])
    videos = metrics["video_paths"]  # lerobot-eval renders up to 10 episodes unasked
    assert len(videos) == 2 and all(os.path.getsize(v) > 0 for v in videos)
