"""The task plugins (``crest_train.tasks``): registry, suites, specs and experts per task."""

import pkgutil
import subprocess
import sys
import textwrap

import gymnasium
import numpy as np
import pytest

import crest_train.tasks
from crest_train.envs.robosuite_env import RobosuiteEnv
from crest_train.tasks import (
    SUITES,
    SUPPORT_MODULES,
    TASKS,
    env_from_env_args,
    expert_tasks,
    has_expert,
    known_suites,
    make_env,
    make_expert,
    task_for_env_name,
)
from crest_train.tasks.gym_env import GYM_IDS
from scripts.measure_experts import main, run_episode

BUILTIN = TASKS.known()


@pytest.fixture(scope="module", params=BUILTIN)
def task_env(request):
    env = make_env(request.param)
    yield env
    env.close()


def test_every_task_module_is_registered():
    modules = [m.name for m in pkgutil.iter_modules(crest_train.tasks.__path__)]
    assert sorted(m for m in modules if m not in SUPPORT_MODULES) == BUILTIN
    assert {"lift", "stack", "pick_place_can", "door"} <= set(BUILTIN)
    for name, task in TASKS.items():
        assert task.name == task.spec.name == name and has_expert(name)
        assert task.instruction and task.obs_dims[0] == 9


def test_importing_tasks_imports_no_simulator():
    code = textwrap.dedent(
        """
        import sys
        from crest_train.tasks import TASKS, has_expert
        assert TASKS.find("libero_object/0") is not None and has_expert("lift")
        sims = ("robosuite", "mujoco", "libero", "gymnasium")
        loaded = [m for m in sys.modules if m.split(".")[0] in sims]
        assert not loaded, loaded
        assert "crest_train.envs.robosuite_env" not in sys.modules
        assert "crest_train.envs.libero_env" not in sys.modules
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_suites_cover_registered_tasks():
    assert known_suites() == ["libero_10", "libero_object", "suite_default"]
    assert SUITES["suite_default"] == ("lift", "stack", "pick_place_can", "door")
    assert SUITES["libero_object"] == tuple(f"libero_object/{i}" for i in range(10))
    assert SUITES["libero_10"] == ("libero_10/0", "libero_10/1", "libero_10/7")
    for suite in SUITES.values():
        assert all(has_expert(t) and t in TASKS for t in suite)
    assert expert_tasks()[: len(BUILTIN)] == BUILTIN
    assert TASKS.get("door").spec.object_joints == ()


def test_unknown_names_list_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown task 'foo'; known: door, lift, .*libero_<s"):
        make_env("foo")
    with pytest.raises(ValueError, match="no expert for task 'foo'; known: door, lift"):
        make_expert("foo")
    with pytest.raises(ValueError, match="unsupported robosuite env_name 'NutAssembly'"):
        task_for_env_name("NutAssembly")
    assert task_for_env_name("PickPlaceCan").name == "pick_place_can"
    with pytest.raises(TypeError, match="takes a TaskSpec"):
        RobosuiteEnv("lift")


def test_env_args_round_trip_and_errors(lift_env):
    args = lift_env.env_args()
    rebuilt = env_from_env_args(args)
    assert rebuilt.task == "lift" and rebuilt.env_args() == args
    rebuilt.close()
    with pytest.raises(ValueError, match="NutAssembly"):
        env_from_env_args({"env_name": "NutAssembly", "type": 1, "env_kwargs": {}})
    with pytest.raises(ValueError, match="not robosuite"):
        env_from_env_args({"env_name": "Lift", "type": 2, "env_kwargs": {}})


def test_expert_params_are_copied_not_changed():
    task = TASKS.get("stack")
    params = type(make_expert("stack").params)()
    expert = make_expert("stack", params=params, rng=np.random.default_rng(0))
    assert expert.params is not params and expert.params.pos_gain != params.pos_gain
    assert params == type(params)()  # the caller's params are untouched
    assert task.expert_factory is type(expert)


@pytest.mark.parametrize("task", BUILTIN)
def test_gym_id_registered(task):
    gym_id = TASKS.get(task).gym_id
    assert GYM_IDS[task] == gym_id and gym_id.startswith("crest_train/") and gym_id.endswith("-v0")
    env = gymnasium.make(gym_id, horizon=2)
    obs, _ = env.reset(seed=1)
    assert obs in env.observation_space
    assert env.step(env.action_space.sample())[0] in env.observation_space
    env.close()


def test_spec_and_observation(task_env):
    obs = task_env.reset(0)
    dims = TASKS.get(task_env.task).obs_dims
    assert obs["observation.state"].shape == (dims[0],)
    assert obs["observation.environment_state"].shape == (dims[1],)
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
