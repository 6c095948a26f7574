import json
import subprocess
import sys

import numpy as np
import pytest

from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.envs.robosuite_env import RobosuiteEnv
from crest_train.tasks import TASKS, make_env

PREFIX, SUFFIX = 40, 150


def full_state(env: RobosuiteEnv) -> np.ndarray:
    return env.snapshot().mujoco


def rollout(env: RobosuiteEnv, actions: np.ndarray) -> list[tuple[np.ndarray, dict]]:
    return [(full_state(env), obs) for obs in (env.step(a) for a in actions)]


def assert_same(ref, got) -> None:
    for t, ((s_ref, o_ref), (s_got, o_got)) in enumerate(zip(ref, got, strict=True)):
        assert np.array_equal(s_ref, s_got), f"MuJoCo state differs at step {t}"
        for key in (STATE_KEY, ENV_STATE_KEY):
            assert np.array_equal(o_ref[key], o_got[key]), f"{key} differs at step {t}"


@pytest.fixture(scope="module")
def recorded(lift_env, mixed_actions):
    """Prefix, snapshot, then the reference continuation of the never-stopped env."""
    actions = mixed_actions(0, PREFIX + SUFFIX)
    lift_env.reset(11)
    for a in actions[:PREFIX]:
        lift_env.step(a)
    snap = lift_env.snapshot()
    return snap, actions[PREFIX:], rollout(lift_env, actions[PREFIX:])


def test_restore_same_env_is_bitwise(lift_env, recorded):
    snap, suffix, reference = recorded
    lift_env.restore(snap)
    assert_same(reference, rollout(lift_env, suffix))


def test_restore_fresh_env_other_seed_is_bitwise(recorded):
    snap, suffix, reference = recorded
    fresh = make_env("lift")
    fresh.reset(12345)
    assert fresh.model_xml() != snap.model_xml  # the cube size differs: restore must recompile
    fresh.restore(snap)
    assert fresh.model_xml() == snap.model_xml
    assert_same(reference, rollout(fresh, suffix))
    fresh.close()


def test_plain_flat_state_restore_is_not_bitwise(lift_env, recorded):
    """Negative control: MuJoCo qpos/qvel alone miss warm-start and controller/gripper memory."""
    snap, suffix, reference = recorded
    lift_env.restore(snap)
    for a in suffix[:30]:
        lift_env.step(a)  # move the hidden state (gripper integral, goals, warm-start) on
    lift_env.sim.set_state_from_flattened(snap.flat)
    lift_env.sim.forward()
    got = rollout(lift_env, suffix)
    assert not all(np.array_equal(r[0], g[0]) for r, g in zip(reference, got, strict=True))


def test_restore_right_after_reset_is_bitwise(lift_env, mixed_actions):
    """Right after a reset the controller still uses kinematics cached before the cube was
    placed (new_update is False); restore must reproduce that too."""
    actions = mixed_actions(3, 25)
    lift_env.reset(5)
    snap = lift_env.snapshot()
    reference = rollout(lift_env, actions)
    other = make_env("lift")
    other.reset(6)
    other.restore(snap)
    assert_same(reference, rollout(other, actions))
    other.close()


def test_reset_seed_deterministic_across_envs(lift_env, mixed_actions):
    a, b = lift_env, make_env("lift")
    actions = mixed_actions(1, 20)
    a.reset(7)
    ref_snap = a.snapshot()
    ref = rollout(a, actions)
    b.reset(3)
    rollout(b, actions[:5])
    for _ in range(2):  # first a hard reset, then the cached-snapshot path
        b.reset(7)
        snap = b.snapshot()
        assert snap.model_xml == ref_snap.model_xml
        assert np.array_equal(snap.mujoco, ref_snap.mujoco)
        assert snap.extras.keys() == ref_snap.extras.keys()
        for key, value in ref_snap.extras.items():
            assert np.array_equal(snap.extras[key], value), key
        assert_same(ref, rollout(b, actions))
    b.reset(8)
    assert not np.array_equal(b.snapshot().mujoco, ref_snap.mujoco)
    b.close()


def test_reset_seed_deterministic_across_processes(lift_env):
    code = (
        "import json, hashlib\n"
        "from crest_train.tasks import make_env\n"
        "s = make_env('lift'); s.reset(3); s = s.snapshot()\n"
        "print(json.dumps([hashlib.sha256(s.mujoco.tobytes()).hexdigest(),"
        " hashlib.sha256(s.model_xml.encode()).hexdigest()]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    child = json.loads(out.stdout.strip().splitlines()[-1])
    import hashlib

    lift_env.reset(3)
    snap = lift_env.snapshot()
    assert child == [
        hashlib.sha256(snap.mujoco.tobytes()).hexdigest(),
        hashlib.sha256(snap.model_xml.encode()).hexdigest(),
    ]


def test_step_obs_equals_observation(lift_env, mixed_actions):
    lift_env.reset(2)
    for a in mixed_actions(2, 30):
        obs = lift_env.step(a)
        again = lift_env.observation()
        for key in (STATE_KEY, ENV_STATE_KEY):
            assert obs[key].dtype == np.float32
            assert np.array_equal(obs[key], again[key])
    assert obs[STATE_KEY].shape == (9,) and obs[ENV_STATE_KEY].shape == (10,)
    # the obs is of the current state, not robosuite's one-substep-stale sample
    assert np.allclose(obs[STATE_KEY][:3], lift_env.eef_pos(), atol=1e-6)
    cube = lift_env.sim.data.body_xpos[lift_env.env.cube_body_id]
    assert np.allclose(obs[ENV_STATE_KEY][:3], cube, atol=1e-6)
    assert np.allclose(obs[ENV_STATE_KEY][7:], lift_env.eef_pos() - cube, atol=1e-6)


@pytest.mark.parametrize("task", TASKS.known())
def test_restore_every_task_is_bitwise(task, mixed_actions):
    """Per task: 150-step continuation after a 40-step prefix, in the same env and in a fresh
    env reset to another seed (Door's placement lives in ``model.body_pos``, not the XML)."""
    env = make_env(task)
    actions = mixed_actions(5, PREFIX + SUFFIX)
    env.reset(21)
    for a in actions[:PREFIX]:
        env.step(a)
    snap = env.snapshot()
    reference = rollout(env, actions[PREFIX:])
    env.restore(snap)
    assert_same(reference, rollout(env, actions[PREFIX:]))
    env.close()
    fresh = make_env(task)
    fresh.reset(4321)
    if task == "door":
        assert not np.array_equal(fresh.sim.model.body_pos, snap.extras["model.body_pos"])
    fresh.restore(snap)
    assert_same(reference, rollout(fresh, actions[PREFIX:]))
    fresh.close()
