"""Demo files recorded the way other tools record them, and stock robosuite playback of them.

- ``record_robosuite_file``: robosuite's own collection format, recorded through robosuite's
  real ``DataCollectionWrapper`` and gathered with the logic of robosuite's
  ``scripts/collect_human_demonstrations.py::gather_demonstrations_as_hdf5`` (re-implemented:
  importing the script pulls in the keyboard device and ``pynput``).
- ``record_robomimic_file``: robomimic's format (``env_args`` JSON, type 1), recorded from a
  raw robosuite env the way robomimic's rollout scripts record (state and model XML right after
  ``reset()``, ``states[t]`` before ``actions[t]``).

Both record Lift with a non-default OSC_POSE config, table friction and cube placement, the
actions from our scripted lift expert acting on a mirror of the raw env's state (plus noise).
``stock_playback`` is robosuite's ``playback_demonstrations_from_hdf5.py`` on a raw env built
from the file's env info.
"""

from __future__ import annotations

import glob
import json
import os
from pathlib import Path

import h5py
import numpy as np

CONTROLLER = {
    "type": "OSC_POSE",
    "input_max": 1,
    "input_min": -1,
    "output_max": [0.08, 0.08, 0.08, 0.6, 0.6, 0.6],
    "output_min": [-0.08, -0.08, -0.08, -0.6, -0.6, -0.6],
    "kp": 120,
    "damping_ratio": 1,
    "impedance_mode": "fixed",
    "kp_limits": [0, 300],
    "damping_ratio_limits": [0, 10],
    "position_limits": None,
    "orientation_limits": None,
    "uncouple_pos_ori": True,
    "control_delta": True,
    "interpolation": None,
    "ramp_ratio": 0.2,
}
"""A non-default OSC_POSE config (robosuite's default: kp 150, output_max 0.05 / 0.5)."""

CONFIG = {
    "env_name": "Lift",
    "robots": "Panda",
    "controller_configs": CONTROLLER,
    "table_friction": [0.7, 5e-3, 1e-4],
}
"""What the collection script's ``config`` (its ``env_info``) records (a less grippy table)."""

RAW_FLAGS = {
    "has_renderer": False,
    "has_offscreen_renderer": False,
    "use_camera_obs": False,
    "ignore_done": True,
}


def raw_env(config: dict, placed: bool = False):
    """A raw robosuite env of ``config`` (``env_name`` + ``robosuite.make`` kwargs).

    Args:
        placed: place the cube with ``placement()`` (recording only: it is in no env info,
            only in each demo's ``states[0]``).
    """
    import robosuite

    kwargs = {"reward_shaping": True, "control_freq": 20, **config, **RAW_FLAGS}
    if placed:
        kwargs["placement_initializer"] = placement()
    return robosuite.make(**kwargs)


def placement():
    """A non-default cube placement: 6-10 cm forward, 4-8 cm right (default +-3 cm), any yaw."""
    from robosuite.utils.placement_samplers import UniformRandomSampler

    return UniformRandomSampler(
        name="ObjectSampler",
        x_range=[0.06, 0.10],
        y_range=[-0.08, -0.04],
        rotation=None,
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=np.array((0, 0, 0.8)),
        z_offset=0.01,
    )


class _Mirror:
    """Our lift expert acting on a raw env: a RobosuiteEnv of the same model, synced per step."""

    def __init__(self, config: dict, seed: int):
        from crest_train.tasks import env_from_env_args, make_expert

        self.env = env_from_env_args({"env_name": "Lift", "env_kwargs": config})
        self.expert = make_expert("lift")
        self.rng = np.random.default_rng(seed)

    def start(self, raw) -> None:
        self.env.reset_to_demo_start(raw.sim.get_state().flatten(), raw.sim.model.get_xml())
        self.expert.reset()

    def action(self, raw, noise: float) -> np.ndarray:
        self.env.sim.set_state_from_flattened(raw.sim.get_state().flatten())
        self.env.sim.forward()
        self.env.robot.gripper.current_action = np.array(raw.robots[0].gripper.current_action)
        a = np.asarray(self.expert.action(self.env), dtype=np.float64)
        a[:6] += noise * self.rng.standard_normal(6)
        return np.clip(a, -1.0, 1.0)

    def close(self) -> None:
        self.env.close()


