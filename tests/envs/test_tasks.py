import gymnasium
import numpy as np
import pytest

import crest_train.envs  # noqa: F401  (registers the gymnasium ids)
from crest_train.envs import make_env
from crest_train.envs.experts import EXPERTS, has_expert, make_expert
from crest_train.envs.gym_env import GYM_IDS
from crest_train.envs.registry import TASKS, resolve_task
from crest_train.envs.tasks import SUITES, TASK_SPECS, known_suites
from scripts.measure_experts import main, run_episode

NEW_TASKS = ["stack", "pick_place_can", "door"]
OBS_DIMS = {"stack": 23, "pick_place_can": 14, "door": 14}


@pytest.fixture(scope="module", params=NEW_TASKS)
def task_env(request):
    env = make_env(request.param)
    yield env
    env.close()


def test_suites_cover_registered_tasks():
    assert known_suites() == ["libero_10", "libero_object", "suite_default"]
    assert SUITES["suite_default"] == ("lift", "stack", "pick_place_can", "door")
    assert set(SUITES["suite_default"]) <= set(TASK_SPECS) & set(EXPERTS)
    assert SUITES["libero_object"] == tuple(f"libero_object/{i}" for i in range(10))
    assert SUITES["libero_10"] == ("libero_10/0", "libero_10/1", "libero_10/7")
    for suite in SUITES.values():
        assert all(has_expert(t) and (t in TASKS or resolve_task(t)) for t in suite)
    assert TASK_SPECS["door"].object_joints == ()


def test_gym_ids_registered():
    assert GYM_IDS == {
        "lift": "crest_train/Lift-v0",
        "stack": "crest_train/Stack-v0",
        "pick_place_can": "crest_train/PickPlaceCan-v0",
        "door": "crest_train/Door-v0",
    }
    env = gymnasium.make("crest_train/Door-v0", horizon=2)
    obs, _ = env.reset(seed=1)
    assert obs in env.observation_space
    assert env.step(env.action_space.sample())[0] in env.observation_space
    env.close()


def test_spec_and_observation(task_env):
    obs = task_env.reset(0)
    assert obs["observation.state"].shape == (9,)
    assert obs["observation.environment_state"].shape == (OBS_DIMS[task_env.task],)
    assert len(task_env.arm_qpos_indices) == 7
    for name in task_env.object_joints:  # free joints: 7 qpos entries each
        assert (
            task_env.sim.model.get_joint_qpos_addr(name)[1] - 7
            == (task_env.sim.model.get_joint_qpos_addr(name)[0])
        )
    if task_env.task == "pick_place_can":  # relative pose is live, not robosuite's zeros
        assert np.abs(obs["observation.environment_state"][7:10]).sum() > 0.01


def _rates(env, seeds, noise):
    expert = make_expert(env.task)
    results = []
    for seed in seeds:
        env.reset(seed)
        assert not env.success(), "predicate holds at reset"
        results.append(run_episode(env, expert, seed, noise))
    return np.mean([ok for ok, _ in results]), np.mean([n for _, n in results])


def test_expert_clean_and_noisy_8_seeds(task_env):
    rate, steps = _rates(task_env, range(8), 0.0)
    assert rate >= 0.95 and task_env.success()  # predicate true at the expert's final state
    noisy, noisy_steps = _rates(task_env, range(100, 108), 0.2)
    print(f"{task_env.task}: clean {rate:.2f} ({steps:.0f} steps), noisy {noisy:.2f}")
    assert noisy >= 0.9


def test_expert_seeded_variation_runs(task_env):
    expert = make_expert(task_env.task, rng=np.random.default_rng(0))
    assert run_episode(task_env, expert, 3)[0]


@pytest.mark.slow
@pytest.mark.measure
def test_expert_clean_50_seeds(task_env):
    assert _rates(task_env, range(50), 0.0)[0] >= 0.95


@pytest.mark.slow
@pytest.mark.measure
def test_expert_noisy_50_seeds(task_env):
    assert _rates(task_env, range(200, 250), 0.2)[0] >= 0.9


def test_measure_cli_prints_table(capsys):
    main(["--tasks", "stack", "--seeds", "1", "--noise", "0"])
    out = capsys.readouterr().out
    assert "| stack | 0 | 1/1 | 1.00 |" in out
