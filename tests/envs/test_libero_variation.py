"""Seeded variation of the LIBERO basket expert (``LiberoBasketExpert.vary``): arm action noise.

The noise unit tests need no LIBERO (the servo action is stubbed); the episodes from a sampled
start skip when ``libero`` is not importable.
"""

import numpy as np
import pytest

from crest_train.tasks import make_expert
from crest_train.tasks.control import ScriptedExpert
from crest_train.tasks.libero.basket import DEMO_NOISE, LiberoBasketExpert, LiberoBasketExpertParams
from crest_train.tasks.variation import make_varied_expert, variation_rngs

SKIP_REASON = "LIBERO is not installed (uv sync --extra libero)"
TASK = "libero_object/0"


def _stub_servo(monkeypatch, value: float = 0.0) -> None:
    """``ScriptedExpert.action`` returns ``value`` on the arm dims and -1 (open) for the gripper."""
    action = np.array([value] * 6 + [-1.0])
    monkeypatch.setattr(ScriptedExpert, "action", lambda self, env: action.copy())


def test_default_expert_has_no_noise(monkeypatch):
    _stub_servo(monkeypatch, 0.3)
    expert = make_expert(TASK)
    assert expert.params.action_noise == 0.0
    np.testing.assert_array_equal(expert.action(None), [0.3] * 6 + [-1.0])


def test_vary_turns_on_demo_noise_seeded_by_the_rng(monkeypatch):
    _stub_servo(monkeypatch)
    a = make_expert(TASK, rng=variation_rngs(3)[1])
    b = make_expert(TASK, rng=variation_rngs(3)[1])
    c = make_expert(TASK, rng=variation_rngs(4)[1])
    assert a.params.action_noise == DEMO_NOISE == 0.1
    assert a.noise_seed == b.noise_seed != c.noise_seed
    seq_a = np.stack([a.action(None) for _ in range(50)])
    seq_b = np.stack([b.action(None) for _ in range(50)])
    np.testing.assert_array_equal(seq_a, seq_b)  # bitwise per seed
    assert not np.array_equal(seq_a, np.stack([c.action(None) for _ in range(50)]))
    # The arm dims carry the noise (std 0.1 about the stubbed 0), the gripper none.
    assert np.all(seq_a[:, 6] == -1.0)
    assert 0.07 < seq_a[:, :6].std() < 0.13
    expected = np.random.default_rng(a.noise_seed).normal(0.0, 0.1, (50, 6))
    np.testing.assert_array_equal(seq_a[:, :6], np.clip(expected, -1.0, 1.0))
    a.reset()  # the stream restarts
    np.testing.assert_array_equal(a.action(None), seq_a[0])


def test_noise_is_clipped_and_demo_noise_is_a_param(monkeypatch):
    _stub_servo(monkeypatch, 0.99)
    loud = make_expert(
        TASK, params=LiberoBasketExpertParams(demo_noise=0.5), rng=variation_rngs(0)[1]
    )
    seq = np.stack([loud.action(None) for _ in range(100)])
    assert seq.max() <= 1.0 and seq[:, :6].min() < 0.5
    quiet = make_expert(
        TASK, params=LiberoBasketExpertParams(demo_noise=0.0), rng=variation_rngs(0)[1]
    )
    np.testing.assert_array_equal(quiet.action(None), [0.99] * 6 + [-1.0])
    assert isinstance(quiet, LiberoBasketExpert)


def test_vary_keeps_the_earlier_draws():
    """The noise seed is drawn after the gain and height draws, which are unchanged."""
    rng = np.random.default_rng(7)
    gain, hover, depth = rng.uniform(0.8, 1.25), rng.uniform(0.8, 1.25), rng.uniform(0.8, 1.2)
    expert = make_expert(TASK, rng=np.random.default_rng(7))
    base = LiberoBasketExpertParams()
    assert expert.params.pos_gain == pytest.approx(base.pos_gain * gain)
    assert expert.params.grasp.hover == pytest.approx(base.grasp.hover * hover)
    assert expert.params.grasp_depth == pytest.approx(base.grasp_depth * depth)


# ---------------------------------------------------------------------------- with LIBERO
@pytest.fixture(scope="module")
def libero_env():
    pytest.importorskip("libero", reason=SKIP_REASON)
    from crest_train.tasks import make_env

    env = make_env(TASK)
    yield env
    env.close()


def _rollout(env, expert, seed: int, steps: int) -> tuple[np.ndarray, bool]:
    env.reset(seed)
    expert.reset()
    actions, ok = [], False
    for _ in range(steps):
        actions.append(np.asarray(expert.action(env), dtype=np.float64))
        env.step(actions[-1])
        if env.success():
            ok = True
            break
    return np.stack(actions), ok


def test_varied_episode_is_deterministic_per_seed(libero_env):
    first, _ = _rollout(libero_env, make_varied_expert(TASK, 5), 5, 40)
    again, _ = _rollout(libero_env, make_varied_expert(TASK, 5), 5, 40)
    other, _ = _rollout(libero_env, make_varied_expert(TASK, 6), 5, 40)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_varied_expert_succeeds_from_a_sampled_start(libero_env):
    actions, ok = _rollout(libero_env, make_varied_expert(TASK, 0), 0, libero_env.horizon)
    assert ok, f"no success in {len(actions)} steps"


# ------------------------------------------------------------- scripts/libero_base experts
def test_libero_base_dart_kind_relabels_with_clean_actions(monkeypatch):
    """``dart<std>``: noisy execution, the expert's clean actions as the demo's labels."""
    from types import SimpleNamespace

    from scripts.libero_base import DartFactory, expert_for_seed

    _stub_servo(monkeypatch, 0.3)
    factory = expert_for_seed(TASK, "dart0.2")
    assert isinstance(factory, DartFactory) and factory.std == 0.2
    expert = factory(4)
    expert.reset()
    executed = np.stack([expert.action(None) for _ in range(20)])
    assert np.all(executed[:, 6] == -1.0) and executed[:, :6].std() > 0.1
    again = factory(4)
    np.testing.assert_array_equal(np.stack([again.action(None) for _ in range(20)]), executed)
    demo = SimpleNamespace(name="demo_0", actions=executed, attrs={"seed": 4})
    factory.relabel([demo])
    np.testing.assert_array_equal(demo.actions, np.tile([0.3] * 6 + [-1.0], (20, 1)))
    assert demo.attrs["labels"] == "clean"
    assert expert_for_seed(TASK, "default") is None
    with pytest.raises(ValueError, match="unknown kind"):
        expert_for_seed(TASK, "dagger")
