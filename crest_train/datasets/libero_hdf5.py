"""Read LIBERO-format demo files (LIBERO's datasets, ``export_libero``'s) as demos to audit.

The layout (``export_libero``): ``data`` attrs ``problem_info``, ``bddl_file_name``,
``env_args``; per demo ``actions`` (T, 7), ``states`` (T, S), ``obs/...`` (LIBERO's keys) and
attrs ``init_state``, ``model_file``. The file names its task by ``env_args["libero"]["task"]``
(files we write), else by its BDDL file (``data.attrs["bddl_file_name"]`` or
``env_args["env_kwargs"]["bddl_file_name"]``, matched by file name: ``libero_env.task_for_bddl``).

Our observations (``observation.state``, ``observation.environment_state``) are not in these
files, so each demo is replayed open loop in a ``LiberoEnv`` of the task, recording the flat
state and the observation before every action. It starts from our exact ``init_snapshot``
when the file carries one (the replay is then bitwise the recording), else from LIBERO's start:
``reset()`` then ``set_init_state(init_state)`` (``LiberoEnv.start_from_state``, as LIBERO's and
OpenVLA-OFT's dataset scripts replay), which is not bitwise (the controller's and the settled
objects' state are not in ``init_state``). The returned demos carry the recorded actions
unchanged, the replayed states, our observations, the replay start as ``init_snapshot`` (so the
audit's prefix replay reproduces the replay exactly) and attrs ``replay_success`` (LIBERO's
predicate held after some action), ``replay_success_step`` (1-based, -1 if never) and, when
the file's ``states`` fit the model, ``replay_max_deviation`` (max-abs, replayed vs recorded).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from crest_train.datasets.generate import _obs_array
from crest_train.datasets.robomimic_hdf5 import _read_snapshot, demo_names
from crest_train.states.demo import Demo

OUR_STATE_OBS = "observation.state"


def is_libero_file(path: str | Path) -> bool:
    """Whether ``path`` is in LIBERO's layout (``problem_info``, no ``observation.*`` obs)."""
    with h5py.File(path, "r") as f:
        if "data" not in f or "problem_info" not in f["data"].attrs:
            return False
        groups = [f["data"][k] for k in f["data"] if k.startswith("demo_")]
        return not any(f"obs/{OUR_STATE_OBS}" in g for g in groups)


def libero_file_task(path: str | Path) -> str:
    """The LIBERO task (``libero_<suite>/<i>``) a LIBERO-format file records.

    By ``env_args["libero"]["task"]`` (files we write), else its BDDL file
    (``data.attrs['bddl_file_name']`` or ``env_args.env_kwargs.bddl_file_name``), else the
    ``language_instruction`` of ``data.attrs['problem_info']`` (first standard suite's task).

    Raises:
        ValueError: the file names no task this install knows (one line naming the field).
    """
    with h5py.File(path, "r") as f:
        attrs = dict(f["data"].attrs)
    env_args = json.loads(attrs["env_args"]) if "env_args" in attrs else {}
    task = (env_args.get("libero") or {}).get("task")
    if task:
        return str(task)
    field, bddl = "data.attrs['bddl_file_name']", attrs.get("bddl_file_name")
    if not bddl:
        field = "data.attrs['env_args'].env_kwargs.bddl_file_name"
        bddl = (env_args.get("env_kwargs") or {}).get("bddl_file_name")
    if bddl:
        from crest_train.envs.libero_env import task_for_bddl

        bddl = bddl.decode() if isinstance(bddl, bytes) else str(bddl)
        try:
            return task_for_bddl(bddl)
        except ValueError as exc:
            raise ValueError(f"{path}: {field} {bddl!r}: {exc}") from None
    language = _language(attrs.get("problem_info"))
    task = _task_for_language(language) if language else None
    if task:
        return task
    raise ValueError(
        f"{path}: LIBERO file names no task this install knows: no env_args.libero.task, no "
        f"data.attrs['bddl_file_name'], data.attrs['problem_info'].language_instruction "
        f"{language!r} matches no task"
    )


def _language(problem_info) -> str:
    """``problem_info``'s instruction (LIBERO stores it as a string or a list of strings)."""
    if problem_info is None:
        return ""
    try:
        info = json.loads(
            problem_info.decode() if isinstance(problem_info, bytes) else problem_info
        )
    except (TypeError, ValueError):
        return ""
    text = info.get("language_instruction", "") if isinstance(info, dict) else ""
    return ("".join(text) if isinstance(text, list) else str(text)).strip().strip('"')


