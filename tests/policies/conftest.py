import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

N_EPISODES, EP_LEN = 20, 100


def make_bc_data(seed: int = 0) -> dict[str, np.ndarray]:
    """Synthetic BC data: actions a fixed smooth function of the normalised observations."""
    rng = np.random.default_rng(seed)
    n = N_EPISODES * EP_LEN
    state = rng.normal(size=(n, 9)).astype(np.float32)
    env = (0.3 + 0.05 * rng.normal(size=(n, 10))).astype(np.float32)
    weights = np.random.default_rng(123).normal(size=(19, 7)) * 0.3
    feats = np.concatenate([state, (env - 0.3) / 0.05], axis=1)
    return {
        "observation.state": state,
        "observation.environment_state": env,
        "action": np.tanh(feats @ weights).astype(np.float32),
        "episode_index": np.repeat(np.arange(N_EPISODES), EP_LEN).astype(np.int64),
        "frame_index": np.tile(np.arange(EP_LEN), N_EPISODES).astype(np.int64),
    }


@pytest.fixture(scope="session")
def bc_data() -> dict[str, np.ndarray]:
    return make_bc_data()


@pytest.fixture(scope="session")
def trained_mlp(bc_data):
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    policy = POLICIES.make("crest_mlp", data=bc_data)
    losses = train_bc(policy, bc_data, steps=300, progress=False)
    return policy, losses


@pytest.fixture(scope="session")
def small_act(bc_data):
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    policy = POLICIES.make("act", data=bc_data)
    train_bc(policy, bc_data, steps=3, batch_size=32, progress=False)
    return policy
