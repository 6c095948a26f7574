from dataclasses import replace

import numpy as np
import pytest

from crest_train.tasks import TASKS, make_env, make_expert
from crest_train.tasks.control import heading
from crest_train.tasks.grasping import OFFSET_TOL, GraspingExpert
from crest_train.tasks.pick_place_can import PickPlaceCanExpertParams
from crest_train.tasks.variation import (
    DEFAULT_VARIATION,
    DemoVariation,
    VariationDraw,
    VariedExpert,
    default_variation,
    draw_variation,
    make_varied_expert,
    variation_rngs,
)


def rollout(env, expert, seed: int, steps: int | None = None, stop_on_success: bool = True):
    """(actions (T, 7), flat states (T, d), phases, success) of one episode from reset(seed)."""
    env.reset(seed)
    expert.reset()
    actions, states, phases = [], [], []
    for _ in range(steps or env.horizon):
        states.append(env.flat_state())
        actions.append(np.array(expert.action(env)))
        phases.append(expert.phase)
        env.step(actions[-1])
        if stop_on_success and env.success():
            break
    return np.stack(actions), np.stack(states), phases, env.success()


def test_rngs_are_the_documented_function_of_seed():
    draw_rng, expert_rng = variation_rngs(7)
    np.testing.assert_array_equal(
        draw_rng.uniform(size=4), np.random.default_rng([20_000, 7, 0]).uniform(size=4)
    )
    np.testing.assert_array_equal(
        expert_rng.uniform(size=4), np.random.default_rng([20_000, 7, 1]).uniform(size=4)
    )


def test_draw_within_ranges():
    var = DEFAULT_VARIATION
    for seed in range(50):
        d = draw_variation(var, variation_rngs(seed)[0])
        rel = d.via_offset - np.asarray(var.via_centre)
        assert np.all(np.abs(rel) <= np.asarray(var.via_box))
        assert var.via_yaw[0] <= d.via_yaw <= var.via_yaw[1]
        for speed in (d.speed, *d.phase_speeds):
            assert var.speed[0] <= speed <= var.speed[1]
        assert len(d.phase_speeds) == var.phase_speeds
        radius = 0.0 if d.approach_offset is None else np.linalg.norm(d.approach_offset)
        assert var.approach_offset[0] - 1e-12 <= radius <= var.approach_offset[1] + 1e-12


def test_same_seed_is_bitwise_identical_and_reset_rearms(lift_env):
    a1, s1, p1, _ = rollout(lift_env, make_varied_expert("lift", 3), seed=5)
    expert = make_varied_expert("lift", 3)
    a2, s2, p2, _ = rollout(lift_env, expert, seed=5)
    a3, s3, p3, _ = rollout(lift_env, expert, seed=5)  # same instance: reset re-arms the via
    assert p1[0] == "via"
    for a, s, p in ((a2, s2, p2), (a3, s3, p3)):
        np.testing.assert_array_equal(a, a1)
        np.testing.assert_array_equal(s, s1)
        assert p == p1


def test_different_seeds_give_different_trajectories(lift_env):
    trajs = [rollout(lift_env, make_varied_expert("lift", v), seed=5, steps=30)[1] for v in (0, 1)]
    assert np.abs(trajs[0] - trajs[1]).max() > 0.05
    draws = [make_varied_expert("lift", v).draw for v in (0, 1)]
    assert draws[0].speed != draws[1].speed


def test_none_variation_is_the_default_expert_bitwise(lift_env):
    a_plain, s_plain, p_plain, ok = rollout(lift_env, make_expert("lift"), seed=4)
    a_none, s_none, p_none, _ = rollout(
        lift_env, make_varied_expert("lift", 9, DemoVariation.none()), seed=4
    )
    assert ok
    np.testing.assert_array_equal(a_none, a_plain)
    np.testing.assert_array_equal(s_none, s_plain)
    assert p_none == p_plain


