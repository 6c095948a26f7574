"""Compose every config file in conf/ and turn it into typed objects; bad values fail early."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import crest_train
from crest_train.algos import ALGOS
from crest_train.config import Config, PolicyConfig
from crest_train.plugins import arm_algos, register_configs, task_names
from crest_train.plugins import validated as to_config
from crest_train.policies.build import trainable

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
    untrainable = group == "policy" and not trainable(_compose([override]).policy.type)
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
        ("algo.name=foo", "unknown algo 'foo'; known: " + ", ".join(ALGOS.known())),
        ("task.name=foo", "unknown task 'foo'; known: .*lift"),
        ("audit.family=foo", "unknown audit.family 'foo'; known: action_noise, .*robot_joint"),
        ("policy.type=foo", "unknown policy 'foo'; known:"),
        ("audit.sigmas=[0.01,0.1]", "audit.sigmas: must contain audit.auc_upper=0.03"),
        ("audit.phases=[1.5]", "audit.phases"),
        ("demos.n_audit=0", "demos.n_audit: must be >= 1"),
        ("wandb.mode=cloud", "wandb.mode"),
        ("algo.resets=anywhere", "unknown algo.resets 'anywhere'; known: crest, initial_states"),
        ("algo.label_budget=-1", "algo.label_budget: must be >= 0"),
        ("audit.horizon_mode=long", "audit.horizon_mode: must be remaining or full"),
        ("task.name=foo", "known: .*suite_default"),
        ("audit.construction=teleport", "unknown audit.construction 'teleport'; known: inj"),
        ("audit.executor=cluster", "unknown audit.executor 'cluster'; known: auto, process"),
        ("audit.n_workers=-1", "audit.n_workers: must be >= 0"),
        ("demos.path=/nonexistent/demos.hdf5", "demos.path: no file at '/nonexistent/"),
        ("policy.checkpoint=/nonexistent/%task%", "policy.checkpoint: no checkpoint at"),
        ("algo.expert=oracle", "unknown algo.expert 'oracle'; known: corrective, scripted"),
        ("algo=bc algo.expert=corrective", "algo.expert: bc records fresh demos"),
        ("arms=[{algo:dart},{algo:foo}]", "unknown arms 'foo'; known: bc, dagger"),
        ("arms=[{algo:dart},{algo:dart}]", "arms: repeated arm"),
        ("arms=[{algo:dart,resets:nowhere}]", "unknown arms.resets 'nowhere'; known: crest"),
        (
            "arms=[{algo:dart,overrides:{beta:0.5}}]",
            "arms.dart.overrides: dart has no field 'beta'",
        ),
        ("algo=dagger algo.beta=2", "algo.beta: is a probability"),
        ("algo.name=dagger", "algo.name: 'dagger' is configured by DaggerConfig"),
        ("algo.reset_sigma_dist=gamma", "unknown algo.reset_sigma_dist 'gamma'"),
        ("algo=residual_rl algo.curriculum_threshold=2", "algo.curriculum_threshold: must be in"),
    ],
)
def test_bad_values_fail_with_field_name(override, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
        to_config(_compose(override.split()))


def test_arms_resolve_to_algo_configs():
    from crest_train.algos.dagger import DaggerConfig
    from crest_train.algos.residual_rl import ResidualRLConfig

    arms = (
        "arms=[{algo:dart},{algo:dagger,resets:initial_states},"
        "{algo:residual_rl,overrides:{rl_frames:9}}]"
    )
    cfg = to_config(_compose([arms, "algo.label_budget=77", "algo.action_noise=0.3"]))
    algos = arm_algos(cfg)
    assert list(algos) == ["dart", "dagger_twin", "residual_rl"]
    twin = algos["dagger_twin"]
    assert type(twin) is DaggerConfig and (twin.name, twin.resets) == ("dagger", "initial_states")
    assert algos["dart"].resets == "crest" and twin.label_budget == 77
    assert algos["dart"].action_noise == 0.3 and twin.beta == 1.0  # shared by name, else default
    rl = algos["residual_rl"]
    assert type(rl) is ResidualRLConfig and rl.rl_frames == 9 and rl.label_budget == 77
    twin = to_config(_compose(["algo.resets=initial_states"]))
    assert list(arm_algos(twin)) == ["dart_twin"]


def test_compare_interventions_preset():
    cfg = to_config(_compose(["+experiment=compare_interventions"]))
    assert cfg.task.name == "suite_default" and len(cfg.arms) == 9
    names = [a.name for a in cfg.arms]
    assert names == [
        "bc",
        "dart",
        "dart_twin",
        "dagger",
        "dagger_twin",
        "filtered_bc",
        "filtered_bc_twin",
        "residual_rl",
        "residual_rl_twin",
    ]
    algos = arm_algos(cfg)
    assert algos["residual_rl_twin"].rl_frames == 3000 and algos["bc"].label_budget == 3000


def test_a_field_of_another_algo_is_rejected():
    # algo=dart composes DartConfig, which has no DAgger field: Hydra names the key.
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="Could not override 'algo.beta'"):
        _compose(["algo.beta=0.5"])
    assert to_config(_compose(["algo=dagger", "algo.beta=0.5"])).algo.beta == 0.5


def test_unknown_key_is_rejected():
    # OmegaConf.to_object silently drops a key added with '+'; to_config names it.
    with pytest.raises(ValueError, match="audit.nosuchfield: unknown field; known: auc_upper"):
        to_config(_compose(["+audit.nosuchfield=1"]))


def test_suite_names_its_tasks():
    cfg = to_config(_compose(["task=suite_default"]))
    assert task_names(cfg) == ("lift", "stack", "pick_place_can", "door")
    assert task_names(to_config(_compose(["task=stack"]))) == ("stack",)


def test_suite_needs_per_task_checkpoints_and_no_single_demo_file(tmp_path):
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(ValueError, match=r"policy.checkpoint: a suite needs one checkpoint"):
        to_config(_compose(["task=suite_default", f"policy.checkpoint={tmp_path / 'ckpt'}"]))
    for t in ("lift", "stack", "pick_place_can", "door"):
        (tmp_path / t).mkdir()
    with pytest.raises(ValueError, match=r"policy.checkpoint: .*/lift/config.json: missing"):
        to_config(_compose(["task=suite_default", f"policy.checkpoint={tmp_path}/%task%"]))
    assert PolicyConfig(checkpoint=f"{tmp_path}/%task%").checkpoint_for("door") == str(
        tmp_path / "door"
    )
    demo_file = tmp_path / "demos.hdf5"
    demo_file.write_bytes(b"")
    with pytest.raises(ValueError, match=r"demos.path: one demo file cannot serve the suite"):
        to_config(_compose(["task=suite_default", f"demos.path={demo_file}"]))
