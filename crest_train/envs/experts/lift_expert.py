"""Closed-loop privileged scripted expert for robosuite Lift.

The phase is inferred from the sim state at every call (cube grasped? gripper over the cube?
fingers open?), so the expert can take over from any state: a noisy rollout, a learner's state,
a perturbed mid-task state. The only memory is whether a close was started here (hysteresis)
and a short re-open count-down after a grasp that closed on nothing.
Arm commands are proportional to the end-effector error, clipped to [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from crest_train.envs.experts.common import OFFSET_RISE, OFFSET_TOL
from crest_train.envs.robosuite_env import RobosuiteEnv

_DOWN = np.array([0.0, 0.0, -1.0])
OPEN, CLOSE = -1.0, 1.0


@dataclass
class LiftExpertParams:
    """Gains and geometry of the lift expert (metres, radians).

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        hover: approach height of the grip site above the cube centre.
        grasp_dz: grip-site height above the cube centre when closing.
        lift_height: grip-site target height above the table top while lifting.
        xy_tol: horizontal error below which the expert descends / closes.
        z_tol: vertical error below which the expert closes.
        keep_tol: looser tolerance that keeps a closing gripper closing (hysteresis).
        grasp_closed: integrated gripper command (0 half, 1 closed) required before lifting.
        reopen_steps: steps spent opening and rising after a close that caught nothing.
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    hover: float = 0.06
    grasp_dz: float = 0.0
    lift_height: float = 0.14
    xy_tol: float = 0.01
    z_tol: float = 0.012
    keep_tol: float = 0.025
    grasp_closed: float = 0.6
    reopen_steps: int = 6


@dataclass(frozen=True)
class _View:
    """What the expert reads from the privileged sim state (world frame, metres)."""

    eef: np.ndarray
    eef_mat: np.ndarray
    cube: np.ndarray
    cube_mat: np.ndarray
    table_z: float
    finger_gap: float
    closedness: float
    grasped: bool

    @property
    def dxy(self) -> float:
        return float(np.linalg.norm(self.cube[:2] - self.eef[:2]))

    @property
    def dz(self) -> float:
        """Grip-site height above the cube centre."""
        return float(self.eef[2] - self.cube[2])


def _view(env: RobosuiteEnv) -> _View:
    rs, robot = env.env, env.robot
    data = env.sim.data
    gripper_q = data.qpos[robot._ref_gripper_joint_pos_indexes]
    action = np.asarray(robot.gripper.current_action, dtype=np.float64)
    return _View(
        eef=env.eef_pos(),
        eef_mat=env.eef_mat(),
        cube=data.body_xpos[rs.cube_body_id].copy(),
        cube_mat=data.body_xmat[rs.cube_body_id].reshape(3, 3).copy(),
        table_z=float(rs.model.mujoco_arena.table_offset[2]),
        finger_gap=float(gripper_q[0] - gripper_q[1]),
        closedness=float(action[-1]) if action.shape[0] == 2 else 0.0,  # Panda: [-c, c]
        grasped=bool(rs._check_grasp(gripper=robot.gripper, object_geoms=rs.cube)),
    )


def _wrap(angle: float, period: float) -> float:
    """Wrap ``angle`` into [-period / 2, period / 2)."""
    return (angle + period / 2) % period - period / 2


def _target_orientation(view: _View) -> np.ndarray:
    """Gripper pointing down, its x axis on the cube face direction nearest to its own."""
    horizontal = view.cube_mat[:, np.argmin(np.abs(view.cube_mat[2]))]
    face = np.arctan2(horizontal[1], horizontal[0])
    heading = np.arctan2(view.eef_mat[1, 0], view.eef_mat[0, 0])
    yaw = heading + _wrap(face - heading, np.pi / 2)
    x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return np.column_stack([x_axis, np.cross(_DOWN, x_axis), _DOWN])


