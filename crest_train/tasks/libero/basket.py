"""Closed-loop privileged scripted expert for LIBERO's put-in-the-basket tasks.

Tasks: every goal of the BDDL file is ``(In <object> <basket>_contain_region)`` for one
basket (all ten ``libero_object`` tasks; ``libero_10`` tasks 0, 1 and 7, two objects each:
``tasks.libero.BASKET_TASKS``). LIBERO's ``In`` holds when the object's body origin lies in the
contain region's box (about the basket's inside up to its rim), whether the object is held or not.

Geometry comes from the collision geoms, never from body origins (mesh origins are not object
centres): each object's oriented box (``object_box``: the geoms' bounding boxes in the object's
body frame) gives its centre, its horizontal extents and its top. The phase is inferred from
the sim state at every call, so the expert takes over from any state:

1. the hand is low over the basket holding nothing -> rise straight up (after a release);
2. a goal object is held -> carry it (tracking the object, not the hand) at a height that
   clears every other object and the rim, over its slot in the basket (one object: the
   centre; two: against opposite walls along the basket's shorter inner side, the fingers
   turned along the longer one so that they fit between the walls), lower it until the hand
   is ``rim_clearance`` above the rim (or the object is just above the floor, or above an
   object already lying under it), then open;
3. otherwise the first goal object (BDDL order) not yet in the basket is grasped top-down
   (``GraspPlanner``: hover, open, descend, close, re-open after closing on nothing), the
   fingers closing across its shorter horizontal side, the grasp yaw and a shift along the
   object's long side chosen to keep the 21 cm wide Panda hand clear of neighbours, the
   direction of each turn chosen to keep the last arm joint away from its limits (``turn``).
   An object that slips is grasped again wherever it lies; one knocked out of the basket too;
4. every goal object is in the basket and none is held -> hold still, open, above the rim.

Success and release: LIBERO's predicate fires while the object is still held once its origin
is inside the region (typically a few steps before the expert opens). ``LiberoEnv.success()``
stays LIBERO's ``check_success()`` (OpenVLA-OFT's criterion, so official-start rates compare
with published ones): a success does not require a release. The expert releases anyway and
rises; ``goal_objects_held`` tells whether a success is also a release (``measure_libero``
reports both). Demos recorded by ``generate_demos`` end at the first success, so the last
object of a demo is often still in the fingers.

World frame, metres, radians. The Panda hand, pointing down: the fingers close along the
grip site's x axis; the hand's lowest face is ``HAND_ABOVE_GRIP`` above the grip site and
+-10.5 cm x +-2.2 cm wide; the open fingers reach ``FINGERTIP_BELOW_GRIP`` below it and
+-6.5 cm along x (collision meshes of robosuite 1.4's ``PandaGripper``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from crest_train.tasks.control import (
    CLOSE,
    OPEN,
    ScriptedExpert,
    Target,
    down_mat,
    heading,
    wrap,
)
from crest_train.tasks.grasping import (
    GraspParams,
    GraspPlanner,
    GripView,
    Plan,
    carry_to,
    grip_view,
)

HAND_ABOVE_GRIP = 0.031
"""Height of the Panda hand's lowest face above the grip site (pointing down), metres."""
FINGERTIP_BELOW_GRIP = 0.009
"""Depth of the fingertips below the grip site, metres."""
HAND_HALF = (0.105, 0.022)
"""Half sizes of the hand's lower face along the finger axis and across it, metres."""
FINGERS_HALF = (0.067, 0.012)
"""Half sizes of the open fingers' footprint (along the finger axis, across), metres."""
FINGER_THICKNESS = 0.026
"""Thickness of a Panda finger along the closing axis (pad to outer face), metres."""
MAX_GRASP_WIDTH = 0.075
"""Widest side the fingers close across (they open to 8 cm), metres."""
BASKET_WALL = 0.02
"""Thickness of the basket's walls and floor (its collision boxes), metres."""
DEMO_NOISE = 0.1
"""Arm action noise std (action units) of the seeded variation (``LiberoBasketExpert.vary``).
The noise is in the recorded action. BC official-start success from such varied demos:
experiments/libero_base.md."""


