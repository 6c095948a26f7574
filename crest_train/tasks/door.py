"""Door (robosuite ``Door``, latched: ``use_latch=True``): open it; its scripted expert.

A top-down grasp does not fit (the Panda hand is ~21 cm across its fingers' travel), so the
lever is grasped from the front: the gripper points into the door along the latch axis with
its fingers straddling the lever's height. The phase is inferred from the sim state at every
call: lever not held -> line up in front of the lever, move in open, close; lever held and the
latch not yet clear (lever turn below ``unlatch``) -> turn the lever down along its arc about
the latch axis; otherwise -> pull the grip point along its arc about the door hinge while
holding the lever turned. A lever that slips out is re-approached from wherever the door is.

The lever is a bar: the fingers straddle it at an angle. The default expert approaches along
the latch axis; the seeded variation (``vary``, ``DoorVariation``) draws a grasp point along
the lever, a small tilt of the whole grasp about the lever's axis and a larger twist about the
fingers' closing direction (the pads stay flat on the bar's faces, the bar crosses them
obliquely; tilted, the fingers close across the box-shaped bar at an angle and the grasp
contact flickers: the tilt stays small).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from crest_train.envs.spec import TaskSpec
from crest_train.tasks.base import robosuite_task
from crest_train.tasks.control import CLOSE, OPEN, ScriptedExpert, Target
from crest_train.tasks.grasping import OFFSET_TOL
from crest_train.tasks.variation import DEFAULT_VARIATION

SPEC = TaskSpec(
    name="door",
    env_name="Door",  # use_latch=True (robosuite default)
    horizon=300,
    # The door has no free joint: its hinge and latch are hinge joints (in qpos), and its
    # placement is a model body pose (``model.body_pos``), not a joint.
    object_joints=(),
    env_state_keys=(  # == "object-state" (14)
        "door_pos",
        "handle_pos",
        "door_to_eef_pos",
        "handle_to_eef_pos",
        "hinge_qpos",
        "handle_qpos",
    ),
    success_doc="door hinge opened more than 0.3 rad",
)

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class DoorVariation:
    """Ranges of the door expert's own seeded variation (metres, radians).

    Attributes:
        grip_radius: (low, high) of the uniform change of the grasp point's distance from
            the latch axis.
        tilt: (low, high) of the uniform tilt of the grasp about the lever's axis (at
            +-0.3 rad 20 of 70 seeds failed, e.g. re-grasping until the horizon).
        twist: (low, high) of the uniform twist of the grasp about the fingers' closing
            direction (the lever then crosses the fingers obliquely); most of the spread of
            the grasped arm poses (experiments/experts.md, "Demos that make 'small' small";
            +-0.8: 97 of 100 seeds; (-1.0, 0.5): 91, below ~-0.85 the hand stalls moving in).
    """

    grip_radius: tuple[float, float] = (-0.01, 0.01)
    tilt: tuple[float, float] = (-0.15, 0.15)
    twist: tuple[float, float] = (-0.8, 0.8)


@dataclass
class DoorExpertParams:
    """Gains and geometry of the door expert (metres, radians).

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        grip_radius: grasp point's distance from the latch axis along the lever.
        standoff: pre-grasp distance in front of the lever, along the approach.
        line_tol: lateral error from the approach line below which it moves in.
        grasp_tol: error from the grasp point below which it closes.
        keep_tol: looser tolerance that keeps a closing gripper closing.
        grasp_closed: integrated gripper command required before turning.
        turn_sign: direction of the lever turn (-1 raises the lever's free end: the wrist,
            joint 7, then turns away from its limit).
        unlatch: lever turn past which the latch is clear and the door is pulled.
        hold_turn: lever turn held while pulling.
        turn_step: lever-arc lead of the turning target per step.
        pull_step: hinge-arc lead of the pulling target per step.
        reopen_steps: steps spent opening and backing off after a close that caught nothing.
        tilt: rotation of the whole grasp (approach, closing direction) about the lever's
            axis, radians; 0: the approach along the latch axis (the default, bitwise).
        twist: rotation of the grasp about the fingers' closing direction (after the tilt),
            radians; 0: the lever square across the fingers (the default, bitwise).
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    grip_radius: float = 0.11
    standoff: float = 0.07
    line_tol: float = 0.012
    grasp_tol: float = 0.01
    keep_tol: float = 0.025
    grasp_closed: float = 0.6
    turn_sign: float = -1.0
    unlatch: float = 1.35
    hold_turn: float = 1.45
    turn_step: float = 0.3
    pull_step: float = 0.15
    reopen_steps: int = 6
    tilt: float = 0.0
    twist: float = 0.0


