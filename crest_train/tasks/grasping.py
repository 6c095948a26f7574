"""Top-down grasping shared by the pick experts (lift, stack, pick_place_can, LIBERO's basket).

``GraspPlanner`` is the closed-loop grasp (hover, open, descend, close, re-open after closing
on nothing) of any object, with an optional offset of the first hover point (the demo
variation's hook); what to do once the object is held is the caller's (``carry``).
``GraspingExpert`` is the base of the experts that grasp one object with one planner: its
params (``pos_gain``, ``rot_gain``, ``grasp``), their seeded variation, the approach-offset
hook and the release hysteresis. World frame, metres, radians.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from crest_train.tasks.control import CLOSE, OPEN, ScriptedExpert

if TYPE_CHECKING:
    from crest_train.envs.robosuite_env import RobosuiteEnv


@dataclass(frozen=True)
class GripView:
    """The privileged state a grasp needs (world frame, metres).

    Attributes:
        eef: grip-site position (3,).
        obj: object centre (3,).
        finger_gap: distance between the finger joints (0.08 fully open).
        closedness: integrated gripper command (-1 open, +1 closed).
        grasped: robosuite's ``_check_grasp`` on the object (both finger pads touch it).
    """

    eef: np.ndarray
    obj: np.ndarray
    finger_gap: float
    closedness: float
    grasped: bool

    @property
    def dxy(self) -> float:
        """Horizontal grip-site distance from the object centre."""
        return float(np.linalg.norm(self.obj[:2] - self.eef[:2]))

    @property
    def dz(self) -> float:
        """Grip-site height above the object centre."""
        return float(self.eef[2] - self.obj[2])


def grip_view(env: RobosuiteEnv, obj_pos: np.ndarray, obj_geoms) -> GripView:
    """Read a ``GripView`` of the object at ``obj_pos`` with contact geoms ``obj_geoms``."""
    robot = env.robot
    gripper_q = env.sim.data.qpos[robot._ref_gripper_joint_pos_indexes]
    action = np.asarray(robot.gripper.current_action, dtype=np.float64)
    return GripView(
        eef=env.eef_pos(),
        obj=np.array(obj_pos, dtype=np.float64),
        finger_gap=float(gripper_q[0] - gripper_q[1]),
        closedness=float(action[-1]) if action.shape[0] == 2 else 0.0,  # Panda: [-c, c]
        grasped=bool(env.env._check_grasp(gripper=robot.gripper, object_geoms=obj_geoms)),
    )


@dataclass
class GraspParams:
    """Geometry and tolerances of a top-down grasp (metres).

    Attributes:
        hover: approach height of the grip site above the object centre.
        grasp_dz: grip-site height above the object centre when closing.
        xy_tol: horizontal error below which the planner descends / closes.
        z_tol: vertical error below which the planner closes.
        keep_tol: looser tolerance that keeps a closing gripper closing (hysteresis).
        grasp_closed: integrated gripper command required before carrying.
        reopen_steps: steps spent opening and rising after a close that caught nothing.
    """

    hover: float = 0.06
    grasp_dz: float = 0.0
    xy_tol: float = 0.01
    z_tol: float = 0.012
    keep_tol: float = 0.025
    grasp_closed: float = 0.6
    reopen_steps: int = 6


@dataclass
class GraspingParams:
    """The gains and grasp every grasping expert's params start with (metres, radians).

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        grasp: top-down grasp geometry and tolerances of the object.
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    grasp: GraspParams = field(default_factory=GraspParams)


Plan = tuple[str, np.ndarray, float]
"""(phase name, grip-site target position (3,), gripper command)."""


OFFSET_TOL = 0.015
"""Horizontal distance (metres) from an offset hover point at which it counts as reached."""
OFFSET_RISE = 0.03
"""Extra height (metres) of an offset hover point: the hand then slides over the object
with this clearance instead of skimming its top at hover height."""