def _episode(raw, mirror: _Mirror, steps: int, noise: float, record=None) -> None:
    mirror.start(raw)
    for _ in range(steps):
        if record is not None:
            record(raw)
        raw.step(mirror.action(raw, noise))


def record_robosuite_file(out_dir: Path, n: int, seed: int = 0, steps: int = 50) -> Path:
    """``n`` Lift demos in robosuite's collection format: ``out_dir/demo.hdf5``."""
    from robosuite.wrappers import DataCollectionWrapper

    np.random.seed(seed)
    tmp = out_dir / "raw"
    env = DataCollectionWrapper(raw_env(CONFIG, placed=True), str(tmp))
    mirror = _Mirror(CONFIG, seed)
    for _ in range(n):
        env.reset()
        _episode(env, mirror, steps, noise=0.05)
    env.close()
    mirror.close()
    return _gather(tmp, out_dir, json.dumps(CONFIG))


def _gather(directory: Path, out_dir: Path, env_info: str) -> Path:
    """robosuite's ``gather_demonstrations_as_hdf5`` (episodes in sorted order here)."""
    import robosuite

    path = out_dir / "demo.hdf5"
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        num_eps, env_name = 0, None
        for ep_directory in sorted(os.listdir(directory)):
            states, actions, success = [], [], False
            for state_file in sorted(glob.glob(str(directory / ep_directory / "state_*.npz"))):
                dic = np.load(state_file, allow_pickle=True)
                env_name = str(dic["env"])
                states.extend(dic["states"])
                actions.extend(ai["actions"] for ai in dic["action_infos"])
                success = success or dic["successful"]
            if not states or not success:
                continue
            del states[-1]
            num_eps += 1
            ep = grp.create_group(f"demo_{num_eps}")
            ep.attrs["model_file"] = (directory / ep_directory / "model.xml").read_text()
            ep.create_dataset("states", data=np.array(states))
            ep.create_dataset("actions", data=np.array(actions))
        grp.attrs["date"] = "1-1-2025"
        grp.attrs["time"] = "0:0:0"
        grp.attrs["repository_version"] = robosuite.__version__
        grp.attrs["env"] = env_name
        grp.attrs["env_info"] = env_info
    return path