def test_varied_lift_succeeds(lift_env):
    for seed in range(4):
        actions, _, phases, ok = rollout(lift_env, make_varied_expert("lift", seed), seed=seed)
        assert ok, f"seed {seed}: last phase {phases[-1]} after {len(actions)} steps"
        assert phases[0] == "via" and "lift" in phases


def test_via_phase_moves_toward_the_waypoint(lift_env):
    offset = np.array([0.08, -0.12, 0.05])
    draw = VariationDraw(via_offset=offset, via_yaw=0.3, speed=1.0)
    expert = VariedExpert(make_expert("lift"), draw)
    lift_env.reset(0)
    expert.reset()
    start, start_heading = lift_env.eef_pos(), heading(lift_env.eef_mat())
    waypoint = start + offset
    dists, first = [], None
    while expert.phase == "via" and len(dists) < 40:
        action = expert.action(lift_env)
        if expert.phase != "via":
            break
        first = action if first is None else first
        dists.append(np.linalg.norm(lift_env.eef_pos() - waypoint))
        lift_env.step(action)
    cos = first[:3] @ offset / np.linalg.norm(first[:3]) / np.linalg.norm(offset)
    assert cos > 0.9  # the first command points at the waypoint
    assert first[6] == -1.0  # open while moving to it
    assert 3 < len(dists) <= DEFAULT_VARIATION.via_timeout
    assert np.linalg.norm(lift_env.eef_pos() - waypoint) < DEFAULT_VARIATION.via_tol
    assert dists[-1] < 0.25 * dists[0]
    turned = heading(lift_env.eef_mat()) - start_heading
    assert abs(turned - 0.3) < DEFAULT_VARIATION.via_rot_tol


def test_via_times_out_on_unreachable_waypoint(lift_env):
    var = DemoVariation(via_timeout=5)
    draw = VariationDraw(via_offset=np.array([0.0, 0.0, -1.0]))  # through the table
    expert = VariedExpert(make_expert("lift"), draw, var)
    _, _, phases, _ = rollout(lift_env, expert, seed=0, steps=10)
    assert phases[:5] == ["via"] * 5 and "via" not in phases[5:]


def test_arm_scaled_gripper_untouched(lift_env):
    draw = VariationDraw(speed=0.5)  # zero via offset: reached at once
    varied = VariedExpert(make_expert("lift"), draw)
    plain = make_expert("lift")
    lift_env.reset(1)
    varied.reset()
    plain.reset()
    grips = set()
    for _ in range(80):
        a = varied.action(lift_env)
        b = plain.action(lift_env)
        np.testing.assert_array_equal(a[:6], np.clip(0.5 * b[:6], -1.0, 1.0))
        assert a[6] == b[6]
        grips.add(float(a[6]))
        lift_env.step(a)
    assert grips == {-1.0, 1.0}


def test_phase_speeds_scale_each_new_phase(lift_env):
    draw = VariationDraw(speed=0.5, phase_speeds=(0.8, 0.6))
    varied = VariedExpert(make_expert("lift"), draw)
    plain = make_expert("lift")
    lift_env.reset(1)
    varied.reset()
    plain.reset()
    order = []
    for _ in range(80):
        a, b = varied.action(lift_env), plain.action(lift_env)
        if plain.phase not in order:
            order.append(plain.phase)
        j = order.index(plain.phase)
        factor = 0.5 if j == 0 else (0.8, 0.6)[(j - 1) % 2]
        np.testing.assert_array_equal(a[:6], np.clip(factor * b[:6], -1.0, 1.0))
        assert a[6] == b[6]
        lift_env.step(a)
    assert order[0] == "approach" and len(order) >= 3


def test_fast_speed_is_clipped(lift_env):
    varied = VariedExpert(make_expert("lift"), VariationDraw(speed=1.5))
    actions, *_ = rollout(lift_env, varied, seed=2, steps=40)
    assert np.all(np.abs(actions) <= 1.0)
    assert set(np.unique(actions[:, 6])) <= {-1.0, 1.0}