class GraspPlanner:
    """Closed-loop top-down grasp of one object; ``carry`` decides once it is held.

    Args:
        params: geometry and tolerances.

    Attributes:
        approach_offset: optional horizontal offset (2,), metres, of the hover point: while
            approaching, first go over ``object + offset`` (``OFFSET_RISE`` above the hover
            height), then over the object (``None``: straight over the object). Spent once
            reached or once past the approach; ``reset`` re-arms it.
    """

    approach_offset: np.ndarray | None = None

    def __init__(self, params: GraspParams | None = None):
        self.params = params or GraspParams()
        self.reset()

    def reset(self) -> None:
        """Forget the hysteresis and re-open memory; re-arm the approach offset."""
        self._reopen = 0
        self._closing = False
        self._offset_pending = True

    def plan(self, v: GripView, carry: Callable[[GripView], Plan]) -> Plan:
        """Phase from the state -> plan; ``carry(v)`` plans once the object is held closed."""
        plan = self._plan(v, carry)
        if plan[0] not in ("approach", "rise"):
            self._offset_pending = False
        return plan

    def _plan(self, v: GripView, carry: Callable[[GripView], Plan]) -> Plan:
        p = self.params
        grasp_at = v.obj + np.array([0.0, 0.0, p.grasp_dz])
        if v.grasped:
            self._closing = False
            return carry(v) if v.closedness >= p.grasp_closed else ("squeeze", grasp_at, CLOSE)
        near = v.dxy < p.keep_tol and abs(v.dz - p.grasp_dz) < p.keep_tol
        if self._closing and near and v.closedness < 0.99:
            return "close", grasp_at, CLOSE
        if self._closing:  # closed on nothing, or drifted away while closing
            self._closing = False
            self._reopen = p.reopen_steps
        if self._reopen > 0:
            self._reopen -= 1
            return "reopen", np.array([*v.eef[:2], v.obj[2] + p.hover]), OPEN
        at_grasp = v.dxy < p.xy_tol and abs(v.dz - p.grasp_dz) < p.z_tol
        if at_grasp and v.finger_gap > 0.06:
            self._closing = True
            return "close", grasp_at, CLOSE
        return self._approach(v, grasp_at)

    def _approach(self, v: GripView, grasp_at: np.ndarray) -> Plan:
        p = self.params
        hover_z = v.obj[2] + p.hover
        if v.dxy > p.keep_tol and v.dz < 0.5 * p.hover:  # low and off to the side: rise first
            return "rise", np.array([*v.eef[:2], hover_z]), OPEN
        if self.approach_offset is not None and self._offset_pending:
            via = v.obj[:2] + self.approach_offset
            if np.linalg.norm(via - v.eef[:2]) > OFFSET_TOL:
                via_z = max(hover_z + OFFSET_RISE, v.eef[2] - 0.02)
                return "approach", np.array([*via, via_z]), OPEN
            self._offset_pending = False
        over = v.dxy < p.xy_tol or (v.dxy < p.keep_tol and v.dz < p.hover - 0.01)
        if not over:
            return "approach", np.array([*v.obj[:2], max(hover_z, v.eef[2] - 0.02)]), OPEN
        if v.finger_gap < 0.06 or v.closedness > -0.9:  # open fully before going down
            return "open", np.array([*v.obj[:2], max(v.eef[2], v.obj[2] + 0.03)]), OPEN
        return "descend", grasp_at, OPEN


def carry_to(v: GripView, goal: np.ndarray, clear_z: float, xy_tol: float) -> np.ndarray:
    """Grip-site target that moves the held object to ``goal`` via height ``clear_z``.

    Tracks the object, not the hand: the hand target is offset by the object's error. Far
    from the goal (> 2 ``xy_tol``) the object travels at ``clear_z`` (rising first if low);
    near it, it descends while correcting, holding its height while off by > ``xy_tol``.

    Args:
        v: current view (object held).
        goal: object centre goal (3,), metres.
        clear_z: object-centre height to travel at, metres.
        xy_tol: horizontal object error below which it descends to ``goal``.
    """
    obj_goal = goal.copy()
    off = float(np.linalg.norm(goal[:2] - v.obj[:2]))
    if off > 2 * xy_tol:
        obj_goal[2] = clear_z
        if v.obj[2] < clear_z - 0.03:  # rise before travelling sideways
            obj_goal[:2] = v.obj[:2] + np.clip(goal[:2] - v.obj[:2], -0.01, 0.01)
    elif off > xy_tol:
        obj_goal[2] = max(v.obj[2], goal[2])
    return v.eef + (obj_goal - v.obj)


class GraspingExpert(ScriptedExpert):
    """Base of the experts that grasp one object top-down with one ``GraspPlanner``.

    ``params_class`` has ``pos_gain``, ``rot_gain`` and ``grasp`` (``GraspParams``). The
    default seeded variation scales the position gain, then the hover height, by
    U(0.8, 1.25) each.

    Attributes:
        approach_offset: horizontal offset (2,), metres, of the first hover point, or None
            (``GraspPlanner.approach_offset``; the demo variation's hook).
    """

    def vary(self, rng: np.random.Generator) -> None:
        """Position gain, then hover height, x U(0.8, 1.25) each."""
        super().vary(rng)
        self.params.grasp.hover *= rng.uniform(0.8, 1.25)

    def setup(self) -> None:
        """The grasp planner (over the final params)."""
        self._grasp = GraspPlanner(self.params.grasp)

    @property
    def approach_offset(self) -> np.ndarray | None:
        """Horizontal offset (2,), metres, of the first hover point (``GraspPlanner``)."""
        return self._grasp.approach_offset

    @approach_offset.setter
    def approach_offset(self, offset: np.ndarray | None) -> None:
        self._grasp.approach_offset = offset

    def reset(self) -> None:
        """Forget the grasp memory and the release hysteresis; re-arm the approach offset."""
        super().reset()
        self._grasp.reset()
        self._releasing = False

    def release_or_grasp(
        self, v: GripView, placed: Callable[[float], bool], carry: Callable[[GripView], Plan]
    ) -> Plan:
        """Open where the held object is placed, else grasp it and ``carry`` it.

        Args:
            v: current view of the object.
            placed: ``placed(slack)``: whether the held object is placed, its tolerances x
                ``slack`` (2 once releasing, so a release is not undone by a small slip).
            carry: plans once the object is held closed (``GraspPlanner.plan``).
        """
        if v.grasped and placed(2.0 if self._releasing else 1.0):
            self._releasing = True
            return "release", v.eef.copy(), OPEN
        self._releasing = False
        return self._grasp.plan(v, carry)
