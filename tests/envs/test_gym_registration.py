"""``import crest_train`` registers the gymnasium ids and imports no simulator (fresh processes)."""

import subprocess
import sys

import crest_train

MAKE_AND_STEP = """
import sys
import crest_train
assert "gymnasium" not in sys.modules  # registering waits for gymnasium's own import
import gymnasium
assert "robosuite" not in sys.modules and "mujoco" not in sys.modules
spec = gymnasium.spec("crest_train/Lift-v0")
assert spec.entry_point == "crest_train.tasks.gym_env:CrestGymEnv", spec.entry_point
env = gymnasium.make("crest_train/Lift-v0")
assert "robosuite" in sys.modules  # built by make
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
assert obs["observation.state"].shape == (9,) and reward == 0.0 and "is_success" in info
print("ok", sorted(i for i in gymnasium.registry if i.startswith("crest_train/")))
"""

GYMNASIUM_FIRST = """
import sys
import gymnasium
import crest_train
assert "robosuite" not in sys.modules
assert gymnasium.spec("crest_train/Stack-v0").kwargs == {"task": "stack"}
assert gymnasium.__spec__.loader is gymnasium.__loader__
print("ok")
"""


def _python(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_import_crest_train_then_make():
    out = _python(MAKE_AND_STEP)
    ids = sorted(crest_train.GYM_IDS.values())
    assert len(ids) == 4 and out.strip() == f"ok {ids}"


def test_gymnasium_imported_first():
    assert _python(GYMNASIUM_FIRST).strip() == "ok"


def test_gym_ids_are_the_task_plugins():
    from crest_train.tasks import gym_env

    assert crest_train.GYM_IDS == gym_env.GYM_IDS
    entry_point = f"{gym_env.__name__}:{gym_env.CrestGymEnv.__name__}"
    assert entry_point == crest_train.GYM_ENTRY_POINT
