"""The fast step path (``envs.fast_step``) is bitwise the stock robosuite substep loop."""

import mujoco
import numpy as np
import pytest

from crest_train.envs.robosuite_env import RobosuiteEnv
from crest_train.tasks import TASKS, make_env

STEPS = 150
SEEDS = (3, 17)
UPDATE_ATTRS = (  # what Controller.update writes
    "ee_pos",
    "ee_ori_mat",
    "ee_pos_vel",
    "ee_ori_vel",
    "joint_pos",
    "joint_vel",
    "J_pos",
    "J_ori",
    "J_full",
    "mass_matrix",
)


def integration_state(env: RobosuiteEnv) -> np.ndarray:
    """MuJoCo's full integration state: time, qpos, qvel, act, ctrl, applied forces, warm start."""
    model, data = env._mj()
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


def assert_same_step(fast: RobosuiteEnv, stock: RobosuiteEnv, obs_f, obs_s, where: str) -> None:
    assert np.array_equal(integration_state(fast), integration_state(stock)), where
    assert obs_f.keys() == obs_s.keys(), where
    for key in obs_f:
        assert np.array_equal(obs_f[key], obs_s[key]), f"{key} differs, {where}"
    assert fast.success() == stock.success(), where
    extras_f, extras_s = fast._get_extras(), stock._get_extras()
    assert extras_f.keys() == extras_s.keys(), where
    for key in extras_f:
        assert np.array_equal(extras_f[key], extras_s[key], equal_nan=True), f"{key}, {where}"


def run_pair(fast, stock, actions, where: str) -> None:
    for t, action in enumerate(actions):
        obs_f, obs_s = fast.step(action), stock.step(action)
        assert_same_step(fast, stock, obs_f, obs_s, f"{where}, step {t}")


def check_against_stock(task: str, seeds, mixed_actions) -> None:
    """150 steps from each seed, then from a mid-episode snapshot of the first (recompiled
    model), fast and stock side by side, every step bitwise."""
    from crest_train.envs.fast_step import supported

    fast, stock = make_env(task), make_env(task, fast_step=False)
    try:
        assert fast.fast_step and not stock.fast_step and supported(fast.env)
        snapshot = None
        for i, seed in enumerate(seeds):
            obs_f, obs_s = fast.reset(seed), stock.reset(seed)
            assert_same_step(fast, stock, obs_f, obs_s, f"{task} seed {seed} reset")
            actions = mixed_actions(seed % 1000, STEPS)
            run_pair(fast, stock, actions[:60], f"{task} seed {seed}")
            if i == 0:
                snapshot = stock.snapshot()  # mid-episode, from the stock env
            run_pair(fast, stock, actions[60:], f"{task} seed {seed}")
        obs_f, obs_s = fast.restore(snapshot), stock.restore(snapshot)
        assert_same_step(fast, stock, obs_f, obs_s, f"{task} restore")
        run_pair(fast, stock, mixed_actions(99, STEPS), f"{task} restored")
    finally:
        fast.close()
        stock.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS.known())
def test_fast_step_is_bitwise_stock(task, mixed_actions):
    """150 steps from two seeds, then from a snapshot of another episode (recompiled model)."""
    check_against_stock(task, SEEDS, mixed_actions)


def test_update_controller_matches_robosuite_update(lift_env, mixed_actions):
    """The forward-free kinematics read gives robosuite's values in robosuite's memory layouts."""
    lift_env.reset(5)
    for action in mixed_actions(5, 20):
        lift_env.step(action)
    controller = lift_env.robot.controller
    lift_env.sim.forward()
    controller.update(force=True)
    expected = {a: np.array(getattr(controller, a), order="K") for a in UPDATE_ATTRS}
    layouts = {a: getattr(controller, a).strides for a in UPDATE_ATTRS}
    for attr in UPDATE_ATTRS:
        setattr(controller, attr, None)
    cache = lift_env._fast_stepper._cache
    cache.update_controller(controller)
    assert controller.new_update is False
    for attr, value in expected.items():
        got = getattr(controller, attr)
        assert np.array_equal(got, value), attr
        assert got.dtype == value.dtype and got.strides == layouts[attr], attr
        assert got.flags.c_contiguous == value.flags.c_contiguous, attr
        assert got.flags.f_contiguous == value.flags.f_contiguous, attr


def test_bad_state_steps_like_stock(mixed_actions):
    """A NaN velocity (MuJoCo resets the data) takes the stock order, so the results agree."""
    fast, stock = make_env("lift"), make_env("lift", fast_step=False)
    try:
        for env in (fast, stock):
            env.reset(8)
            for action in mixed_actions(8, 5):
                env.step(action)
            env.sim.data.qvel[3] = np.nan
        run_pair(fast, stock, mixed_actions(9, 5), "after NaN qvel")
    finally:
        fast.close()
        stock.close()


def test_rk4_model_falls_back_to_stock(mixed_actions):
    """mj_step2 has no RK4: the fast path declines and the env steps stock."""
    fast, stock = make_env("lift"), make_env("lift", fast_step=False)
    try:
        for env in (fast, stock):
            env.reset(4)
            env.sim.model._model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        assert fast._fast_stepper.substeps(fast.env, np.zeros(7)) is False  # nothing ran
        fast.restore(stock.snapshot())
        run_pair(fast, stock, mixed_actions(4, 5), "rk4")
    finally:
        fast.close()
        stock.close()


def test_stock_flag_skips_fast_path(monkeypatch, mixed_actions):
    env = make_env("lift", fast_step=False)
    try:
        calls = []
        monkeypatch.setattr(env._fast_stepper, "substeps", lambda *a: calls.append(a) or True)
        env.reset(1)
        env.step(mixed_actions(1, 1)[0])
        assert calls == []
        assert "fast_step" not in env.env_args()["env_kwargs"]
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["libero_object/0", "libero_10/0"])
def test_fast_step_is_bitwise_stock_on_libero(task, mixed_actions):
    """LIBERO (its ``_pre_action`` only calls robosuite's): official and sampled starts, a
    restore, 150 steps each, bitwise the stock loop (``_post_process`` included)."""
    pytest.importorskip("libero", reason="LIBERO not installed: uv sync --extra libero")
    from crest_train.envs.libero_env import official_seed

    check_against_stock(task, (official_seed(3), 17), mixed_actions)
