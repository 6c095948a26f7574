"""Closed-loop privileged scripted expert for robosuite PickPlaceCan (can into its bin).

The phase is inferred from the sim state at every call: the can rests in its target bin
quadrant and is released -> back off upwards (success needs the grip site >= 7 cm from the
can); the can is held low over the goal -> open; the can is held -> carry it (tracking the
can, not the hand) at a safe height to the goal and lower it; otherwise grasp it top-down
(``GraspPlanner``). A can that slips is grasped again wherever it lies.

The target quadrant's centre is at the edge of the Panda's reach, so the goal is shifted
towards the robot (still well inside the quadrant, whose half sizes are ~10 x 12 cm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from crest_train.envs.experts.common import (
    OPEN,
    GraspParams,
    GraspPlanner,
    GripView,
    Plan,
    box_down_mat,
    carry_to,
    grip_view,
    servo,
)
from crest_train.envs.robosuite_env import RobosuiteEnv

CAN_HALF_HEIGHT = 0.04
"""Half height of robosuite's can, metres (its radius is 0.025)."""


@dataclass
class PickPlaceCanExpertParams:
    """Gains and geometry of the pick-place-can expert (metres, radians).

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        grasp: top-down grasp geometry of the can (grip site at the can's centre).
        goal_shift: (dx, dy) from the quadrant centre to the place goal.
        travel_z: can-centre height while travelling between bins.
        drop: can bottom above the bin floor when it is let go.
        place_xy_tol: horizontal can-over-goal error below which it is lowered.
        retreat_z: grip-site height above the can centre after letting go.
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    grasp: GraspParams = field(default_factory=GraspParams)
    goal_shift: tuple[float, float] = (-0.03, -0.04)
    travel_z: float = 1.0
    drop: float = 0.02
    place_xy_tol: float = 0.02
    retreat_z: float = 0.12


class PickPlaceCanExpert:
    """Scripted pick-place-can expert.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of hover height, position gain
            and the place goal (up to 1 cm towards the robot in x and y: a goal further out
            than the default is at the edge of the arm's reach).
    """

    def __init__(
        self,
        params: PickPlaceCanExpertParams | None = None,
        rng: np.random.Generator | None = None,
    ):
        self.params = params or PickPlaceCanExpertParams()
        if rng is not None:
            p = self.params
            p.pos_gain *= rng.uniform(0.8, 1.25)
            p.grasp.hover *= rng.uniform(0.8, 1.25)
            shift = rng.uniform([-0.01, -0.01], [0.0, 0.0])
            p.goal_shift = tuple(np.add(p.goal_shift, shift))
        self._grasp = GraspPlanner(self.params.grasp)
        self.reset()

    @property
    def approach_offset(self) -> np.ndarray | None:
        """Horizontal offset (2,), metres, of the first hover point (``GraspPlanner``)."""
        return self._grasp.approach_offset

    @approach_offset.setter
    def approach_offset(self, offset: np.ndarray | None) -> None:
        self._grasp.approach_offset = offset

    def reset(self) -> None:
        """Forget the short-term memory (call at episode start or when taking over)."""
        self._grasp.reset()
        self._releasing = False
        self.phase = "approach"

    def action(self, env: RobosuiteEnv) -> np.ndarray:
        """The expert's action (7,) in [-1, 1] for the env's current state.

        Args:
            env: a pick_place_can ``RobosuiteEnv``; its sim state is read, never changed.
        """
        rs = env.env
        can = rs.objects[rs.object_id]
        view = grip_view(env, env.sim.data.body_xpos[rs.obj_body_id[can.name]], can)
        goal = self._goal(rs)
        self.phase, target, grip = self._plan(view, goal, rs.not_in_bin(view.obj, rs.object_id))
        p = self.params
        mat = box_down_mat(np.eye(3), env.eef_mat())  # the can is round: keep a square heading
        return servo(env, target, mat, grip, p.pos_gain, p.rot_gain)

    def _goal(self, rs) -> np.ndarray:
        """Can-centre place goal: shifted quadrant centre, ``drop`` above the bin floor."""
        centre = rs.target_bin_placements[rs.object_id]
        floor = rs.bin2_pos[2] + 0.02  # bin floor top, as the can rests at reset
        xy = centre[:2] + np.asarray(self.params.goal_shift)
        return np.array([*xy, floor + CAN_HALF_HEIGHT + self.params.drop])

    def _plan(self, v: GripView, goal: np.ndarray, outside: bool) -> Plan:
        p = self.params
        if not v.grasped and not outside:
            self._releasing = False
            return "retreat", np.array([*v.eef[:2], v.obj[2] + p.retreat_z]), OPEN
        slack = 2.0 if self._releasing else 1.0
        over = np.linalg.norm(v.obj[:2] - goal[:2]) < slack * p.place_xy_tol
        if v.grasped and over and v.obj[2] < goal[2] + slack * 0.015:
            self._releasing = True
            return "release", v.eef.copy(), OPEN
        self._releasing = False
        return self._grasp.plan(v, lambda view: self._carry(view, goal))

    def _carry(self, v: GripView, goal: np.ndarray) -> Plan:
        p = self.params
        target = carry_to(v, goal, p.travel_z, p.place_xy_tol)
        aligned = np.linalg.norm(v.obj[:2] - goal[:2]) < p.place_xy_tol
        return ("lower" if aligned else "carry"), target, 1.0
