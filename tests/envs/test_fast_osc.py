"""The faster OSC path (``envs.fast_osc``, ``task.fast_osc``): rounding-only agreement with the
exact fast step, the fall-backs, the config switch, and the McNemar statistic of its benchmark.

The benchmark (``benchmarks/osc_agreement.py``) measures 1,000 states and 200+ paired rollouts;
these tests check a few states per task.
"""

import importlib.util
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from crest_train.tasks import make_env

QPOS_TOL = 1e-9
"""The issue's per-step agreement target (|qpos diff| after one control step)."""
BUILTIN = ("lift", "stack", "pick_place_can", "door")
LIBERO = ("libero_object/0", "libero_10/0")
N_STATES = 4
STEPS_BEFORE = 12


def _states(env, seed: int, mixed_actions) -> list:
    """``N_STATES`` snapshots along a random-action episode from ``reset(seed)``."""
    env.reset(seed)
    states = []
    for t, action in enumerate(mixed_actions(seed, N_STATES * STEPS_BEFORE)):
        env.step(action)
        if t % STEPS_BEFORE == STEPS_BEFORE - 1:
            states.append(env.snapshot())
    assert len(states) == N_STATES
    return states


def _one_step_diffs(task: str, mixed_actions, seed: int = 7) -> tuple[list[float], object]:
    """|qpos| differences after one step from each state, and the fused env's stepper."""
    exact, fused = make_env(task), make_env(task, fast_osc=True)
    try:
        assert fused.fast_osc and not exact.fast_osc
        diffs = []
        for i, state in enumerate(_states(exact, seed, mixed_actions)):
            action = mixed_actions(100 + i, 1)[0]
            exact.restore(state)
            fused.restore(state)
            exact.step(action)
            fused.step(action)
            diffs.append(float(np.max(np.abs(exact.qpos() - fused.qpos()))))
            extras_e, extras_f = exact._get_extras(), fused._get_extras()
            assert extras_e.keys() == extras_f.keys()
            for key in extras_e:  # robosuite's internals: equal up to rounding
                np.testing.assert_allclose(extras_f[key], extras_e[key], rtol=0, atol=1e-6)
        return diffs, fused._fast_stepper
    finally:
        exact.close()
        fused.close()


@pytest.mark.parametrize("task", BUILTIN)
def test_fused_step_agrees_with_exact(task, mixed_actions):
    """One control step from a few mid-episode states: qpos within 1e-9 of the exact path."""
    diffs, stepper = _one_step_diffs(task, mixed_actions)
    assert len(diffs) == N_STATES
    assert max(diffs) <= QPOS_TOL, diffs
    assert stepper.fused_substeps >= N_STATES * 24  # it ran (substeps 2..25 at least)
    assert stepper.declined_substeps == 0


@pytest.mark.slow
@pytest.mark.parametrize("task", LIBERO)
def test_fused_step_agrees_with_exact_on_libero(task, mixed_actions):
    pytest.importorskip("libero", reason="LIBERO not installed: uv sync --extra libero")
    diffs, stepper = _one_step_diffs(task, mixed_actions)
    assert len(diffs) == N_STATES
    assert max(diffs) <= QPOS_TOL, diffs
    assert stepper.fused_substeps >= N_STATES * 24


def test_first_step_after_reset_broadcasts_the_gripper(mixed_actions):
    """A reset leaves the Panda's ``current_action`` at (1,) (``zeros(dof)``), which robosuite
    broadcasts to its two fingers; fused from there, with fresh kinematics, it agrees."""
    exact, fused = make_env("lift"), make_env("lift", fast_osc=True)
    try:
        exact.reset(4)
        assert exact.robot.gripper.current_action.shape == (1,)
        exact.set_qpos(exact.qpos())  # kinematics refreshed: the policy substep runs fused
        assert exact.robot.controller.new_update
        start = exact.snapshot()
        fused.restore(start)
        action = mixed_actions(4, 1)[0]
        exact.step(action)
        fused.step(action)
        assert fused._fast_stepper.fused_substeps == 25
        assert np.max(np.abs(exact.qpos() - fused.qpos())) <= QPOS_TOL
        grip_exact, grip_fused = (
            exact.robot.gripper.current_action,
            fused.robot.gripper.current_action,
        )
        assert np.array_equal(grip_exact, grip_fused)
    finally:
        exact.close()
        fused.close()