@dataclass(frozen=True)
class ObjectBox:
    """An object's oriented collision box (world frame, metres).

    Attributes:
        centre: box centre (3,).
        axes: the object body's axes as columns (3, 3).
        half: half extents along ``axes`` (3,).
        z_lo: lowest point of the box.
        z_hi: highest point of the box.
    """

    centre: np.ndarray
    axes: np.ndarray
    half: np.ndarray
    z_lo: float
    z_hi: float

    @property
    def horizontal(self) -> tuple[int, int]:
        """The two body axes closest to horizontal, the shorter extent first."""
        i, j = (int(k) for k in np.argsort(np.abs(self.axes[2]))[:2])
        return (i, j) if self.half[i] <= self.half[j] else (j, i)

    def yaw_of(self, k: int) -> float:
        """Heading (radians) of body axis ``k`` projected on the table."""
        return float(np.arctan2(self.axes[1, k], self.axes[0, k]))

    def footprint(self, n: int = 5) -> np.ndarray:
        """An ``n`` x ``n`` grid of points (n * n, 2) over the box's horizontal footprint."""
        i, j = self.horizontal
        s = np.linspace(-1.0, 1.0, n)
        a, b = np.meshgrid(s * self.half[i], s * self.half[j])
        pts = self.centre[:2] + np.outer(a.ravel(), self.axes[:2, i])
        return pts + np.outer(b.ravel(), self.axes[:2, j])


def collision_geoms(model, body_id: int) -> np.ndarray:
    """Ids of the colliding geoms of ``body_id``'s subtree (its root body's), int."""
    mine = model.body_rootid[model.geom_bodyid] == model.body_rootid[body_id]
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    return np.flatnonzero(mine & colliding)


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def object_box(model, data, body_id: int, geoms: np.ndarray) -> ObjectBox:
    """The oriented box of ``geoms`` (their bounding boxes) in body ``body_id``'s frame."""
    aabb = model.geom_aabb[geoms]  # (G, 6): centre, half sizes in the geom frame
    mats = data.geom_xmat[geoms].reshape(-1, 3, 3)
    local = aabb[:, None, :3] + aabb[:, None, 3:] * _SIGNS  # (G, 8, 3)
    world = data.geom_xpos[geoms][:, None] + np.einsum("gij,gkj->gki", mats, local)
    world = world.reshape(-1, 3)
    pos, rot = data.xpos[body_id], data.xmat[body_id].reshape(3, 3)
    body = (world - pos) @ rot
    lo, hi = body.min(axis=0), body.max(axis=0)
    return ObjectBox(
        centre=pos + rot @ ((lo + hi) / 2),
        axes=rot.copy(),
        half=(hi - lo) / 2,
        z_lo=float(world[:, 2].min()),
        z_hi=float(world[:, 2].max()),
    )


@dataclass(frozen=True)
class Grasp:
    """A top-down grasp of one object.

    Attributes:
        point: grip-site target (3,), metres.
        yaw: heading of the finger (closing) axis, radians.
        below_top: depth of ``point`` under the object's top, metres.
        along: the object's half extent across the finger axis, metres.
    """

    point: np.ndarray
    yaw: float
    below_top: float
    along: float


def clearance(
    centre: np.ndarray, yaw: float, half: tuple[float, float], points: np.ndarray
) -> float:
    """Smallest distance (metres) of ``points`` (n, 2) outside a rectangle at ``yaw``."""
    if not len(points):
        return np.inf
    c, s = np.cos(yaw), np.sin(yaw)
    d = points - centre[:2]
    along, across = d @ np.array([c, s]), d @ np.array([-s, c])
    out = np.hypot(np.maximum(np.abs(along) - half[0], 0), np.maximum(np.abs(across) - half[1], 0))
    return float(out.min())


def goal_objects_held(env) -> bool:
    """Whether the gripper grasps any object named in the env's BDDL goal."""
    rs = env.env
    names = {a for pred in rs.parsed_problem["goal_state"] for a in pred[1:]}
    objs = [rs.objects_dict[n] for n in names if n in rs.objects_dict]
    return any(rs._check_grasp(gripper=env.robot.gripper, object_geoms=o) for o in objs)


