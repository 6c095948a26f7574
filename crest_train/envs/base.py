"""The SimEnv protocol: what every simulator backend offers the audit and the trainers.

A backend wraps one task of one simulator. Everything CREST does is expressed through this
protocol: prefix replay (``reset`` + ``step``), the verified-state cache (``snapshot`` /
``restore``), perturbations (``qpos`` / ``set_qpos`` on ``arm_qpos_indices`` or the objects'
free joints) and scoring (``success``, the task predicate).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

Observation = dict[str, np.ndarray]
"""A state-only observation: ``observation.state`` (robot proprioception, float32 (D_s,)) and
``observation.environment_state`` (object state, float32 (D_e,)), the LeRobot feature names."""

STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"


@dataclass(frozen=True)
class SimState:
    """Everything needed to continue a rollout bitwise identically, in this or a fresh env.

    Attributes:
        task: registered task name (``lift``).
        mujoco: MuJoCo full integration state (``mjSTATE_INTEGRATION``), float64 (S,), includes
            time, qpos, qvel, act, warm-start accelerations, ctrl, mocap and applied forces.
        flat: robosuite's flattened ``sim.get_state().flatten()`` (time, qpos, qvel), float64; the
            robomimic ``states`` row for this instant.
        model_xml: the exact pre-compile model XML the sim was built from.
        extras: controller and gripper internals that the MuJoCo state does not carry (OSC
            ``initial_joint``, ``goal_ori``, gripper ``current_action``, step counters, ...),
            name -> float64 array.
    """

    task: str
    mujoco: np.ndarray
    flat: np.ndarray
    model_xml: str
    extras: dict[str, np.ndarray] = field(default_factory=dict)


@runtime_checkable
class SimEnv(Protocol):
    """One simulator task behind the calls CREST needs.

    Actions are 7-D float in [-1, 1]: OSC_POSE delta (dx, dy, dz in metres after scaling,
    droll, dpitch, dyaw) + gripper (-1 open, +1 close), as LIBERO configures it.
    """

    task: str
    horizon: int
    action_dim: int
    arm_qpos_indices: np.ndarray
    """Indices into ``qpos`` of the 7 Panda arm joints, int (7,)."""
    object_joints: tuple[str, ...]
    """Names of the objects' free joints (for object perturbations)."""

    def reset(self, seed: int | None = None) -> Observation:
        """Start an episode from the task's seeded initial-state distribution."""
        ...

    def step(self, action: np.ndarray, images: bool = True) -> Observation:
        """Apply one control step (7,) and return the fresh observation.

        ``images=False``: the state keys only, no camera render (same physics); rollouts pass
        it at steps where no policy reads the images (``Policy.needs_images``).
        """
        ...

    def success(self) -> bool:
        """The task predicate on the current state."""
        ...

    def observation(self, images: bool = True) -> Observation:
        """Observation of the current state, refreshed through the path the policy reads.

        ``images=False``: the state keys only (envs without cameras ignore it).
        """
        ...

    def snapshot(self) -> SimState:
        """Capture the full continuation state."""
        ...

    def restore(self, state: SimState) -> Observation:
        """Restore a snapshot (rebuilding the model if its XML differs) and return the obs."""
        ...

    def reset_to_flat(self, flat: np.ndarray, model_xml: str | None = None) -> Observation:
        """robomimic-style reset to a flattened state row (time, qpos, qvel), fresh controller."""
        ...

    def qpos(self) -> np.ndarray:
        """Copy of MuJoCo ``qpos``, float64 (nq,), radians / metres."""
        ...

    def set_qpos(self, qpos: np.ndarray) -> Observation:
        """Overwrite ``qpos`` (qvel and ctrl untouched), run ``mj_forward``, refresh the obs."""
        ...

    def eef_pos(self) -> np.ndarray:
        """End-effector (grip site) position in the world frame, metres (3,)."""
        ...

    def flat_state(self) -> np.ndarray:
        """The robosuite flattened state (time, qpos, qvel), float64."""
        ...

    def model_xml(self) -> str:
        """The exact XML the current model was compiled from."""
        ...

    def env_args(self) -> dict:
        """The robomimic ``env_args`` (``env_name``, ``type``, ``env_kwargs``) of this env."""
        ...

    def close(self) -> None:
        """Release the simulator."""
        ...
