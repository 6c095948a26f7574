import numpy as np
import pytest

from crest_train.datasets.generate import record_expert_demo
from crest_train.states.candidates import build_candidates
from crest_train.states.corrective import DemoTrackingExpert
from crest_train.states.perturbations.robot_joint import robot_joint
from crest_train.tasks import make_expert


@pytest.fixture(scope="module")
def lift_demo_cands(lift_env):
    demo = record_expert_demo(lift_env, make_expert("lift"), seed=0, name="demo_0")
    assert demo is not None
    cands = build_candidates(lift_env, [demo], [0.25, 0.5, 0.75], progress=False)
    return demo, cands


def test_follows_demo_exactly_when_on_it(lift_env, lift_demo_cands):
    demo, cands = lift_demo_cands
    expert = DemoTrackingExpert(demo)
    for c in cands:
        lift_env.restore(c.state)
        expert.track(demo, c.k)
        actions = []
        for _ in range(c.remaining):
            actions.append(expert.action(lift_env))
            lift_env.step(actions[-1])
        assert expert.mode == "replay" and expert.servo_steps == 0
        np.testing.assert_array_equal(np.stack(actions), demo.actions[c.k :])
        assert lift_env.success()


def test_recovers_from_small_joint_perturbation(lift_env, lift_demo_cands):
    demo, cands = lift_demo_cands
    cand = cands[1]  # tau 0.5
    expert = DemoTrackingExpert(demo)
    wins = 0
    for seed in range(3):
        lift_env.restore(cand.state)
        info = robot_joint(lift_env, 0.01, np.random.default_rng(seed))
        assert info["eef_shift"] > 0.0
        expert.track(demo, cand.k)
        for _ in range(cand.remaining + 40):
            action = expert.action(lift_env)
            assert action.shape == (7,) and np.all(np.abs(action) <= 1.0)
            lift_env.step(action)
            if lift_env.success():
                wins += 1
                break
    assert wins >= 2


def test_dagger_label_servos_toward_demo(lift_env, lift_demo_cands):
    demo, cands = lift_demo_cands
    cand = cands[0]
    expert = DemoTrackingExpert(demo, k_start=cand.k)
    lift_env.restore(cand.state)
    robot_joint(lift_env, 0.03, np.random.default_rng(0))
    label = expert.label(lift_env)
    assert label.shape == (7,) and np.all(np.abs(label) <= 1.0)
    assert expert.mode == "servo"
    target = expert.poses(lift_env).pos[min(expert.progress + expert.params.lookahead, demo.length)]
    # the position part points toward the lookahead pose
    assert float(np.dot(label[:3], target - lift_env.eef_pos())) > 0.0