def test_lift_approach_offset_hovers_beside_the_cube_first(lift_env):
    offset = np.array([0.04, -0.03])
    expert = make_expert("lift")
    expert.approach_offset = offset
    for _ in range(2):  # the second episode checks that reset re-arms the offset
        lift_env.reset(0)
        expert.reset()
        cube_id = lift_env.env.cube_body_id
        reached = False
        for _ in range(lift_env.horizon):
            cube = lift_env.sim.data.body_xpos[cube_id]
            eef = lift_env.eef_pos()
            reached |= np.linalg.norm(eef[:2] - (cube[:2] + offset)) < OFFSET_TOL
            lift_env.step(expert.action(lift_env))
            if expert.phase in ("descend", "close"):
                break
        assert reached
    for _ in range(lift_env.horizon):
        if lift_env.success():
            break
        lift_env.step(expert.action(lift_env))
    assert lift_env.success()


def test_reset_without_via_takes_over(lift_env):
    expert = make_varied_expert("lift", 0)
    expert.reset(via=False)
    assert expert.phase != "via"
    lift_env.reset(0)
    action = expert.action(lift_env)
    assert expert.phase == "approach" and action.shape == (7,)


@pytest.mark.parametrize("task", [t for t in TASKS.known() if t != "lift"])
def test_varied_expert_succeeds_on_other_tasks(task):
    env = make_env(task)
    try:
        for seed in range(2):
            expert = make_varied_expert(task, seed)
            assert hasattr(expert.expert, "approach_offset")
            actions, _, phases, ok = rollout(env, expert, seed=seed)
            assert ok, f"{task} seed {seed}: last phase {phases[-1]} after {len(actions)} steps"
            assert phases[0] == "via"
            assert set(np.unique(actions[:, 6])) <= {-1.0, 1.0}
    finally:
        env.close()


def test_door_default_keeps_the_heading():
    assert default_variation("door").via_yaw == (0.0, 0.0)
    assert default_variation("door") is TASKS.get("door").variation
    assert default_variation("lift") is DEFAULT_VARIATION
    assert default_variation("libero_object/0") is DEFAULT_VARIATION
    assert make_varied_expert("door", 3).draw.via_yaw == 0.0
    assert make_varied_expert("lift", 3).variation is DEFAULT_VARIATION


def test_grasping_experts_forward_the_offset_to_the_planner():
    grasping = [t for t in TASKS.known() if isinstance(make_expert(t), GraspingExpert)]
    assert {"lift", "stack", "pick_place_can"} <= set(grasping)
    for task in grasping:
        expert = make_varied_expert(
            task, 0, replace(DEFAULT_VARIATION, approach_offset=(0.03, 0.03))
        )
        assert expert.expert._grasp.approach_offset is expert.draw.approach_offset
        assert np.linalg.norm(expert.draw.approach_offset) == pytest.approx(0.03)


def test_pick_place_can_rng_goal_moves_towards_the_robot_only():
    default = PickPlaceCanExpertParams().goal_shift
    for seed in range(20):
        shift = make_expert("pick_place_can", rng=np.random.default_rng(seed)).params.goal_shift
        assert all(d - 0.01 <= s <= d for s, d in zip(shift, default, strict=True))


@pytest.mark.parametrize("task", ["pick_place_can", "door"])
def test_task_variation_is_seeded_and_differs_across_seeds(task):
    """The experts' own draws (heading / waypoint / tilt) repeat per seed, differ across them."""
    fields = {
        "pick_place_can": ("yaws", "carry_via", "carry_tilt"),
        "door": ("tilt", "twist"),
    }[task]

    def drawn(seed: int):
        params = make_varied_expert(task, seed).expert.params
        return [np.asarray(getattr(params, f), dtype=float) for f in fields]

    defaults = [np.asarray(getattr(make_expert(task).params, f) or 0.0) for f in fields]
    assert all(not np.any(d) for d in defaults)  # the default expert is not varied
    for seed in (0, 1, 2):
        for a, b in zip(drawn(seed), drawn(seed), strict=True):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(drawn(0), drawn(1), strict=True):
        assert not np.array_equal(a, b)


