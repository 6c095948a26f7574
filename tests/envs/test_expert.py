import numpy as np
import pytest

from crest_train.tasks import make_expert


def run_expert(env, seeds, noise: float = 0.0) -> tuple[float, float]:
    expert = make_expert("lift")
    successes, lengths = [], []
    for seed in seeds:
        env.reset(seed)
        expert.reset()
        rng = np.random.default_rng(10_000 + seed)
        steps = 0
        while steps < env.horizon and not env.success():
            action = expert.action(env)
            assert action.shape == (7,) and np.all(np.abs(action) <= 1.0)
            action[:6] += rng.normal(0.0, noise, 6) if noise else 0.0
            env.step(action)
            steps += 1
        successes.append(env.success())
        lengths.append(steps)
    return float(np.mean(successes)), float(np.mean(lengths))


def test_make_expert_unknown():
    with pytest.raises(ValueError, match="known: door, lift, pick_place_can, stack"):
        make_expert("foo")


@pytest.mark.measure  # a 50-seed re-measurement (experiments/experts.md): -m measure
def test_expert_clean_50_seeds(lift_env):
    rate, length = run_expert(lift_env, range(50))
    print(f"clean expert success {rate:.2f}, mean length {length:.1f} steps")
    assert rate >= 0.95


def test_expert_noisy_20_seeds(lift_env):
    rate, length = run_expert(lift_env, range(100, 120), noise=0.2)
    print(f"noisy (std 0.2) expert success {rate:.2f}, mean length {length:.1f} steps")
    assert rate >= 0.9


def test_expert_takes_over_mid_task(lift_env):
    """From states reached by random actions (cube possibly pushed, gripper closed)."""
    expert = make_expert("lift")
    successes = []
    for seed in range(8):
        lift_env.reset(200 + seed)
        rng = np.random.default_rng(seed)
        for _ in range(int(rng.integers(5, 40))):
            action = rng.uniform(-1.0, 1.0, 7)
            action[6] = np.sign(action[6])
            lift_env.step(action)
        expert.reset()
        ok = False
        for _ in range(lift_env.horizon):
            lift_env.step(expert.action(lift_env))
            if lift_env.success():
                ok = True
                break
        successes.append(ok)
    assert np.mean(successes) >= 0.85
