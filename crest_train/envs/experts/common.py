"""Shared pieces of the pick-style scripted experts (stack, pick_place_can).

``GraspPlanner`` is the lift expert's closed-loop grasp logic (hover, open, descend, close,
re-open after closing on nothing) generalised to any object; what to do once the object is
held is the caller's (``carry``). ``servo`` turns a grip-site target pose into an OSC_POSE
action. World frame, metres, radians.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from crest_train.envs.robosuite_env import RobosuiteEnv

DOWN = np.array([0.0, 0.0, -1.0])
OPEN, CLOSE = -1.0, 1.0


def servo(
    env: RobosuiteEnv,
    target: np.ndarray,
    target_mat: np.ndarray,
    grip: float,
    pos_gain: float,
    rot_gain: float,
) -> np.ndarray:
    """Proportional OSC_POSE action (7,) driving the grip site to ``target`` / ``target_mat``.

    Args:
        env: the env whose end effector is servoed.
        target: grip-site target position, metres (3,).
        target_mat: grip-site target orientation, rotation matrix (3, 3).
        grip: gripper command (-1 open, +1 close).
        pos_gain: action per metre of position error.
        rot_gain: action per radian of orientation error.
    """
    pos = np.clip(pos_gain * (target - env.eef_pos()), -1.0, 1.0)
    rot_err = Rotation.from_matrix(target_mat @ env.eef_mat().T).as_rotvec()
    rot = np.clip(rot_gain * rot_err, -1.0, 1.0)
    return np.concatenate([pos, rot, [grip]])


def wrap(angle: float, period: float) -> float:
    """Wrap ``angle`` (radians) into [-period / 2, period / 2)."""
    return (angle + period / 2) % period - period / 2


def down_mat(yaw: float) -> np.ndarray:
    """Gripper pointing down with its x axis at heading ``yaw`` (radians)."""
    x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return np.column_stack([x_axis, np.cross(DOWN, x_axis), DOWN])


def heading(mat: np.ndarray) -> float:
    """Heading (radians) of a frame's x axis projected on the table."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


def box_down_mat(obj_mat: np.ndarray, eef_mat: np.ndarray) -> np.ndarray:
    """Pointing down, the x axis on the box face direction nearest to the gripper's own."""
    horizontal = obj_mat[:, np.argmin(np.abs(obj_mat[2]))]
    face = np.arctan2(horizontal[1], horizontal[0])
    own = heading(eef_mat)
    return down_mat(own + wrap(face - own, np.pi / 2))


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