@dataclass(frozen=True)
class _View:
    """Privileged door state (world frame, metres, radians)."""

    eef: np.ndarray
    eef_mat: np.ndarray
    latch: np.ndarray
    latch_mat: np.ndarray
    hinge_anchor: np.ndarray
    hinge_axis: np.ndarray
    lever_turn: float
    door_angle: float
    closedness: float
    grasped: bool


def _view(env) -> _View:
    rs, data, robot = env.env, env.sim.data, env.robot
    latch_id = rs.object_body_ids["latch"]
    hinge_id = env.sim.model.joint_name2id(rs.door.joints[0])
    action = np.asarray(robot.gripper.current_action, dtype=np.float64)
    return _View(
        eef=env.eef_pos(),
        eef_mat=env.eef_mat(),
        latch=data.body_xpos[latch_id].copy(),
        latch_mat=data.body_xmat[latch_id].reshape(3, 3).copy(),
        hinge_anchor=data.xanchor[hinge_id].copy(),
        hinge_axis=data.xaxis[hinge_id].copy(),
        lever_turn=float(data.qpos[rs.handle_qpos_addr]),
        door_angle=float(data.qpos[rs.hinge_qpos_addr]),
        closedness=float(action[-1]) if action.shape[0] == 2 else 0.0,
        grasped=bool(
            rs._check_grasp(gripper=robot.gripper, object_geoms=f"{rs.door.naming_prefix}handle")
        ),
    )


def _grasp_point(v: _View, radius: float) -> np.ndarray:
    """Point on the lever's centre line ``radius`` from the latch axis (lever at y=-0.10)."""
    return v.latch + v.latch_mat @ np.array([radius, -0.10, 0.0])


def _lever_dist(v: _View) -> float:
    """Grip-site distance from the lever's centre line (0.02 m to 0.15 m from the axis)."""
    local = v.latch_mat.T @ (v.eef - v.latch)
    nearest = np.array([np.clip(local[0], 0.02, 0.15), -0.10, 0.0])
    return float(np.linalg.norm(local - nearest))


def _grip_mat(v: _View, tilt: float = 0.0, twist: float = 0.0) -> np.ndarray:
    """Approach along the latch axis, fingers (grip-site x) closing across the lever (its z).

    Of the two symmetric hand flips, the one whose wrist (joint 7) stays inside its range
    through the lever turn from robosuite's initial pose. ``tilt`` (radians) turns that
    frame about the lever's axis (the latch frame's x): the fingers still straddle the bar;
    ``twist`` (radians) then turns it about its own closing direction (its x).
    """
    mat = np.column_stack([-v.latch_mat[:, 2], -v.latch_mat[:, 0], v.latch_mat[:, 1]])
    if tilt:
        mat = Rotation.from_rotvec(tilt * v.latch_mat[:, 0]).as_matrix() @ mat
    if twist:
        mat = Rotation.from_rotvec(twist * mat[:, 0]).as_matrix() @ mat
    return mat


def _rotate(point: np.ndarray, mat: np.ndarray, centre: np.ndarray, rotvec: np.ndarray):
    """``point`` and frame ``mat`` rotated by ``rotvec`` (radians) about ``centre``."""
    rot = Rotation.from_rotvec(rotvec).as_matrix()
    return centre + rot @ (point - centre), rot @ mat


