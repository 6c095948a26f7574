"""Demo-tracking corrective expert: servo the end effector back onto a demo, then its suffix.

Works for any demo file (no scripted expert needed): the demo's grip-site poses are computed
once by replaying its actions from its first state (``start_demo``), and the gripper command at
index ``t`` is the demo's recorded ``actions[t, -1]``. From a state near demo ``d`` (e.g. a
perturbed mid-task state at step ``k``) the expert

1. **servos** (CREST §VI-B "IK proportional EEF-tracking oracle"): proportional OSC_POSE delta
   actions toward the demo pose ``lookahead`` steps past the matched index, clipped to [-1, 1]
   (1.0 action = 0.05 m / 0.5 rad, so the default gains 15 / 3 saturate at 6.7 cm / 0.33 rad),
   with the gripper command recorded at the matched index (``grip_lookahead`` = 0 by default:
   closing ahead of the pose closes beside the object);
2. **replays** the recorded action suffix from the matched index once the grip site is within
   ``pos_tol`` / ``rot_tol`` of the matched pose, or after ``max_servo_steps`` servo steps (time
   out: replay from the matched index anyway). After the suffix it holds the final demo pose.

Matching: the nearest demo index by grip-site distance plus a gripper-closedness mismatch
cost (``grip_weight``), searched only in a window
``[progress - back, progress + ahead]`` around the current progress (so a trajectory passing
the same point twice, e.g. down to a grasp and back up, is not confused), ties within
``tie_tol`` broken toward the later index (so stationary stretches such as a closing gripper
are passed instead of stalling). The progress index itself wins while the grip site is within
tolerance of it, which makes the expert replay the suffix bitwise when started exactly on the
demo. The progress index moves to each match.

As a DAgger labeller, ``label(env)`` gives the servo action toward the demo pose at
``nearest + lookahead`` from any visited state near the demo, without switching to replay.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from crest_train.states.demo import Demo
from crest_train.states.replay import start_demo
from crest_train.tasks.control import servo


@dataclass(frozen=True)
class DemoPoses:
    """Grip-site poses along a demo, world frame.

    Attributes:
        pos: (T + 1, 3) positions, metres; ``pos[t]`` is before ``actions[t]``, ``pos[T]`` after
            the last action.
        mat: (T + 1, 3, 3) rotation matrices.
        grip: (T + 1,) integrated gripper command (-1 open, +1 closed), see ``closedness``.
    """

    pos: np.ndarray
    mat: np.ndarray
    grip: np.ndarray


def closedness(env) -> float:
    """The gripper's integrated command (-1 open, +1 closed; Panda's is ``[-c, c]``)."""
    action = np.asarray(env.robot.gripper.current_action, dtype=np.float64).reshape(-1)
    return float(action[-1]) if action.size else 0.0


def demo_eef_poses(env, demo: Demo) -> DemoPoses:
    """Replay ``demo`` open-loop from its first state and record the grip-site pose each step.

    The env's current state is snapshotted before and restored after (exact), so calling this
    mid-episode leaves the episode untouched.

    Args:
        env: a ``RobosuiteEnv`` of the demo's task.
        demo: the demo to replay.
    """
    saved = env.snapshot()
    try:
        start_demo(env, demo)
        pos, mat, grip = [env.eef_pos()], [env.eef_mat()], [closedness(env)]
        for action in demo.actions:
            env.step(action)
            pos.append(env.eef_pos())
            mat.append(env.eef_mat())
            grip.append(closedness(env))
    finally:
        env.restore(saved)
    return DemoPoses(np.stack(pos), np.stack(mat), np.asarray(grip))


@dataclass
class TrackingParams:
    """Gains, tolerances and windows of the demo-tracking expert.

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        lookahead: servo target = matched index + ``lookahead`` (steps).
        grip_lookahead: gripper command taken at matched index + ``grip_lookahead`` (steps).
        pos_tol: grip-site distance to the matched pose below which replay starts, metres.
        rot_tol: orientation error below which replay starts, radians.
        max_servo_steps: servo steps before replay starts regardless (time-out).
        back: matching window reaches this many steps behind the progress index.
        ahead: matching window reaches this many steps past the progress index.
        tie_tol: distances within this of the minimum count as ties (later index wins), metres.
        grip_weight: matching cost per unit of gripper-closedness mismatch, metres (so a
            stretch where the gripper closes in place matches by how closed it is).
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    lookahead: int = 3
    grip_lookahead: int = 0
    pos_tol: float = 0.004
    rot_tol: float = 0.04
    max_servo_steps: int = 40
    back: int = 5
    ahead: int = 5
    tie_tol: float = 5e-4
    grip_weight: float = 0.05


