"""Closed-loop control shared by the scripted experts: the servo, gripper frames, a base class.

``servo`` turns a grip-site target pose into an OSC_POSE action; ``down_mat`` /
``box_down_mat`` are gripper-pointing-down orientations; ``ScriptedExpert`` holds what every
scripted expert repeats (its params, their seeded variation, the phase, the servo gains).
World frame, metres, radians.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:
    from crest_train.envs.robosuite_env import RobosuiteEnv

DOWN = np.array([0.0, 0.0, -1.0])
OPEN, CLOSE = -1.0, 1.0

Target = tuple[str, np.ndarray, np.ndarray, float]
"""(phase name, grip-site target position (3,), target orientation (3, 3), gripper command)."""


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
    """Gripper pointing down with its x axis at heading ``yaw`` (radians), (3, 3)."""
    x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return np.column_stack([x_axis, np.cross(DOWN, x_axis), DOWN])


def heading(mat: np.ndarray) -> float:
    """Heading (radians) of a frame's x axis (``mat`` (3, 3)) projected on the table."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


def box_down_mat(obj_mat: np.ndarray, eef_mat: np.ndarray) -> np.ndarray:
    """Pointing down, the x axis on the box face direction nearest to the gripper's own."""
    horizontal = obj_mat[:, np.argmin(np.abs(obj_mat[2]))]
    face = np.arctan2(horizontal[1], horizontal[0])
    own = heading(eef_mat)
    return down_mat(own + wrap(face - own, np.pi / 2))


class ScriptedExpert:
    """Base of the scripted experts: params, their seeded variation, phase and servo.

    A subclass names its params dataclass (``params_class``, with ``pos_gain`` and
    ``rot_gain``), plans one step (``plan(env) -> Target``) and may add seeded variations
    (``vary``), long-lived parts (``setup``) and short-term memory (``reset``).

    Args:
        params: gains and geometry (copied, never changed); defaults are deterministic.
        rng: optional generator for small seeded variations of the params (``vary``).
    """

    params_class: ClassVar[type]

    def __init__(self, params: Any = None, rng: np.random.Generator | None = None):
        self.params = copy.deepcopy(params) if params is not None else self.params_class()
        if rng is not None:
            self.vary(rng)
        self.setup()
        self.reset()

    def vary(self, rng: np.random.Generator) -> None:
        """Seeded variation of the params: the position gain x U(0.8, 1.25)."""
        self.params.pos_gain *= rng.uniform(0.8, 1.25)

    def setup(self) -> None:
        """Build the parts that live across episodes (after the params are final)."""

    def reset(self) -> None:
        """Forget the short-term memory (call at episode start or when taking over)."""
        self.phase = "approach"

    def plan(self, env: Any) -> Target:
        """The phase, grip-site target pose and gripper command of the current state."""
        raise NotImplementedError

    def action(self, env: Any) -> np.ndarray:
        """The expert's action (7,) in [-1, 1] for the env's current state.

        Args:
            env: an env of the expert's task; its sim state is read, never changed.
        """
        self.phase, target, mat, grip = self.plan(env)
        p = self.params
        return servo(env, target, mat, grip, p.pos_gain, p.rot_gain)
