"""Stage 0: the base policy of a task (a checkpoint, BC on the train demos, or a fixed policy)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from crest_train.audit.rows import write_atomic
from crest_train.config import Config
from crest_train.policies.render_record import render_files


def policy_inputs(cfg: Config, view) -> tuple[str, ...]:
    """The observation keys a policy trained here reads (its BC and stage data keys).

    ``policy.inputs`` when given; else, with cameras (``view.cameras``, the task's
    ``taskrun.View``), the proprio state and every camera's image (a vision policy: the
    objects are found in the images); else the proprio and object state.
    """
    if cfg.policy.inputs:
        return tuple(cfg.policy.inputs)
    if view.cameras:
        return ("observation.state", *("observation.images." + c for c in view.cameras))
    return ("observation.state", "observation.environment_state")


def train_base(cfg: Config, train_demos, ckpt: Path, progress: bool, view=None):
    """BC on the train demos (saved to ``ckpt`` with ``<ckpt>.train.json``), or reload it.

    Args:
        cfg: the run's config (``policy``, ``seed``, ``task.render``).
        train_demos: the train split's demos (with the view's images when it has cameras).
        ckpt: the checkpoint directory (``checkpoints/0_base``); reloaded when it exists.
        progress: show a progress bar.
        view: what the policy sees (``taskrun.View``): its inputs are
            :func:`policy_inputs`; a policy that reads images gets ``render.json``.
    """
    from crest_train.datasets.generate import bc_arrays
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import POLICIES, load_policy
    from crest_train.policies.bc import train_bc

    if ckpt.exists():
        return load_policy(str(ckpt), trust_processor_code=cfg.policy.trust_processor_code)
    t0 = time.time()
    keys = (STATE_KEY, ENV_STATE_KEY)
    if view is not None:
        keys = policy_inputs(cfg, view)
    data = bc_arrays(train_demos, keys)
    policy = POLICIES.make(cfg.policy.type, data=data, seed=cfg.seed, **cfg.policy.overrides)
    train_bc(
        policy,
        data,
        steps=cfg.policy.bc_steps,
        batch_size=cfg.policy.batch_size,
        seed=cfg.seed,
        lr=cfg.policy.lr,
        progress=progress,
        stage=f"{ckpt.name} BC",
    )
    cameras = [k.removeprefix("observation.images.") for k in keys if "images." in k]
    files = render_files(cameras, view.image_size, cfg.task.render.flags()) if cameras else {}
    record = {
        "train_time_s": time.time() - t0,
        "bc_steps": cfg.policy.bc_steps,
        "batch_size": cfg.policy.batch_size,
        "frames": int(data["action"].shape[0]),
        "demos": len(train_demos),
        "inputs": list(keys),
    }
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(ckpt.with_suffix(".train.json"), json.dumps(record))
    policy.save(ckpt, extra_files=files)  # last: a checkpoint on disk is a finished stage
    return policy


def base_policy(
    cfg: Config,
    task: str,
    train_demos,
    task_dir: Path,
    envs,
    progress: bool,
    view=None,
    instruction: str = "",
):
    """A task's stage-0 policy.

    ``policy.checkpoint`` (a saved directory, ours or LeRobot's) is loaded; a LeRobot type is
    trained by BC on the train demos (``train_base``); a fixed policy (``zero``, ``expert``,
    ``remote``, ``openvla_oft_remote``) is built by the policy registry from the config.

    Args:
        cfg: the run's config (``policy``, ``seed``, ``audit.n_envs``).
        task: the task name (``%task%`` in ``policy.checkpoint``).
        train_demos: the train split's demos (BC data).
        task_dir: the task's run dir (``checkpoints/0_base`` lives there).
        envs: a callable giving the task's in-process envs (the ``expert`` policy acts in them).
        progress: show progress bars.
        view: what the policy sees (``taskrun.View``); a checkpoint of another observation
            convention is wrapped in ``policies.conventions.ConventionPolicy``.
        instruction: the task's language, sent by remote policies unless
            ``policy.instruction`` is given.
    """
    from crest_train.policies import load_policy
    from crest_train.policies.build import fixed_policy, trainable

    p = cfg.policy
    convention = view.convention if view is not None else "crest"
    if p.checkpoint:
        from crest_train.policies.conventions import wrap

        trust = p.trust_processor_code
        policy = load_policy(p.checkpoint_for(task), trust_processor_code=trust)
        return wrap(policy, convention, instruction)
    if trainable(p.type):
        return train_base(cfg, train_demos, task_dir / "checkpoints" / "0_base", progress, view)
    blind = cfg.task.cameras is not None and not cfg.task.cameras  # task.cameras=[]
    return fixed_policy(p, envs, cfg.audit.n_envs, instruction=instruction, blind=blind)
