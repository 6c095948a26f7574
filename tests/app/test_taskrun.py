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


def _cfg(**parts):
    from crest_train.algos.dart import DartConfig
    from crest_train.config import Config, PolicyConfig, TaskConfig

    return Config(
        task=TaskConfig(**parts.get("task", {})),
        policy=PolicyConfig(**parts.get("policy", {})),
        algo=DartConfig(),
    )


def _checkpoint(tmp_path: Path, features: dict) -> str:
    import json

    (tmp_path / "config.json").write_text(json.dumps({"input_features": features}))
    return str(tmp_path)


def test_task_view_rules(tmp_path: Path):
    from crest_train.taskrun import View, task_view

    assert task_view(_cfg(), "lift") == View("crest", (), 128, 0, False)
    oft = {"type": "openvla_oft_remote", "url": "http://127.0.0.1:1"}
    assert task_view(_cfg(policy=oft), "libero_object/0") == View(
        "openvla_oft", ("agentview", "wrist"), 256, 280, False
    )
    blind = task_view(_cfg(policy=oft, task={"cameras": []}), "libero_object/0")
    assert blind.cameras == ()
    crest_images = _checkpoint(
        tmp_path,
        {
            "observation.state": {"type": "STATE", "shape": [9]},
            "observation.images.wrist": {"type": "VISUAL", "shape": [3, 64, 64]},
        },
    )
    view = task_view(_cfg(policy={"checkpoint": crest_images}), "lift")
    assert view == View("crest", ("wrist",), 64, 0, True)
    sized = task_view(_cfg(policy={"checkpoint": crest_images}, task={"image_size": 96}), "lift")
    assert sized.image_size == 96 and sized.cameras == ("wrist",)
