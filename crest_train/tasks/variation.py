"""Seeded demo diversity for the scripted experts: via waypoint, speed, approach offset.

The scripted experts are closed-loop and nearly deterministic: from a given start they drive
the hand in a near straight line to the same pre-grasp point, so their demos are unimodal.
``make_varied_expert(task, seed)`` wraps the task's expert in a ``VariedExpert`` whose
episode draws (``VariationDraw``) come from ``variation_rngs(seed)``:

1. **via** - first servo the grip site to a random waypoint ``start EEF + via_offset`` with
   its heading turned by ``via_yaw`` about the world z axis (gripper open), until within
   ``via_tol`` / ``via_rot_tol`` or for at most ``via_timeout`` steps;
2. then follow the expert, with an ``approach_offset`` of its first hover / pre-grasp point
   (an expert hook, see below) and its six arm action dims scaled by the episode's ``speed``
   factor (with ``phase_speeds``, a factor per phase of the expert; clipped to [-1, 1]); the
   gripper command is passed through unscaled, always +-1.

The expert's own ``rng`` variation (hover height, gain, ...) is used when
``DemoVariation.expert_rng``. A heading change at the via point also changes which face of a
box the pick experts grasp (they take the face nearest to their own heading).

Approach-offset hook: each expert has an ``approach_offset`` attribute (``None`` by default,
(2,) metres when set). Lift, stack and pick_place_can first hover over ``object + offset``
(horizontal, ``grasping.OFFSET_RISE`` above their hover height), then over the object; door
first goes to its pre-grasp point shifted ``offset[0]`` across the approach and
``|offset[1]|`` further back from the door, then to the true one. Experts without the
attribute are simply not offset.

Defaults: ``default_variation(task)``: the task plugin's ``Task.variation``, else
``DEFAULT_VARIATION`` (door: without the heading change), measured in experiments/experts.md.
The experts' own ``vary`` adds task-specific draws there (pick_place_can: a hand heading per
stage and a carry waypoint; door: a tilt and a twist of the lever grasp), so that same-phase
demo states spread well beyond the audit's smallest perturbation. ``demo_variation_on(task, flag)``:
whether a run's scripted demos are varied (``demos.variation``; unset: on for the tasks in
``VARIED_BY_DEFAULT``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from crest_train.tasks import TASKS, make_expert
from crest_train.tasks.control import OPEN, servo

if TYPE_CHECKING:
    from crest_train.envs.robosuite_env import RobosuiteEnv

VARIATION_STREAM = 20_000
"""First entropy word of the variation generators (measure.py's action noise uses 10_000)."""


@dataclass(frozen=True)
class DemoVariation:
    """Ranges of the per-episode variation of a scripted expert (metres, radians, steps).

    Attributes:
        via_centre: centre (x, y, z) of the via box relative to the start grip-site
            position, metres (world frame; +x is away from the robot base).
        via_box: half-widths (x, y, z) of the box in which the via waypoint is drawn
            uniformly, metres.
        via_yaw: (low, high) of the uniform heading change at the via waypoint, radians
            (about the world z axis; positive is counter-clockwise seen from above).
        via_tol: grip-site distance from the waypoint at which it counts as reached, metres.
        via_rot_tol: orientation error at which the via heading counts as reached, radians.
        via_timeout: most control steps spent servoing to the via waypoint.
        speed: (low, high) of the uniform per-episode factor on the six arm action dims
            (translation and rotation), a fraction; the gripper is never scaled.
        phase_speeds: how many more factors from ``speed`` to draw for the expert's phases:
            its first phase (and the via) use the episode's factor, each new phase name
            after it the next one (cycling); a phase seen again keeps its factor. 0: one
            factor for the whole episode.
        approach_offset: (low, high) radius of the first hover / pre-grasp point's offset,
            metres; its direction is uniform on the circle. (0, 0) disables it.
        expert_rng: also pass a seeded ``rng`` to the expert (its own small variations of
            hover height, gain, ...).
        pos_gain: via servo action per metre of position error.
        rot_gain: via servo action per radian of orientation error.
    """

    via_centre: tuple[float, float, float] = (0.06, 0.0, 0.02)
    via_box: tuple[float, float, float] = (0.08, 0.22, 0.06)
    via_yaw: tuple[float, float] = (-0.5, 0.5)
    via_tol: float = 0.02
    via_rot_tol: float = 0.15
    via_timeout: int = 25
    speed: tuple[float, float] = (0.5, 1.0)
    phase_speeds: int = 6
    approach_offset: tuple[float, float] = (0.0, 0.06)
    expert_rng: bool = True
    pos_gain: float = 15.0
    rot_gain: float = 3.0

    @classmethod
    def none(cls) -> DemoVariation:
        """No variation: the wrapped default expert acts bitwise as it does unwrapped."""
        return cls(
            via_centre=(0.0, 0.0, 0.0),
            via_box=(0.0, 0.0, 0.0),
            via_yaw=(0.0, 0.0),
            speed=(1.0, 1.0),
            phase_speeds=0,
            approach_offset=(0.0, 0.0),
            expert_rng=False,
        )


DEFAULT_VARIATION = DemoVariation()
"""The default ``DemoVariation`` (its field defaults; measured in experiments/experts.md)."""


def default_variation(task: str) -> DemoVariation:
    """The default ``DemoVariation`` of ``task``: its plugin's, else ``DEFAULT_VARIATION``."""
    plugin = TASKS.find(task)
    return DEFAULT_VARIATION if plugin is None or plugin.variation is None else plugin.variation


VARIED_BY_DEFAULT = frozenset({"lift", "stack", "pick_place_can", "door"})
"""Tasks whose demos are varied unless ``demos.variation`` says otherwise: the built-in
robosuite tasks, where the varied experts' success and the audit's scale were measured
(experiments/experts.md, "Demos that make 'small' small")."""


def demo_variation_on(task: str, flag: bool | None) -> bool:
    """Whether ``task``'s scripted demos are varied.

    Args:
        task: the task name.
        flag: ``demos.variation``: True / False decide; None: ``task in VARIED_BY_DEFAULT``.
    """
    return task in VARIED_BY_DEFAULT if flag is None else bool(flag)


@dataclass(frozen=True)
class VariationDraw:
    """One episode's variation, drawn from a ``DemoVariation``.

    Attributes:
        via_offset: via waypoint minus the start grip-site position (3,), metres.
        via_yaw: heading change at the via waypoint, radians.
        speed: factor on the six arm action dims (via and the expert's first phase).
        approach_offset: offset (2,) of the expert's first hover point, metres, or None.
        phase_speeds: factors of the expert's later phases, in order of first appearance.
    """

    via_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    via_yaw: float = 0.0
    speed: float = 1.0
    approach_offset: np.ndarray | None = None
    phase_speeds: tuple[float, ...] = ()


def variation_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(draw rng, expert rng) of ``seed``.

    They are ``np.random.default_rng([VARIATION_STREAM, seed, 0])`` and
    ``np.random.default_rng([VARIATION_STREAM, seed, 1])``: independent of each other, of
    the env's ``reset(seed)`` and of measure.py's noise ``default_rng(10_000 + seed)``.
    """
    return (
        np.random.default_rng([VARIATION_STREAM, seed, 0]),
        np.random.default_rng([VARIATION_STREAM, seed, 1]),
    )


def draw_variation(variation: DemoVariation, rng: np.random.Generator) -> VariationDraw:
    """One episode's ``VariationDraw``; 7 + ``phase_speeds`` uniform draws, in this order."""
    box = np.asarray(variation.via_box, dtype=np.float64)
    via = np.asarray(variation.via_centre, dtype=np.float64) + rng.uniform(-1.0, 1.0, 3) * box
    yaw = float(rng.uniform(*variation.via_yaw))
    speed = float(rng.uniform(*variation.speed))
    angle = rng.uniform(0.0, 2.0 * np.pi)
    radius = float(rng.uniform(*variation.approach_offset))
    offset = radius * np.array([np.cos(angle), np.sin(angle)]) if radius > 0 else None
    phase_speeds = tuple(float(x) for x in rng.uniform(*variation.speed, variation.phase_speeds))
    return VariationDraw(
        via_offset=via, via_yaw=yaw, speed=speed, approach_offset=offset, phase_speeds=phase_speeds
    )


class VariedExpert:
    """A scripted expert with a via waypoint, a speed factor and an approach offset.

    Same interface as the experts: ``reset()``, ``action(env)`` and ``phase`` (``"via"``
    during the via phase, else the wrapped expert's). Deterministic: the draw is fixed at
    construction, so every ``reset`` replays the same variation.

    Args:
        expert: the wrapped expert (``reset()``, ``action(env)``).
        draw: this episode's variation.
        variation: the tolerances, time-out and gains of the via phase.
    """

    def __init__(
        self, expert: Any, draw: VariationDraw, variation: DemoVariation = DEFAULT_VARIATION
    ):
        self.expert = expert
        self.draw = draw
        self.variation = variation
        self.reset()

    @property
    def phase(self) -> str:
        """``"via"`` while servoing to the via waypoint, else the wrapped expert's phase."""
        if self._in_via:
            return "via"
        return self.expert.phase

    def reset(self, via: bool = True) -> None:
        """Re-arm the episode: the expert's memory, its approach offset and the via phase.

        Args:
            via: run the via phase first (``False`` to take over mid-task without it).
        """
        self.expert.reset()
        if hasattr(self.expert, "approach_offset"):
            self.expert.approach_offset = self.draw.approach_offset
        self._in_via = via
        self._phase_index: dict[str, int] = {}
        self._via_steps = 0
        self._via_target: tuple[np.ndarray, np.ndarray] | None = None

    def action(self, env: RobosuiteEnv) -> np.ndarray:
        """The action (7,) in [-1, 1] for the env's current state; the sim is not changed."""
        if self._in_via:
            action = self._via_action(env)
            if action is not None:
                return self._scaled(action, self.draw.speed)
            self._in_via = False
        action = np.array(self.expert.action(env), dtype=np.float64)
        return self._scaled(action, self._speed(getattr(self.expert, "phase", None)))

    def _speed(self, phase: str | None) -> float:
        """The arm factor of the wrapped expert's ``phase`` (see ``DemoVariation.phase_speeds``)."""
        if not self.draw.phase_speeds or phase is None:
            return self.draw.speed
        j = self._phase_index.setdefault(phase, len(self._phase_index))
        return (
            self.draw.speed
            if j == 0
            else self.draw.phase_speeds[(j - 1) % len(self.draw.phase_speeds)]
        )

    def _via_action(self, env: RobosuiteEnv) -> np.ndarray | None:
        """The via servo action, or None once the waypoint is reached or timed out."""
        var = self.variation
        if self._via_target is None:  # first call of the episode: the start pose is known
            turn = Rotation.from_rotvec([0.0, 0.0, self.draw.via_yaw]).as_matrix()
            self._via_target = (env.eef_pos() + self.draw.via_offset, turn @ env.eef_mat())
        pos, mat = self._via_target
        pos_err = float(np.linalg.norm(pos - env.eef_pos()))
        rot_err = float(Rotation.from_matrix(mat @ env.eef_mat().T).magnitude())
        reached = pos_err < var.via_tol and rot_err < var.via_rot_tol
        if reached or self._via_steps >= var.via_timeout:
            return None
        self._via_steps += 1
        return servo(env, pos, mat, OPEN, var.pos_gain, var.rot_gain)

    @staticmethod
    def _scaled(action: np.ndarray, speed: float) -> np.ndarray:
        """Arm dims x ``speed``, clipped to [-1, 1]; the gripper command untouched."""
        if speed != 1.0:
            action[:6] = np.clip(action[:6] * speed, -1.0, 1.0)
        return action


def make_varied_expert(
    task: str, seed: int, variation: DemoVariation | None = None, **expert_kwargs
) -> VariedExpert:
    """The task's scripted expert with seeded demo variation.

    Deterministic in ``seed``: draws from ``variation_rngs(seed)``, the expert's own ``rng``
    (when ``variation.expert_rng``) from the second of them. Use as
    ``generate_demos(..., expert_for_seed=lambda s: make_varied_expert(task, s))``.

    Args:
        task: registered expert task name.
        seed: variation seed (e.g. the env seed of the demo).
        variation: ranges; ``default_variation(task)`` when None, ``DemoVariation.none()``
            for none.
        **expert_kwargs: passed to ``make_expert`` (e.g. ``params``).
    """
    variation = default_variation(task) if variation is None else variation
    draw_rng, expert_rng = variation_rngs(seed)
    if variation.expert_rng:
        expert_kwargs = {**expert_kwargs, "rng": expert_rng}
    expert = make_expert(task, **expert_kwargs)
    return VariedExpert(expert, draw_variation(variation, draw_rng), variation)
