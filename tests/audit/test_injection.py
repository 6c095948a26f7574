"""Direct-injection constructions against prefix replay (real simulator, lift + door)."""

import numpy as np
import pytest

from crest_train.datasets.generate import generate_demos
from crest_train.states.candidates import Candidate, build_candidates, verify
from crest_train.states.injection import (
    CONSTRUCTIONS,
    build_candidates_by,
    build_candidates_with,
    closeness,
    get_construction,
    inject_repaired,
    repaired_without,
    replay_prefix,
)
from crest_train.tasks import make_env, make_expert
from scripts.measure_injection import main

PHASES = [0.25, 0.75]
# Measured (experiments/injection_validity.md, 30 states per task): repaired vs replayed qpos,
# max over states after 1 / 20 demo actions: lift 1.5e-17 / 1.2e-15, door 1.7e-13 / 2.3e-12
# (stack 5.1e-9, pick_place_can 3.2e-5: contact-rich grasps amplify the warm-start residual).
# The tests use lift and door: 1e-9 leaves a >400x margin. Stock injection is far off after 20
# actions (lift median: injection 1.3e-2, robomimic_injection 6.2e-2); asserted > 1e-4.
REPAIRED_TOL = 1e-9
STOCK_MIN_DIFF = 1e-4


def _setup(task: str, n: int, seed: int):
    demos = generate_demos(lambda: make_env(task), make_expert(task), n, seed, progress=False)
    env = make_env(task)
    cands = {c: build_candidates_by(env, demos, PHASES, c, progress=False) for c in CONSTRUCTIONS}
    return env, demos, cands


@pytest.fixture(scope="module")
def lift():
    env, demos, cands = _setup("lift", 2, 3)
    yield env, demos, cands
    env.close()


@pytest.fixture(scope="module")
def door():
    env, demos, cands = _setup("door", 1, 0)
    yield env, demos, cands
    env.close()


def _pairs(setup, construction):
    """(constructed, replayed) candidates, one per (demo, phase); never empty."""
    _, demos, cands = setup
    pairs = list(zip(cands[construction], cands["replay"], strict=True))
    assert len(pairs) == len(demos) * len(PHASES) > 0
    return pairs


def test_unknown_construction_lists_known_names(lift):
    env, demos, _ = lift
    with pytest.raises(ValueError, match="unknown construction 'teleport'; known: injection, "):
        build_candidates_by(env, demos, PHASES, "teleport", progress=False)
    with pytest.raises(ValueError, match="repaired_injection, replay, robomimic_injection"):
        get_construction("teleport")
    with pytest.raises(ValueError, match="known: placement, nullspace, goal, gripper"):
        repaired_without("warmstart")
    with pytest.raises(ValueError, match="unknown repairs"):
        inject_repaired(env, demos[0], 3, repairs=("goal", "warmstart"))


def test_replay_construction_is_build_candidates(lift):
    env, demos, cands = lift
    ref = build_candidates(env, demos, PHASES, progress=False)
    assert [c.state_id for c in cands["replay"]] == [c.state_id for c in ref]
    for a, b in zip(cands["replay"], ref, strict=True):
        assert (a.k, a.remaining) == (b.k, b.remaining)
        assert np.array_equal(a.state.mujoco, b.state.mujoco)
    # every construction keeps the replay's ids and k (matched state by state)
    for name in CONSTRUCTIONS:
        assert [(c.state_id, c.k) for c in cands[name]] == [(c.state_id, c.k) for c in ref]


@pytest.mark.parametrize("construction", ["injection", "robomimic_injection"])
def test_stock_injection_loses_controller_state(lift, construction):
    env, demos, _ = lift
    by_name = {d.name: d for d in demos}
    for inj, rep in _pairs(lift, construction):
        # the flattened state itself is the replayed one, bit for bit
        assert np.array_equal(inj.state.flat, rep.state.flat)
        ei, er = inj.state.extras, rep.state.extras
        # ... but the nullspace target is the noise-free init_qpos, not the episode's
        assert (
            np.max(np.abs(ei["controller.initial_joint"] - er["controller.initial_joint"])) > 1e-3
        )
        # ... and the gripper's integrated command is lost (replay integrates it to +-1)
        assert not np.array_equal(ei["gripper.current_action"], er["gripper.current_action"])
        c = closeness(env, inj, rep, by_name[inj.demo])
        assert c.qpos0 == 0.0 and c.qvel0 == 0.0
        assert c.after[20] > STOCK_MIN_DIFF


