"""robosuite 1.4 backend of the SimEnv protocol (Panda, OSC_POSE as LIBERO configures it).

Exact restore: robosuite keeps state outside MuJoCo's ``qpos``/``qvel``. A snapshot therefore
holds MuJoCo's full integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act, ctrl,
applied forces, warm-start accelerations), the pre-compile model XML (Lift samples the cube size
when the model is built), and the robosuite internals in ``SimState.extras``: the gripper's
integrated ``current_action``, the OSC controller's goals, nullspace target ``initial_joint``
and cached kinematics (``new_update`` is False right after a reset, so the first control substep
uses kinematics cached before the gripper and cube were placed), the robots' ``recent_*``
buffers and the env's step counters. Body poses set on the compiled model at reset (Door
places the door through ``model.body_pos`` / ``body_quat``, PickPlace its bins and visual
targets) are in neither the XML nor the MuJoCo state: snapshots carry all model body poses.

Compiled models are cached at two levels, both bounded, least recently used first out. Each
process keeps the pristine compiled ``MjModel`` of every XML any env compiled
(``shared_model_cache_size``, default 8; never handed out, copied with ``mj_copyModel``), and
each env keeps its own sims of the XMLs it used last (``model_cache_size``, the current one
included: 4, or 2 with cameras, where each keeps its offscreen GL context). A restore to another
XML switches to the env's own sim of it, else builds one on a copy of the shared model, else
compiles (and shares) it; in each case robosuite is then reset deterministically on that sim:
robosuite's ``reset_from_xml_string`` minus the compile and minus the free of the outgoing sim
(robosuite's ``MjSim.free`` runs a full ``gc.collect()``, hundreds of ms with torch loaded).
The sim's compiled body poses are written back first and MuJoCo's data is reset
(``mj_resetData``), so the env is bitwise what a recompile gives. Sims that leave (evicted, or
built by robosuite itself: ``robosuite.make``, hard resets) are freed like ``MjSim.free``
without the collection. ``model_cache_size = 0``: the old path (recompile, robosuite's free).

Observations: robosuite's ``env.step`` returns observables sampled during the step (stale by
the last substep's integration). Here ``step`` runs robosuite's own substep loop (forward,
``_pre_action``, ``mj_step``) without the per-substep observable bookkeeping, then
``observation()`` runs ``mj_forward`` and reads robosuite's observables with ``force_update``:
the obs always describes the current state, and ``step(a)`` returns exactly ``observation()``.
By default (``fast_step=True``) the substeps run through ``envs.fast_step``: MuJoCo's split
``mj_step1`` / ``mj_step2`` around the controller instead of three forward passes, bitwise the
same state, observations and robosuite internals (``fast_step=False``: the loop as written).

Images (``cameras=("agentview", "wrist")``): ``observation()`` then also renders each camera
offscreen, as ``observation.images.<camera>`` (RGB, top row first, uint8 (H, W, 3); ``wrist`` is
robosuite's ``robot0_eye_in_hand``, other names are robosuite camera names). robosuite still runs
with its renderer off: the GL context is made lazily per ``MjSim`` (``envs.cameras``) and only
reads the state after ``mj_forward``, so the physics, snapshots and state keys are bitwise those
of the state-only env, and a restored snapshot renders the same image. The GL backend
(``MUJOCO_GL``) is chosen when this module is imported (``cameras.configure_gl_backend``).

Rendering on demand: ``step(action, images=False)`` / ``observation(images=False)`` skip the
renders and return the state keys only (same physics, same state keys), for rollouts whose policy
will not read this step's images (an action chunk still queued: ``audit.rollout.run_batch``).
``env.renders`` counts the camera images rendered so far (one per camera per rendered
observation). ``render={"reflections": False, ...}`` switches robosuite's reflective floor and
table, shadows or skybox off in the images (``cameras.render_settings``): about half the render
cost on CPU software rendering, a different-looking image, the same physics.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import NamedTuple

import numpy as np

from crest_train.envs import cameras as _cameras
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY, Observation, SimState
from crest_train.envs.fast_step import FastStepper
from crest_train.envs.spec import TaskSpec
from crest_train.envs.threads import limit_blas_threads

ROBOSUITE_ENV_TYPE = 1
"""robomimic's ``EnvType.ROBOSUITE_TYPE``."""

_FORCED_KWARGS = {
    "has_renderer": False,
    "has_offscreen_renderer": False,
    "use_camera_obs": False,
    "ignore_done": True,  # horizons are managed by callers
}
_FORTRAN_ATTRS = frozenset({"J_pos", "J_ori", "J_full", "mass_matrix"})
"""Controller caches that robosuite builds Fortran-ordered (by fancy indexing)."""

