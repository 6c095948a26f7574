"""Perturbation families and their fidelity measurements on the real simulator."""

import numpy as np
import pytest

from crest_train.states.fidelity import FIDELITY_KEYS, capture, measure_change, no_change
from crest_train.states.perturbations import BUILTIN, PERTURBATIONS
from crest_train.states.perturbations import controller_realized as cr_module
from crest_train.tasks import make_env, make_expert

FAMILIES = PERTURBATIONS.known()
INJECTIONS = ("robot_joint", "object_xy", "start")  # direct qpos writes: sigma 0 is a no-op


@pytest.fixture(scope="module")
def lift():
    """A lift env and a mid-approach snapshot (cube resting on the table, in contact)."""
    env = make_env("lift")
    env.reset(seed=0)
    expert = make_expert("lift")
    expert.reset()
    for _ in range(25):
        env.step(expert.action(env))
    return env, env.snapshot()


@pytest.fixture(scope="module")
def stack():
    env = make_env("stack")
    env.reset(seed=0)
    return env, env.snapshot()


def _apply(env, state, family, sigma, seed):
    env.restore(state)
    return PERTURBATIONS.get(family)(env, sigma, np.random.default_rng(seed))


def _object_xy_mask(env):
    model = env.sim.model._model
    mask = np.zeros(model.nq, dtype=bool)
    for name in env.object_joints:
        adr = int(model.joint(name).qposadr[0])
        mask[adr : adr + 2] = True
    return mask


def test_registry_holds_the_builtin_families_and_a_miss_lists_them():
    assert set(BUILTIN) <= set(FAMILIES)
    with pytest.raises(ValueError, match="unknown perturbation family 'nope'; known: action_"):
        PERTURBATIONS.get("nope")


@pytest.mark.parametrize("family", FAMILIES)
def test_seeded_and_measured(lift, family):
    env, state = lift
    m = _apply(env, state, family, 0.03, 7)
    q1 = env.qpos()
    assert set(FIDELITY_KEYS) <= set(m)
    assert all(np.isfinite(float(v)) for v in m.values())
    _apply(env, state, family, 0.03, 7)
    assert np.array_equal(env.qpos(), q1)  # same seed: bitwise the same perturbed state
    _apply(env, state, family, 0.03, 8)
    assert not np.array_equal(env.qpos(), q1)
    assert m["joint_limit_violations"] == 0 and m["contacts_before"] > 0


@pytest.mark.parametrize("family", INJECTIONS)
def test_sigma_zero_is_no_change(lift, family):
    env, state = lift
    env.restore(state)
    q0, v0 = env.qpos(), env.sim.data.qvel.copy()
    m = PERTURBATIONS.get(family)(env, 0.0, np.random.default_rng(3))
    assert np.array_equal(env.qpos(), q0) and np.array_equal(env.sim.data.qvel, v0)
    for key in ("qpos_l2", "other_qpos_l2", "qvel_l2", "ctrl_l2", "eef_shift"):
        assert m[key] == 0.0
    assert m["contacts_before"] == m["contacts_after"]


@pytest.mark.parametrize("family", ("robot_joint", "start"))
def test_joint_injection_touches_only_arm_qpos(lift, family):
    env, state = lift
    env.restore(state)
    before = capture(env)
    m = PERTURBATIONS.get(family)(env, 0.03, np.random.default_rng(0))
    dq = env.qpos() - before.qpos
    arm = np.asarray(env.arm_qpos_indices)
    other = np.setdiff1d(np.arange(dq.size), arm)
    assert np.all(dq[arm] != 0) and np.all(dq[other] == 0)
    assert np.array_equal(env.sim.data.qvel, before.qvel)
    assert np.array_equal(env.sim.data.ctrl, before.ctrl)
    z = np.random.default_rng(0).standard_normal(7)
    assert m["qpos_l2"] == pytest.approx(np.linalg.norm(0.03 * z), rel=1e-12)
    assert m["other_qpos_l2"] == m["qvel_l2"] == m["ctrl_l2"] == 0.0
    assert m["eef_shift"] == pytest.approx(np.linalg.norm(env.eef_pos() - before.eef))
    assert 0 < m["eef_shift"] < 0.2