def test_repaired_injection_matches_replay(lift, door):
    for setup in (lift, door):
        env, demos, _ = setup
        by_name = {d.name: d for d in demos}
        for inj, rep in _pairs(setup, "repaired_injection"):
            assert np.array_equal(inj.state.flat, rep.state.flat)  # qpos / qvel exactly
            for key in (
                "controller.initial_joint",
                "controller.goal_pos",
                "controller.goal_ori",
                "gripper.current_action",
                "model.body_pos",
                "model.body_quat",
                "env.timestep",
                "env.cur_time",
            ):
                assert np.array_equal(inj.state.extras[key], rep.state.extras[key]), key
            c = closeness(env, inj, rep, by_name[inj.demo])
            assert c.after[1] < REPAIRED_TOL and c.after[20] < REPAIRED_TOL, c
            # the only residual is MuJoCo's solver warm start: bitwise equal to a cold replay
            assert all(d == 0.0 for d in c.cold_after.values()), c


def test_repaired_injection_near_the_start(lift):
    env, demos, _ = lift
    demo = demos[0]
    for k in (0, 1, 2):
        rep, inj = (
            Candidate(f"lift/{demo.name}/k{k}", "lift", demo.name, 0.0, k, demo.length - k, s)
            for s in (replay_prefix(env, demo, k), inject_repaired(env, demo, k))
        )
        c = closeness(env, inj, rep, demo)
        assert all(d == 0.0 for d in c.cold_after.values()), (k, c)


def test_goal_repair_matters_for_zero_rotation_actions(lift):
    """The OSC goal is rewritten by every action with a rotation (the scripted experts' always
    have one), but kept by zero-rotation actions such as the zero-action control's."""
    env, demos, _ = lift
    demo = demos[0]
    k = int(0.5 * demo.length)
    zeros = np.zeros((10, 7))
    rep = replay_prefix(env, demo, k)

    def final_qpos(state):
        env.restore(state)
        env.sim.data.qacc_warmstart[:] = 0.0
        for a in zeros:
            env.step(a)
        return env.qpos()

    ref = final_qpos(rep)
    assert np.array_equal(final_qpos(inject_repaired(env, demo, k)), ref)
    no_goal = final_qpos(repaired_without("goal")(env, demo, k))
    assert np.max(np.abs(no_goal - ref)) > 1e-6


def test_door_placement(door):
    env, demos, cands = door
    for inj, rep in _pairs(door, "injection"):
        # the door's reset-time placement is in model.body_pos, not in the flattened state
        assert not np.array_equal(
            inj.state.extras["model.body_pos"], rep.state.extras["model.body_pos"]
        )
    stock = verify(env, cands["injection"], demos, progress=False)
    repaired = verify(env, cands["repaired_injection"], demos, progress=False)
    replay = verify(env, cands["replay"], demos, progress=False)
    assert all(v.verified for v in replay) and all(v.verified for v in repaired)
    assert not any(v.valid for v in stock)
    without = build_candidates_with(env, demos, PHASES, repaired_without("placement"), False)
    assert not any(v.valid for v in verify(env, without, demos, progress=False))


def test_cli_one_task_one_demo(capsys):
    assert main(["--tasks", "lift", "--demos", "1", "--phases", "0.5", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "## lift (1 demos" in out
    rows = {ln.split("|")[1].strip(): ln for ln in out.splitlines() if ln.startswith("| ")}
    assert set(CONSTRUCTIONS) <= set(rows)
    assert rows["replay"].startswith("| replay | 1 | 1 | 0 | 1 | 1 |")
    cells = [x.strip() for x in rows["repaired_injection"].split("|")[1:-1]]
    assert cells[1:5] == ["1", "1", "0", "1"] and cells[6] == "1"  # identical to cold replay
    with pytest.raises(SystemExit):
        main(["--tasks", "lift", "--constructions", "teleport"])
    assert "unknown construction(s) ['teleport']" in capsys.readouterr().err
