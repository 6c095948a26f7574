"""Lift (robosuite ``Lift``): lift the cube; its closed-loop privileged scripted expert.

The expert infers the phase from the sim state at every call (cube grasped? gripper over the
cube? fingers open?), so it can take over from any state: a noisy rollout, a learner's state,
a perturbed mid-task state. It grasps the cube top-down (``GraspPlanner``: hover, open,
descend, close, re-open after a close that caught nothing), then lifts it straight up.
Arm commands are proportional to the end-effector error, clipped to [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.envs.spec import TaskSpec
from crest_train.tasks.base import robosuite_task
from crest_train.tasks.control import CLOSE, Target, box_down_mat
from crest_train.tasks.grasping import GraspingExpert, GraspingParams, grip_view

SPEC = TaskSpec(
    name="lift",
    env_name="Lift",
    horizon=150,
    object_joints=("cube_joint0",),
    env_state_keys=("cube_pos", "cube_quat", "gripper_to_cube_pos"),  # == "object-state"
    success_doc="cube centre more than 4 cm above the table top",
)


@dataclass
class LiftExpertParams(GraspingParams):
    """Gains (``GraspingParams``) and geometry of the lift expert (metres, radians).

    Attributes:
        grasp: top-down grasp geometry and tolerances of the cube.
        lift_height: grip-site target height above the table top while lifting.
    """

    lift_height: float = 0.14


class LiftExpert(GraspingExpert):
    """Scripted lift expert: hover over the cube, open, descend, close, lift.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of hover height and position gain.
    """

    params_class = LiftExpertParams

    def vary(self, rng: np.random.Generator) -> None:
        """Hover height, then position gain, x U(0.8, 1.25) each (lift's draw order)."""
        self.params.grasp.hover *= rng.uniform(0.8, 1.25)
        self.params.pos_gain *= rng.uniform(0.8, 1.25)

    def plan(self, env) -> Target:
        """Grasp the cube, then lift it to ``lift_height`` above the table (a lift env)."""
        rs, data = env.env, env.sim.data
        view = grip_view(env, data.body_xpos[rs.cube_body_id], rs.cube)
        lift_z = float(rs.model.mujoco_arena.table_offset[2]) + self.params.lift_height
        phase, target, grip = self._grasp.plan(
            view, lambda v: ("lift", np.array([*v.eef[:2], lift_z]), CLOSE)
        )
        cube_mat = data.body_xmat[rs.cube_body_id].reshape(3, 3)
        return phase, target, box_down_mat(cube_mat, env.eef_mat()), grip


TASK = robosuite_task(
    SPEC,
    expert=LiftExpert,
    instruction="lift the cube",
    obs_dims=(9, 10),
    gym_id="crest_train/Lift-v0",
)