def turn(delta: float, q7: float, wrist_range: float, slack: float = 0.35) -> float:
    """Rotation (radians) of the finger axis by ``delta`` modulo pi that spares the wrist.

    Of the turns within ``slack`` of the shortest, the one leaving the last Panda joint
    (``q7``, which turns by about minus the hand's yaw) nearest 0; if that leaves it outside
    ``+-wrist_range``, the turn (any length) that leaves it nearest 0.
    """
    base = wrap(delta, np.pi)
    options = [base + k * np.pi for k in (-1, 0, 1)]
    near = [d for d in options if abs(d) <= abs(base) + slack]
    best = min(near, key=lambda d: abs(q7 - d))
    if abs(q7 - best) <= wrist_range:
        return best
    return min(options, key=lambda d: abs(q7 - d))


@dataclass
class LiberoBasketExpertParams:
    """Gains and geometry of the basket expert (metres, radians).

    Attributes:
        pos_gain: action per metre of position error (1.0 action = 0.05 m goal offset).
        rot_gain: action per radian of orientation error (1.0 action = 0.5 rad).
        grasp: grasp tolerances (``hover`` is raised per object to clear its neighbours).
        grasp_depth: grip site below the object's top (at most half the object's height).
        clearance: height by which a carried object (or the open fingers) clears every other
            object and the basket rim while travelling.
        rim_clearance: hand above the basket rim when the object is let go.
        floor_gap: object bottom above the basket floor (or an object in it) when let go.
        wall_gap: object to wall when placed against a wall.
        place_xy_tol: horizontal object-over-slot error below which it is lowered.
        release_z_tol: object height above its release height below which it is let go.
        yaw_tol: finger-yaw error above which the hand turns before descending to a grasp.
        grasp_clearance: clearance of the hand from neighbours beyond which grasp candidates
            count as equally good (``_grasp``).
        wrist_range: range (+-, radians) kept for the last arm joint when choosing which way
            to turn the fingers (the Panda's is +-2.9).
        action_noise: standard deviation (action units: 1.0 = 0.05 m of position goal, 0.5
            rad of orientation goal) of Gaussian noise added to the six arm dims of every
            action, clipped to [-1, 1]; the noisy action is what the expert returns, so a
            demo records what was executed and replays exactly. 0 (the default): none.
        demo_noise: the ``action_noise`` that the seeded variation (``vary``) sets.
    """

    pos_gain: float = 15.0
    rot_gain: float = 3.0
    grasp: GraspParams = field(default_factory=GraspParams)
    grasp_depth: float = 0.02
    clearance: float = 0.03
    rim_clearance: float = 0.01
    floor_gap: float = 0.005
    wall_gap: float = 0.004
    place_xy_tol: float = 0.008
    release_z_tol: float = 0.012
    yaw_tol: float = 0.2
    grasp_clearance: float = 0.02
    wrist_range: float = 2.5
    action_noise: float = 0.0
    demo_noise: float = DEMO_NOISE


@dataclass
class _Scene:
    """Names and geoms of one LIBERO model (rebuilt when the model changes)."""

    model: object
    goals: tuple[str, ...]
    basket: str
    region: str
    body: dict[str, int]
    geoms: dict[str, np.ndarray]