def record_robomimic_file(path: Path, n: int, seed: int = 0, steps: int = 50) -> Path:
    """``n`` Lift demos in robomimic's format (``env_args`` type 1), recorded robomimic-style."""
    np.random.seed(seed)
    kwargs = {k: v for k, v in CONFIG.items() if k != "env_name"}
    env_kwargs = {**kwargs, **RAW_FLAGS, "reward_shaping": True, "control_freq": 20}
    env = raw_env(CONFIG, placed=True)
    mirror = _Mirror(CONFIG, seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_args = {"env_name": "Lift", "type": 1, "env_kwargs": env_kwargs}
        data.attrs["env_args"] = json.dumps(env_args, indent=4)
        total = 0
        for i in range(n):
            env.reset()
            xml = env.sim.model.get_xml()
            states, actions, eef = [], [], []
            mirror.start(env)
            for _ in range(steps):
                states.append(env.sim.get_state().flatten())
                eef.append(np.array(env.sim.data.site_xpos[env.robots[0].eef_site_id]))
                a = mirror.action(env, noise=0.05)
                actions.append(a)
                env.step(a)
            g = data.create_group(f"demo_{i}")
            g.attrs["model_file"] = xml
            g.attrs["num_samples"] = len(actions)
            g.create_dataset("states", data=np.array(states))
            g.create_dataset("actions", data=np.array(actions))
            g.create_dataset("rewards", data=np.zeros(len(actions)))
            g.create_dataset("dones", data=np.zeros(len(actions), dtype=np.int64))
            g.create_dataset("obs/robot0_eef_pos", data=np.array(eef))
            total += len(actions)
        data.attrs["total"] = total
    env.close()
    mirror.close()
    return path


def file_config(path: Path) -> dict:
    """The ``robosuite.make`` config a file records (``env_info``, or ``env_args``)."""
    with h5py.File(path, "r") as f:
        attrs = f["data"].attrs
        if "env_info" in attrs:
            return json.loads(attrs["env_info"])
        env_args = json.loads(attrs["env_args"])
    return {"env_name": env_args["env_name"], **env_args["env_kwargs"]}


def stock_playback(path: Path, name: str, env=None) -> tuple[float, bool, np.ndarray]:
    """robosuite's playback script on ``data/<name>``: (max deviation, success, states).

    The deviation compares the state before each action with ``states[t]`` (max-abs over the
    flattened state, as our replay reports); success is ``_check_success`` after any action.
    """
    with h5py.File(path, "r") as f:
        g = f[f"data/{name}"]
        model_xml, states, actions = g.attrs["model_file"], g["states"][()], g["actions"][()]
    env = env if env is not None else raw_env(file_config(path))
    env.reset()
    env.reset_from_xml_string(env.edit_model_xml(model_xml))
    env.sim.reset()
    env.sim.set_state_from_flattened(states[0])
    env.sim.forward()
    played, success = [], False
    for action in actions:
        played.append(env.sim.get_state().flatten())
        env.step(action)
        success = success or bool(env._check_success())
    played = np.array(played)
    return float(np.max(np.abs(played - states))), success, played


LIBERO_TASK = "libero_object/0"
"""The LIBERO task ``record_libero_layout_file`` names (through its BDDL file name)."""


def record_libero_layout_file(path: Path, n: int = 2, steps: int = 20, seed: int = 0) -> Path:
    """``n`` demos laid out as LIBERO's own datasets are (``libero_object/0``), values made up.

    LIBERO's ``scripts/create_dataset.py`` layout: ``data`` attrs ``problem_info`` (JSON with
    ``language_instruction``), ``bddl_file_name`` (a path of the machine that wrote it),
    ``env_args`` (JSON: ``env_name``, ``type``, ``env_kwargs`` with the BDDL file),
    ``macros_applied``; per demo ``actions`` (T, 7), ``states`` (T, S), ``robot_states``,
    ``rewards``, ``dones``, ``obs/{ee_pos, ee_ori, ee_states, gripper_states, joint_states}``
    float64 and ``obs/{agentview_rgb, eye_in_hand_rgb}`` uint8 (T, 8, 8, 3); attrs
    ``num_samples``, ``init_state``, ``model_file``. The numbers are random (finite): enough
    for the checks made before any replay, not for a replay.
    """
    from crest_train.envs.libero_env import load_suite

    task = load_suite("libero_object").get_task(0)
    bddl = f"/home/someone/LIBERO/libero/libero/bddl_files/libero_object/{task.bddl_file}"
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_tabletop_manipulation", "language_instruction": task.language}
        )
        data.attrs["bddl_file_name"] = bddl
        env_kwargs = {"bddl_file_name": bddl, "robots": ["Panda"], "control_freq": 20}
        data.attrs["env_args"] = json.dumps(
            {"env_name": "OffScreenRenderEnv", "type": 1, "env_kwargs": env_kwargs}
        )
        data.attrs["macros_applied"] = "{}"
        for i in range(n):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=rng.uniform(-1, 1, (steps, 7)))
            states = rng.normal(size=(steps, 79))
            g.create_dataset("states", data=states)
            g.create_dataset("robot_states", data=rng.normal(size=(steps, 9)))
            g.create_dataset("rewards", data=np.zeros(steps, np.uint8))
            g.create_dataset("dones", data=np.zeros(steps, np.uint8))
            for key, dim in (("ee_pos", 3), ("ee_ori", 3), ("ee_states", 6)):
                g.create_dataset(f"obs/{key}", data=rng.normal(size=(steps, dim)))
            g.create_dataset("obs/gripper_states", data=rng.normal(size=(steps, 2)))
            g.create_dataset("obs/joint_states", data=rng.normal(size=(steps, 7)))
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                image = rng.integers(0, 255, (steps, 8, 8, 3), np.uint8)
                g.create_dataset(f"obs/{key}", data=image)
            g.attrs["num_samples"] = steps
            g.attrs["init_state"] = states[0]
            g.attrs["model_file"] = "<mujoco/>"
    return path