class DemoTrackingExpert:
    """Closed-loop corrective expert that servos onto ``demo`` and then replays its suffix.

    Args:
        demo: the demonstration to track.
        k_start: demo index (steps) the current state is near (e.g. the candidate's ``k``).
        params: gains and tolerances; defaults as in ``TrackingParams``.
        poses: precomputed ``demo_eef_poses``; computed on the first ``action``/``label`` call
            (one open-loop replay of the demo) otherwise, and kept per demo name.

    Attributes:
        mode: ``"servo"`` or ``"replay"``.
        progress: the current matched demo index (servo) or next action index (replay).
        servo_steps: servo actions issued since the last ``reset``/``track``.
    """

    def __init__(
        self,
        demo: Demo,
        k_start: int = 0,
        params: TrackingParams | None = None,
        poses: DemoPoses | None = None,
    ):
        self.params = params or TrackingParams()
        self._poses: dict[str, DemoPoses] = {}
        if poses is not None:
            self._poses[demo.name] = poses
        self.demo = demo
        self.k_start = int(k_start)
        self.reset()

    # ------------------------------------------------------------------ tracking target
    def track(self, demo: Demo | None = None, k: int | None = None) -> None:
        """Set the demo and/or index to track, and restart in servo mode.

        Args:
            demo: a new demo (its poses are computed on first use, cached by name).
            k: the demo index (steps) the current state is near; defaults to the old ``k_start``.
        """
        if demo is not None:
            self.demo = demo
        if k is not None:
            self.k_start = int(k)
        self.reset()

    def reset(self) -> None:
        """Back to servo mode at ``k_start``."""
        self.mode = "servo"
        self.progress = min(max(self.k_start, 0), self.demo.length)
        self.servo_steps = 0

    def poses(self, env) -> DemoPoses:
        """The tracked demo's grip-site poses (replayed once per demo, then cached)."""
        if self.demo.name not in self._poses:
            self._poses[self.demo.name] = demo_eef_poses(env, self.demo)
        return self._poses[self.demo.name]

    # ------------------------------------------------------------------ acting
    def action(self, env) -> np.ndarray:
        """The expert's action (7,) in [-1, 1] for the env's current state.

        Servo until matched (or timed out), then the recorded actions in order.

        Args:
            env: a ``RobosuiteEnv`` of the demo's task; its state is read, never changed
                (except for the one-off pose replay, which restores the state exactly).
        """
        T = self.demo.length
        if self.mode == "servo":
            poses = self.poses(env)
            i = self.match(env, poses)
            pos_err, rot_err = self._errors(env, poses, i)
            timed_out = self.servo_steps >= self.params.max_servo_steps
            if (pos_err <= self.params.pos_tol and rot_err <= self.params.rot_tol) or timed_out:
                self.mode = "replay"
                self.progress = i
            else:
                self.servo_steps += 1
                return self._servo(env, poses, i)
        if self.progress < T:
            a = np.asarray(self.demo.actions[self.progress], dtype=np.float64).copy()
            self.progress += 1
            return a
        return self._servo(env, self.poses(env), T)  # suffix done: hold the final pose

    def label(self, env) -> np.ndarray:
        """DAgger label (7,): servo action toward the demo pose at nearest index + lookahead.

        Updates ``progress`` to the match (the window follows the visited states) but never
        switches to replay.

        Args:
            env: a ``RobosuiteEnv`` at a visited state near the demo.
        """
        poses = self.poses(env)
        return self._servo(env, poses, self.match(env, poses))

    def match(self, env, poses: DemoPoses | None = None) -> int:
        """Nearest demo index to the current grip site, in the window around ``progress``.

        Sets ``progress`` to the result.
        """
        poses = poses or self.poses(env)
        p = self.params
        T = self.demo.length
        lo = max(self.progress - p.back, 0)
        hi = min(self.progress + p.ahead, T)
        eef = env.eef_pos()
        d = np.linalg.norm(poses.pos[lo : hi + 1] - eef, axis=1)
        d = d + p.grip_weight * np.abs(poses.grip[lo : hi + 1] - closedness(env))
        on_progress = d[self.progress - lo] <= p.pos_tol
        if on_progress and self._errors(env, poses, self.progress)[1] <= p.rot_tol:
            return self.progress
        ties = np.flatnonzero(d <= d.min() + p.tie_tol)
        self.progress = int(lo + ties[-1])
        return self.progress

    def _errors(self, env, poses: DemoPoses, i: int) -> tuple[float, float]:
        """(position error m, orientation error rad) of the grip site to demo pose ``i``."""
        pos_err = float(np.linalg.norm(poses.pos[i] - env.eef_pos()))
        rot_err = float(
            np.linalg.norm(Rotation.from_matrix(poses.mat[i] @ env.eef_mat().T).as_rotvec())
        )
        return pos_err, rot_err

    def _servo(self, env, poses: DemoPoses, i: int) -> np.ndarray:
        p = self.params
        T = self.demo.length
        j = min(i + p.lookahead, T)
        g = min(i + p.grip_lookahead, T - 1)
        grip = float(self.demo.actions[g, -1])
        return servo(env, poses.pos[j], poses.mat[j], grip, p.pos_gain, p.rot_gain)


class CorrectiveLabeller:
    """The demo-tracking expert as a stage's labeller, for any demo file (no scripted expert).

    At each reset (``start(candidate)``) it tracks the candidate's own demo from the
    candidate's index ``k``; ``action(env)`` is the closed-loop servo label (``label``): the
    OSC_POSE delta toward the demo's grip-site pose ``lookahead`` steps past the nearest
    index, with the demo's gripper command. It never switches to open-loop replay, so every
    label depends on the visited state (DART's noisy execution and DAgger's learner-driven
    states both get state-dependent corrections).

    Args:
        demos: the demos the reset states came from (train split), by ``Demo.name``.
        params: tracking gains and tolerances (``TrackingParams`` defaults).
    """

    def __init__(self, demos, params: TrackingParams | None = None):
        self.demos = {d.name: d for d in demos}
        if not self.demos:
            raise ValueError("CorrectiveLabeller needs at least one demo")
        self.expert = DemoTrackingExpert(next(iter(self.demos.values())), 0, params)

    def start(self, candidate) -> None:
        """Track ``candidate.demo`` from index ``candidate.k`` (raises on an unknown demo)."""
        if candidate.demo not in self.demos:
            raise KeyError(f"reset state {candidate.state_id}: demo '{candidate.demo}' unknown")
        self.expert.track(self.demos[candidate.demo], candidate.k)

    def reset(self) -> None:
        """Restart tracking at the current candidate's index."""
        self.expert.reset()

    def action(self, env) -> np.ndarray:
        """The servo label (7,) in [-1, 1] at the env's current state."""
        return self.expert.label(env)