@pytest.mark.parametrize("task", ("lift", "stack"))
def test_object_xy_touches_only_object_xy(lift, stack, task):
    env, state = {"lift": lift, "stack": stack}[task]
    env.restore(state)
    q0, v0 = env.qpos(), env.sim.data.qvel.copy()
    m = PERTURBATIONS.get("object_xy")(env, 0.03, np.random.default_rng(5))
    dq = env.qpos() - q0
    mask = _object_xy_mask(env)
    assert mask.sum() == 2 * len(env.object_joints)
    assert np.all(dq[mask] != 0) and np.all(dq[~mask] == 0)
    assert np.array_equal(env.sim.data.qvel, v0)
    z = np.random.default_rng(5).standard_normal((len(env.object_joints), 2))
    assert np.allclose(dq[mask], (0.03 * z).ravel(), rtol=0, atol=1e-12)
    assert m["object_xy_l2"] == pytest.approx(np.linalg.norm(0.03 * z), rel=1e-9)
    assert m["other_qpos_l2"] == pytest.approx(m["object_xy_l2"])
    assert m["qpos_l2"] == m["qvel_l2"] == m["eef_shift"] == 0.0
    if task == "lift":  # one object: the hand computation the brief spells out
        z1 = np.random.default_rng(5).standard_normal(2)
        assert m["object_xy_l2"] == pytest.approx(np.linalg.norm(0.03 * z1), rel=1e-9)


def test_object_xy_rejects_door():
    env = make_env("door")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"object_xy.*door"):
            PERTURBATIONS.get("object_xy")(env, 0.03, np.random.default_rng(0))
    finally:
        env.close()


@pytest.mark.parametrize("family", ("robot_joint", "object_xy"))
def test_same_direction_at_every_sigma(lift, family):
    env, state = lift
    env.restore(state)
    q0 = env.qpos()
    small = _apply(env, state, family, 0.02, 11)
    dq_small = env.qpos() - q0
    large = _apply(env, state, family, 0.05, 11)
    dq_large = env.qpos() - q0
    assert np.allclose(dq_large, 2.5 * dq_small, rtol=0, atol=1e-12)
    key = "qpos_l2" if family == "robot_joint" else "object_xy_l2"
    assert large[key] / small[key] == pytest.approx(2.5, rel=1e-9)


def test_controller_realized_reaches_target(lift):
    env, state = lift
    env.restore(state)
    t0 = env.env.timestep
    q0 = env.qpos()
    m = PERTURBATIONS.get("controller_realized")(env, 0.03, np.random.default_rng(0))
    k = cr_module.HANDOFF_STEPS
    assert m["handoff_steps"] == k and env.env.timestep == t0 + k
    arm = np.asarray(env.arm_qpos_indices)
    q_target = q0[arm] + 0.03 * np.random.default_rng(0).standard_normal(7)
    assert m["target_l2"] == pytest.approx(np.linalg.norm(q_target - q0[arm]))
    assert m["residual_l2"] == pytest.approx(np.linalg.norm(env.qpos()[arm] - q_target))
    assert m["qpos_l2"] == pytest.approx(np.linalg.norm(env.qpos()[arm] - q0[arm]))
    assert m["residual_l2"] < m["qpos_l2"]  # ends nearer q* than where it started from q
    assert m["eef_residual"] < 0.25 * m["target_eef_shift"]
    assert m["qvel_l2"] > 0 and m["ctrl_l2"] > 0  # consistent dynamics at hand-off


def test_action_noise_is_one_noisy_expert_step(lift):
    env, state = lift
    env.restore(state)
    t0 = env.env.timestep
    m = PERTURBATIONS.get("action_noise")(env, 0.03, np.random.default_rng(4))
    assert m["handoff_steps"] == 1 and env.env.timestep == t0 + 1
    q1 = env.qpos()
    # by hand: the expert's action plus sigma z on the arm dims, one step
    env.restore(state)
    expert = make_expert("lift")
    expert.reset()
    action = np.asarray(expert.action(env), dtype=np.float64)
    noise = 0.03 * np.random.default_rng(4).standard_normal(6)
    clean = action[:6].copy()
    action[:6] = np.clip(clean + noise, -1, 1)
    env.step(action)
    assert np.array_equal(env.qpos(), q1)
    assert m["action_noise_l2"] == pytest.approx(np.linalg.norm(action[:6] - clean))
    assert m["qvel_l2"] > 0 and m["qpos_l2"] > 0


def test_measure_change_on_snapshots_and_limits(lift):
    env, state = lift
    env.restore(state)
    assert no_change(env)["qpos_l2"] == 0.0
    m = PERTURBATIONS.get("robot_joint")(env, 0.03, np.random.default_rng(0))
    after = env.snapshot()
    # snapshots are measured on a scratch MjData: same numbers as the live captures
    assert measure_change(env, state, after) == pytest.approx(m)
    assert np.array_equal(env.qpos(), after.flat[1 : 1 + env.qpos().size])
    # one arm joint pushed 0.1 rad past its upper bound: one violation, margin -0.1
    env.restore(state)
    before = capture(env)
    model = env.sim.model._model
    adr = int(np.asarray(env.arm_qpos_indices)[3])
    (jid,) = np.flatnonzero(np.asarray(model.jnt_qposadr) == adr)
    q = env.qpos()
    q[adr] = model.jnt_range[jid][1] + 0.1
    env.set_qpos(q)
    m = measure_change(env, before)
    assert m["joint_limit_violations"] == 1
    assert m["joint_limit_margin"] == pytest.approx(-0.1)