_CONTROLLER_ATTRS = (
    "goal_pos",
    "goal_ori",
    "initial_joint",
    "initial_ee_pos",
    "initial_ee_ori_mat",
    "relative_ori",
    "ori_ref",
    "torques",
    "kp",
    "kd",
    # kinematics cached by Controller.update(); used while new_update is False
    "ee_pos",
    "ee_ori_mat",
    "ee_pos_vel",
    "ee_ori_vel",
    "joint_pos",
    "joint_vel",
    "J_pos",
    "J_ori",
    "J_full",
    "mass_matrix",
)
_BUFFER_NAMES = (
    "recent_qpos",
    "recent_actions",
    "recent_torques",
    "recent_ee_forcetorques",
    "recent_ee_pose",
    "recent_ee_vel",
    "recent_ee_vel_buffer",
    "recent_ee_acc",
)
_BUFFER_ATTRS = ("last", "current", "buf", "ptr", "_size")
_INT_ATTRS = {"ptr", "_size"}
_ENV_COUNTERS = ("timestep", "cur_time", "done")
_RESET_CACHE_SIZE = 32
_MODEL_CACHE_SIZE = 4
_MODEL_CACHE_SIZE_CAMERAS = 2
_SHARED_MODEL_CACHE_SIZE = 8
_shared_models: OrderedDict[str, object] = OrderedDict()
"""XML -> pristine compiled ``mujoco.MjModel`` (process-wide, least recently used first)."""

_cameras.configure_gl_backend()  # before anything imports robosuite (its GL choice is final)


def default_controller_config() -> dict:
    """The robosuite default OSC_POSE config (LIBERO's): 7-D delta in [-1, 1], 0.05 m / 0.5 rad."""
    import robosuite

    return robosuite.load_controller_config(default_controller="OSC_POSE")


@contextmanager
def _numpy_seed(seed: int | None) -> Iterator[None]:
    """Seed numpy's global RNG (robosuite's only randomness) and restore it afterwards."""
    if seed is None:
        yield
        return
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def _concat(raw: dict, keys: tuple[str, ...]) -> np.ndarray:
    """Observables ``keys`` (scalars such as Door's ``hinge_qpos`` as length 1) as float32."""
    return np.concatenate([np.atleast_1d(raw[k]) for k in keys]).astype(np.float32)


def _as_f64(value) -> np.ndarray:
    return np.array(value, dtype=np.float64)


class _CompiledModel(NamedTuple):
    """One env's compiled robosuite ``MjSim`` of one XML and the body poses it compiled to."""

    sim: object
    body_pos: np.ndarray
    """(nbody, 3) float64, metres."""
    body_quat: np.ndarray
    """(nbody, 4) float64, (w, x, y, z)."""


def _compiled_copy(xml: str, keep: int):
    """A fresh copy of ``xml``'s compiled ``mujoco.MjModel``, compiling it on a miss.

    Args:
        xml: the exact XML to compile.
        keep: pristine models the process keeps (least recently used dropped; 0: none).

    Raises:
        ValueError: the XML does not compile (MuJoCo's message).
    """
    import mujoco

    model = _shared_models.pop(xml, None)
    if model is None:
        model = mujoco.MjModel.from_xml_string(xml)
    if keep < 1:
        _shared_models.clear()
        return model
    _shared_models[xml] = model
    while len(_shared_models) > keep:
        _shared_models.popitem(last=False)
    return copy.copy(model)  # mj_copyModel: bitwise the compiled model


def clear_shared_models() -> None:
    """Drop the process-wide pristine compiled models (envs keep their own sims)."""
    _shared_models.clear()


def _alive(sim) -> bool:
    """Whether ``sim`` was not freed (robosuite's ``MjSim.free`` deletes its model and data)."""
    return "model" in vars(sim) and "data" in vars(sim)


def _free_sim(sim) -> None:
    """Free ``sim`` as robosuite's ``MjSim.free`` does, minus its full ``gc.collect()``.

    Dropping the offscreen render context first breaks the sim <-> context cycle, so the GL
    context is released now (``cameras`` makes it current before it frees); refcounting frees
    the rest.
    """
    for name in ("_render_context_offscreen", "data", "model"):
        vars(sim).pop(name, None)