def _task_for_language(language: str) -> str | None:
    """The first task of the standard suites whose language is ``language``, else None."""
    from crest_train.envs.libero_env import STANDARD_SUITES, load_suite

    for suite in STANDARD_SUITES:
        suite_obj = load_suite(suite)
        for i in range(suite_obj.n_tasks):
            if suite_obj.get_task(i).language.strip() == language:
                return f"{suite}/{i}"
    return None


def libero_file_env_args(path: str | Path) -> dict:
    """The env a LIBERO-format file records, for ``tasks.env_from_env_args``.

    Its ``env_args`` when they name a LIBERO task (files we export); else
    ``{"libero": {"task": libero_file_task(path)}, "problem_info", "bddl_file_name"}``.
    """
    with h5py.File(path, "r") as f:
        attrs = dict(f["data"].attrs)
    env_args = json.loads(attrs["env_args"]) if "env_args" in attrs else {}
    if (env_args.get("libero") or {}).get("task"):
        return env_args
    text = {k: v.decode() if isinstance(v, bytes) else v for k, v in attrs.items()}
    return {
        "libero": {"task": libero_file_task(path)},
        "problem_info": {"language_instruction": _language(text.get("problem_info"))},
        "bddl_file_name": str(text.get("bddl_file_name", "")),
    }


def _start(env, g: h5py.Group, seed: int) -> None:
    """Put ``env`` at the demo's start: its exact snapshot, else LIBERO's init_state start."""
    if "init_snapshot" in g:
        env.restore(_read_snapshot(g["init_snapshot"]))
        return
    init = g.attrs["init_state"] if "init_state" in g.attrs else g["states"][0]
    env.start_from_state(np.asarray(init, dtype=np.float64), seed=seed)


def replay_libero_demo(env, g: h5py.Group, name: str, seed: int = 0) -> Demo:
    """One LIBERO demo group replayed in ``env`` (a ``LiberoEnv`` of its task) as a Demo.

    Args:
        env: a ``LiberoEnv`` of the file's task.
        g: the ``data/demo_<i>`` group.
        name: the demo's name.
        seed: numpy seed of the reset before ``set_init_state`` (it places the fixtures, which
            ``init_state`` does not record); unused with a snapshot.
    """
    actions = np.asarray(g["actions"][()], dtype=np.float64)
    _start(env, g, seed)
    init = env.snapshot()
    obs = env.observation()
    states, seq = [], {k: [] for k in obs}
    recorded = g["states"][()] if "states" in g else None
    success_step = -1
    for t, action in enumerate(actions):
        states.append(env.flat_state())
        for k, v in obs.items():
            seq[k].append(v)
        obs = env.step(action)
        if success_step < 0 and env.success():
            success_step = t + 1
    n = len(actions)
    attrs = {"replay_success": success_step >= 0, "replay_success_step": success_step}
    if recorded is not None and recorded.shape == (n, states[0].size):
        attrs["replay_max_deviation"] = float(np.max(np.abs(np.stack(states) - recorded)))
    rewards = np.asarray(g["rewards"][()], dtype=np.float64) if "rewards" in g else np.zeros(n)
    dones = np.asarray(g["dones"][()], dtype=np.int64) if "dones" in g else np.zeros(n, np.int64)
    return Demo(
        name=name,
        states=np.stack(states),
        actions=actions,
        obs={k: _obs_array(k, v) for k, v in seq.items()},
        model_file=init.model_xml,
        rewards=rewards,
        dones=dones,
        init_snapshot=init,
        attrs=attrs,
    )


def read_libero_demos(path: str | Path, env, names: list[str] | None = None) -> list[Demo]:
    """The demos of a LIBERO-format file, replayed in ``env`` (``replay_libero_demo``).

    Args:
        path: LIBERO-format HDF5 file.
        env: a ``LiberoEnv`` of the file's task (``libero_file_task``).
        names: demo groups to read; default all, in numeric order. The ``i``-th is started
            with reset seed ``i`` (``replay_libero_demo``), so a read is reproducible.
    """
    names = names if names is not None else demo_names(path)
    with h5py.File(path, "r") as f:
        return [replay_libero_demo(env, f[f"data/{n}"], n, seed=i) for i, n in enumerate(names)]