class DoorExpert(ScriptedExpert):
    """Scripted door expert: front-grasp the lever, turn it down, pull the door open.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for seeded variations of the gain, the grasp radius and the
            grasp's tilt about the lever and twist about the closing direction
            (``variation_ranges``).

    Attributes:
        approach_offset: optional horizontal offset (2,), metres, of the pre-grasp point:
            ``offset[0]`` across the approach, ``|offset[1]|`` further back from the door.
            While lining up, the expert first goes to the offset pre-grasp point, then to the
            true one (``None``: straight to it). Spent once reached or once past lining up;
            ``reset`` re-arms it.
        variation_ranges: the ranges of ``vary``'s grasp radius, tilt and twist draws.
    """

    params_class = DoorExpertParams
    approach_offset: np.ndarray | None = None
    variation_ranges = DoorVariation()

    def vary(self, rng: np.random.Generator) -> None:
        """Position gain x U(0.8, 1.25), then the grasp radius, tilt and twist (this order)."""
        super().vary(rng)
        r = self.variation_ranges
        self.params.grip_radius += rng.uniform(*r.grip_radius)
        self.params.tilt = float(rng.uniform(*r.tilt))
        self.params.twist = float(rng.uniform(*r.twist))

    def reset(self) -> None:
        """Forget the short-term memory; re-arm the approach offset."""
        super().reset()
        self._closing = False
        self._held = False
        self._reopen = 0
        self._offset_pending = True

    def plan(self, env) -> Target:
        """Grasp the lever from the front, turn it, pull the door (a door env)."""
        target = self._plan(_view(env))
        if target[0] not in ("line_up", "reopen"):  # past lining up: the offset is spent
            self._offset_pending = False
        return target

    def _plan(self, v: _View) -> Target:
        p = self.params
        # Contacts flicker while turning: a closed hand still on the lever keeps holding it.
        held = self._held and v.closedness >= p.grasp_closed and _lever_dist(v) < p.keep_tol
        self._held = (v.grasped or held) and v.closedness >= p.grasp_closed
        if self._held:
            self._closing = False
            return self._turn_or_pull(v)
        if v.grasped:
            return "squeeze", v.eef.copy(), _grip_mat(v, p.tilt, p.twist), CLOSE
        return self._approach(v)

    def _turn_or_pull(self, v: _View) -> Target:
        p = self.params
        axis = p.turn_sign * v.latch_mat[:, 1]  # latch joint axis, signed as the turn
        done = p.turn_sign * v.lever_turn
        turn = p.turn_step if done < p.unlatch else np.clip(p.hold_turn - done, 0.0, 0.1)
        target, mat = _rotate(v.eef, _grip_mat(v, p.tilt, p.twist), v.latch, turn * axis)
        if done < p.unlatch and v.door_angle < 0.05:
            return "turn", target, mat, CLOSE
        target, mat = _rotate(target, mat, v.hinge_anchor, p.pull_step * v.hinge_axis)
        return "pull", target, mat, CLOSE

    def _approach(self, v: _View) -> Target:
        p = self.params
        mat = _grip_mat(v, p.tilt, p.twist)
        approach = mat[:, 2]
        grasp_at = _grasp_point(v, p.grip_radius)
        err = v.eef - grasp_at
        depth = float(np.dot(err, approach))  # < 0: in front of the lever
        lateral = float(np.linalg.norm(err - depth * approach))
        if self._closing and np.linalg.norm(err) < p.keep_tol and v.closedness < 0.99:
            return "close", grasp_at, mat, CLOSE
        if self._closing:  # closed on nothing, or slipped off while closing
            self._closing, self._reopen = False, p.reopen_steps
        pre = grasp_at - p.standoff * approach
        if self._reopen > 0:
            self._reopen -= 1
            return "reopen", pre, mat, OPEN
        if self.approach_offset is not None and self._offset_pending:
            side = np.cross(approach, UP)
            side /= max(np.linalg.norm(side), 1e-9)
            back = np.cross(side, UP)  # horizontal, away from the door (-approach if level)
            via = pre + self.approach_offset[0] * side + abs(self.approach_offset[1]) * back
            if np.linalg.norm(via - v.eef) > OFFSET_TOL:
                return "line_up", via, mat, OPEN
            self._offset_pending = False
        if np.linalg.norm(err) < p.grasp_tol and v.closedness < -0.9:
            self._closing = True
            return "close", grasp_at, mat, CLOSE
        if lateral < p.line_tol and -p.standoff - 0.02 < depth < 0.01:
            return "move_in", grasp_at, mat, OPEN
        return "line_up", pre, mat, OPEN


TASK = robosuite_task(
    SPEC,
    expert=DoorExpert,
    instruction="open the door",
    obs_dims=(9, 14),
    gym_id="crest_train/Door-v0",
    # The door grasp needs a large re-orientation from the start pose; a turned wrist at the
    # via point sends joint 6 to its limit on the way (line_up stalls), and the door expert's
    # target orientation does not depend on the heading anyway.
    variation=replace(DEFAULT_VARIATION, via_yaw=(0.0, 0.0)),
)