class RobosuiteEnv:
    """One robosuite task behind the SimEnv protocol.

    Args:
        spec: the task's spec (a task plugin's ``Task.spec``; build by name with
            ``crest_train.tasks.make_env``).
        horizon: episode length in control steps; defaults to the spec's.
        cameras: cameras rendered into every observation as ``observation.images.<camera>``
            (``agentview``, ``wrist`` = ``robot0_eye_in_hand``, or any robosuite camera name);
            empty (the default): state only, no GL needed.
        camera_size: image (height, width) in pixels, or an int for square images.
        render: renderer settings ``{"reflections", "shadows", "skybox"}`` -> bool (any subset;
            None or a missing key: on, robosuite's look); recorded in ``env_args`` only with
            cameras and when not all on.
        fast_step: step with ``envs.fast_step`` (the default): the same substeps without the
            redundant forward passes and per-call lookups, bitwise equal to the stock loop;
            False runs robosuite's substep loop as written (not recorded in ``env_args``).
        fast_osc: with ``fast_step``, run the OSC, torque clip and gripper of every substep
            through ``envs.fast_osc`` (one compiled function: rounding-only, not bitwise; off
            by default; not recorded in ``env_args``).
        **env_kwargs: extra ``robosuite.make`` keyword arguments (override the defaults; the
            renderer flags and ``ignore_done`` are always forced off / on; ``cameras`` are not
            recorded in ``env_args``).

    Raises:
        RuntimeError: cameras were asked for and no offscreen GL context can be made (the
            message names ``MUJOCO_GL``).
        TypeError: ``spec`` is not a ``TaskSpec`` (a task name: use ``tasks.make_env``).
        ValueError: unknown camera, a bad ``camera_size``, or an unknown ``render`` key.
    """

    reset_cache_size = _RESET_CACHE_SIZE
    """Seeded starts kept as snapshots (a repeated ``reset(seed)`` restores instead)."""

    model_cache_size: int | None = None
    """Sims this env keeps per XML, the current one included; None: 4, or 2 with cameras (lift:
    about 70 MiB a sim, 330 MiB with its offscreen GL context on OSMesa). 0: no caches at all,
    recompile on every XML change and free the old sim through robosuite (its
    ``reset_from_xml_string``)."""

    shared_model_cache_size = _SHARED_MODEL_CACHE_SIZE
    """Pristine compiled models the process keeps per XML, for every env (0: none; lift: about
    70 MiB each)."""

    _model_sims: OrderedDict[str, _CompiledModel] | None = None
    """XML -> compiled model, least recently used first; None (subclasses that build their own
    env, e.g. ``LiberoEnv``, whose wrappers hard-reset it directly): no cache."""

    _images_on = True
    """False inside ``without_images()``: observations skip the renders."""

    action_dim = 7

    def __init__(
        self,
        spec: TaskSpec,
        horizon: int | None = None,
        cameras: Sequence[str] = (),
        camera_size: int | tuple[int, int] = (128, 128),
        fast_step: bool = True,
        render: dict | None = None,
        fast_osc: bool = False,
        **env_kwargs,
    ):
        if not isinstance(spec, TaskSpec):
            raise TypeError(
                f"RobosuiteEnv takes a TaskSpec, got {spec!r}; build a task by name with "
                "crest_train.tasks.make_env"
            )
        limit_blas_threads(1)
        self.spec: TaskSpec = spec
        self.task = spec.name
        self.horizon = int(horizon if horizon is not None else self.spec.horizon)
        self.object_joints = self.spec.object_joints
        self.cameras: tuple[str, ...] = self._check_cameras(cameras)
        self.camera_size: tuple[int, int] = _cameras.image_size(camera_size)
        self._render = _cameras.render_settings(render)
        self.renders = 0
        """Camera images rendered so far (one per camera per observation with images)."""
        if self.cameras:
            _cameras.require_offscreen_gl()
        self._kwargs = self._make_kwargs(env_kwargs)
        self._xml: str = ""
        self._xml_source: str | None = None
        self._reset_cache: OrderedDict[int, SimState] = OrderedDict()
        self._model_sims = OrderedDict()
        self.fast_step = bool(fast_step)
        self.fast_osc = bool(fast_osc)
        self._fast_stepper = FastStepper()
        self.env = self._make_robosuite_env()
        self._disable_unused_observables()
        self._check_camera_names()

    # ------------------------------------------------------------------ construction
    def _make_kwargs(self, env_kwargs: dict) -> dict:
        kwargs = {
            "robots": ["Panda"],
            "controller_configs": default_controller_config(),
            "control_freq": 20,
            "reward_shaping": False,
            "use_object_obs": True,
            "hard_reset": True,
            **self.spec.env_kwargs,
            **env_kwargs,
            **_FORCED_KWARGS,
        }
        kwargs["horizon"] = self.horizon
        return kwargs

    def _make_robosuite_env(self):
        import robosuite

        try:
            env = robosuite.make(self.spec.env_name, **copy.deepcopy(self._kwargs))
        except TypeError as err:
            raise TypeError(f"robosuite {self.spec.env_name} rejected env_kwargs: {err}") from err
        # Called by robosuite with the final XML each time a sim is compiled: record it.
        env.set_xml_processor(self._record_xml)
        self._xml = env.model.get_xml()  # what the first compile used (no processor was set)
        return env

    @staticmethod
    def _check_cameras(cameras: Sequence[str]) -> tuple[str, ...]:
        if isinstance(cameras, str):
            cameras = (cameras,)
        cameras = tuple(cameras)
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct, got {cameras}")
        return cameras

    def _check_camera_names(self) -> None:
        known = tuple(self.sim.model.camera_names)
        missing = [c for c in self.cameras if _cameras.robosuite_camera(c) not in known]
        if missing:
            self.close()
            raise ValueError(
                f"unknown camera(s) {missing} for {self.spec.env_name}; known: wrist, "
                + ", ".join(known)
            )

    def _record_xml(self, xml: str) -> str:
        self._xml = xml
        return xml

    def _disable_unused_observables(self) -> None:
        used = (
            set(self.spec.state_keys) | set(self.spec.env_state_keys) | set(self.spec.helper_keys)
        )
        for name in list(self.env._observables):
            if name not in used:
                self.env.modify_observable(name, "enabled", False)

    @classmethod
    def from_env_args(cls, env_args: dict, spec: TaskSpec, **overrides) -> RobosuiteEnv:
        """Rebuild an env from robomimic ``env_args`` (``env_name``, ``type``, ``env_kwargs``).

        Args:
            env_args: robomimic env metadata, e.g. from a dataset's ``data.attrs["env_args"]``.
            spec: the spec of the task ``env_args`` records (``tasks.env_from_env_args`` finds it).
            **overrides: keyword arguments that replace recorded ``env_kwargs`` entries.

        Raises:
            ValueError: not a robosuite env.
        """
        env_type = env_args.get("type", ROBOSUITE_ENV_TYPE)
        if env_type != ROBOSUITE_ENV_TYPE:
            raise ValueError(f"env_args type {env_type!r} is not robosuite ({ROBOSUITE_ENV_TYPE})")
        kwargs = {**dict(env_args.get("env_kwargs", {})), **overrides}
        kwargs.pop("env_name", None)
        return cls(spec, **kwargs)

    # ------------------------------------------------------------------ handles
    @property
    def sim(self):
        """The current robosuite ``MjSim`` (replaced on every hard reset / rebuild)."""
        return self.env.sim

    @property
    def robot(self):
        """The single robosuite robot (replaced on every hard reset)."""
        return self.env.robots[0]

    @property
    def arm_qpos_indices(self) -> np.ndarray:
        """Indices into ``qpos`` of the 7 Panda arm joints, read from the sim model, int (7,)."""
        return np.asarray(self.robot._ref_joint_pos_indexes, dtype=np.int64)

    def _mj(self):
        return self.sim.model._model, self.sim.data._data

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> Observation:
        """Hard-reset from robosuite's initial-state distribution, seeded through numpy.

        The cube size (sampled at model build), the cube pose and the arm's init noise are all
        drawn from numpy's global RNG, which is seeded with ``seed`` and then restored. Repeated
        seeds restore a cached snapshot of the first reset (bitwise identical, no recompile when
        the XML is unchanged).

        Args:
            seed: RNG seed; ``None`` draws from numpy's global RNG as it stands.
        """
        return self._cached_reset(seed, self._fresh_reset)

    def _fresh_reset(self, seed: int | None) -> None:
        self._before_hard_reset()
        with _numpy_seed(seed):
            self.env.reset()
        self._xml_source = None

    def _cached_reset(self, seed: int | None, fresh) -> Observation:
        """A seeded reset from the snapshot cache, else ``fresh(seed)`` (then cached)."""
        if seed is not None and seed in self._reset_cache:
            self._reset_cache.move_to_end(seed)
            return self.restore(self._reset_cache[seed])
        fresh(seed)
        obs = self.observation()
        if seed is not None:
            self._reset_cache[seed] = self.snapshot()
            while len(self._reset_cache) > self.reset_cache_size:
                self._reset_cache.popitem(last=False)
        return obs

    def step(self, action: np.ndarray, images: bool = True) -> Observation:
        """Apply one 20 Hz control step: robosuite's substep loop, then a fresh observation.

        With ``fast_step`` (the default) the substeps run through ``envs.fast_step`` (bitwise
        the same result, about half the time), with ``fast_osc`` their OSC fused
        (``envs.fast_osc``, rounding-only); otherwise robosuite's loop as written.

        Args:
            action: (7,) OSC_POSE delta in [-1, 1] (x, y, z, roll, pitch, yaw) + gripper
                (-1 open, +1 close).
            images: render the cameras into the observation (False: state keys only; the
                physics is the same either way).
        """
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        env, sim = self.env, self.env.sim
        env.timestep += 1
        if not (self.fast_step and self._fast_stepper.substeps(env, action, self.fast_osc)):
            for substep in range(self._n_substeps()):
                sim.forward()
                env._pre_action(action, substep == 0)
                sim.step()
        env.cur_time += env.control_timestep
        env._post_action(action)
        return self.observation(images)

    def _n_substeps(self) -> int:
        return int(self.env.control_timestep / self.env.model_timestep)

    def success(self) -> bool:
        """The task predicate (robosuite ``_check_success``; lift: cube 4 cm above the table)."""
        return bool(self.env._check_success())

    def observation(self, images: bool = True) -> Observation:
        """``mj_forward``, robosuite's observables with ``force_update`` (float32), then images.

        Args:
            images: with ``cameras``, also render ``observation.images.<camera>``: RGB uint8
                (H, W, 3), top row first, from the current state (``render_settings`` applied;
                each adds 1 to ``renders``). False (or inside ``without_images``): the state
                keys only.
        """
        self.sim.forward()
        raw = self.env._get_observations(force_update=True)
        obs = {
            STATE_KEY: _concat(raw, self.spec.state_keys),
            ENV_STATE_KEY: _concat(raw, self.spec.env_state_keys),
        }
        if images and self.cameras and self._images_on:
            height, width = self.camera_size
            model = self.sim.model
            for camera in self.cameras:
                camera_id = model.camera_name2id(_cameras.robosuite_camera(camera))
                obs[_cameras.image_key(camera)] = _cameras.render_rgb(
                    self.sim, camera_id, height, width, self._render
                )
                self.renders += 1
        return obs

    @contextmanager
    def without_images(self) -> Iterator[None]:
        """Skip the renders of every observation made inside (state keys only).

        For observations nobody reads: ``restore``, ``set_qpos``, ``step``, ... of a job's start
        and perturbation, before its first observation. Nests; the physics is the same.
        """
        saved = self._images_on
        self._images_on = False
        try:
            yield
        finally:
            self._images_on = saved

    @property
    def render_settings(self) -> dict[str, bool]:
        """The renderer settings: ``{"reflections", "shadows", "skybox"}`` -> bool (a copy)."""
        return dict(self._render)

    def _render_kwargs(self) -> dict:
        """``{"render": settings}`` for ``env_args`` with cameras and non-default settings."""
        if self.cameras and self._render != _cameras.RENDER_DEFAULTS:
            return {"render": dict(self._render)}
        return {}

    @property
    def image_keys(self) -> tuple[str, ...]:
        """Observation keys of the camera images, in ``cameras`` order (empty: state only)."""
        return tuple(_cameras.image_key(c) for c in self.cameras)

    @property
    def image_shapes(self) -> dict[str, tuple[int, int, int]]:
        """Image key -> (height, width, 3) of the uint8 RGB images."""
        return {key: (*self.camera_size, 3) for key in self.image_keys}

    # ------------------------------------------------------------------ snapshot / restore
    def snapshot(self) -> SimState:
        """Capture MuJoCo's integration state, the model XML and robosuite's internals."""
        import mujoco

        model, data = self._mj()
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
        mujoco.mj_getState(model, data, state, spec)
        return SimState(
            task=self.task,
            mujoco=state,
            flat=self.flat_state(),
            model_xml=self._xml,
            extras=self._get_extras(),
        )

    def restore(self, state: SimState) -> Observation:
        """Restore a snapshot and return the fresh obs.

        A snapshot of another XML switches to its compiled model when cached (see
        ``model_cache_size``), else recompiles; the same XML keeps the current model.

        Args:
            state: a snapshot taken by any ``RobosuiteEnv`` of the same task.
        """
        import mujoco

        if state.task != self.task:
            raise ValueError(f"snapshot is for task {state.task!r}, this env is {self.task!r}")
        if state.model_xml != self._xml:
            self._rebuild(state.model_xml)
        self._xml_source = None
        model, data = self._mj()
        # a read-only array (a Ray result's zero-copy arrays) is refused by mj_setState
        qs = state.mujoco if state.mujoco.flags.writeable else state.mujoco.copy()
        mujoco.mj_setState(model, data, qs, mujoco.mjtState.mjSTATE_INTEGRATION)
        self._set_extras(state.extras)
        return self.observation()

    def _rebuild(self, xml: str) -> None:
        """Compile ``xml`` (``reset_from_xml_string``), through the compiled-model caches.

        This env's sim of ``xml`` is switched to; otherwise one is built on a copy of the
        process's compiled model (compiled and shared on a miss) and kept, evicting this env's
        least recently used sim beyond ``model_cache_size``. The outgoing sim stays kept, or is
        freed without a ``gc.collect()``.

        Args:
            xml: the exact XML to compile (after ``edit_model_xml`` where that applies).

        Raises:
            ValueError: the XML does not compile (the env keeps its current model).
        """
        from robosuite.utils.binding_utils import MjSim

        cache = self._model_sims
        if cache is None or self._model_cache_limit() < 1:
            self._clear_model_cache()
            self.env.reset_from_xml_string(xml)  # frees the old sim (and collects)
            return
        entry = cache.pop(xml, None)
        if entry is not None and not _alive(entry.sim):  # freed behind our back
            entry = None
        if entry is None:
            sim = MjSim(_compiled_copy(xml, self.shared_model_cache_size))
            model = sim.model
            entry = _CompiledModel(sim, model.body_pos.copy(), model.body_quat.copy())
        cache[xml] = entry  # before the detach: a rebuild of the current XML keeps its sim
        self._detach_sim()
        self._switch_sim(entry)
        self._xml = xml
        while len(cache) > self._model_cache_limit():
            _free_sim(cache.popitem(last=False)[1].sim)

    def _model_cache_limit(self) -> int:
        """``model_cache_size``, or its default (fewer with cameras: GL contexts are large)."""
        if self.model_cache_size is not None:
            return int(self.model_cache_size)
        return _MODEL_CACHE_SIZE_CAMERAS if self.cameras else _MODEL_CACHE_SIZE

    def _switch_sim(self, entry: _CompiledModel) -> None:
        """``reset_from_xml_string`` on an already compiled sim (``env.sim`` detached: None).

        ``close()`` (the viewer; the old sim is already detached), ``deterministic_reset``,
        ``_initialize_sim`` minus the compile (``forward``, ``initialize_time``), ``reset()``
        (``mj_resetData``, robots and controllers rebuilt, observables rebound), with the
        sim's compiled body poses written back first (Door / PickPlace place bodies through
        ``model.body_pos``, restores write snapshot poses).
        """
        env, sim = self.env, entry.sim
        env._destroy_viewer()
        sim.model.body_pos[:] = entry.body_pos
        sim.model.body_quat[:] = entry.body_quat
        env.deterministic_reset = True
        try:
            env.sim = sim
            sim.forward()
            env.initialize_time(env.control_freq)
            env.reset()
        finally:
            env.deterministic_reset = False

    def _detach_sim(self) -> None:
        """Take the current sim out of robosuite's hands before it would free it.

        A cached sim stays in the cache; any other (built by ``robosuite.make`` or a hard
        reset: the body poses its compile gave are gone) is freed without a ``gc.collect()``.
        No-op without the cache (robosuite frees it as it always did).
        """
        cache, env = self._model_sims, self.env
        if cache is None or self._model_cache_limit() < 1 or env.sim is None:
            return
        entry = cache.get(self._xml)
        if entry is None or entry.sim is not env.sim:
            _free_sim(env.sim)
        env.sim = None

    def _before_hard_reset(self) -> None:
        """``_detach_sim`` before ``env.reset()`` when that reset compiles a new sim."""
        if self.env.hard_reset and not self.env.deterministic_reset:
            self._detach_sim()

    def _clear_model_cache(self) -> None:
        """Free every cached sim but the current one (robosuite frees that one)."""
        cache = self._model_sims
        if not cache:
            return
        current = getattr(self.env, "sim", None)
        for entry in cache.values():
            if entry.sim is not current:
                _free_sim(entry.sim)
        cache.clear()

    def _get_extras(self) -> dict[str, np.ndarray]:
        env, robot = self.env, self.robot
        controller = robot.controller
        if getattr(controller, "interpolator_pos", None) or getattr(
            controller, "interpolator_ori", None
        ):
            raise NotImplementedError("snapshot of controllers with interpolators")
        extras = {f"env.{k}": _as_f64([getattr(env, k)]) for k in _ENV_COUNTERS}
        extras["controller.new_update"] = _as_f64([controller.new_update])
        extras["model.body_pos"] = _as_f64(self.sim.model.body_pos)
        extras["model.body_quat"] = _as_f64(self.sim.model.body_quat)
        for attr in _CONTROLLER_ATTRS:
            if getattr(controller, attr, None) is not None:
                extras[f"controller.{attr}"] = _as_f64(getattr(controller, attr))
        extras["gripper.current_action"] = _as_f64(robot.gripper.current_action)
        if robot.torques is not None:
            extras["robot.torques"] = _as_f64(robot.torques)
        for name in _BUFFER_NAMES:
            for attr, value in vars(getattr(robot, name)).items():
                if attr in _BUFFER_ATTRS:
                    extras[f"robot.{name}.{attr}"] = _as_f64(value)
        return extras

    def _set_extras(self, extras: dict[str, np.ndarray]) -> None:
        env, robot = self.env, self.robot
        controller = robot.controller
        env.timestep = int(extras["env.timestep"][0])
        env.cur_time = float(extras["env.cur_time"][0])
        env.done = bool(extras["env.done"][0])
        controller.new_update = bool(extras["controller.new_update"][0])
        for attr in ("body_pos", "body_quat"):
            value = extras.get(f"model.{attr}")
            if value is not None:
                getattr(self.sim.model, attr)[:] = value
        for attr in _CONTROLLER_ATTRS:
            value = extras.get(f"controller.{attr}")
            # Memory layout matters bitwise (BLAS picks kernels by it): robosuite builds the
            # Jacobians and mass matrix Fortran-ordered, and HDF5 reads back C order.
            order = "F" if attr in _FORTRAN_ATTRS else "C"
            setattr(controller, attr, None if value is None else np.array(value, order=order))
        robot.gripper.current_action = np.array(extras["gripper.current_action"])
        torques = extras.get("robot.torques")
        robot.torques = None if torques is None else np.array(torques)
        for name in _BUFFER_NAMES:
            buffer = getattr(robot, name)
            for attr in _BUFFER_ATTRS:
                value = extras.get(f"robot.{name}.{attr}")
                if value is not None:
                    setattr(buffer, attr, int(value) if attr in _INT_ATTRS else np.array(value))

    # ------------------------------------------------------------------ direct injection
    def reset_to_flat(
        self,
        flat: np.ndarray,
        model_xml: str | None = None,
        gripper_action: float | None = None,
    ) -> Observation:
        """robomimic-style reset (``EnvRobosuite.reset_to``) to a flattened state row.

        Optionally recompiles ``model_xml`` (after robosuite's ``edit_model_xml`` path fix-up),
        resets robosuite deterministically (fresh controller, nullspace target = the robot's
        ``init_qpos``), sets ``(time, qpos, qvel)`` and runs ``mj_forward``. Unlike robomimic,
        the controller's kinematics are then refreshed and its goal set to the current pose
        (robosuite would otherwise use kinematics cached at ``init_qpos`` for the first step),
        and the gripper's integrated command is set so the fingers hold their current opening.
        Not bitwise equal to prefix replay (warm-start, controller memory are lost).

        Args:
            flat: ``[time, qpos (nq), qvel (nv)]``, float64, radians / metres.
            model_xml: the model XML recorded with the state; ``None`` keeps the current model.
            gripper_action: integrated gripper command in [-1 open, +1 closed]; ``None`` infers
                it from the finger positions.
        """
        if model_xml is not None and model_xml not in (self._xml, self._xml_source):
            self._rebuild(self.env.edit_model_xml(model_xml))
            self._xml_source = model_xml
        else:
            self._deterministic_soft_reset()
        flat = np.asarray(flat, dtype=np.float64)
        model = self.sim.model
        if flat.shape != (1 + model.nq + model.nv,):
            raise ValueError(
                f"flat state must have {1 + model.nq + model.nv} entries, got {flat.shape}"
            )
        self.sim.set_state_from_flattened(flat)
        self.sim.forward()
        controller = self.robot.controller
        controller.update(force=True)
        controller.reset_goal()
        self._set_gripper_action(gripper_action)
        return self.observation()

    def reset_to_demo_start(self, flat: np.ndarray, model_xml: str) -> Observation:
        """A recorded demo's start, exactly as stock robosuite / robomimic play it back.

        robosuite's ``playback_demonstrations_from_hdf5.py`` and robomimic's
        ``EnvRobosuite.reset_to``: ``env.reset()``, ``reset_from_xml_string(edit_model_xml(
        model_xml))`` (always recompiled; robosuite resets deterministically: controller
        rebuilt at the robot's noise-free ``init_qpos``, kinematics cached there), ``sim.reset()``,
        ``set_state_from_flattened(flat)``, ``sim.forward()``. Nothing is refreshed or inferred
        (unlike ``reset_to_flat``). The only departures, neither of which changes the state: the
        first ``reset()`` runs under a fixed numpy seed (the global RNG is left as it was; the
        recompile discards what it drew), and the gripper's integrated command is set to a fresh
        gripper's zeros (what stock gets from a hard reset, with any ``hard_reset``).

        Args:
            flat: ``[time, qpos (nq), qvel (nv)]`` of the demo's first state, float64.
            model_xml: the demo's ``model_file`` (the XML recorded with the episode).

        Raises:
            ValueError: the XML does not compile (robosuite / MuJoCo's message), or ``flat``
                does not fit the compiled model.
        """
        self._before_hard_reset()
        with _numpy_seed(0):
            self.env.reset()
        self._rebuild(self.env.edit_model_xml(model_xml))
        self._xml_source = model_xml
        sim = self.sim
        sim.reset()
        flat = np.asarray(flat, dtype=np.float64)
        if flat.shape != (1 + sim.model.nq + sim.model.nv,):
            raise ValueError(
                f"flat state has {flat.size} entries, the model of model_file "
                f"{1 + sim.model.nq + sim.model.nv} (1 + nq + nv)"
            )
        sim.set_state_from_flattened(flat)
        sim.forward()
        gripper = self.robot.gripper
        gripper.current_action = np.zeros(gripper.dof)
        return self.observation()

    def _deterministic_soft_reset(self) -> None:
        self.env.deterministic_reset = True
        try:
            self.env.reset()
        finally:
            self.env.deterministic_reset = False

    def _set_gripper_action(self, gripper_action: float | None) -> None:
        robot = self.robot
        if gripper_action is None:
            ids = [self.sim.model.actuator_name2id(a) for a in robot.gripper.actuators]
            ctrl_range = self.sim.model.actuator_ctrlrange[ids]
            bias, weight = ctrl_range.mean(axis=1), 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])
            qpos = self.sim.data.qpos[robot._ref_gripper_joint_pos_indexes]
            robot.gripper.current_action = np.clip((qpos - bias) / weight, -1.0, 1.0)
            return
        # Probe the gripper's "close" direction (e.g. Panda: [-1, +1]) from one integration step.
        robot.gripper.current_action = np.zeros(robot.gripper.dof)
        direction = np.sign(robot.gripper.format_action(np.ones(robot.gripper.dof)))
        robot.gripper.current_action = np.clip(direction * float(gripper_action), -1.0, 1.0)

    # ------------------------------------------------------------------ state access
    def qpos(self) -> np.ndarray:
        """Copy of MuJoCo ``qpos``, float64 (nq,), radians / metres."""
        return self.sim.data.qpos.copy()

    def set_qpos(self, qpos: np.ndarray) -> Observation:
        """Overwrite ``qpos`` (qvel, ctrl, controller goals untouched) and refresh the obs.

        The controller is told to re-read its kinematics on the next step (robosuite would
        otherwise use pre-perturbation kinematics if this follows a reset directly).

        Args:
            qpos: (nq,) float64, radians / metres; free joints as (x, y, z, qw, qx, qy, qz).
        """
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.shape != self.sim.data.qpos.shape:
            raise ValueError(f"qpos must have shape {self.sim.data.qpos.shape}, got {qpos.shape}")
        self.sim.data.qpos[:] = qpos
        self.robot.controller.new_update = True
        return self.observation()

    def eef_pos(self) -> np.ndarray:
        """Grip-site position in the world frame, metres (3,)."""
        return self.sim.data.site_xpos[self.robot.eef_site_id].copy()

    def eef_mat(self) -> np.ndarray:
        """Grip-site orientation (rotation matrix, world frame), (3, 3)."""
        return self.sim.data.site_xmat[self.robot.eef_site_id].reshape(3, 3).copy()

    def flat_state(self) -> np.ndarray:
        """The robosuite flattened state (time, qpos, qvel), float64."""
        return np.asarray(self.sim.get_state().flatten(), dtype=np.float64)

    def model_xml(self) -> str:
        """The exact XML string the current model was compiled from."""
        return self._xml

    def env_args(self) -> dict:
        """The robomimic ``env_args``: ``{"env_name", "type": 1, "env_kwargs"}``.

        ``env_kwargs`` also holds ``render`` (the renderer settings) when the env has cameras
        and the settings are not robosuite's look, so state-only and default envs write what
        they always wrote.
        """
        return {
            "env_name": self.spec.env_name,
            "type": ROBOSUITE_ENV_TYPE,
            "env_kwargs": {**copy.deepcopy(self._kwargs), **self._render_kwargs()},
        }

    def close(self) -> None:
        """Release the simulator and every cached compiled model."""
        if getattr(self, "_fast_stepper", None) is not None:
            self._fast_stepper.clear()
        if getattr(self, "env", None) is not None:
            self._clear_model_cache()
            self.env.close()
            self.env = None

    def __repr__(self) -> str:
        extra = f", cameras={self.cameras}, camera_size={self.camera_size}" if self.cameras else ""
        if self._render_kwargs():
            extra += f", render={self._render}"
        return f"RobosuiteEnv(task={self.task!r}, horizon={self.horizon}{extra})"
