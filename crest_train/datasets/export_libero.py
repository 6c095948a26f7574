"""Export demos to LIBERO's HDF5 layout (what LIBERO's loaders and OpenVLA-OFT's pipeline read).

Layout (LIBERO ``scripts/create_dataset.py`` / OpenVLA-OFT ``regenerate_libero_dataset.py``):
``data`` attrs ``env_name``, ``env_args`` (JSON), ``problem_info`` (JSON: ``problem_name``,
``domain_name``, ``language_instruction``), ``bddl_file_name`` (only when known: our robosuite
tasks have no BDDL file), ``macros_image_convention``, ``num_demos``, ``total``; one group
``data/demo_<i>`` per demo with

* ``actions`` (T, 7) OSC_POSE delta + gripper (-1 open, +1 close), as recorded;
* ``states`` (T, S) flattened MuJoCo states [time, qpos, qvel], ``states[t]`` before
  ``actions[t]``;
* ``robot_states`` (T, 9): gripper qpos (2), eef pos (3), eef quat xyzw (4)
  (LIBERO's ``get_robot_state_vector``);
* ``rewards`` (T,) float64 as recorded (ours: 1 from the first success on; LIBERO writes a
  single 1 at the end) and ``dones`` (T,) uint8 (1 at the last step);
* ``obs/ee_states`` (T, 6) eef pos + axis-angle (robosuite ``quat2axisangle``), ``obs/ee_pos``
  (3), ``obs/ee_ori`` (3), ``obs/gripper_states`` (T, 2), ``obs/joint_states`` (T, 7) arm qpos;
* ``obs/agentview_rgb`` / ``obs/eye_in_hand_rgb`` (T, H, W, 3) uint8, only when the demos'
  obs hold ``observation.images.agentview`` / ``observation.images.wrist`` (rendered with
  ``cameras=("agentview", "wrist")``: RGB, top row first). By default they are flipped back to
  robosuite's raw OpenGL readout (bottom row first, ``macros_image_convention = "opengl"``),
  which is how LIBERO's datasets store them and what OpenVLA-OFT's RLDS conversion (a 180 degree
  rotation) expects; ``image_convention="opencv"`` stores them as given. Demos recorded without
  cameras give state-only files: LIBERO's state-based loaders read them, OpenVLA-OFT's RLDS
  builder (which reads the two image datasets) cannot;
* attrs ``num_samples``, ``model_file`` (pre-compile XML), ``init_state`` (``states[0]``), and
  our exact ``init_snapshot/*`` group (extension, ignored by LIBERO) so ``read_demos`` on the
  file replays bitwise.

Observations are paired with the action taken after them (OpenVLA-OFT's alignment; LIBERO's
original ``create_dataset.py`` records the observation after each action instead). Values of
``ee_states``, ``gripper_states`` and ``robot_states`` come from the demos' float32
``observation.state``; ``joint_states`` come from ``states`` (float64).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from crest_train.datasets.export_lerobot import as_image
from crest_train.datasets.robomimic_hdf5 import write_snapshot
from crest_train.policies.remote import quat2axisangle
from crest_train.states.demo import Demo

STATE_KEY = "observation.state"
IMAGE_KEYS = {
    "agentview_rgb": "observation.images.agentview",
    "eye_in_hand_rgb": "observation.images.wrist",
}
"""LIBERO obs dataset -> our observation key."""
IMAGE_CONVENTIONS = ("opengl", "opencv")
"""robosuite's ``macros.IMAGE_CONVENTION`` values: ``opengl`` (its default, LIBERO's: bottom row
first, i.e. upside down) and ``opencv`` (top row first, as our env renders)."""


def libero_file_name(instruction: str) -> str:
    """``<instruction with underscores>_demo.hdf5``, LIBERO's file naming.

    OpenVLA-OFT's RLDS builder and many LIBERO loaders read the instruction off the file name.
    """
    words = "".join(c if c.isalnum() else " " for c in instruction.lower()).split()
    return "_".join(words) + "_demo.hdf5"


def default_problem_info(env_args: dict, language_instruction: str | None = None) -> dict:
    """LIBERO ``problem_info`` of the demos' env (domain ``robosuite``).

    A LIBERO task's own problem name and language (``env_args["libero"]``); for a robosuite
    env the problem name is the env name.
    """
    from crest_train.datasets.export_lerobot import default_instruction

    libero = env_args.get("libero") or {}
    name = str(libero.get("problem_name") or env_args.get("env_name", ""))
    language = language_instruction or libero.get("language") or default_instruction(name)
    return {"problem_name": name, "domain_name": "robosuite", "language_instruction": language}


def arm_qpos_indices_for(env_args: dict) -> np.ndarray:
    """Indices into ``qpos`` of the 7 arm joints, read from an env built from ``env_args``."""
    from crest_train.tasks import env_from_env_args

    env = env_from_env_args(env_args)
    try:
        return np.asarray(env.arm_qpos_indices, dtype=np.int64)
    finally:
        env.close()


def libero_demo_arrays(
    demo: Demo, arm_qpos_indices: np.ndarray, image_convention: str = "opengl"
) -> dict[str, np.ndarray]:
    """The LIBERO datasets of one demo: path (``obs/ee_states``, ``robot_states``, ...) -> array.

    ``image_convention`` ``opengl`` flips our top-row-first images to bottom row first (each
    frame upside down: ``frames[:, ::-1]``; the time axis is kept).

    Raises:
        ValueError: the demo has no 9-D ``observation.state``, or images of the wrong shape.
    """
    state = demo.obs.get(STATE_KEY)
    if state is None or state.ndim != 2 or state.shape[1] != 9:
        shape = None if state is None else state.shape
        raise ValueError(f"{demo.name}: needs '{STATE_KEY}' (T, 9), has {shape}")
    state = np.asarray(state, dtype=np.float64)
    pos, quat, grip = state[:, :3], state[:, 3:7], state[:, 7:9]
    ori = quat2axisangle(quat)
    joints = np.asarray(demo.states, dtype=np.float64)[:, 1 + np.asarray(arm_qpos_indices)]
    out = {
        "actions": np.asarray(demo.actions, dtype=np.float64),
        "states": np.asarray(demo.states, dtype=np.float64),
        "robot_states": np.concatenate([grip, pos, quat], axis=1),
        "rewards": np.asarray(demo.rewards, dtype=np.float64),
        "dones": np.asarray(demo.dones).astype(np.uint8),
        "obs/ee_states": np.concatenate([pos, ori], axis=1),
        "obs/ee_pos": pos,
        "obs/ee_ori": ori,
        "obs/gripper_states": grip,
        "obs/joint_states": joints,
    }
    for libero_key, our_key in IMAGE_KEYS.items():
        if our_key in demo.obs:
            try:
                img = as_image(our_key, demo.obs[our_key])
            except ValueError as exc:
                raise ValueError(f"{demo.name}: {exc}") from None
            out[f"obs/{libero_key}"] = img[:, ::-1] if image_convention == "opengl" else img
    n = demo.length
    bad = {k: len(v) for k, v in out.items() if len(v) != n}
    if bad:
        raise ValueError(f"{demo.name}: arrays of unequal length ({n} actions): {bad}")
    return out


def export_libero(
    demos: Sequence[Demo],
    path: str | Path,
    env_args: dict,
    problem_info: dict | None = None,
    bddl_file_name: str | None = None,
    *,
    language_instruction: str | None = None,
    arm_qpos_indices: Sequence[int] | None = None,
    image_convention: str = "opengl",
    with_snapshots: bool = True,
) -> Path:
    """Write ``demos`` to a new LIBERO-format HDF5 file (atomically: temp file, then rename).

    Args:
        demos: demos with ``observation.state`` (9) in their obs (our demo files have it).
        path: file to create; must not exist.
        env_args: robomimic ``env_args`` of the demos' env (``read_env_args``).
        problem_info: LIBERO ``problem_info``; default ``default_problem_info``.
        bddl_file_name: the task's BDDL file, written when given or recorded in
            ``env_args["env_kwargs"]`` (LIBERO tasks).
        language_instruction: instruction for the default ``problem_info``.
        arm_qpos_indices: qpos indices of the 7 arm joints; default read from an env built
            from ``env_args``.
        image_convention: ``opengl`` (LIBERO's: images flipped to bottom row first) or
            ``opencv`` (images stored top row first, as the env renders them).
        with_snapshots: also write each demo's exact ``init_snapshot`` (our extension).

    Returns:
        ``path``.

    Raises:
        FileExistsError: ``path`` exists.
        ValueError: no demos, or a demo lacking what the layout needs.
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: exists; refusing to overwrite it")
    if not demos:
        raise ValueError(f"{path}: no demos to export")
    if image_convention not in IMAGE_CONVENTIONS:
        raise ValueError(f"image_convention must be one of {IMAGE_CONVENTIONS}")
    if problem_info is None:
        problem_info = default_problem_info(env_args, language_instruction)
    if bddl_file_name is None:  # our LIBERO demos record it; robosuite tasks have none
        bddl_file_name = (env_args.get("env_kwargs") or {}).get("bddl_file_name")
    if arm_qpos_indices is None:
        arm_qpos_indices = arm_qpos_indices_for(env_args)
    idx = np.asarray(arm_qpos_indices)
    arrays = [libero_demo_arrays(d, idx, image_convention) for d in demos]

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["env_name"] = str(env_args.get("env_name", ""))
            data.attrs["env_args"] = json.dumps(env_args)
            data.attrs["problem_info"] = json.dumps(problem_info)
            if bddl_file_name is not None:
                data.attrs["bddl_file_name"] = str(bddl_file_name)
            data.attrs["macros_image_convention"] = image_convention
            data.attrs["num_demos"] = len(demos)
            data.attrs["total"] = int(sum(d.length for d in demos))
            for i, (d, arr) in enumerate(zip(demos, arrays, strict=True)):
                _write_libero_demo(data.create_group(f"demo_{i}"), d, arr, with_snapshots)
        tmp.rename(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _write_libero_demo(g: h5py.Group, demo: Demo, arrays: dict, with_snapshot: bool) -> None:
    for key, value in arrays.items():
        g.create_dataset(key, data=value)
    g.attrs["num_samples"] = demo.length
    g.attrs["model_file"] = demo.model_file
    g.attrs["init_state"] = arrays["states"][0]
    g.attrs["source_demo"] = demo.name
    if with_snapshot and demo.init_snapshot is not None:
        write_snapshot(g, demo.init_snapshot)


def with_camera_images(demos: Sequence[Demo], env, image_keys: Sequence[str]) -> list[Demo]:
    """``demos`` with the camera images ``env`` renders, replayed in ``env`` where missing.

    A demo whose obs hold every key of ``image_keys`` is kept as it is; another is replayed
    open loop in ``env`` (an env of the demos' task rendering those cameras): from its exact
    ``init_snapshot`` when it has one (bitwise the recording for our own demos), else
    ``reset_to_flat(states[0], model_file)``, stepping its actions and taking each image
    before each action. Its other obs, states and actions are kept.

    Raises:
        ValueError: ``env`` does not render one of ``image_keys``.
    """
    out = []
    for demo in demos:
        if all(k in demo.obs for k in image_keys):
            out.append(demo)
            continue
        if demo.init_snapshot is not None:
            obs = env.restore(demo.init_snapshot)
        else:
            obs = env.reset_to_flat(np.asarray(demo.states[0]), demo.model_file)
        if not all(k in obs for k in image_keys):
            obs = env.observation()
        missing = [k for k in image_keys if k not in obs]
        if missing:
            raise ValueError(f"{demo.name}: the env renders no {', '.join(missing)}")
        frames: dict[str, list[np.ndarray]] = {k: [obs[k]] for k in image_keys}
        for action in demo.actions[:-1]:
            obs = env.step(np.asarray(action))
            for k in image_keys:
                frames[k].append(obs[k])
        images = {k: np.stack(v).astype(np.uint8) for k, v in frames.items()}
        out.append(
            Demo(
                name=demo.name,
                states=demo.states,
                actions=demo.actions,
                obs={**demo.obs, **images},
                model_file=demo.model_file,
                rewards=demo.rewards,
                dones=demo.dones,
                init_snapshot=demo.init_snapshot,
                attrs=dict(demo.attrs),
            )
        )
    return out
