"""PickPlaceCan (robosuite ``PickPlaceCan``): the can into its bin; its scripted expert.

The phase is inferred from the sim state at every call: the can rests in its target bin
quadrant and is released -> back off upwards (success needs the grip site >= 7 cm from the
can); the can is held low over the goal -> open; the can is held -> carry it (tracking the
can, not the hand) at a safe height to the goal and lower it; otherwise grasp it top-down
(``GraspPlanner``). A can that slips is grasped again wherever it lies.

The target quadrant's centre is at the edge of the Panda's reach, so the goal is shifted
towards the robot (still well inside the quadrant, whose half sizes are ~10 x 12 cm).

The can is round, so the hand's heading about the vertical is free: the default expert keeps
the square heading nearest its own; the seeded variation (``vary``, ``PickPlaceCanVariation``)
turns it by a drawn offset per stage (grasp, carry, place) and carries the can through a drawn
waypoint between the bins first, the hand tilted on the way there (level again for the last
leg: tilted near the goal, at the edge of the arm's reach, the arm stalled stretched).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from crest_train.envs.spec import TaskSpec
from crest_train.tasks.base import robosuite_task
from crest_train.tasks.control import OPEN, Target, box_down_mat, down_mat, heading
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

PLACE_PHASES = ("lower", "release", "retreat")
"""Phases of the place stage (the heading ``yaws[2]``); ``carry`` / ``carry_via`` use
``yaws[1]`` (``carry_via`` also the carry tilt), every other phase (the grasp) ``yaws[0]``."""

CARRY_VIA_TOL = 0.03
"""Horizontal can distance (metres) from the carry waypoint at which it counts as reached."""


@dataclass(frozen=True)
class PickPlaceCanVariation:
    """Ranges of the expert's own seeded variation beyond the shared one (metres, radians).

    Attributes:
        yaw: half-range of the uniform hand heading offsets, one per stage (grasp, carry,
            place), from the square heading nearest the hand's first one.
        carry_via_low: low corner of the uniform carry waypoint box, relative to (goal x,
            goal y, ``travel_z``) (can centre; -y is towards the pick bin).
        carry_via_high: its high corner.
        carry_tilt: radius of the uniform hand tilt (a horizontal rotation vector, uniform
            direction) while carrying to the waypoint.
    """

    yaw: float = 0.8
    carry_via_low: tuple[float, float, float] = (-0.10, -0.34, -0.03)
    carry_via_high: tuple[float, float, float] = (0.02, -0.14, 0.08)
    carry_tilt: float = 0.3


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
        yaws: hand heading offsets while grasping, carrying and placing (``PLACE_PHASES``),
            from the square heading nearest the hand's first one; all 0: that square heading
            throughout (the default, bitwise).
        carry_via: can-centre waypoint of the carry, relative to (goal x, goal y,
            ``travel_z``), reached first (``CARRY_VIA_TOL``) while carrying; None: straight.
        carry_tilt: (x, y) rotation vector of the hand tilt while carrying to the waypoint
            (``carry_via``; world frame).
    """

    goal_shift: tuple[float, float] = (-0.03, -0.04)
    travel_z: float = 1.0
    drop: float = 0.02
    place_xy_tol: float = 0.02
    retreat_z: float = 0.12
    yaws: tuple[float, float, float] = (0.0, 0.0, 0.0)
    carry_via: tuple[float, float, float] | None = None
    carry_tilt: tuple[float, float] = (0.0, 0.0)


class PickPlaceCanExpert(GraspingExpert):
    """Scripted pick-place-can expert.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for seeded variations of hover height, position gain, the
            place goal (up to 1 cm towards the robot in x and y: a goal further out than the
            default is at the edge of the arm's reach), the hand heading per stage, the carry
            waypoint and tilt (``variation_ranges``).

    Attributes:
        variation_ranges: the ranges of ``vary``'s heading, waypoint and tilt draws.
    """

    params_class = PickPlaceCanExpertParams
    variation_ranges = PickPlaceCanVariation()

    def vary(self, rng: np.random.Generator) -> None:
        """Gain, hover, the goal up to 1 cm towards the robot; then headings, waypoint, tilt.

        Draw order (after ``GraspingExpert.vary``'s two): the goal shift (2), the three
        stage headings, the carry waypoint (3), the tilt's direction and radius.
        """
        super().vary(rng)
        shift = rng.uniform([-0.01, -0.01], [0.0, 0.0])
        self.params.goal_shift = tuple(np.add(self.params.goal_shift, shift))
        r = self.variation_ranges
        self.params.yaws = tuple(float(y) for y in rng.uniform(-r.yaw, r.yaw, 3))
        via = rng.uniform(r.carry_via_low, r.carry_via_high)
        self.params.carry_via = tuple(float(x) for x in via)
        angle, radius = rng.uniform(0.0, 2.0 * np.pi), rng.uniform(0.0, r.carry_tilt)
        self.params.carry_tilt = (float(radius * np.cos(angle)), float(radius * np.sin(angle)))

    def reset(self) -> None:
        """Forget the grasp memory; re-arm the carry waypoint and the heading reference."""
        super().reset()
        self._via_pending = True
        self._base_heading: float | None = None

    def plan(self, env) -> Target:
        """Retreat once placed and released, else grasp, carry and release the can."""
        rs = env.env
        can = rs.objects[rs.object_id]
        view = grip_view(env, env.sim.data.body_xpos[rs.obj_body_id[can.name]], can)
        goal = self._goal(rs)
        phase, target, grip = self._plan(view, goal, rs.not_in_bin(view.obj, rs.object_id))
        p = self.params
        if any(p.yaws) or any(p.carry_tilt):
            return phase, target, self._varied_mat(phase, env.eef_mat()), grip
        mat = box_down_mat(np.eye(3), env.eef_mat())  # the can is round: keep a square heading
        return phase, target, mat, grip

    def _varied_mat(self, phase: str, eef_mat: np.ndarray) -> np.ndarray:
        """Pointing down at the stage's heading offset (tilted on the way to the waypoint)."""
        if self._base_heading is None:  # the square heading nearest the hand's first one
            self._base_heading = heading(box_down_mat(np.eye(3), eef_mat))
        p = self.params
        carrying = phase in ("carry", "carry_via")
        stage = 1 if carrying else 2 if phase in PLACE_PHASES else 0
        mat = down_mat(self._base_heading + p.yaws[stage])
        if phase == "carry_via" and any(p.carry_tilt):
            mat = Rotation.from_rotvec([*p.carry_tilt, 0.0]).as_matrix() @ mat
        return mat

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
        if p.carry_via is not None and self._via_pending:
            dx, dy, dz = p.carry_via
            via = np.array([goal[0] + dx, goal[1] + dy, p.travel_z + dz])
            if np.linalg.norm(via[:2] - v.obj[:2]) > CARRY_VIA_TOL:
                return "carry_via", carry_to(v, via, via[2], p.place_xy_tol), 1.0
            self._via_pending = False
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
