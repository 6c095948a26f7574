"""Made-up BC data for the algo tests that need a dataset but no simulator."""

import numpy as np

STATE, ENV_STATE = "observation.state", "observation.environment_state"


def bc_data(episodes: int = 2, length: int = 20, seed: int = 0) -> dict[str, np.ndarray]:
    """A made-up BC dataset of our keys (finite), ``episodes`` x ``length`` frames."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    return {
        STATE: rng.normal(size=(n, 9)).astype(np.float32),
        ENV_STATE: rng.normal(size=(n, 10)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        "episode_index": np.repeat(np.arange(episodes), length),
        "frame_index": np.tile(np.arange(length), episodes),
    }
