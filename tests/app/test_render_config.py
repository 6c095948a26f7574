"""``task.render`` and ``policy.inputs`` (#17): validated at composition, recorded, checked.

A checkpoint trained here on images records its render flags (``render.json``); auditing it
under other flags stops the run with one line naming ``task.render`` unless
``task.render.allow_mismatch=true``. Defaults leave the config hash of state-only runs as it
was, so earlier rows keep their identity.
"""

import json
from dataclasses import replace
from pathlib import Path

from crest_train.config import Config, PolicyConfig, RenderConfig, TaskConfig
from crest_train.policies.render_record import read_render_record, write_render_record
from crest_train.provenance import config_hash
from tests import runs
from tests.app.test_byo_inputs import one_line_error


def _image_checkpoint(tmp_path, flags: dict):
    """An image checkpoint's ``config.json`` (our keys) and the ``render.json`` we write."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    features = {
        "observation.state": {"type": "STATE", "shape": [9]},
        "observation.images.agentview": {"type": "VISUAL", "shape": [3, 32, 32]},
    }
    (ckpt / "config.json").write_text(json.dumps({"type": "act", "input_features": features}))
    write_render_record(ckpt, ["agentview"], 32, flags)
    return ckpt


def test_render_record_round_trip_and_nothing_for_state_policies(tmp_path):
    flags = RenderConfig(reflections=False).flags()
    assert flags == {"reflections": False, "shadows": True, "skybox": True}
    write_render_record(tmp_path, ["agentview", "wrist"], 64, flags)
    record = read_render_record(tmp_path)
    assert record == {"cameras": ["agentview", "wrist"], "image_size": 64, "render": flags}
    other = tmp_path / "state"
    other.mkdir()
    write_render_record(other, [], 64, flags)
    assert read_render_record(other) is None


def test_defaults_keep_the_config_hash_and_a_setting_changes_it():
    base = Config()
    assert config_hash(base) == config_hash(replace(base, task=TaskConfig(render=RenderConfig())))
    dark = replace(base, task=TaskConfig(render=RenderConfig(reflections=False)))
    assert config_hash(dark) != config_hash(base)
    reads = replace(base, policy=PolicyConfig(inputs=["observation.state"]))
    assert config_hash(reads) != config_hash(base)


def test_a_checkpoint_rendered_otherwise_is_refused_in_one_line(tmp_path):
    ckpt = _image_checkpoint(tmp_path, RenderConfig(reflections=False).flags())
    run = [
        "+experiment=audit",
        "task=lift",
        f"policy.checkpoint={ckpt}",
        f"hydra.run.dir={tmp_path / 'r'}",
    ]
    line = one_line_error(runs.run_crest(*run, rc=2))
    assert "task.render" in line and "reflections=False" in line
    assert "task.render.reflections=false" in line and "allow_mismatch" in line
    assert not (tmp_path / "r" / "rows.jsonl").exists()


def test_unknown_render_flag_and_unknown_input_key_name_the_field(tmp_path):
    proc = runs.run_crest("+experiment=smoke", "task.render.mirrors=false", rc=1)
    assert "Key 'mirrors' not in 'RenderConfig'" in proc.stderr  # Hydra's own schema check
    line = one_line_error(
        runs.run_crest("+experiment=smoke", "policy.inputs=[observation.depth]", rc=2)
    )
    assert "policy.inputs" in line and "observation.depth" in line


def test_cameras_make_the_default_policy_the_vision_preset():
    """``task.cameras=[...]`` with the default ``crest_mlp`` trains the vision preset."""
    import yaml

    import crest_train

    path = Path(crest_train.__file__).parent / "conf" / "policy" / "crest_mlp_vision.yaml"
    preset = yaml.safe_load(path.read_text())
    vision = Config(task=TaskConfig(cameras=["agentview", "wrist"]))
    assert vision.policy.overrides == preset["overrides"]
    assert vision.policy.overrides["chunk_size"] == 8
    assert vision.policy.batch_size == preset["batch_size"]
    assert Config().policy.overrides == {}  # no cameras: the state default as it was
    own = Config(
        task=TaskConfig(cameras=["agentview"]), policy=PolicyConfig(overrides={"chunk_size": 1})
    )
    assert own.policy.overrides == {"chunk_size": 1}
