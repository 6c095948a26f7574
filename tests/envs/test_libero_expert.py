"""The LIBERO basket expert (``tasks.libero.basket``) and its registration.

Geometry helpers and the registry run without LIBERO; the per-task episodes (one official
start each, success within OFT's step limit) skip when ``libero`` is not importable.
"""

import numpy as np
import pytest

from crest_train.tasks import SUITES, has_expert, make_env, make_expert
from crest_train.tasks.libero import BASKET_TASKS
from crest_train.tasks.libero.basket import (
    HAND_HALF,
    LiberoBasketExpert,
    ObjectBox,
    _Basket,
    clearance,
    turn,
)

SKIP_REASON = "LIBERO is not installed (uv sync --extra libero)"


# ---------------------------------------------------------------------------- no LIBERO needed
def test_registered_for_the_basket_tasks_only():
    in_suites = {t for name, suite in SUITES.items() if name.startswith("libero") for t in suite}
    assert in_suites == set(BASKET_TASKS) and len(BASKET_TASKS) == 13
    assert isinstance(make_expert("libero_object/3"), LiberoBasketExpert)
    assert has_expert("libero_10/7") and has_expert("lift")
    assert not has_expert("libero_10/2")  # turn on the stove: no expert
    with pytest.raises(ValueError, match="no expert for task 'libero_10/2'"):
        make_expert("libero_10/2")


def test_turn_prefers_the_short_way_unless_the_wrist_is_near_its_limit():
    assert turn(0.3, q7=0.0, wrist_range=2.5) == pytest.approx(0.3)
    assert turn(0.3 + np.pi, q7=0.0, wrist_range=2.5) == pytest.approx(0.3)  # modulo pi
    # A quarter turn either way: the one leaving the last joint nearer 0.
    assert turn(np.pi / 2, q7=1.0, wrist_range=2.5) == pytest.approx(np.pi / 2)
    assert turn(np.pi / 2, q7=-1.0, wrist_range=2.5) == pytest.approx(-np.pi / 2)
    # The short way would push q7 (which moves by about -turn) past the range: go round.
    assert turn(-0.5, q7=2.3, wrist_range=2.5) == pytest.approx(np.pi - 0.5)


def test_clearance_of_points_outside_a_turned_rectangle():
    pts = np.array([[0.2, 0.0], [0.0, 0.05]])
    assert clearance(np.zeros(3), 0.0, (0.1, 0.02), pts) == pytest.approx(0.03)
    assert clearance(np.zeros(3), np.pi / 2, (0.1, 0.02), pts) == pytest.approx(0.0)
    assert clearance(np.zeros(3), 0.0, (0.1, 0.02), np.zeros((0, 2))) == np.inf


def _box(centre, half, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    axes = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.asarray(centre, float)
    half = np.asarray(half, float)
    return ObjectBox(centre, axes, half, centre[2] - half[2], centre[2] + half[2])


def test_basket_opening_from_its_box():
    # LIBERO's basket: ~15.7 x 17 cm outside, 2 cm walls; turned 90 degrees on the table.
    basket = _Basket.of(_box([0.0, 0.25, 0.07], [0.085, 0.0785, 0.07], yaw=np.pi / 2))
    assert basket.inner_u == pytest.approx(0.0585) and basket.inner_v == pytest.approx(0.065)
    assert abs(basket.u @ np.array([1.0, 0.0])) == pytest.approx(1.0)  # shorter side along x
    assert abs(np.cos(basket.finger_yaw)) == pytest.approx(0.0, abs=1e-9)  # fingers along y
    assert basket.rim == pytest.approx(0.14) and basket.floor == pytest.approx(0.02)
    assert basket.covers([0.05, 0.3], 0.0) and not basket.covers([0.2, 0.25], 0.03)
    can = 0.0315 + 0.026  # a held can with the closed fingers round it
    assert basket.fits(np.pi / 2, can, 0.0315, 0.005)  # fingers along the longer side
    assert not basket.fits(0.0, can + 0.002, 0.0315, 0.005)


def test_grasp_turns_and_shifts_the_hand_clear_of_a_tall_neighbour():
    """A flat box with a carton 8.7 cm off along the finger axis (libero_10/1's cream cheese
    and milk): the straight centred grasp would put the 21 cm hand on the carton."""
    boxes = {
        "box": _box([0.0, 0.0, 0.009], [0.041, 0.021, 0.009]),
        "carton": _box([-0.016, 0.087, 0.066], [0.027, 0.027, 0.066]),
    }
    carton = boxes["carton"].footprint()
    straight = clearance(np.zeros(3), np.pi / 2, HAND_HALF, carton)
    assert straight == 0.0
    expert = LiberoBasketExpert()
    grasp = expert._grasp(boxes, "box", slot_yaw=0.0)
    assert clearance(grasp.point, grasp.yaw, HAND_HALF, carton) > 0.005
    assert abs(np.sin(grasp.yaw)) > np.cos(0.45)  # still across the box's short side (y)
    assert abs(grasp.point[0]) <= 0.041 - 0.012 + 1e-9 and grasp.point[1] == 0.0
    again = expert._grasp(boxes, "box", slot_yaw=0.0)  # stable while nothing moves
    assert np.array_equal(again.point, grasp.point) and again.yaw == grasp.yaw


# ---------------------------------------------------------------------------- real LIBERO
@pytest.mark.slow
@pytest.mark.parametrize("task", BASKET_TASKS)
def test_expert_succeeds_from_an_official_start(task):
    pytest.importorskip("libero", reason=SKIP_REASON)
    from scripts.measure_libero import run_episode

    env = make_env(task)
    try:
        episode = run_episode(env, make_expert(task), 3)
        assert episode.first_success is not None and episode.first_success <= env.horizon
        assert episode.released is not None  # and it let go, in place
        assert env.success()
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.measure
@pytest.mark.parametrize("task", BASKET_TASKS)
def test_expert_rate_over_the_50_official_starts(task):
    """The rate recorded in experiments/experts.md (``measure_libero --starts 50``)."""
    pytest.importorskip("libero", reason=SKIP_REASON)
    from scripts.measure_libero import run_episode

    env = make_env(task)
    try:
        expert = make_expert(task)
        episodes = [run_episode(env, expert, k) for k in range(env.n_init_states)]
        assert np.mean([e.first_success is not None for e in episodes]) >= 0.9
    finally:
        env.close()


@pytest.mark.slow
def test_expert_grasps_again_after_a_drop():
    """Closed loop: the object, dropped on the table mid-carry, is picked up again."""
    pytest.importorskip("libero", reason=SKIP_REASON)

    env = make_env("libero_object/0")
    try:
        from crest_train.envs.libero_env import official_seed

        expert = make_expert("libero_object/0")
        env.reset(official_seed(0))
        expert.reset()
        phases, dropped = [], False
        for _ in range(env.horizon):
            action = expert.action(env)
            phases.append(expert.phase)
            if not dropped and phases.count("carry") == 8:
                for _ in range(12):  # open the gripper: the can falls back on the table
                    env.step(np.r_[action[:6], -1.0])
                dropped = True
                continue
            env.step(action)
            if env.success() and expert.phase == "done":
                break
        assert dropped and env.success()
        after = phases[phases.index("carry") + 8 :]
        assert "close" in after and "release" in after  # grasped again, then placed
    finally:
        env.close()
