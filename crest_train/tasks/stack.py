"""Stack (robosuite ``Stack``): cubeA onto cubeB; its closed-loop privileged scripted expert.

The phase is inferred from the sim state at every call: cubeA resting on cubeB and released
-> back off upwards; cubeA held low over cubeB -> open; cubeA held -> carry it (tracking the
cube, not the hand) over cubeB and lower it; otherwise grasp cubeA (``GraspPlanner``: hover,
open, descend, close, re-open after a miss). A cube that slips is simply grasped again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crest_train.envs.spec import TaskSpec
from crest_train.tasks.base import robosuite_task
from crest_train.tasks.control import OPEN, Target, box_down_mat
from crest_train.tasks.grasping import (
    GraspingExpert,
    GraspingParams,
    GripView,
    Plan,
    carry_to,
    grip_view,
)

SPEC = TaskSpec(
    name="stack",
    env_name="Stack",
    horizon=250,
    object_joints=("cubeA_joint0", "cubeB_joint0"),
    env_state_keys=(  # == "object-state" (23)
        "cubeA_pos",
        "cubeA_quat",
        "cubeB_pos",
        "cubeB_quat",
        "gripper_to_cubeA",
        "gripper_to_cubeB",
        "cubeA_to_cubeB",
    ),
    success_doc="cubeA 4 cm above the table, touching cubeB, not grasped",
)

CUBE_A_HALF, CUBE_B_HALF = 0.02, 0.025
"""Half sizes of robosuite Stack's cubes, metres."""


@dataclass
class StackExpertParams(GraspingParams):
    """Gains (``GraspingParams``) and geometry of the stack expert (metres, radians).

    Attributes:
        grasp: top-down grasp geometry of cubeA.
        clearance: height of cubeA's bottom above cubeB's top while travelling.
        place_gap: cubeA's bottom above cubeB's top when lowering ends.
        place_xy_tol: horizontal cubeA-over-cubeB error below which it is lowered.
        release_dz: cubeA's bottom within this of cubeB's top -> open.
    """

    clearance: float = 0.04
    place_gap: float = 0.003
    place_xy_tol: float = 0.012
    release_dz: float = 0.01


class StackExpert(GraspingExpert):
    """Scripted stack expert.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of hover height and position gain.
    """

    params_class = StackExpertParams

    def plan(self, env) -> Target:
        """Retreat once stacked, open once placed, else grasp and carry cubeA (a stack env)."""
        rs, data = env.env, env.sim.data
        cube_b = data.body_xpos[rs.cubeB_body_id].copy()
        view = grip_view(env, data.body_xpos[rs.cubeA_body_id], rs.cubeA)
        if self._stacked(view, cube_b):
            plan = ("retreat", np.array([*view.eef[:2], view.obj[2] + 0.08]), OPEN)
        else:
            plan = self.release_or_grasp(
                view,
                lambda slack: self._placed(view, cube_b, slack),
                lambda v: self._carry(v, cube_b),
            )
        phase, target, grip = plan
        mat_a = data.body_xmat[rs.cubeA_body_id].reshape(3, 3)
        return phase, target, box_down_mat(mat_a, env.eef_mat()), grip

    def _stacked(self, v: GripView, cube_b: np.ndarray) -> bool:
        """Whether cubeA rests on cubeB and is not held."""
        rest = CUBE_A_HALF + CUBE_B_HALF
        on_top = abs(v.obj[2] - cube_b[2] - rest) < 0.01
        return not v.grasped and on_top and np.linalg.norm(v.obj[:2] - cube_b[:2]) < 0.03

    def _placed(self, v: GripView, cube_b: np.ndarray, slack: float) -> bool:
        """Whether the held cubeA is low enough over cubeB to let go (tolerances x ``slack``)."""
        p = self.params
        low = v.obj[2] - (cube_b[2] + CUBE_B_HALF + CUBE_A_HALF) < slack * p.release_dz
        return low and np.linalg.norm(v.obj[:2] - cube_b[:2]) < slack * p.place_xy_tol

    def _carry(self, v: GripView, cube_b: np.ndarray) -> Plan:
        p = self.params
        rest = cube_b[2] + CUBE_B_HALF + CUBE_A_HALF
        goal = np.array([*cube_b[:2], rest + p.place_gap])
        aligned = np.linalg.norm(v.obj[:2] - cube_b[:2]) < p.place_xy_tol
        target = carry_to(v, goal, rest + p.clearance, p.place_xy_tol)
        return ("lower" if aligned else "carry"), target, 1.0


TASK = robosuite_task(
    SPEC,
    expert=StackExpert,
    instruction="stack the red cube on the green cube",
    obs_dims=(9, 23),
    gym_id="crest_train/Stack-v0",
)
