"""Compose every config file in conf/ and turn it into typed objects; bad values fail early."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import crest_train
from crest_train.config import Config, register_configs, to_config

CONF = Path(crest_train.__file__).parent / "conf"
register_configs()


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


@pytest.mark.parametrize(
    "group,name",
    [(p.parent.name, p.stem) for p in sorted(CONF.glob("*/*.yaml"))],
)
def test_every_config_file_composes(group, name):
    override = f"+experiment={name}" if group == "experiment" else f"{group}={name}"
    untrainable = group == "policy" and name in ("zero", "expert", "remote", "openvla_oft_remote")
    cfg = to_config(_compose([override] + (["stages=0"] if untrainable else [])))
    assert isinstance(cfg, Config)


def test_experiment_presets_differ():
    smoke = to_config(_compose(["+experiment=smoke"]))
    full = to_config(_compose(["+experiment=dart_recovery"]))
    assert smoke.demos.n_train < full.demos.n_train
    assert full.audit.sigmas == [0.01, 0.03, 0.1] and full.audit.phases == [0.0, 0.25, 0.5, 0.75]


@pytest.mark.parametrize(
    "override,message",
    [
        ("algo.name=foo", "unknown algo 'foo'; known: bc, dagger, dart, filtered_bc, residual_rl"),
        ("task.name=foo", "unknown task 'foo'; known: .*lift"),
        ("audit.family=foo", "unknown audit.family 'foo'; known: action_noise, .*robot_joint"),
        ("policy.type=foo", "unknown policy 'foo'; known:"),
        ("audit.sigmas=[0.01,0.1]", "audit.sigmas: must contain audit.auc_upper=0.03"),
        ("audit.phases=[1.5]", "audit.phases"),
        ("demos.n_audit=0", "demos.n_audit: must be >= 1"),
        ("wandb.mode=cloud", "wandb.mode"),
        ("algo.resets=anywhere", "algo.resets: must be crest or initial_states"),
        ("algo.label_budget=-1", "algo.label_budget: must be >= 0"),
        ("audit.horizon_mode=long", "audit.horizon_mode: must be remaining or full"),
        ("task.name=foo", "known: .*suite_default"),
        ("audit.construction=teleport", "unknown audit.construction 'teleport'; known: inj"),
        ("audit.executor=cluster", "unknown audit.executor 'cluster'; known: process, ray"),
        ("demos.path=/nonexistent/demos.hdf5", "demos.path: no file at '/nonexistent/"),
        ("policy.checkpoint=/nonexistent/%task%", "policy.checkpoint: no checkpoint at"),
        ("algo.expert=oracle", "algo.expert: must be scripted or corrective"),
        ("algo=bc algo.expert=corrective", "algo.expert: bc records fresh demos"),
        ("arms=[dart,foo]", "unknown arms 'foo'; known: bc, dagger"),
        ("arms=[dart,dart]", "arms: repeated arm"),
        ("algo.reset_sigma_dist=gamma", "unknown algo.reset_sigma_dist 'gamma'"),
        ("algo.curriculum_threshold=2", "algo.curriculum_threshold: must be in"),
        (
            "policy=expert stages=0 audit.executor=process",
            "audit.executor: policy 'expert' reads the envs it acts in",
        ),
    ],
)
def test_bad_values_fail_with_field_name(override, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
        to_config(_compose(override.split()))


def test_arms_resolve_to_algo_configs():
    from crest_train.config import arm_algos

    cfg = to_config(_compose(["arms=[dart,dagger_twin]", "algo.label_budget=77"]))
    arms = arm_algos(cfg)
    assert list(arms) == ["dart", "dagger_twin"]
    assert (arms["dagger_twin"].name, arms["dagger_twin"].resets) == ("dagger", "initial_states")
    assert arms["dart"].resets == "crest" and arms["dagger_twin"].label_budget == 77
    twin = to_config(_compose(["algo.resets=initial_states"]))
    assert list(arm_algos(twin)) == ["dart_twin"]


def test_compare_interventions_preset():
    cfg = to_config(_compose(["+experiment=compare_interventions"]))
    assert cfg.task.name == "suite_default" and len(cfg.arms) == 9
    assert {a.removesuffix("_twin") for a in cfg.arms} == {
        "bc",
        "dart",
        "dagger",
        "filtered_bc",
        "residual_rl",
    }


def test_unknown_key_is_rejected():
    # OmegaConf.to_object silently drops a key added with '+'; to_config names it.
    with pytest.raises(ValueError, match="audit.nosuchfield: unknown field; known: auc_upper"):
        to_config(_compose(["+audit.nosuchfield=1"]))


def test_suite_names_its_tasks():
    cfg = to_config(_compose(["task=suite_default"]))
    assert cfg.task.tasks == ("lift", "stack", "pick_place_can", "door")
    assert to_config(_compose(["task=stack"])).task.tasks == ("stack",)


def test_suite_needs_per_task_checkpoints_and_no_single_demo_file(tmp_path):
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(ValueError, match=r"policy.checkpoint: a suite needs one checkpoint"):
        to_config(_compose(["task=suite_default", f"policy.checkpoint={tmp_path / 'ckpt'}"]))
    for t in ("lift", "stack", "pick_place_can", "door"):
        (tmp_path / t).mkdir()
    cfg = to_config(_compose(["task=suite_default", f"policy.checkpoint={tmp_path}/%task%"]))
    assert cfg.policy.checkpoint_for("door") == str(tmp_path / "door")
    demo_file = tmp_path / "demos.hdf5"
    demo_file.write_bytes(b"")
    with pytest.raises(ValueError, match=r"demos.path: one demo file cannot serve the suite"):
        to_config(_compose(["task=suite_default", f"demos.path={demo_file}"]))
