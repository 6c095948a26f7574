"""Official-start success of a LIBERO BC base: scripted demos -> BC -> held-out official starts.

The cheapest route to the number the run's ``audit.official_starts`` rows give, with the app's
own functions: demos from sampled starts (``generate_demos``, seeds ``0, 1, ...``, the train
split of a run with the same ``demos.seed``), the base trained as ``algos.pretrain.train_base``
trains it (``POLICIES.make`` + ``train_bc``, seed 0, inputs ``observation.state`` +
``observation.environment_state``), then one unperturbed rollout per official initial state
``k`` (``reset(official_seed(k))``, the task's horizon: OFT's 280 steps on libero_object),
run by the audit's ``run_batch`` in this process. No verification, no audit grid.

Run ``python -m scripts.libero_base --task libero_object/0 --demos 50 --bc-steps 6000
--starts 20``. Demos are kept under ``--out`` (``<task>/<expert>/demos_n<N>.hdf5``) and a
later run with more demos of the same expert extends the largest file (demos are
deterministic per seed, so the first N of a longer file are the N-demo file); each run
appends one JSON line to ``<out>/results.jsonl`` and prints one markdown row. Its
``expert_seeds`` is how many sampled starts (seeds ``0..expert_seeds-1``) the expert took to
record the N successful demos: N / ``expert_seeds`` is its success rate from sampled starts.

``--expert`` (demo seed ``s``):

* ``default``: ``make_expert(task)``;
* ``varied``: ``make_varied_expert(task, s)`` (the task's default variation, the expert's own
  seeded variation included: what ``demos.variation=true`` records);
* ``varied<std>``: the same with the basket expert's ``demo_noise`` set to ``std`` (``varied0``:
  the variation without action noise);
* ``noise<std>``: the default expert with seeded Gaussian noise of ``std`` action units on its
  six arm dims (``default_rng([30_000, s])``), nothing else varied.
* ``dart<std>``: the same noisy execution, but the demo's recorded actions are the expert's
  clean actions at the visited states (DART labels), not the executed ones.

Noise is in the executed and recorded action for every kind but ``dart<std>``, so those demos
replay exactly; a ``dart<std>`` file holds BC labels (attr ``labels = "clean"``) and does not
replay.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np

NOISE_STREAM = 30_000
"""First entropy word of the ``noise<std>`` expert's generators."""


class NoisyExpert:
    """An expert whose six arm action dims get seeded Gaussian noise (the returned action).

    Args:
        expert: the wrapped expert (``reset()``, ``action(env)``).
        std: noise standard deviation, action units (1.0 = 5 cm of OSC goal offset).
        seed: the episode's seed; every ``reset`` restarts the same noise stream.
    """

    def __init__(self, expert, std: float, seed: int):
        self.expert, self.std, self.seed = expert, float(std), int(seed)
        self.clean: list[np.ndarray] = []
        self.reset()

    @property
    def phase(self) -> str:
        """The wrapped expert's phase."""
        return self.expert.phase

    def reset(self) -> None:
        """Reset the expert and restart the noise stream."""
        self.expert.reset()
        self._rng = np.random.default_rng([NOISE_STREAM, self.seed])
        self.clean.clear()

    def action(self, env) -> np.ndarray:
        """The expert's action (7,) with noise on dims 0..5, clipped to [-1, 1].

        The clean action is appended to ``self.clean`` (the episode's DART labels).
        """
        action = np.array(self.expert.action(env), dtype=np.float64)
        self.clean.append(action.copy())
        action[:6] = np.clip(action[:6] + self._rng.normal(0.0, self.std, 6), -1.0, 1.0)
        return action


class DartFactory:
    """``expert_for_seed`` of ``dart<std>``: noisy experts whose clean actions relabel demos.

    Only each seed's label list is kept, not its expert: with every seed's expert kept alive a
    200-demo run grew to 19.6 GB and was OOM-killed; with the lists alone it peaked at 4 GB.

    Args:
        task: the task name.
        std: the execution noise, action units.
    """

    def __init__(self, task: str, std: float):
        self.task, self.std = task, float(std)
        self.labels: dict[int, list[np.ndarray]] = {}

    def __call__(self, seed: int) -> NoisyExpert:
        """The noisy default expert of demo seed ``seed``."""
        from crest_train.tasks import make_expert

        expert = NoisyExpert(make_expert(self.task), self.std, seed)
        self.labels[seed] = expert.clean
        return expert

    def relabel(self, demos: list) -> None:
        """Replace each demo's executed actions by its expert's clean actions, in place."""
        for demo in demos:
            clean = np.stack(self.labels[int(demo.attrs["seed"])])
            if clean.shape != demo.actions.shape:
                raise RuntimeError(f"{demo.name}: {clean.shape} labels, {demo.actions.shape}")
            demo.actions = clean
            demo.attrs["labels"] = "clean"


def expert_for_seed(task: str, kind: str):
    """``generate_demos``' ``expert_for_seed`` for ``--expert kind`` (None: the default)."""
    from crest_train.tasks import make_expert

    if kind == "default":
        return None
    from crest_train.tasks.libero.basket import LiberoBasketExpertParams
    from crest_train.tasks.variation import make_varied_expert

    if kind == "varied":
        return lambda s: make_varied_expert(task, s)
    match = re.fullmatch(r"(varied|noise|dart)([0-9.]+)", kind)
    if match and match.group(1) == "dart":
        return DartFactory(task, float(match.group(2)))
    if match and match.group(1) == "varied":
        params = LiberoBasketExpertParams(demo_noise=float(match.group(2)))
        return lambda s: make_varied_expert(task, s, params=params)
    if match:
        std = float(match.group(2))
        return lambda s: NoisyExpert(make_expert(task), std, s)
    raise ValueError(
        f"--expert: unknown kind {kind!r} (default, varied[<std>], noise<std>, dart<std>)"
    )