class LiberoBasketExpert(ScriptedExpert):
    """Scripted expert putting every goal object of a LIBERO basket task into the basket.

    Args:
        params: gains and geometry; defaults are deterministic.
        rng: optional generator for small seeded variations of the hover height, the
            position gain and the grasp depth, and for seeded arm action noise
            (``params.demo_noise``; ``vary``).
    """

    params_class = LiberoBasketExpertParams
    noise_seed: int = 0
    """Seed of the action-noise stream (``vary`` draws it; restarted by every ``reset``)."""

    def vary(self, rng: np.random.Generator) -> None:
        """Gains, heights and arm action noise, from ``rng``.

        Position gain and hover height x U(0.8, 1.25), grasp depth x U(0.8, 1.2), then arm
        action noise of std ``params.demo_noise`` from a stream seeded by one more draw.
        """
        super().vary(rng)
        self.params.grasp.hover *= rng.uniform(0.8, 1.25)
        self.params.grasp_depth *= rng.uniform(0.8, 1.2)
        self.params.action_noise = self.params.demo_noise
        self.noise_seed = int(rng.integers(2**63))

    def setup(self) -> None:
        """No scene read yet (``_read_scene`` at the first action)."""
        self._scene: _Scene | None = None

    def reset(self) -> None:
        """Forget the short-term memory (call at episode start or when taking over).

        The action-noise stream restarts: the same state sequence gets the same noise.
        """
        super().reset()
        self._planners: dict[str, GraspPlanner] = {}
        self._grasp_keys: dict[str, tuple] = {}
        self._releasing = False
        self.target: str | None = None
        self._noise = np.random.default_rng(self.noise_seed)

    def action(self, env) -> np.ndarray:
        """The servo action (7,) in [-1, 1], its arm dims plus ``params.action_noise`` noise.

        Args:
            env: a ``LiberoEnv`` of a basket task; its sim state is read, never changed.
        """
        action = super().action(env)
        std = self.params.action_noise
        if std > 0:
            action[:6] = np.clip(action[:6] + self._noise.normal(0.0, std, 6), -1.0, 1.0)
        return action

    # ------------------------------------------------------------------ scene
    def _read_scene(self, env) -> _Scene:
        rs, model = env.env, env.sim.model._model
        if self._scene is not None and self._scene.model is model:
            return self._scene
        goals, regions = [], set()
        for pred in rs.parsed_problem["goal_state"]:
            if len(pred) != 3 or str(pred[0]).lower() != "in":
                raise ValueError(f"{env.task}: goal {pred} is not (In <object> <basket>)")
            goals.append(pred[1])
            regions.add(pred[2])
        basket = next(iter(regions)).removesuffix("_contain_region")
        if len(regions) != 1 or basket not in rs.objects_dict:
            raise ValueError(f"{env.task}: goal regions {sorted(regions)} are not one basket's")
        names = [o.name for o in rs.objects]
        body = {n: int(rs.obj_body_id[n]) for n in names}
        self._scene = _Scene(
            model=model,
            goals=tuple(goals),
            basket=basket,
            region=next(iter(regions)),
            body=body,
            geoms={n: collision_geoms(model, b) for n, b in body.items()},
        )
        return self._scene

    def _boxes(self, env, scene: _Scene) -> dict[str, ObjectBox]:
        model, data = env.sim.model._model, env.sim.data._data
        return {n: object_box(model, data, scene.body[n], scene.geoms[n]) for n in scene.body}

    def in_basket(self, env, name: str) -> bool:
        """LIBERO's ``In`` of one object: its body origin inside the contain region."""
        states = env.env.object_states_dict
        scene = self._read_scene(env)
        return bool(states[scene.region].check_contain(states[name]))

    # ------------------------------------------------------------------ action
    def plan(self, env) -> Target:
        """The target of the current state of a ``LiberoEnv`` of a basket task (read only)."""
        scene = self._read_scene(env)
        boxes = self._boxes(env, scene)
        rs, gripper = env.env, env.robot.gripper
        held = [n for n in scene.goals if rs._check_grasp(gripper, rs.objects_dict[n])]
        basket = _Basket.of(boxes[scene.basket])
        eef = env.eef_pos()
        if held:
            name = held[0]
        else:
            self._releasing = False
            name = next((n for n in scene.goals if not self.in_basket(env, n)), None)
        self.target = name
        if name is None:
            phase, target, grip, yaw = self._done(env, basket)
        elif not held and self._low_over(eef, basket, boxes[name]):
            phase, grip, yaw = "retreat", OPEN, heading(env.eef_mat())
            target = np.array([*eef[:2], self._hand_clear_z(boxes, name)])
        else:
            phase, target, grip, yaw = self._pick_place(env, scene, boxes, basket, name)
        own = heading(env.eef_mat())
        q7 = float(env.qpos()[env.arm_qpos_indices[6]])
        return phase, target, down_mat(own + turn(yaw - own, q7, self.params.wrist_range)), grip

    def _done(self, env, basket: _Basket) -> tuple[str, np.ndarray, float, float]:
        """Everything is in: hold still above the rim, open."""
        eef = env.eef_pos()
        z = max(eef[2], basket.rim + FINGERTIP_BELOW_GRIP + self.params.clearance)
        return "done", np.array([*eef[:2], z]), OPEN, heading(env.eef_mat())

    def _low_over(self, eef: np.ndarray, basket: _Basket, obj: ObjectBox) -> bool:
        """The hand is low over the basket while ``obj`` is not in it: rise first."""
        if basket.covers(obj.centre[:2], 0.0):
            return False  # the object lies in the basket: go and get it there
        low = eef[2] - FINGERTIP_BELOW_GRIP < basket.rim + 0.5 * self.params.clearance
        return low and basket.covers(eef[:2], 0.03)

    def _hand_clear_z(self, boxes: dict[str, ObjectBox], name: str | None) -> float:
        """Grip-site height at which the fingertips clear everything but ``name``."""
        top = max(b.z_hi for n, b in boxes.items() if n != name)
        return top + FINGERTIP_BELOW_GRIP + self.params.clearance

    def _pick_place(self, env, scene, boxes, basket, name) -> tuple[str, np.ndarray, float, float]:
        p, obj = self.params, boxes[name]
        held = env.env._check_grasp(env.robot.gripper, env.env.objects_dict[name])
        grasp = self._held_grasp(env, obj) if held else None
        slot_yaw = self._slot_yaw(env, scene, basket, obj, grasp)
        grasp = grasp or self._grasp(boxes, name, slot_yaw)
        view = grip_view(env, grasp.point, env.env.objects_dict[name])
        planner = self._planners.setdefault(name, GraspPlanner(GraspParams(**vars(p.grasp))))
        planner.params.hover = max(p.grasp.hover, self._hand_clear_z(boxes, name) - grasp.point[2])
        goal = self._place_goal(scene, boxes, basket, name, grasp)
        if view.grasped:
            release = self._release(view, goal)
            if release is not None:
                return (*release, slot_yaw)
        clear_z = self._carry_clear_z(boxes, name, obj, grasp)
        phase, target, grip = planner.plan(view, lambda v: self._carry(v, goal, clear_z))
        yaw = slot_yaw if view.grasped else grasp.yaw
        twisted = abs(wrap(yaw - heading(env.eef_mat()), np.pi)) > p.yaw_tol
        if phase == "descend" and twisted:  # turn the fingers before going down
            phase, target = "turn", np.array([*target[:2], max(target[2], view.eef[2])])
        return phase, target, grip, yaw

    def _slot_yaw(self, env, scene, basket: _Basket, obj: ObjectBox, held: Grasp | None) -> float:
        """Finger yaw (radians) over the basket: along its longer side.

        With one goal object, held: the current heading when the object and the closed
        fingers fit the opening that way (no turn needed).
        """
        if held is None or len(scene.goals) != 1:
            return basket.finger_yaw
        own = heading(env.eef_mat())
        i, j = obj.horizontal
        closing = obj.half[j] if np.isclose(obj.half[i], held.along) else obj.half[i]
        finger_half = closing + FINGER_THICKNESS
        fits = basket.fits(own, finger_half, held.along, self.params.wall_gap + 0.006)
        return own if fits else basket.finger_yaw

    def _release(self, v: GripView, goal: np.ndarray) -> tuple[str, np.ndarray, float] | None:
        p = self.params
        slack = 2.0 if self._releasing else 1.0
        over = np.linalg.norm(v.obj[:2] - goal[:2]) < slack * p.place_xy_tol
        if over and v.obj[2] < goal[2] + slack * p.release_z_tol:
            self._releasing = True
            return "release", v.eef.copy(), OPEN
        self._releasing = False
        return None

    def _carry(self, v: GripView, goal: np.ndarray, clear_z: float) -> Plan:
        target = carry_to(v, goal, clear_z, self.params.place_xy_tol)
        aligned = np.linalg.norm(v.obj[:2] - goal[:2]) < self.params.place_xy_tol
        return ("lower" if aligned else "carry"), target, CLOSE

    def _carry_clear_z(self, boxes, name: str, obj: ObjectBox, grasp: Grasp) -> float:
        """Grasp-point height at which the held object's bottom clears everything else."""
        top = max(b.z_hi for n, b in boxes.items() if n != name)
        return top + self.params.clearance + (grasp.point[2] - obj.z_lo)

    # ------------------------------------------------------------------ grasp and place
    def _held_grasp(self, env, obj: ObjectBox) -> Grasp:
        """The held object's centre as the tracked point; its half side across the fingers."""
        below = min(self.params.grasp_depth, (obj.z_hi - obj.z_lo) / 2)
        i, j = obj.horizontal
        finger = env.eef_mat()[:2, 0]
        k = i if abs(obj.axes[:2, i] @ finger) >= abs(obj.axes[:2, j] @ finger) else j
        along = obj.half[j if k == i else i]
        point = np.array([*obj.centre[:2], obj.z_hi - below])
        return Grasp(point, heading(env.eef_mat()), below, float(along))

    def _grasp(self, boxes, name: str, slot_yaw: float) -> Grasp:
        """Grip-site target and finger yaw for ``name``, clear of its neighbours.

        Of ``_grasp_candidates``, the one whose hand and fingers keep the most clearance
        (capped at ``grasp_clearance``) from the objects rising above them, the least turned
        and shifted first; the previous choice is kept while within 5 mm of the best.
        """
        p, obj = self.params, boxes[name]
        below = min(p.grasp_depth, (obj.z_hi - obj.z_lo) / 2)
        z = obj.z_hi - below
        hand_pts = self._obstacle_points(boxes, name, z + HAND_ABOVE_GRIP)
        finger_pts = self._obstacle_points(boxes, name, z - FINGERTIP_BELOW_GRIP)
        scored = {}
        for key, yaw, centre, along, cost in self._grasp_candidates(obj, slot_yaw):
            room = min(
                clearance(centre, yaw, HAND_HALF, hand_pts),
                clearance(centre, yaw, FINGERS_HALF, finger_pts),
                p.grasp_clearance,
            )
            scored[key] = (room - cost, Grasp(np.array([*centre, z]), yaw, below, along))
        best = max(scored, key=lambda k: scored[k][0])  # the first of equals
        kept = self._grasp_keys.get(name)
        if kept in scored and scored[kept][0] >= scored[best][0] - 0.005:
            best = kept
        self._grasp_keys[name] = best
        return scored[best][1]

    @staticmethod
    def _grasp_candidates(obj: ObjectBox, slot_yaw: float):
        """``(key, finger yaw, grip xy, half side across the fingers, cost)`` candidates.

        Fingers across the shorter side (any side of a round or square object, the slot's
        yaw first), turned by up to 0.4 rad while the fingers still span the object, the hand
        shifted along the other side by up to its half length less 12 mm.
        """
        i, j = obj.horizontal
        round_ = obj.half[j] - obj.half[i] < 0.004 or 2 * obj.half[i] > MAX_GRASP_WIDTH
        bases = [(slot_yaw, i), (obj.yaw_of(i), i), (obj.yaw_of(j), j)] if round_ else []
        bases = bases or [(obj.yaw_of(i), i)]
        for b, (base, k) in enumerate(bases):
            other = j if k == i else i
            shift_max = max(0.0, obj.half[other] - 0.012)
            for tilt in (0.0, -0.2, 0.2, -0.4, 0.4):
                width = 2 * (obj.half[k] * np.cos(tilt) + obj.half[other] * abs(np.sin(tilt)))
                if not round_ and width > MAX_GRASP_WIDTH:
                    continue
                for frac in (0.0, -1.0, 1.0, -0.5, 0.5):
                    centre = obj.centre[:2] + frac * shift_max * obj.axes[:2, other]
                    cost = 0.001 * abs(frac) + 0.002 * abs(tilt) / 0.4
                    yield (b, tilt, frac), base + tilt, centre, float(obj.half[other]), cost

    @staticmethod
    def _obstacle_points(boxes, name: str, z: float) -> np.ndarray:
        """Footprint points of the objects (not ``name``) rising above height ``z``."""
        pts = [b.footprint() for n, b in boxes.items() if n != name and b.z_hi > z]
        return np.concatenate(pts) if pts else np.zeros((0, 2))

    def _place_goal(self, scene, boxes, basket: _Basket, name: str, grasp: Grasp) -> np.ndarray:
        """Grasp-point goal over the object's slot at its release height."""
        p, obj = self.params, boxes[name]
        rank = scene.goals.index(name)
        offset = 0.0
        if len(scene.goals) == 2:
            offset = max(0.0, basket.inner_u - grasp.along - p.wall_gap) * (1 - 2 * rank)
        xy = basket.inner_centre[:2] + offset * basket.u
        hang = grasp.point[2] - obj.z_lo  # grasp point above the object's bottom
        floor = basket.floor
        across = obj.half[obj.horizontal[0]]  # the side the fingers close on
        u_yaw = float(np.arctan2(basket.u[1], basket.u[0]))
        for other in scene.goals:
            pts = boxes[other].footprint()
            if other != name and clearance(xy, u_yaw, (grasp.along, across), pts) == 0.0:
                floor = max(floor, boxes[other].z_hi)  # lands on an object already there
        z = max(
            floor + p.floor_gap + hang,
            basket.rim + p.rim_clearance - HAND_ABOVE_GRIP,
        )
        return np.array([*xy, z])


