"""A task's demos for a run: a user's file, or scripted ones (from the demo cache), checked.

``prepare_demos`` gives the train / audit split the run uses; ``read_checked_demos`` reads any
demo file we accept (robomimic, ours or recorded elsewhere; LIBERO format, replayed in an env of
the task) and checks it against the task, with one-line errors that name the file.

A file recorded elsewhere is replayed in the env it records: ``file_env_args`` reads that env
(robomimic's ``env_args``, robosuite's collection ``env`` / ``env_info``, LIBERO's
``problem_info`` / ``bddl_file_name``) and ``make_file_env`` builds it (picklable through
``functools.partial``). Before the split, ``replay_check`` replays each of its demos open-loop
once from its first state (stock robosuite's start), writes ``<task_dir>/demo_replay.json`` and
excludes the demos whose replay fails. Our own demos (exact ``init_snapshot``) skip all this.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np

from crest_train import faults
from crest_train.config import DemoConfig
from crest_train.errors import InputError


def _drop_partial(path: Path) -> None:
    """Remove what a killed write of our demo file ``path`` may have left, so it is rebuilt.

    The temporary files of a write (``<name>.partial``, ``<name>.tmp``) and a ``path`` that
    does not open or lacks what a complete write has (``cache.check_demo_file``; a warning
    names it). A complete file is kept whatever its demo count (``prepare_demos`` checks it).
    """
    from crest_train.datasets.cache import check_demo_file

    for leftover in (path.with_name(path.name + ".partial"), path.with_name(path.name + ".tmp")):
        leftover.unlink(missing_ok=True)
    if path.exists():
        problem = check_demo_file(path, None)
        if problem is not None:
            msg = f"{path}: partial or corrupt demo file ({problem}); rebuilding it"
            warnings.warn(msg, stacklevel=3)
            path.unlink()


def _generate_into(
    d: DemoConfig, task: str, horizon: int, make_env, path: Path, progress: bool, pool=None
) -> None:
    """Scripted demos of ``task`` into ``path``: copied from the demo cache, or generated.

    Varied or not (``tasks.variation.demo_variation_on(task, d.variation)``), the cache holds
    them under their own key; it holds default-horizon demos only.
    """
    from crest_train.datasets.cache import cached_demos, scripted_demos
    from crest_train.datasets.robomimic_hdf5 import write_demos
    from crest_train.tasks.variation import demo_variation_on

    n = d.n_train + d.n_audit
    varied = demo_variation_on(task, d.variation)
    if d.cache and not horizon:
        tmp = path.with_name(path.name + ".partial")
        shutil.copyfile(
            cached_demos(task, n, d.seed, progress=progress, variation=varied, pool=pool), tmp
        )
        tmp.replace(path)  # atomic: a killed copy never leaves a half demo file
        return
    demos = scripted_demos(make_env, task, n, d.seed, varied, progress, pool)
    env = make_env()
    write_demos(path, env.env_args(), demos)
    env.close()


def prepare_demos(
    d: DemoConfig,
    task: str,
    make_env,
    task_dir: Path,
    horizon: int = 0,
    progress: bool = True,
    *,
    replay: dict | None = None,
    pool=None,
):
    """The task's demos (``d.path``, or scripted ones in ``task_dir``), split train / audit.

    Args:
        d: the run's demo config (``n_train``, ``n_audit``, ``path``, ``seed``, ...).
        task: the task name.
        make_env: builds an env of the task (with the run's horizon).
        task_dir: where scripted demos are written (``demos.hdf5``).
        horizon: the run's ``task.horizon`` (0: the task's default; the demo cache holds
            default-horizon demos only).
        progress: show progress bars.
        replay: filled with ``replay_check``'s summary for a user's file (``demos``,
            ``succeeded``, ``excluded``, ``max_state_deviation``, ``per_demo``; also written
            to ``task_dir/demo_replay.json``); left empty when no demo needed a replay.
        pool: an env pool whose envs are bitwise the task's default env with the run's
            horizon (no cameras, no ``task.fast_osc``): scripted demos are generated in its
            workers (``generate_demos``, the same demos); None: in this process.

    A user's file is checked against this install first (``check_file_env``), its demos
    recorded elsewhere are replayed once in ``make_env()`` (which should be the file's env,
    ``make_file_env``) and those whose replay fails are excluded before the split.

    Raises:
        InputError: the file is missing, unreadable or neither robomimic nor LIBERO format,
            records another task or an env this install cannot build (unknown env name,
            robot or controller type; a ``model_file`` that does not load), holds fewer
            (kept) demos than ``n_train + n_audit``, an empty demo or actions of the wrong
            dimension, lacks a dataset we read or holds a NaN / inf (``check_demo_arrays``:
            all before any replay or rollout).
    """
    n = d.n_train + d.n_audit
    if d.path:
        path = Path(d.path)
    else:
        path = task_dir / "demos.hdf5"
        _drop_partial(path)
        if not path.exists():
            _generate_into(d, task, horizon, make_env, path, progress, pool)
            faults.point("demos.saved")
    if d.path:  # the file's env and task are checked before any env is built
        file_task, libero = _file_task(path)
        if file_task != task:
            raise InputError(f"{path}: demos of task '{file_task}', but task.name is '{task}'")
        check_demo_arrays(path, libero)  # before the file's env is built (action dim: later)
    demos, n_read = _read_replayed(path, task, make_env, task_dir if d.path else None, replay)
    if len(demos) < n or (not d.path and len(demos) != n):
        excluded = f" ({n_read - len(demos)} of {n_read} excluded: replay fails)"
        raise InputError(
            f"{path}: has {len(demos)} demos{excluded * (n_read != len(demos))}, config asks "
            f"for demos.n_train + demos.n_audit = {n}"
        )
    return demos[: d.n_train], demos[d.n_train : n]


def _read_replayed(path: Path, task: str, make_env, task_dir, replay) -> tuple[list, int]:
    """(the file's checked demos, less those whose replay fails; how many were read).

    ``task_dir`` None (our scripted demos): no replay check at all.
    """
    env = make_env()
    try:
        demos = read_checked_demos(path, task, env.action_dim, env)
        n_read = len(demos)
        if task_dir is not None:
            demos, summary = replay_check(demos, env, path, task_dir)
            if replay is not None:
                replay.update(summary)
    finally:
        env.close()
    return demos, n_read


def _file_task(path: Path) -> tuple[str, bool]:
    """(the task a demo file records, whether it is LIBERO format), its env checked."""
    from crest_train.tasks import task_for_env_args

    env_args = check_file_env(path)
    return task_for_env_args(env_args), "libero" in env_args


def read_checked_demos(path: Path, task: str, action_dim: int, env=None) -> list:
    """All demos of a demo file, checked against the task; one-line errors naming it.

    A robomimic file (ours) is read as it is; a LIBERO-format file (LIBERO's datasets,
    ``export_libero``'s) is replayed in ``env``, an env of the task, to get our observations
    (``datasets.libero_hdf5``). Before anything is read or replayed, the file's datasets are
    checked (``check_demo_arrays``: required groups and datasets, finite values).

    Raises:
        InputError: the file is unreadable, records another task or env, or a demo lacks a
            dataset, holds a NaN / inf, is empty or has actions of the wrong dimension.
    """
    from crest_train.datasets.libero_hdf5 import read_libero_demos
    from crest_train.datasets.robomimic_hdf5 import read_demos

    def fail(exc: Exception) -> InputError:
        msg = str(exc).splitlines()[0].strip("'\"")
        return InputError(msg if str(path) in msg else f"{path}: {msg}")

    try:
        file_task, libero = _file_task(path)
    except (OSError, KeyError, ValueError) as exc:
        raise fail(exc) from None
    if file_task != task:
        raise InputError(f"{path}: demos of task '{file_task}', but task.name is '{task}'")
    try:
        check_demo_arrays(path, libero, action_dim)
        demos = read_libero_demos(path, env) if libero else read_demos(path)
    except (OSError, KeyError, ValueError) as exc:
        raise fail(exc) from None
    for demo in demos:
        _check_demo(path, demo, action_dim)
    return demos


OUR_OBS = ("observation.state", "observation.environment_state")
"""The observations every demo of ours carries (``envs.base.STATE_KEY``, ``ENV_STATE_KEY``)."""

_BLOCK_ROWS = 4096
"""Rows of a dataset read at a time by the finiteness scan."""


def check_demo_arrays(
    path: str | Path, libero: bool | None = None, action_dim: int | None = None
) -> None:
    """Every demo of a demo file has what our readers need, and all of it is finite.

    Checked straight from the HDF5 file, before any demo is read or replayed: each
    ``data/<demo>`` is a group with a non-empty ``actions`` dataset, (T, ``action_dim``) when
    given, and a ``states`` dataset (a LIBERO-format demo may do without ``states`` when it
    has an ``init_state`` attr or an ``init_snapshot``), both numeric (real); in robomimic
    layout, ``states`` and every float ``obs/<key>`` have as many rows as ``actions``; a
    robomimic-layout demo that is not replayed (it has an ``init_snapshot``: ours) or that
    carries one of our observations has both ``obs/observation.state`` and
    ``obs/observation.environment_state``. Every float
    value of ``actions``, ``states``, ``obs/*``, ``init_snapshot/{flat, mujoco}`` and the
    ``init_state`` attr is finite (integer data, e.g. uint8 images, is finite by type).

    Args:
        path: the demo file (robomimic or LIBERO layout; its ``data`` group is checked by
            ``check_file_env`` first).
        libero: whether the file is LIBERO format (None: ``libero_hdf5.is_libero_file``).
        action_dim: the task's action dimension (None: not checked).

    Raises:
        InputError: one line naming the file, the dataset and, for a non-finite value, its
            first index (``demos.hdf5: data/demo_3/actions[17, 2] is nan``).
    """
    import h5py

    from crest_train.datasets.libero_hdf5 import is_libero_file

    path = Path(path)
    if libero is None:
        libero = is_libero_file(path)
    try:
        with h5py.File(path, "r") as f:
            if "data" not in f or not isinstance(f["data"], h5py.Group):
                raise InputError(f"{path}: not a demo file (no 'data' group)")
            for name in f["data"]:
                _check_group(path, f["data"][name], f"data/{name}", libero, action_dim)
    except (OSError, KeyError) as exc:  # h5py: a truncated or corrupt file
        msg = str(exc).splitlines()[0].strip("'\"") if str(exc) else type(exc).__name__
        raise InputError(f"{path}: {msg}") from None


def _check_group(path: Path, g, where: str, libero: bool, action_dim: int | None) -> None:
    """The checks of ``check_demo_arrays`` on one demo group ``g`` (at ``where``)."""
    import h5py

    if not isinstance(g, h5py.Group):
        raise InputError(f"{path}: {where} is not a demo group (a dataset)")
    if not isinstance(g.get("actions"), h5py.Dataset):
        raise InputError(f"{path}: {where} has no 'actions' dataset")
    has_start = "init_snapshot" in g or "init_state" in g.attrs
    if not isinstance(g.get("states"), h5py.Dataset) and not (libero and has_start):
        raise InputError(f"{path}: {where} has no 'states' dataset")
    shape = g["actions"].shape
    if shape and shape[0] == 0:
        raise InputError(f"{path}: {where} is empty (no actions)")
    if action_dim is not None and (len(shape) != 2 or shape[1] != action_dim):
        raise InputError(
            f"{path}: {where}/actions has shape {shape}, the task's actions are ({action_dim},)"
        )
    rows = shape[0] if shape else None
    for key in ("actions", "states"):
        if key in g:
            _check_finite(path, f"{where}/{key}", g[key], None if libero else rows)
    obs = g.get("obs")
    if obs is not None and not isinstance(obs, h5py.Group):
        raise InputError(f"{path}: {where}/obs is not a group")
    for key, ds in (obs or {}).items():
        if isinstance(ds, h5py.Dataset) and ds.dtype.kind in "fc":
            _check_finite(path, f"{where}/obs/{key}", ds, None if libero else rows)
    if not libero and ("init_snapshot" in g or any(k in (obs or {}) for k in OUR_OBS)):
        if obs is None:
            raise InputError(
                f"{path}: {where} has no 'obs' group (a demo with an init_snapshot is not "
                f"replayed: it needs obs/{OUR_OBS[0]} and obs/{OUR_OBS[1]})"
            )
        for key in OUR_OBS:
            if key not in obs:
                raise InputError(f"{path}: {where}/obs/{key} is missing")
    snap = g.get("init_snapshot")
    for key in ("flat", "mujoco"):
        if isinstance(snap, h5py.Group) and isinstance(snap.get(key), h5py.Dataset):
            _check_finite(path, f"{where}/init_snapshot/{key}", snap[key])
    if libero and "init_state" in g.attrs:
        _check_finite(path, f"{where}.attrs['init_state']", np.asarray(g.attrs["init_state"]))


def _check_finite(path: Path, where: str, ds, rows: int | None = None) -> None:
    """``ds`` (an h5py dataset or array) is real numbers, all finite; ``rows`` rows if given.

    Read in blocks of ``_BLOCK_ROWS`` rows; a bad value is named by its first index.
    """
    if ds.dtype.kind not in "fiu":
        raise InputError(f"{path}: {where} has dtype {ds.dtype}, not real numbers")
    shape = ds.shape
    if rows is not None and (not shape or shape[0] != rows):
        got = shape[0] if shape else "no"
        raise InputError(f"{path}: {where} has {got} rows, its demo has {rows} actions")
    if ds.dtype.kind != "f":
        return
    if not shape:
        value = np.asarray(ds[()])
        if not np.isfinite(value):
            raise InputError(f"{path}: {where} is {value}")
        return
    for start in range(0, shape[0], _BLOCK_ROWS):
        block = np.asarray(ds[start : start + _BLOCK_ROWS])
        bad = ~np.isfinite(block)
        if bad.any():
            index = np.argwhere(bad)[0]
            value = block[tuple(index)]
            index[0] += start
            raise InputError(f"{path}: {where}[{', '.join(str(int(i)) for i in index)}] is {value}")


def _check_demo(path: Path, demo, action_dim: int) -> None:
    if demo.length == 0:
        raise InputError(f"{path}: data/{demo.name} is empty (no actions)")
    if demo.actions.ndim != 2 or demo.actions.shape[1] != action_dim:
        raise InputError(
            f"{path}: data/{demo.name}/actions has shape {demo.actions.shape}, the task's "
            f"actions are ({action_dim},)"
        )


# ---------------------------------------------------------------------------- the file's env
REPLAY_REPORT = "demo_replay.json"
"""The replay check's record in the task dir (``replay_check``)."""


def file_env_args(path: str | Path) -> dict:
    """The env a demo file records, as robomimic ``env_args`` (``env_name``, type, kwargs).

    robomimic files: ``data.attrs['env_args']`` as stored. robosuite's collection format:
    ``{"env_name": data.attrs['env'], "type": 1, "env_kwargs": data.attrs['env_info']}``
    (less its ``env_name``). LIBERO files: their ``env_args`` when these name a LIBERO task
    (files we export), else ``{"libero": {"task": ...}, "problem_info", "bddl_file_name"}``
    with the task found from the BDDL file or the language of ``problem_info``.

    Raises:
        InputError: unreadable file, or no env recorded (one line naming the file and field).
    """
    return _file_env(Path(path))[0]


def _file_env(path: Path) -> tuple[dict, dict, bool]:
    """(env_args, the attrs they came from by role, whether it is a LIBERO file)."""
    from crest_train.datasets.libero_hdf5 import is_libero_file, libero_file_env_args

    try:
        if is_libero_file(path):
            return libero_file_env_args(path), {}, True
        return _robosuite_env(path)
    except (OSError, KeyError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        msg = str(exc).splitlines()[0].strip("'\"")
        raise InputError(msg if str(path) in msg else f"{path}: {msg}") from None


def _robosuite_env(path: Path) -> tuple[dict, dict, bool]:
    import h5py

    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise InputError(f"{path}: not a demo file (no 'data' group)")
        attrs = dict(f["data"].attrs)
    if "env_args" in attrs:
        where = "data.attrs['env_args']"
        env_args = _json(path, where, attrs["env_args"])
        return env_args, {"name": f"{where}.env_name", "kwargs": f"{where}.env_kwargs"}, False
    if "env_info" not in attrs:
        raise InputError(f"{path}: data attrs have neither 'env_args' nor 'env_info'")
    info = _json(path, "data.attrs['env_info']", attrs["env_info"])
    name = attrs.get("env", info.get("env_name"))
    kwargs = {k: v for k, v in info.items() if k != "env_name"}
    fields = {"name": "data.attrs['env']", "kwargs": "data.attrs['env_info']"}
    return {"env_name": _text(name), "type": 1, "env_kwargs": kwargs}, fields, False


def _text(value):
    return value.decode() if isinstance(value, bytes) else value


def _json(path: Path, field: str, value) -> dict:
    try:
        out = json.loads(_text(value))
    except (TypeError, ValueError):
        raise InputError(f"{path}: {field} is not JSON") from None
    if not isinstance(out, dict):
        raise InputError(f"{path}: {field} is not a JSON object")
    return out


def check_file_env(path: str | Path) -> dict:
    """``file_env_args(path)``, checked against this install before anything is built or run.

    Checks the robosuite env type and name (and that a task of ours uses it), the robots and
    each controller config's ``type``. LIBERO files are checked by finding their task.

    Raises:
        InputError: one line naming the file and the field (``data.attrs['env_args'].env_name``,
            ``data.attrs['env_info'].controller_configs.type``, ...).
    """
    path = Path(path)
    env_args, fields, libero = _file_env(path)
    if not libero and "libero" not in env_args:  # our LIBERO files name their task there
        _check_robosuite_env(path, env_args, fields)
    return env_args


def _check_robosuite_env(path: Path, env_args: dict, fields: dict) -> None:
    import robosuite

    from crest_train.tasks import task_for_env_name

    args_field = fields["name"].rsplit(".", 1)[0]
    if env_args.get("type", 1) != 1:
        raise InputError(f"{path}: {args_field}.type is {env_args['type']!r}, not robosuite (1)")
    name = env_args.get("env_name")
    if not name:
        raise InputError(f"{path}: {fields['name']} is missing")
    if name not in robosuite.ALL_ENVIRONMENTS:
        raise InputError(
            f"{path}: unsupported robosuite env_name {name!r} ({fields['name']}): robosuite "
            f"{robosuite.__version__} has no such env"
        )
    try:
        task_for_env_name(name)
    except ValueError as exc:
        raise InputError(f"{path}: {exc} ({fields['name']})") from None
    kwargs = env_args.get("env_kwargs", {})
    if not isinstance(kwargs, dict):
        raise InputError(f"{path}: {fields['kwargs']} is not a JSON object")
    _check_robots(path, fields["kwargs"], kwargs.get("robots"))
    _check_controllers(path, fields["kwargs"], kwargs.get("controller_configs"))


def _check_robots(path: Path, field: str, robots) -> None:
    from robosuite.robots import ALL_ROBOTS

    for robot in [robots] if isinstance(robots, str) else list(robots or []):
        if robot not in ALL_ROBOTS:
            raise InputError(
                f"{path}: {field}.robots names robot {robot!r}, unknown to this robosuite "
                f"(known: {', '.join(sorted(ALL_ROBOTS))})"
            )


def _check_controllers(path: Path, field: str, configs) -> None:
    import robosuite
    from robosuite.controllers import ALL_CONTROLLERS

    for config in configs if isinstance(configs, list) else [configs]:
        if config is None:
            continue
        kind = config.get("type") if isinstance(config, dict) else None
        if kind not in ALL_CONTROLLERS:
            raise InputError(
                f"{path}: {field}.controller_configs.type is {kind!r}, unknown to robosuite "
                f"{robosuite.__version__} (known: {', '.join(ALL_CONTROLLERS)})"
            )


def make_file_env(
    source: str | Path | dict,
    horizon: int = 0,
    cameras: tuple[str, ...] = (),
    camera_size: int | tuple[int, int] = 128,
    fast_step: bool = True,
    render: dict | None = None,
    fast_osc: bool = False,
):
    """The env a demo file records (``check_file_env``), with the run's overrides.

    Module-level and built from plain arguments, so ``functools.partial(make_file_env, path,
    ...)`` pickles for worker processes. robosuite files go through ``tasks.env_from_env_args``
    (the recorded controller configs, robots, control frequency, table, ...); ``use_object_obs``
    is forced on (our observations read the objects), the recorded ``horizon`` is dropped
    unless ``horizon`` is given. LIBERO files build the LIBERO task they record.

    Args:
        source: a demo file, or robomimic ``env_args`` (e.g. ``file_env_args``'s).
        horizon: episode length in control steps (0: the task's default).
        cameras: cameras rendered into every observation (empty: state only).
        camera_size: image side (or (height, width)), pixels.
        fast_step: step through ``envs.fast_step`` (bitwise the stock loop).
        render: renderer flags of the camera images (``reflections``, ``shadows``,
            ``skybox``; None: robosuite's look).
        fast_osc: fuse the OSC of every substep (``envs.fast_osc``: rounding-only, opt-in).

    Raises:
        InputError: the file's env cannot be reproduced here (one line naming file and field).
    """
    from crest_train.tasks import env_from_env_args

    if isinstance(source, dict):
        label, env_args, fields, libero = "env_args", source, {}, "libero" in source
    else:
        label = str(source)
        env_args = check_file_env(source)
        fields, libero = _file_env(Path(source))[1:]
    overrides: dict = {"fast_step": fast_step}
    if fast_osc:
        overrides["fast_osc"] = True
    if cameras:
        overrides |= {"cameras": tuple(cameras), "camera_size": camera_size}
        if render is not None:
            overrides["render"] = dict(render)
    if horizon:
        overrides["horizon"] = int(horizon)
    if not libero:
        kwargs = dict(env_args.get("env_kwargs") or {})
        if not horizon:
            kwargs.pop("horizon", None)
        env_args = {**env_args, "env_kwargs": {**kwargs, "use_object_obs": True}}
    try:
        return env_from_env_args(env_args, **overrides)
    except (TypeError, AssertionError, KeyError) as exc:
        field = fields.get("kwargs", "env_kwargs")
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{label}: {field}: {msg}") from None


# ---------------------------------------------------------------------------- replay check
def replay_check(demos: list, env, path: str | Path, task_dir: Path | None) -> tuple[list, dict]:
    """Replay each demo recorded elsewhere once; keep those whose replay succeeds.

    Demos without an ``init_snapshot`` (robomimic / robosuite files recorded elsewhere) are
    replayed open-loop in ``env`` from their first state (``states.replay.replay_demo``, stock
    robosuite's start); their missing observations of ours (``observation.state``, ...) are
    filled from that replay. LIBERO-format demos (replayed when read) report their
    ``replay_success`` attrs. Demos with a snapshot and no such attrs (our own) are kept as
    they are, untouched. A demo whose replay never reaches the task predicate is excluded.

    Args:
        demos: the file's demos (``read_checked_demos``), in file order.
        env: the env the file records (``make_file_env``).
        path: the demo file (for messages and the record).
        task_dir: where ``demo_replay.json`` is written; None: not written.

    Returns:
        (the kept demos, in order; the summary: ``file``, ``demos`` (replayed), ``succeeded``,
        ``excluded``, ``max_state_deviation`` and ``per_demo`` (``name``, ``steps``,
        ``max_state_deviation``, ``success``, ``success_step``, ``excluded``)), or an empty
        summary (and no record) when no demo needed a replay.

    Raises:
        InputError: a demo's ``model_file`` does not load, or its ``states`` do not fit it.
    """
    rows, kept = [], []
    for demo in demos:
        row = _replay_row(env, Path(path), demo)
        if row is not None:
            rows.append(row)
        if row is None or not row["excluded"]:
            kept.append(demo)
    if not rows:
        return kept, {}
    summary = {
        "file": str(path),
        "demos": len(rows),
        "succeeded": sum(r["success"] for r in rows),
        "excluded": sum(r["excluded"] for r in rows),
        "max_state_deviation": max(
            (r["max_state_deviation"] for r in rows if r["max_state_deviation"] is not None),
            default=0.0,
        ),
        "per_demo": rows,
    }
    if task_dir is not None:
        out = Path(task_dir) / REPLAY_REPORT
        tmp = out.with_suffix(".json.partial")
        tmp.write_text(json.dumps(summary, indent=1))
        tmp.replace(out)
    return kept, summary


def _replay_row(env, path: Path, demo) -> dict | None:
    """The replay record of one demo (filling its observations), or None (our own demo)."""
    from crest_train.datasets.generate import _obs_array
    from crest_train.envs.base import STATE_KEY
    from crest_train.states.replay import replay_demo

    if demo.init_snapshot is not None:
        if "replay_success" not in demo.attrs:
            return None
        success = bool(demo.attrs["replay_success"])
        dev = demo.attrs.get("replay_max_deviation")  # absent: the file's states don't fit
        dev = None if dev is None else float(dev)
        step = int(demo.attrs.get("replay_success_step", -1))
    else:
        r = replay_demo(env, demo, observe=True, started=start_checked(env, path, demo))
        success, dev, step = r.success, r.max_deviation, r.success_step
        if STATE_KEY not in demo.obs:
            demo.obs.update({k: _obs_array(k, v) for k, v in r.obs.items()})
    return {
        "name": demo.name,
        "steps": demo.length,
        "max_state_deviation": dev,
        "success": success,
        "success_step": step,
        "excluded": not success,
    }


def start_checked(env, path: Path, demo):
    """``start_demo``, with a model XML or first state that does not load as an InputError."""
    from crest_train.states.replay import start_demo

    try:
        return start_demo(env, demo)
    except Exception as exc:  # robosuite / MuJoCo / XML parser: any failure to load the model
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        field = (
            f"data/{demo.name}/states"
            if msg.startswith("flat state")
            else f"data/{demo.name}.attrs['model_file']"
        )
        raise InputError(f"{path}: {field} does not load here: {msg}") from None