def demos_for(task: str, kind: str, n: int, out: Path, make_env) -> tuple[list, float]:
    """The first ``n`` demos (seeds 0, 1, ...) of ``kind``, from ``out`` or generated.

    Returns:
        (the demos, wall seconds spent generating here).
    """
    from crest_train.datasets.generate import generate_demos
    from crest_train.datasets.robomimic_hdf5 import read_demos, write_demos
    from crest_train.tasks import make_expert

    folder = out / task.replace("/", "_") / kind
    folder.mkdir(parents=True, exist_ok=True)
    files = sorted(folder.glob("demos_n*.hdf5"), key=lambda p: int(p.stem.removeprefix("demos_n")))
    have = read_demos(files[-1]) if files else []
    if len(have) >= n:
        return have[:n], 0.0
    t0 = time.perf_counter()
    seed = int(have[-1].attrs["seed"]) + 1 if have else 0
    factory = expert_for_seed(task, kind)
    more = generate_demos(
        make_env, make_expert(task), n - len(have), seed, progress=False, expert_for_seed=factory
    )
    if isinstance(factory, DartFactory):
        factory.relabel(more)
    for i, demo in enumerate(more):
        demo.name = f"demo_{len(have) + i}"
    demos = have + more
    env = make_env()
    write_demos(folder / f"demos_n{len(demos)}.hdf5", env.env_args(), demos)
    env.close()
    return demos, time.perf_counter() - t0


def train(demos: list, steps: int, overrides: dict, batch_size: int, lr: float | None, seed: int):
    """The BC base, as ``train_base`` trains it; (policy, wall seconds)."""
    from crest_train.datasets.generate import bc_arrays
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc

    t0 = time.perf_counter()
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = POLICIES.make("crest_mlp", data=data, seed=seed, **overrides)
    train_bc(policy, data, steps=steps, batch_size=batch_size, seed=seed, lr=lr, progress=False)
    return policy, time.perf_counter() - t0


def official_success(policy, make_env, starts: int, n_envs: int) -> tuple[list[bool], float]:
    """Success of ``policy`` from official starts ``0..starts-1``; (per start, wall seconds)."""
    from crest_train.audit.auditor import official_start_jobs
    from crest_train.audit.rollout import run_batch
    from crest_train.envs.libero_env import official_seed
    from crest_train.states.verified import official_starts

    t0 = time.perf_counter()
    envs = [make_env() for _ in range(n_envs)]
    snaps = official_starts(envs[0], starts, official_seed(0))
    jobs = official_start_jobs(snaps, envs[0].task, envs[0].horizon, "0_base", "bc")
    ok: list[bool] = []
    for i in range(0, len(jobs), n_envs):
        outs = run_batch(envs, policy, jobs[i : i + n_envs])
        bad = [o["error"] for o in outs if o["status"] != "ok"]
        if bad:
            raise RuntimeError(f"rollout errors: {bad}")
        ok += [bool(o["success"]) for o in outs]
    for env in envs:
        env.close()
    return ok, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    import torch

    from crest_train.taskrun import make_task_env

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="libero_object/0")
    parser.add_argument(
        "--expert", default="default", help="default, varied[<std>], noise<std> or dart<std>"
    )
    parser.add_argument("--demos", type=int, default=50, help="train demos (seeds 0, 1, ...)")
    parser.add_argument("--bc-steps", type=int, default=6000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--overrides", default="{}", help="crest_mlp config overrides (JSON)")
    parser.add_argument("--seed", type=int, default=0, help="BC seed (the run's seed)")
    parser.add_argument("--starts", type=int, default=20, help="official starts 0..N-1")
    parser.add_argument("--n-envs", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("outputs/libero_base"))
    parser.add_argument("--tag", default="", help="a label for the row")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    def make_env():
        return make_task_env(args.task, 0)

    t0 = time.perf_counter()
    demos, demo_s = demos_for(args.task, args.expert, args.demos, args.out, make_env)
    overrides = json.loads(args.overrides)
    policy, bc_s = train(demos, args.bc_steps, overrides, args.batch_size, args.lr, args.seed)
    ok, eval_s = official_success(policy, make_env, args.starts, args.n_envs)
    record = {
        "task": args.task,
        "expert": args.expert,
        "demos": args.demos,
        "frames": int(sum(d.length for d in demos)),
        "expert_seeds": int(demos[-1].attrs["seed"]) + 1,
        "bc_steps": args.bc_steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "overrides": overrides,
        "seed": args.seed,
        "starts": args.starts,
        "success": int(sum(ok)),
        "failed_starts": [k for k, s in enumerate(ok) if not s],
        "demo_gen_s": round(demo_s, 1),
        "bc_s": round(bc_s, 1),
        "eval_s": round(eval_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "tag": args.tag,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "results.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")
    print(json.dumps(record))
    print(
        f"| {args.task} | {args.expert} | {args.demos} | {args.bc_steps} | {overrides or '-'} "
        f"| {sum(ok)}/{len(ok)} | {args.demos}/{record['expert_seeds']} "
        f"| {demo_s:.0f} / {bc_s:.0f} / {eval_s:.0f} s |"
    )


if __name__ == "__main__":
    main()