@dataclass(frozen=True)
class _Basket:
    """The basket's opening (world frame, metres).

    Attributes:
        inner_centre: centre of the opening (3,).
        u: unit horizontal axis (2,) of the shorter inner side (objects line up along it).
        inner_u: half the inner length along ``u``.
        inner_v: half the inner length across ``u``.
        finger_yaw: heading (radians) of the longer inner side, along which the fingers go.
        rim: top of the walls.
        floor: top of the floor.
        outer: half outer sizes along ``u`` and across it.
    """

    inner_centre: np.ndarray
    u: np.ndarray
    inner_u: float
    inner_v: float
    finger_yaw: float
    rim: float
    floor: float
    outer: tuple[float, float]

    @classmethod
    def of(cls, box: ObjectBox) -> _Basket:
        """The opening of a basket box whose walls and floor are ``BASKET_WALL`` thick."""
        i, j = box.horizontal  # i: shorter side
        u = box.axes[:2, i] / np.linalg.norm(box.axes[:2, i])
        return cls(
            inner_centre=box.centre.copy(),
            u=u,
            inner_u=float(box.half[i] - BASKET_WALL),
            inner_v=float(box.half[j] - BASKET_WALL),
            finger_yaw=box.yaw_of(j),
            rim=box.z_hi,
            floor=box.z_lo + BASKET_WALL,
            outer=(float(box.half[i]), float(box.half[j])),
        )

    def fits(self, yaw: float, half_f: float, half_g: float, margin: float) -> bool:
        """Whether a rectangle centred in the opening stays ``margin`` inside its walls.

        Args:
            yaw: heading of the rectangle's first axis, radians.
            half_f: half size along that axis, metres.
            half_g: half size across it, metres.
            margin: required gap to the walls, metres.
        """
        f = np.array([np.cos(yaw), np.sin(yaw)])
        g = np.array([-f[1], f[0]])
        v = np.array([-self.u[1], self.u[0]])
        along_u = abs(f @ self.u) * half_f + abs(g @ self.u) * half_g
        along_v = abs(f @ v) * half_f + abs(g @ v) * half_g
        return along_u + margin <= self.inner_u and along_v + margin <= self.inner_v

    def covers(self, xy: np.ndarray, margin: float) -> bool:
        """Whether ``xy`` lies over the basket's outer footprint grown by ``margin``."""
        d = np.asarray(xy) - self.inner_centre[:2]
        a = abs(float(d @ self.u))
        b = abs(float(d @ np.array([-self.u[1], self.u[0]])))
        return a < self.outer[0] + margin and b < self.outer[1] + margin
