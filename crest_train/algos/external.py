"""``algo.finetune=external``: collect a stage's data here, fine-tune the policy elsewhere.

For a policy this process cannot train (OpenVLA-OFT behind its server, any remote policy) the
stage runs its collection as usual (DAgger: the remote policy acts and the labeller labels;
DART: the expert acts with noise), then, instead of ``train_bc``, exports the aggregated data
(the train demos + the new episodes) into the stage's directory:

* ``libero/<instruction>_demo.hdf5``: LIBERO's HDF5 layout (``datasets.export_libero``), the
  input of OpenVLA-OFT's fine-tuning through its RLDS conversion. ``actions`` are the labels
  (the training targets); the actions actually executed are kept beside them as
  ``executed_actions`` (an extension, ignored by LIBERO and OFT), so ``states`` follow from
  ``executed_actions``, not from ``actions``, where they differ (DART's noise, DAgger's
  learner steps). Camera images are in the file when the stage's env renders cameras (the train
  demos are replayed to render them when theirs lack them).
* ``lerobot/``: the same episodes as a LeRobotDataset (``datasets.export_lerobot``).

``Stage.train`` returns ``StageResult(policy=None, budget, info={"external": {"exports",
"next", ...}})`` from ``train_external``'s parts:
``next`` holds the exact commands that fine-tune OpenVLA-OFT on the export, serve it and
re-audit it on the run's matched states and noise seeds.

Where the episodes' simulator states come from: the stage's env is wrapped in a
``RecordingEnv`` which, from each ``observation()`` call (the start of an episode of the shared
loop, ``algos.resets``) to the next reset of the env (``restore``, ``reset``, ``reset_to_flat``,
``set_qpos``), records the snapshot, the flat state and observation before every step, the
executed action and whether the predicate held after it. Episode ``i`` of the loop is the
``i``-th recorded segment; rows of the collected data are matched to it (their
``observation.state`` must equal the recorded one).
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from crest_train.states.demo import Demo

STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
IMAGE_PREFIX = "observation.images."
EXTERNAL_JSON = "external.json"
OFT_REPO = "https://github.com/moojink/openvla-oft"
RLDS_BUILDER_REPO = "https://github.com/moojink/rlds_dataset_builder"
_RESETS = ("restore", "reset", "reset_to_flat", "set_qpos")


# ---------------------------------------------------------------------------------------------
# recording the stage's episodes


@dataclass
class Segment:
    """One recorded episode: what happened between an ``observation()`` and the next reset."""

    snapshot: Any
    model_xml: str
    obs: list[dict[str, np.ndarray]] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    executed: list[np.ndarray] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)


class RecordingEnv:
    """A ``SimEnv`` proxy recording each episode of the shared loop (see the module docstring).

    Attribute reads and writes other than its own go to the wrapped env (``images_off`` sets
    ``cameras`` on it). The env's ``env_args`` and arm joint indices are read when it is
    wrapped (the stage closes its env before the export).
    """

    _OWN = ("_env", "segments", "_open", "_current", "recorded_env_args", "recorded_arm_qpos")

    def __init__(self, env):
        object.__setattr__(self, "_env", env)
        object.__setattr__(self, "segments", [])
        object.__setattr__(self, "recorded_env_args", env.env_args())
        object.__setattr__(self, "recorded_arm_qpos", np.asarray(env.arm_qpos_indices).copy())
        object.__setattr__(self, "_open", None)
        object.__setattr__(self, "_current", None)

    def __getattr__(self, name: str):
        env = object.__getattribute__(self, "_env")
        attr = getattr(env, name)
        if name in _RESETS:

            def reset(*args, **kwargs):
                object.__setattr__(self, "_open", None)
                return attr(*args, **kwargs)

            return reset
        return attr

    def __setattr__(self, name: str, value) -> None:
        if name in self._OWN:
            object.__setattr__(self, name, value)
        else:
            setattr(self._env, name, value)

    def observation(self, images: bool = True):
        """The wrapped env's observation; opens a new segment (an episode starts).

        ``images=False`` (the shared loop of a state-only policy): the state keys only.
        """
        obs = self._env.observation() if images else self._env.observation(images=False)
        seg = Segment(snapshot=self._env.snapshot(), model_xml=self._env.model_xml())
        self.segments.append(seg)
        self._open, self._current = seg, obs
        return obs

    def step(self, action, images: bool = True):
        """Step the wrapped env; inside a segment, record the step (``images`` as ``step``'s)."""
        seg = self._open
        if seg is not None:
            seg.obs.append(self._current)
            seg.states.append(np.asarray(self._env.flat_state(), np.float64).copy())
            seg.executed.append(np.asarray(action, np.float64).copy())
        obs = self._env.step(action) if images else self._env.step(action, images=False)
        if seg is not None:
            seg.success.append(False)
            self._current = obs
        return obs

    def success(self) -> bool:
        """The wrapped env's predicate; inside a segment, recorded for the last step."""
        ok = bool(self._env.success())
        if self._open is not None and self._open.success:
            self._open.success[-1] = ok
        return ok


def _runs(episode_index: np.ndarray) -> list[tuple[int, int, int]]:
    """``(episode value, start row, stop row)`` of each contiguous run of equal values."""
    if not len(episode_index):
        return []
    cuts = np.flatnonzero(np.diff(episode_index)) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [len(episode_index)]])
    return [(int(episode_index[a]), int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def recorded_demos(
    new: dict[str, np.ndarray], segments: list[Segment], prefix: str, keys: tuple[str, ...]
) -> list[Demo]:
    """The collected episodes as ``Demo``s: labels as ``actions``, the recorded rest.

    Args:
        new: the stage's collected data (BC format: ``episode_index`` = the loop's episode).
        segments: the ``RecordingEnv``'s segments (segment ``i`` = the loop's episode ``i``).
        prefix: demo name prefix (``<stage>_r<round>``).
        keys: observation keys the demos keep.

    Raises:
        RuntimeError: a data episode does not match its recorded segment.
    """
    demos = []
    if not new or not new["action"].size:
        return demos
    for ep, a, b in _runs(np.asarray(new["episode_index"])):
        n = b - a
        if ep >= len(segments) or len(segments[ep].states) < n:
            raise RuntimeError(f"episode {ep}: {n} rows but no recorded segment that long")
        seg = segments[ep]
        obs = {k: np.stack([o[k] for o in seg.obs[:n]]) for k in keys if k in seg.obs[0]}
        if not np.array_equal(obs[STATE_KEY].astype(np.float32), new[STATE_KEY][a:b]):
            raise RuntimeError(f"episode {ep}: recorded observations differ from the data's")
        success = np.asarray(seg.success[:n], dtype=bool)
        dones = np.zeros(n, np.int64)
        dones[-1] = 1
        demos.append(
            Demo(
                name=f"{prefix}_ep{ep}",
                states=np.stack(seg.states[:n]),
                actions=np.asarray(new["action"][a:b], np.float64),
                obs=obs,
                model_file=seg.model_xml,
                rewards=success.astype(np.float64),
                dones=dones,
                init_snapshot=seg.snapshot,
                attrs={"executed_actions": np.stack(seg.executed[:n]), "episode": ep},
            )
        )
    return demos


# ---------------------------------------------------------------------------------------------
# the external stage


def train_external(stage, ctx) -> tuple[dict, dict, dict[str, np.ndarray]]:
    """Collect as ``stage`` does, export demos + new episodes; ``(budget, info, new data)``.

    ``info["external"]`` holds ``exports`` (paths), ``next`` (the commands to run) and
    ``unverified`` (what of them could not be checked here). ``ctx``: a ``StageContext``.

    Reads from ``ctx`` (attributes the app sets on the stage context): ``out_dir`` (the
    stage's directory, required), ``train_demos`` (the train split's ``Demo``s; without them
    the exports hold the new episodes only), ``instruction`` (the task's language), ``command``
    (the base run's command line, for the re-audit command), ``run_dir`` and ``stage_name``.

    Raises:
        ValueError: ``ctx`` has no ``out_dir``, or the stage collected nothing.
    """
    from crest_train.datasets.export_lerobot import export_lerobot
    from crest_train.datasets.export_libero import export_libero, libero_file_name

    out_dir = getattr(ctx, "out_dir", None)
    if out_dir is None:
        raise ValueError("algo.finetune=external: the stage context has no out_dir to export to")
    out_dir = Path(out_dir)
    name = getattr(ctx, "stage_name", None) or f"{ctx.round}_{stage.name}"
    recorders: list[RecordingEnv] = []

    def make_env():
        env = RecordingEnv(ctx.make_env())
        recorders.append(env)
        return env

    new, budget = stage.collect(replace(ctx, make_env=make_env, pool=None))  # one recorded env
    if not new or not new["action"].size:
        raise ValueError(f"{name}: the stage collected no episode to export")
    if len(recorders) != 1:
        raise RuntimeError(f"{name}: the stage built {len(recorders)} envs; expected one")
    segments = recorders[0].segments
    keys = tuple(k for k in segments[0].obs[0] if k in (STATE_KEY, ENV_STATE_KEY))
    image_keys = tuple(k for k in segments[0].obs[0] if k.startswith(IMAGE_PREFIX))
    new_demos = recorded_demos(new, segments, f"{name}_new", keys + image_keys)
    train_demos = list(getattr(ctx, "train_demos", None) or [])
    if train_demos and image_keys:
        from crest_train.datasets.export_libero import with_camera_images

        env = ctx.make_env()
        try:
            train_demos = with_camera_images(train_demos, env, image_keys)
        finally:
            env.close()
    train_demos = [_keep_obs(d, keys + image_keys) for d in train_demos]
    demos = train_demos + new_demos
    instruction = getattr(ctx, "instruction", "") or ""

    env_args = recorders[0].recorded_env_args  # the stage closed its env
    libero_path = out_dir / "libero" / libero_file_name(instruction or name)
    export_libero(
        demos,
        libero_path,
        env_args,
        language_instruction=instruction or None,
        arm_qpos_indices=recorders[0].recorded_arm_qpos,
    )
    _write_executed(libero_path, demos)
    lerobot_path = out_dir / "lerobot"
    export_lerobot(demos, lerobot_path, task_description=instruction or None)

    exports = {"libero_hdf5": str(libero_path), "lerobot": str(lerobot_path)}
    next_commands, unverified = next_steps(ctx, name, exports, instruction, env_args)
    n_new = int(new["action"].shape[0])
    info = {
        "new_samples": n_new,
        "export_samples": int(sum(d.length for d in demos)),
        "export_episodes": {"demos": len(train_demos), "new": len(new_demos)},
        "images": list(image_keys),
        "external": {
            "exports": exports,
            "next": next_commands,
            "unverified": unverified,
        },
    }
    if ctx.previous:
        info["external"]["previous_rounds_not_exported"] = int(ctx.previous["action"].shape[0])
    if getattr(stage, "last_resets", None) is not None:
        info["resets"] = stage.last_resets
    out_dir.mkdir(parents=True, exist_ok=True)
    record = {"stage": name, "budget": budget, "info": info}
    (out_dir / EXTERNAL_JSON).write_text(json.dumps(record, indent=2, default=_jsonable))
    (out_dir / "next.sh").write_text(
        "#!/bin/sh\n# "
        + name
        + ": the commands after algo.finetune=external (run them by hand)\n"
        + "\n".join(next_commands)
        + "\n"
    )
    return {**budget, "grad_steps": 0}, info, new


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _keep_obs(demo: Demo, keys: tuple[str, ...]) -> Demo:
    """``demo`` with only the observation ``keys`` (every export episode has the same)."""
    missing = [k for k in keys if k not in demo.obs]
    if missing:
        raise ValueError(f"{demo.name}: lacks {', '.join(missing)} the new episodes have")
    return replace(demo, obs={k: demo.obs[k] for k in keys})


def _write_executed(path: Path, demos: list[Demo]) -> None:
    """Add ``executed_actions`` (the actions stepped; = ``actions`` for demos) to each group."""
    import h5py

    with h5py.File(path, "a") as f:
        for i, demo in enumerate(demos):
            executed = demo.attrs.get("executed_actions", demo.actions)
            f[f"data/demo_{i}"].create_dataset("executed_actions", data=np.asarray(executed))
        f["data"].attrs["actions_are"] = "labels (training targets); executed_actions: stepped"


# ---------------------------------------------------------------------------------------------
# what to run next


def _dataset_name(env_args: dict) -> str:
    """The RLDS dataset name OpenVLA-OFT already knows for this LIBERO suite, else a new one."""
    suite = ((env_args.get("libero") or {}).get("suite") or "").replace("libero_", "")
    if suite in ("spatial", "object", "goal", "10"):
        return f"libero_{suite}_no_noops"
    return "crest_external"


def next_steps(
    ctx, name: str, exports: dict[str, str], instruction: str, env_args: dict
) -> tuple[list[str], list[str]]:
    """The commands after the export, and which of them could not be checked here.

    1. OpenVLA-OFT's RLDS conversion of the LIBERO file (``rlds_dataset_builder``'s LIBERO
       builder, its ``_split_paths`` glob pointed at the export's directory);
    2. OpenVLA-OFT's ``vla-scripts/finetune.py`` (its LIBERO.md recipe) on that dataset;
    3. OpenVLA-OFT's ``vla-scripts/deploy.py`` serving the fine-tuned checkpoint;
    4. the re-audit: the base run's command with ``policy.url`` of the new server, audit only,
       in a run directory of its own (same demos, audit and seed settings: same matched
       states, ``subset_hash`` and noise seeds), then ``python -m crest_train.compare`` of the
       two runs.
    """
    libero_dir = str(Path(exports["libero_hdf5"]).parent)
    out = Path(exports["libero_hdf5"]).parent.parent
    rlds_dir = out / "rlds"
    ckpt_dir = out / "oft_checkpoints"
    dataset = _dataset_name(env_args)
    run_dir = Path(getattr(ctx, "run_dir", None) or out.parent)
    reaudit_dir = run_dir.parent / f"{run_dir.name}.reaudit_{name}"
    base = _reaudit_overrides(getattr(ctx, "command", "") or "")
    q = shlex.quote
    commands = [
        f"# 1. RLDS: in {RLDS_BUILDER_REPO}'s LIBERO builder for {dataset} (its _split_paths "
        f"glob set to {libero_dir}/*.hdf5):",
        f"tfds build --data_dir {q(str(rlds_dir))}",
        f"# 2. fine-tune (in {OFT_REPO}; --vla_path: the OFT checkpoint being hardened):",
        "torchrun --standalone --nnodes 1 --nproc-per-node 8 vla-scripts/finetune.py "
        f"--vla_path <OFT_CHECKPOINT> --data_root_dir {q(str(rlds_dir))} "
        f"--dataset_name {dataset} --run_root_dir {q(str(ckpt_dir))} "
        "--use_l1_regression True --use_diffusion False --use_film False "
        "--num_images_in_input 2 --use_proprio True --batch_size 8 --learning_rate 5e-4 "
        "--image_aug True --lora_rank 32",
        "# 3. serve the fine-tuned checkpoint:",
        "python vla-scripts/deploy.py --pretrained_checkpoint <FINETUNED_CHECKPOINT> "
        "--use_l1_regression True --use_film False --num_images_in_input 2 "
        f"--use_proprio True --center_crop True --unnorm_key {dataset} --port 8778",
        "# 4. re-audit on the same matched states and noise seeds, then compare:",
        " ".join(
            [
                "python -m crest_train",
                *[q(o) for o in base],
                "stages=0",
                f"audit_stage={name}",
                "policy.url=http://127.0.0.1:8778",
                q(f"hydra.run.dir={reaudit_dir}"),
            ]
        ),
        f"python -m crest_train.compare {q(str(run_dir))} {q(str(reaudit_dir))} "
        f"--out {q(str(run_dir.parent / (run_dir.name + '.compare')))}",
    ]
    unverified = [
        "rlds_dataset_builder's LIBERO builder (not read here): the glob it reads, that it "
        "takes the instruction from the file name and turns images by 180 degrees",
        "finetune.py's flags beyond OFT's LIBERO.md recipe (resuming from an OFT checkpoint "
        "rather than openvla/openvla-7b)",
    ]
    if instruction:
        unverified.append(f"the file name carries the instruction: {instruction!r}")
    return commands, unverified


_DROP = (
    "hydra.run.dir=",
    "stages=",
    "algo=",
    "algo.",
    "arms=",
    "+arms",
    "policy.url=",
    "audit_stage=",
    "audit_parent=",
)


def _reaudit_overrides(command: str) -> list[str]:
    """The base run's overrides that fix demos, audit and seeds (stage/arm/url ones dropped).

    ``command``: the base run's command line (``run_info.json``'s ``command``), e.g.
    ``python -m crest_train task=libero_object/0 policy=openvla_oft_remote ...``.
    """
    words = shlex.split(command) if command else []
    while words and not ("=" in words[0] and not words[0].startswith("-")):
        words = words[1:]  # the program and its module
    kept = [w for w in words if "=" in w and not w.startswith(_DROP)]
    return kept or ["<the base run's task, demos, audit and seed overrides>"]
