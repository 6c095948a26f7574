"""A new built-in task is one module in the tasks package: the registry finds it by itself.

The module is written outside the source tree and put on ``crest_train.tasks.__path__`` in a
fresh interpreter, so no other file of the package changes; the task then builds, its expert
solves it, the gymnasium id and the config checks know it.
"""

import subprocess
import sys
import textwrap

MODULE = """
from dataclasses import replace

from crest_train.tasks.base import robosuite_task
from crest_train.tasks.lift import SPEC, LiftExpert

TASK = robosuite_task(
    replace(SPEC, name="lift_short", horizon=90),
    expert=LiftExpert,
    instruction="lift the cube, quickly",
    obs_dims=(9, 10),
    gym_id="crest_train/LiftShort-v0",
)
"""

CHECK = """
import sys
import crest_train.tasks as tasks
tasks.__path__.append(sys.argv[1])
from crest_train.tasks import TASKS, make_env, make_expert
assert "lift_short" in TASKS.known(), TASKS.known()
env, expert = make_env("lift_short"), make_expert("lift_short")
assert env.horizon == 90
env.reset(seed=0)
expert.reset()
for t in range(env.horizon):
    env.step(expert.action(env))
    if env.success():
        break
assert env.success(), "the expert did not lift the cube"
import gymnasium
import crest_train.tasks.gym_env  # noqa: F401
assert "crest_train/LiftShort-v0" in gymnasium.registry
from crest_train.algos.dart import DartConfig
from crest_train.config import Config, TaskConfig
from crest_train.plugins import check_plugins, task_names
cfg = Config(task=TaskConfig("lift_short"), algo=DartConfig())
check_plugins(cfg)
assert task_names(cfg) == ("lift_short",)
print("ok", t + 1)
"""


def test_a_task_module_is_all_a_new_task_needs(tmp_path):
    (tmp_path / "lift_short.py").write_text(textwrap.dedent(MODULE))
    proc = subprocess.run(
        [sys.executable, "-c", CHECK, str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok ")