def test_fused_torques_match_robosuite_controller(lift_env, mixed_actions):
    """The kernel's torques at one state against robosuite's ``run_controller`` (rounding)."""
    from crest_train.envs import fast_osc

    env = lift_env
    env.reset(2)
    for action in mixed_actions(2, 15):
        env.step(action)
    controller, robot = env.robot.controller, env.robot
    env.sim.forward()
    controller.update(force=True)
    expected = controller.run_controller()
    expected_clipped = np.clip(expected, *robot.torque_limits)
    cache = env._fast_stepper._cache
    plan = cache.fused_plan()
    grip = np.array(robot.gripper.current_action, dtype=np.float64)
    ctrl = env.sim.data.ctrl.copy()
    par = plan.params(cache, controller, np.zeros(len(grip)))
    status = fast_osc.osc_substep(*plan.data_args, *plan.site_args, par, grip, ctrl, plan.out)
    assert status == 0
    n = plan.n
    np.testing.assert_allclose(plan.out[:n], expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(plan.out[n:], expected_clipped, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(ctrl[cache.arm_actuators], plan.out[n:])


def _run_pair(a, b, actions) -> None:
    for action in actions:
        obs_a, obs_b = a.step(action), b.step(action)
        for key in obs_a:
            assert np.array_equal(obs_a[key], obs_b[key]), key


def test_declined_substeps_are_bitwise_exact(monkeypatch, mixed_actions):
    """Every substep the kernel declines runs robosuite's controller: bitwise the exact path."""
    from crest_train.envs import fast_osc

    calls = []

    def decline(*args):
        calls.append(1)
        return 1

    monkeypatch.setattr(fast_osc, "osc_substep", decline)
    exact, fused = make_env("lift"), make_env("lift", fast_osc=True)
    try:
        for env in (exact, fused):
            env.reset(11)
        _run_pair(exact, fused, mixed_actions(11, 8))
        assert len(calls) >= 8 * 24  # every substep 2..25, and the policy substeps it tried
        assert fused._fast_stepper.declined_substeps == len(calls)
        assert fused._fast_stepper.fused_substeps == 0
        assert np.array_equal(exact.flat_state(), fused.flat_state())
    finally:
        exact.close()
        fused.close()


def test_non_panda_gripper_falls_back_to_exact(mixed_actions):
    """A gripper whose ``format_action`` is not fused: the env steps the exact way."""
    from crest_train.envs import fast_step

    kw = {"gripper_types": "Robotiq85Gripper"}
    exact, fused = make_env("lift", **kw), make_env("lift", fast_osc=True, **kw)
    try:
        assert not fast_step.fused_supported(fused.env)
        for env in (exact, fused):
            env.reset(5)
        _run_pair(exact, fused, mixed_actions(5, 6))
        assert fused._fast_stepper._cache.fused_plan() is None
        assert np.array_equal(exact.flat_state(), fused.flat_state())
    finally:
        exact.close()
        fused.close()


def test_stock_loop_ignores_fast_osc(mixed_actions):
    """``fast_step=False`` runs robosuite's loop whatever ``fast_osc`` says (the config refuses
    the pair; a direct env still steps stock)."""
    stock = make_env("lift", fast_step=False)
    both = make_env("lift", fast_step=False, fast_osc=True)
    try:
        for env in (stock, both):
            env.reset(3)
        _run_pair(stock, both, mixed_actions(3, 4))
        assert both._fast_stepper._cache is None  # the fast stepper never ran
    finally:
        stock.close()
        both.close()


def test_bad_state_takes_the_stock_order(mixed_actions):
    """A NaN velocity (MuJoCo resets the data): the fused path neither raises nor drifts."""
    exact, fused = make_env("lift"), make_env("lift", fast_osc=True)
    try:
        for env in (exact, fused):
            env.reset(8)
            for action in mixed_actions(8, 3):
                env.step(action)
            env.sim.data.qvel[3] = np.nan
        for action in mixed_actions(9, 3):
            exact.step(action)
            fused.step(action)
            assert np.max(np.abs(exact.qpos() - fused.qpos())) <= QPOS_TOL
    finally:
        exact.close()
        fused.close()


def test_fast_osc_is_not_in_env_args():
    env = make_env("lift", fast_osc=True)
    try:
        assert env.fast_osc
        assert "fast_osc" not in env.env_args()["env_kwargs"]
    finally:
        env.close()


# --------------------------------------------------------------------------- the config switch
def test_config_switch_reaches_the_env(tmp_path):
    """``task.fast_osc=true`` composes, checks against ``fast_step``, and builds fused envs."""
    from hydra import compose, initialize_config_dir

    import crest_train
    from crest_train.app import Runner
    from crest_train.plugins import register_configs
    from crest_train.plugins import validated as to_config

    register_configs()
    conf = Path(crest_train.__file__).parent / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = to_config(compose(config_name="config", overrides=["task.fast_osc=true"]))
        with pytest.raises(ValueError, match="task.fast_osc: needs task.fast_step=true"):
            to_config(
                compose(
                    config_name="config",
                    overrides=["task.fast_osc=true", "task.fast_step=false"],
                )
            )
    assert cfg.task.fast_osc and cfg.task.name == "lift"
    app = Runner(cfg, tmp_path)
    env = app.tasks["lift"].make_env()
    state_env = app.tasks["lift"].make_state_env()
    try:
        assert env.fast_osc and env.fast_step and state_env.fast_osc
    finally:
        env.close()
        state_env.close()
    default = Runner(replace(cfg, task=replace(cfg.task, fast_osc=False)), tmp_path / "other")
    env = default.tasks["lift"].make_env()
    try:
        assert not env.fast_osc
    finally:
        env.close()


def test_make_task_env_passes_fast_osc():
    from crest_train.taskrun import make_task_env

    env = make_task_env("lift", 0, fast_osc=True)
    try:
        assert env.fast_osc
    finally:
        env.close()


def test_fast_osc_enters_the_config_hash_only_when_on():
    """Other rounding, other rows: a fused run is another identity; the default keeps its hash."""
    from crest_train.config import Config
    from crest_train.provenance import config_hash, identity_fields

    base = Config()
    on = replace(base, task=replace(base.task, fast_osc=True))
    assert "fast_osc" not in identity_fields(asdict(base))["task"]
    assert config_hash(on) != config_hash(base)
    assert identity_fields(asdict(on))["task"]["fast_osc"] is True


# --------------------------------------------------------------------------- the statistic
def _benchmark():
    path = Path(__file__).parents[2] / "benchmarks" / "osc_agreement.py"
    spec = importlib.util.spec_from_file_location("osc_agreement", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "b,c,expected",
    [
        (0, 0, 1.0),  # no discordant pair
        (0, 6, 2 / 64),  # 2 * C(6,0) / 2^6
        (1, 5, 2 * 7 / 64),  # 2 * (C(6,0) + C(6,1)) / 2^6 = 0.21875
        (5, 1, 2 * 7 / 64),  # symmetric
        (2, 10, 2 * 79 / 4096),  # 2 * (1 + 12 + 66) / 2^12 = 0.03857421875
        (3, 3, 1.0),  # 2 * 42/64 > 1: capped
        (0, 1, 1.0),  # one discordant pair: 2 * 1/2
    ],
)
def test_mcnemar_exact_p_hand_computed(b, c, expected):
    assert _benchmark().mcnemar_exact_p(b, c) == pytest.approx(expected, rel=1e-12)


def test_mcnemar_rejects_negative_counts():
    with pytest.raises(ValueError, match="counts must be >= 0"):
        _benchmark().mcnemar_exact_p(-1, 2)
