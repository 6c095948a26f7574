"""Closed-loop privileged scripted expert for robosuite Stack (cubeA onto cubeB).

The phase is inferred from the sim state at every call: cubeA resting on cubeB and released
-> back off upwards; cubeA held -> carry it (tracking the cube, not the hand) over cubeB,
lower it and open; otherwise grasp cubeA (``GraspPlanner``: hover, open, descend, close,
re-open after a miss). A cube that slips is simply grasped again.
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

CUBE_A_HALF, CUBE_B_HALF = 0.02, 0.025
"""Half sizes of robosuite Stack's cubes, metres."""


@dataclass
class StackExpertParams:
    """Gains and geometry of the stack expert (metres, radians).

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        grasp: top-down grasp geometry of cubeA.
        clearance: height of cubeA's bottom above cubeB's top while travelling.
        place_gap: cubeA's bottom above cubeB's top when lowering ends.
        place_xy_tol: horizontal cubeA-over-cubeB error below which it is lowered.
        release_dz: cubeA's bottom within this of cubeB's top -> open.
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    grasp: GraspParams = field(default_factory=GraspParams)
    clearance: float = 0.04
    place_gap: float = 0.003
    place_xy_tol: float = 0.012
    release_dz: float = 0.01


class StackExpert:
    """Scripted stack expert.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of hover height and position gain.
    """

    def __init__(
        self, params: StackExpertParams | None = None, rng: np.random.Generator | None = None
    ):
        self.params = params or StackExpertParams()
        if rng is not None:
            self.params.pos_gain *= rng.uniform(0.8, 1.25)
            self.params.grasp.hover *= rng.uniform(0.8, 1.25)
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
            env: a stack ``RobosuiteEnv``; its sim state is read, never changed.
        """
        rs, data = env.env, env.sim.data
        cube_b = data.body_xpos[rs.cubeB_body_id].copy()
        view = grip_view(env, data.body_xpos[rs.cubeA_body_id], rs.cubeA)
        if self._stacked(view, cube_b):
            plan = ("retreat", np.array([*view.eef[:2], view.obj[2] + 0.08]), OPEN)
        elif view.grasped and self._placed(view, cube_b, 2.0 if self._releasing else 1.0):
            self._releasing = True
            plan = ("release", view.eef.copy(), OPEN)
        else:
            self._releasing = False
            plan = self._grasp.plan(view, lambda v: self._carry(v, cube_b))
        self.phase, target, grip = plan
        mat_a = data.body_xmat[rs.cubeA_body_id].reshape(3, 3)
        p = self.params
        return servo(env, target, box_down_mat(mat_a, env.eef_mat()), grip, p.pos_gain, p.rot_gain)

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
