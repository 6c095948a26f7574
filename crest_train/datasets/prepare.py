"""A task's demos for a run: a user's file, or scripted ones (from the demo cache), checked.

``prepare_demos`` gives the train / audit split the run uses; ``read_checked_demos`` reads any
demo file we accept (robomimic, ours or recorded elsewhere; LIBERO format, replayed in an env of
the task) and checks it against the task, with one-line errors that name the file.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from crest_train.config import DemoConfig
from crest_train.errors import InputError


def _generate_into(
    d: DemoConfig, task: str, horizon: int, make_env, path: Path, progress: bool
) -> None:
    """Scripted demos of ``task`` into ``path``: copied from the demo cache, or generated."""
    from crest_train.datasets.cache import cached_demos
    from crest_train.datasets.generate import generate_demos
    from crest_train.datasets.robomimic_hdf5 import write_demos
    from crest_train.tasks import make_expert

    n = d.n_train + d.n_audit
    varied = None
    if d.variation:
        from crest_train.tasks.variation import make_varied_expert

        def varied(s: int):
            return make_varied_expert(task, s)

    if d.cache and not d.variation and not horizon:  # the cache holds default-horizon demos
        tmp = path.with_suffix(".hdf5.partial")
        shutil.copyfile(cached_demos(task, n, d.seed, progress=progress), tmp)
        tmp.replace(path)  # atomic: a killed copy never leaves a half demo file
        return
    demos = generate_demos(
        make_env, make_expert(task), n, d.seed, progress=progress, expert_for_seed=varied
    )
    env = make_env()
    write_demos(path, env.env_args(), demos)
    env.close()


def prepare_demos(
    d: DemoConfig, task: str, make_env, task_dir: Path, horizon: int = 0, progress: bool = True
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

    Raises:
        InputError: the file is missing, unreadable or neither robomimic nor LIBERO format,
            records another task or an unsupported env, holds fewer demos than
            ``n_train + n_audit``, an empty demo or actions of the wrong dimension.
    """
    n = d.n_train + d.n_audit
    if d.path:
        path = Path(d.path)
    else:
        path = task_dir / "demos.hdf5"
        if not path.exists():
            _generate_into(d, task, horizon, make_env, path, progress)
    env = make_env()
    try:
        demos = read_checked_demos(path, task, env.action_dim, env)
    finally:
        env.close()
    if len(demos) < n or (not d.path and len(demos) != n):
        raise InputError(
            f"{path}: has {len(demos)} demos, config asks for demos.n_train + demos.n_audit = {n}"
        )
    return demos[: d.n_train], demos[d.n_train : n]


def _file_task(path: Path) -> tuple[str, bool]:
    """(the task a demo file records, whether it is LIBERO format)."""
    from crest_train.datasets.libero_hdf5 import is_libero_file, libero_file_task
    from crest_train.datasets.robomimic_hdf5 import read_env_args
    from crest_train.tasks import task_for_env_args

    libero = is_libero_file(path)
    return (libero_file_task(path) if libero else task_for_env_args(read_env_args(path))), libero


def read_checked_demos(path: Path, task: str, action_dim: int, env=None) -> list:
    """All demos of a demo file, checked against the task; one-line errors naming it.

    A robomimic file (ours) is read as it is; a LIBERO-format file (LIBERO's datasets,
    ``export_libero``'s) is replayed in ``env``, an env of the task, to get our observations
    (``datasets.libero_hdf5``).
    """
    from crest_train.datasets.libero_hdf5 import read_libero_demos
    from crest_train.datasets.robomimic_hdf5 import read_demos

    def fail(exc: Exception) -> InputError:
        msg = str(exc).splitlines()[0].strip("'\"")
        return InputError(msg if str(path) in msg else f"{path}: {msg}")

    try:
        file_task, libero = _file_task(path)
        demos = [] if libero else read_demos(path)
    except (OSError, KeyError, ValueError) as exc:
        raise fail(exc) from None
    if file_task != task:
        raise InputError(f"{path}: demos of task '{file_task}', but task.name is '{task}'")
    if libero:
        try:
            demos = read_libero_demos(path, env)
        except (OSError, KeyError, ValueError) as exc:
            raise fail(exc) from None
    for demo in demos:
        _check_demo(path, demo, action_dim)
    return demos


def _check_demo(path: Path, demo, action_dim: int) -> None:
    if demo.length == 0:
        raise InputError(f"{path}: data/{demo.name} is empty (no actions)")
    if demo.actions.ndim != 2 or demo.actions.shape[1] != action_dim:
        raise InputError(
            f"{path}: data/{demo.name}/actions has shape {demo.actions.shape}, the task's "
            f"actions are ({action_dim},)"
        )
