import numpy as np
import pytest

from crest_train.envs.base import SimEnv
from crest_train.tasks import make_env


def test_protocol_and_indices(lift_env):
    assert isinstance(lift_env, SimEnv)
    lift_env.reset(0)
    assert lift_env.action_dim == 7 and lift_env.horizon == 150
    assert lift_env.object_joints == ("cube_joint0",)
    names = [lift_env.sim.model.joint_id2name(i) for i in range(lift_env.sim.model.njnt)]
    arm = [lift_env.sim.model.get_joint_qpos_addr(n) for n in names if "robot0_joint" in n]
    assert lift_env.arm_qpos_indices.tolist() == arm and len(arm) == 7


def test_env_args_roundtrip_and_errors(lift_env):
    args = lift_env.env_args()
    assert args["env_name"] == "Lift" and args["type"] == 1
    assert args["env_kwargs"]["controller_configs"]["type"] == "OSC_POSE"
    assert args["env_kwargs"]["robots"] == ["Panda"]
    rebuilt = type(lift_env).from_env_args(args, lift_env.spec)
    assert rebuilt.task == "lift" and rebuilt.env_args() == args
    rebuilt.close()
    with pytest.raises(ValueError, match="not robosuite"):
        type(lift_env).from_env_args({"env_name": "Lift", "type": 2}, lift_env.spec)


def test_set_qpos_and_eef(lift_env):
    lift_env.reset(1)
    q = lift_env.qpos()
    q[lift_env.arm_qpos_indices[0]] += 0.05
    before = lift_env.eef_pos()
    obs = lift_env.set_qpos(q)
    assert np.array_equal(lift_env.qpos(), q)
    assert not np.allclose(before, lift_env.eef_pos())
    assert np.allclose(obs["observation.state"][:3], lift_env.eef_pos(), atol=1e-6)


def test_reset_to_flat_injects_state(lift_env, mixed_actions):
    lift_env.reset(4)
    for a in mixed_actions(4, 30):
        lift_env.step(a)
    flat, xml = lift_env.flat_state(), lift_env.model_xml()
    obs = lift_env.observation()
    other = make_env("lift")
    other.reset(9)
    injected = other.reset_to_flat(flat, xml)
    assert np.array_equal(other.flat_state(), flat)
    for key, value in obs.items():
        assert np.allclose(injected[key], value, atol=1e-6)
    other.step(np.zeros(7))  # continues without a jump
    assert np.linalg.norm(other.eef_pos() - lift_env.eef_pos()) < 0.02
    other.close()


def test_reset_to_flat_gripper_action(lift_env):
    lift_env.reset(0)
    flat = lift_env.flat_state()
    lift_env.reset_to_flat(flat, gripper_action=1.0)
    assert np.array_equal(lift_env.robot.gripper.current_action, [-1.0, 1.0])  # Panda: closed
    lift_env.reset_to_flat(flat)  # inferred: the fingers hold their current opening
    ctrl = lift_env.robot.gripper.current_action * 0.02 + np.array([0.02, -0.02])
    assert np.allclose(ctrl, lift_env.qpos()[7:9])