@pytest.mark.parametrize("task", ["pick_place_can", "door"])
def test_task_variation_rollouts_repeat_bitwise_and_differ_across_seeds(task):
    env = make_env(task)
    try:
        a1, s1, p1, _ = rollout(env, make_varied_expert(task, 4), seed=6, steps=60)
        a2, s2, p2, _ = rollout(env, make_varied_expert(task, 4), seed=6, steps=60)
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(s1, s2)
        assert p1 == p2
        _, s3, _, _ = rollout(env, make_varied_expert(task, 5), seed=6, steps=60)
        assert np.abs(s3 - s1).max() > 0.05
    finally:
        env.close()


def test_pick_place_can_varied_heading_follows_the_stage():
    env = make_env("pick_place_can")
    try:
        expert = make_varied_expert("pick_place_can", 0)
        inner = expert.expert
        env.reset(0)
        expert.reset()
        seen = {}
        for _ in range(env.horizon):
            action = expert.action(env)
            if expert.phase in ("carry_via", "descend") and expert.phase not in seen:
                seen[expert.phase] = inner._base_heading
            env.step(action)
            if env.success():
                break
        assert env.success() and set(seen) == {"carry_via", "descend"}
        base = seen["descend"]
        assert base is not None and abs(base - round(base / (np.pi / 2)) * np.pi / 2) < 1e-9
        stage_of = {"descend": 0, "carry_via": 1, "lower": 2}
        mats = {p: inner._varied_mat(p, env.eef_mat()) for p in stage_of}
        for phase, stage in stage_of.items():
            if phase != "carry_via":  # the carry's frame is also tilted
                assert heading(mats[phase]) == pytest.approx(
                    wrap_angle(base + inner.params.yaws[stage])
                )
    finally:
        env.close()


def wrap_angle(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_door_tilt_turns_the_grasp_about_the_lever():
    from crest_train.tasks import door

    env = make_env("door")
    try:
        env.reset(0)
        v = door._view(env)
        flat, tilted = door._grip_mat(v), door._grip_mat(v, 0.3)
        lever = v.latch_mat[:, 0]
        np.testing.assert_allclose(tilted.T @ tilted, np.eye(3), atol=1e-12)
        assert float(flat[:, 2] @ tilted[:, 2]) == pytest.approx(np.cos(0.3))
        assert abs(float(tilted[:, 0] @ lever)) < 1e-12  # the fingers still close across it
        np.testing.assert_array_equal(door._grip_mat(v, 0.0), flat)
        twisted = door._grip_mat(v, 0.0, 0.5)  # about the closing direction: pads stay flat
        np.testing.assert_allclose(twisted[:, 0], flat[:, 0], atol=1e-12)
        assert float(flat[:, 2] @ twisted[:, 2]) == pytest.approx(np.cos(0.5))
        np.testing.assert_array_equal(door._grip_mat(v, 0.0, 0.0), flat)
    finally:
        env.close()


def test_door_variation_ranges_keep_the_tilt_small():
    """Tilted grasps slip off the box bar (20/70 seeds failed at +-0.3 rad); the twist is wide."""
    from crest_train.tasks.door import DoorExpert

    r = DoorExpert.variation_ranges
    assert max(abs(x) for x in r.tilt) <= 0.2
    assert max(abs(x) for x in r.twist) >= 0.5
    for seed in range(10):
        params = make_varied_expert("door", seed).expert.params
        assert r.tilt[0] <= params.tilt <= r.tilt[1]
        assert r.twist[0] <= params.twist <= r.twist[1]


def test_demo_variation_on_defaults_per_task():
    from crest_train.tasks.variation import VARIED_BY_DEFAULT, demo_variation_on

    assert {"lift", "stack", "pick_place_can", "door"} == VARIED_BY_DEFAULT
    assert demo_variation_on("lift", None) and demo_variation_on("door", None)
    assert not demo_variation_on("libero_object/0", None)
    assert not demo_variation_on("lift", False) and demo_variation_on("libero_object/0", True)
