"""A task's envs are built on first use and freed between a suite's tasks."""

from pathlib import Path

from crest_train.taskrun import TaskRun, make_task_env


def test_envs_are_lazy_and_rebuilt_after_release(tmp_path: Path):
    built = []

    def make():
        built.append(make_task_env("lift", 0))
        return built[-1]

    tr = TaskRun("lift", tmp_path, make, n_envs=3)
    assert built == []
    first = tr.env0
    assert len(built) == 1 and tr.envs[0] is first and len(built) == 3
    assert tr.envs is tr.envs  # no rebuild while alive
    tr.release()
    assert all(env.env is None for env in built)  # closed
    assert len(tr.envs) == 3 and len(built) == 6 and tr.env0 is built[3]
    tr.close()
