"""robomimic-format demo files: write, read, and open-loop replay.

Layout (robomimic's): ``data`` with attrs ``env_args`` (JSON) and ``total``; one group
``data/demo_<i>`` per demo with datasets ``states`` (T, S) flattened MuJoCo state (time, qpos,
qvel), ``actions`` (T, 7), ``rewards`` (T,), ``dones`` (T,), ``obs/<key>`` (T, D) and attrs
``model_file`` (the pre-compile XML) and ``num_samples`` (T). Files we write also carry the exact
initial snapshot (``init_snapshot/*``, our extension, ignored by robomimic) so that prefix
replay from our own demos is bitwise; foreign files replay from ``states[0]`` instead.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from crest_train.envs.base import SimState
from crest_train.states.demo import Demo


def write_demos(path: str | Path, env_args: dict, demos: list[Demo]) -> Path:
    """Write demos to a new robomimic-format file (atomically: temp file, then rename).

    Raises:
        FileExistsError: if ``path`` exists (results are never overwritten).
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: demo file exists; refusing to overwrite it")
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["env_args"] = json.dumps(env_args)
            data.attrs["total"] = int(sum(d.length for d in demos))
            for d in demos:
                _write_demo(data.create_group(d.name), d)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())  # on disk before the rename makes it the file
        tmp.rename(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _write_demo(g: h5py.Group, d: Demo) -> None:
    g.create_dataset("states", data=d.states)
    g.create_dataset("actions", data=d.actions)
    g.create_dataset("rewards", data=d.rewards)
    g.create_dataset("dones", data=d.dones)
    for key, val in d.obs.items():
        g.create_dataset(f"obs/{key}", data=val)
    g.attrs["model_file"] = d.model_file
    g.attrs["num_samples"] = d.length
    for key, val in d.attrs.items():
        g.attrs[key] = val
    if d.init_snapshot is not None:
        write_snapshot(g, d.init_snapshot)


def write_snapshot(g: h5py.Group, s: SimState) -> None:
    """Write ``s`` as the demo group's ``init_snapshot`` (read back by ``read_demo``)."""
    snap = g.create_group("init_snapshot")
    snap.attrs["task"] = s.task
    snap.create_dataset("mujoco", data=s.mujoco)
    snap.create_dataset("flat", data=s.flat)
    for key, val in s.extras.items():
        snap.create_dataset(f"extras/{key}", data=np.asarray(val))


def read_env_args(path: str | Path) -> dict:
    """The ``env_args`` of a robomimic file (or, in older files, built from ``env_info``)."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: not a robomimic demo file (no 'data' group)")
        attrs = f["data"].attrs
        if "env_args" in attrs:
            return json.loads(attrs["env_args"])
        if "env_info" in attrs:  # robosuite's own collection script
            env_info = json.loads(attrs["env_info"])
            return {"env_name": attrs.get("env", env_info.get("env_name")), "env_kwargs": env_info}
    raise ValueError(f"{path}: data attrs have neither 'env_args' nor 'env_info'")


def demo_names(path: str | Path) -> list[str]:
    """Demo group names in numeric order (``demo_2`` before ``demo_10``)."""
    with h5py.File(path, "r") as f:
        names = list(f["data"].keys())
    return sorted(names, key=lambda n: (len(n), n))


def read_demo(path: str | Path, name: str) -> Demo:
    """Read one demo group."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        if f"data/{name}" not in f:
            raise KeyError(f"{path}: no demo '{name}'; has {demo_names(path)[:5]}...")
        g = f[f"data/{name}"]
        for key in ("states", "actions"):
            if key not in g:
                raise ValueError(f"{path}: data/{name} has no '{key}' dataset")
        obs = {k: g[f"obs/{k}"][()] for k in g["obs"]} if "obs" in g else {}
        t = g["actions"].shape[0]
        model_file = g.attrs.get("model_file", "")
        return Demo(
            name=name,
            states=g["states"][()],
            actions=g["actions"][()],
            obs=obs,
            model_file=model_file.decode() if isinstance(model_file, bytes) else str(model_file),
            rewards=g["rewards"][()] if "rewards" in g else np.zeros(t),
            dones=g["dones"][()] if "dones" in g else np.zeros(t, dtype=np.int64),
            init_snapshot=_read_snapshot(g["init_snapshot"]) if "init_snapshot" in g else None,
            attrs={k: v for k, v in g.attrs.items() if k not in ("model_file", "num_samples")},
        )


def _read_snapshot(g: h5py.Group) -> SimState:
    extras = {k: g[f"extras/{k}"][()] for k in g["extras"]} if "extras" in g else {}
    model_xml = g.parent.attrs["model_file"]
    return SimState(
        task=str(g.attrs["task"]),
        mujoco=g["mujoco"][()],
        flat=g["flat"][()],
        model_xml=model_xml.decode() if isinstance(model_xml, bytes) else str(model_xml),
        extras=extras,
    )


def read_demos(path: str | Path, names: list[str] | None = None) -> list[Demo]:
    """Read several demos (all, in numeric order, by default)."""
    return [read_demo(path, n) for n in (names if names is not None else demo_names(path))]
