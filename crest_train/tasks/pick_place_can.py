"""PickPlaceCan (robosuite ``PickPlaceCan``): the can into its bin; its scripted expert.

The phase is inferred from the sim state at every call: the can rests in its target bin
quadrant and is released -> back off upwards (success needs the grip site >= 7 cm from the
can); the can is held low over the goal -> open; the can is held -> carry it (tracking the
can, not the hand) at a safe height to the goal and lower it; otherwise grasp it top-down
(``GraspPlanner``). A can that slips is grasped again wherever it lies.

The target quadrant's centre is at the edge of the Panda's reach, so the goal is shifted
towards the robot (still well inside the quadrant, whose half sizes are ~10 x 12 cm).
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
    name="pick_place_can",
    env_name="PickPlaceCan",  # PickPlace(single_object_mode=2, object_type="can")
    horizon=300,
    # The other three objects' joints exist but robosuite parks them at (10, 10, 10).
    object_joints=("Can_joint0",),
    env_state_keys=("Can_pos", "Can_quat", "Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat"),
    helper_keys=("world_pose_in_gripper",),  # read by Can_to_robot0_eef_{pos,quat}
    success_doc="can in its bin quadrant, < 10 cm above the bin, grip site >= 7 cm away",
)

CAN_HALF_HEIGHT = 0.04
"""Half height of robosuite's can, metres (its radius is 0.025)."""


@dataclass
class PickPlaceCanExpertParams(GraspingParams):
    """Gains (``GraspingParams``) and geometry of the pick-place-can expert (metres, radians).

    Attributes:
        grasp: top-down grasp geometry of the can (grip site at the can's centre).
        goal_shift: (dx, dy) from the quadrant centre to the place goal.
        travel_z: can-centre height while travelling between bins.
        drop: can bottom above the bin floor when it is let go.
        place_xy_tol: horizontal can-over-goal error below which it is lowered.
        retreat_z: grip-site height above the can centre after letting go.
    """

    goal_shift: tuple[float, float] = (-0.03, -0.04)
    travel_z: float = 1.0
    drop: float = 0.02
    place_xy_tol: float = 0.02
    retreat_z: float = 0.12


class PickPlaceCanExpert(GraspingExpert):
    """Scripted pick-place-can expert.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of hover height, position gain
            and the place goal (up to 1 cm towards the robot in x and y: a goal further out
            than the default is at the edge of the arm's reach).
    """

    params_class = PickPlaceCanExpertParams

    def vary(self, rng: np.random.Generator) -> None:
        """Position gain and hover height, then the goal up to 1 cm towards the robot."""
        super().vary(rng)
        shift = rng.uniform([-0.01, -0.01], [0.0, 0.0])
        self.params.goal_shift = tuple(np.add(self.params.goal_shift, shift))

    def plan(self, env) -> Target:
        """Retreat once placed and released, else grasp, carry and release the can."""
        rs = env.env
        can = rs.objects[rs.object_id]
        view = grip_view(env, env.sim.data.body_xpos[rs.obj_body_id[can.name]], can)
        goal = self._goal(rs)
        phase, target, grip = self._plan(view, goal, rs.not_in_bin(view.obj, rs.object_id))
        mat = box_down_mat(np.eye(3), env.eef_mat())  # the can is round: keep a square heading
        return phase, target, mat, grip

    def _goal(self, rs) -> np.ndarray:
        """Can-centre place goal (3,): shifted quadrant centre, ``drop`` above the bin floor."""
        centre = rs.target_bin_placements[rs.object_id]
        floor = rs.bin2_pos[2] + 0.02  # bin floor top, as the can rests at reset
        xy = centre[:2] + np.asarray(self.params.goal_shift)
        return np.array([*xy, floor + CAN_HALF_HEIGHT + self.params.drop])

    def _plan(self, v: GripView, goal: np.ndarray, outside: bool) -> Plan:
        p = self.params
        if not v.grasped and not outside:
            self._releasing = False
            return "retreat", np.array([*v.eef[:2], v.obj[2] + p.retreat_z]), OPEN

        def placed(slack: float) -> bool:
            over = np.linalg.norm(v.obj[:2] - goal[:2]) < slack * p.place_xy_tol
            return over and v.obj[2] < goal[2] + slack * 0.015

        return self.release_or_grasp(v, placed, lambda view: self._carry(view, goal))

    def _carry(self, v: GripView, goal: np.ndarray) -> Plan:
        p = self.params
        target = carry_to(v, goal, p.travel_z, p.place_xy_tol)
        aligned = np.linalg.norm(v.obj[:2] - goal[:2]) < p.place_xy_tol
        return ("lower" if aligned else "carry"), target, 1.0


TASK = robosuite_task(
    SPEC,
    expert=PickPlaceCanExpert,
    instruction="pick up the can and place it in its bin",
    obs_dims=(9, 14),
    gym_id="crest_train/PickPlaceCan-v0",
)