class LiftExpert:
    """Scripted lift expert: hover over the cube, open, descend, close, lift.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of hover height and position gain.

    Attributes:
        approach_offset: optional horizontal offset (2,), metres, of the hover point: while
            approaching, the expert first goes over ``cube + offset`` (``OFFSET_RISE`` above the
            hover height) and then over the cube (``None``: straight over the cube). Spent once
            reached or once past the approach; ``reset`` re-arms it.
    """

    approach_offset: np.ndarray | None = None

    def __init__(
        self, params: LiftExpertParams | None = None, rng: np.random.Generator | None = None
    ):
        self.params = params or LiftExpertParams()
        if rng is not None:
            self.params = LiftExpertParams(
                **{
                    **vars(self.params),
                    "hover": self.params.hover * rng.uniform(0.8, 1.25),
                    "pos_gain": self.params.pos_gain * rng.uniform(0.8, 1.25),
                }
            )
        self.reset()

    def reset(self) -> None:
        """Forget the short-term memory (call at episode start or when taking over)."""
        self._reopen = 0
        self._closing = False
        self._offset_pending = True
        self.phase = "approach"

    def action(self, env: RobosuiteEnv) -> np.ndarray:
        """The expert's action (7,) in [-1, 1] for the env's current state.

        Args:
            env: a lift ``RobosuiteEnv``; its sim state is read, never changed.
        """
        view = _view(env)
        target, grip = self._plan(view)
        p = self.params
        pos = np.clip(p.pos_gain * (target - view.eef), -1.0, 1.0)
        rot_err = Rotation.from_matrix(_target_orientation(view) @ view.eef_mat.T).as_rotvec()
        rot = np.clip(p.rot_gain * rot_err, -1.0, 1.0)
        return np.concatenate([pos, rot, [grip]])

    def _plan(self, v: _View) -> tuple[np.ndarray, float]:
        """Phase from the state -> (grip-site target position, gripper command)."""
        p = self.params
        grasp_at = v.cube + np.array([0.0, 0.0, p.grasp_dz])
        if v.grasped:
            self._closing = False
            if v.closedness >= p.grasp_closed:
                return self._set("lift", np.array([*v.eef[:2], v.table_z + p.lift_height]), CLOSE)
            return self._set("squeeze", grasp_at, CLOSE)
        near = v.dxy < p.keep_tol and abs(v.dz - p.grasp_dz) < p.keep_tol
        if self._closing and near and v.closedness < 0.99:
            return self._set("close", grasp_at, CLOSE)
        if self._closing:  # closed on nothing, or drifted away while closing
            self._closing = False
            self._reopen = p.reopen_steps
        if self._reopen > 0:
            self._reopen -= 1
            return self._set("reopen", np.array([*v.eef[:2], v.cube[2] + p.hover]), OPEN)
        at_grasp = v.dxy < p.xy_tol and abs(v.dz - p.grasp_dz) < p.z_tol
        if at_grasp and v.finger_gap > 0.06:
            self._closing = True
            return self._set("close", grasp_at, CLOSE)
        return self._approach(v, grasp_at)

    def _approach(self, v: _View, grasp_at: np.ndarray) -> tuple[np.ndarray, float]:
        p = self.params
        hover_z = v.cube[2] + p.hover
        if v.dxy > p.keep_tol and v.dz < 0.5 * p.hover:  # low and off to the side: rise first
            return self._set("rise", np.array([*v.eef[:2], hover_z]), OPEN)
        if self.approach_offset is not None and self._offset_pending:
            via = v.cube[:2] + self.approach_offset
            if np.linalg.norm(via - v.eef[:2]) > OFFSET_TOL:
                via_z = max(hover_z + OFFSET_RISE, v.eef[2] - 0.02)
                return self._set("approach", np.array([*via, via_z]), OPEN)
            self._offset_pending = False
        over = v.dxy < p.xy_tol or (v.dxy < p.keep_tol and v.dz < p.hover - 0.01)
        if not over:
            return self._set(
                "approach", np.array([*v.cube[:2], max(hover_z, v.eef[2] - 0.02)]), OPEN
            )
        if v.finger_gap < 0.06 or v.closedness > -0.9:  # open fully before going down
            return self._set("open", np.array([*v.cube[:2], max(v.eef[2], v.cube[2] + 0.03)]), OPEN)
        return self._set("descend", grasp_at, OPEN)

    def _set(self, phase: str, target: np.ndarray, grip: float) -> tuple[np.ndarray, float]:
        self.phase = phase
        if phase not in ("approach", "rise"):  # past the approach: the offset is spent
            self._offset_pending = False
        return target, grip
