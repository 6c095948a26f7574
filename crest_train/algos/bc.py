"""``bc``: more behaviour cloning on more clean expert demos (the control arm).

Fresh demos from the task's own seeded starts (seeds disjoint from the run's demo, audit and
official-start seeds), collected until the label budget is spent, aggregated with the demos,
fine-tuned with the same gradient budget as every other stage. It answers: how much of an
intervention's gain is just more data?
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from crest_train.algos import ALGOS
from crest_train.algos.base import Stage, StageContext
from crest_train.config import AlgoConfig, check

BC_SEED_OFFSET = 200_000
"""Demo seeds of the bc arm start here (the run's demos use 0.., official starts 100000..)."""


@dataclass
class BCConfig(AlgoConfig):
    """The bc control arm's fields (the shared ones; it needs the scripted expert)."""

    name: str = "bc"

    def __post_init__(self) -> None:
        super().__post_init__()
        check(
            self.expert == "scripted",
            "algo.expert",
            "bc records fresh demos from new starts: it needs the scripted expert",
        )


@ALGOS.register("bc")
class BC(Stage):
    """The bc control arm.

    Collects clean expert demos from ``reset(seed)`` until ``label_budget`` labels (or
    ``n_episodes`` episodes when the budget is 0).
    """

    name = "bc"
    config = BCConfig

    def collect(self, ctx: StageContext) -> tuple[dict[str, np.ndarray], dict]:
        """Clean expert episodes from fresh seeded starts, cut at the label budget."""
        from crest_train.datasets.generate import bc_arrays, record_expert_demo
        from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY

        cfg = self.cfg
        env = ctx.make_env()
        demos, labels, seed = [], 0, BC_SEED_OFFSET + ctx.seed
        bar = tqdm(desc="bc demos", disable=not ctx.progress, leave=False)
        while self._more(len(demos), labels):
            demo = record_expert_demo(env, ctx.expert, seed, f"bc_{seed}")
            seed += 1
            if demo is None:
                continue
            demos.append(demo)
            labels += demo.length
            bar.update(1)
        bar.close()
        env.close()
        data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
        if cfg.label_budget:
            data = {k: v[: cfg.label_budget] for k, v in data.items()}
        n = int(data["action"].shape[0])
        return data, {"env_steps": n, "expert_labels": n, "episodes": len(demos)}

    def _more(self, episodes: int, labels: int) -> bool:
        if self.cfg.label_budget:
            return labels < self.cfg.label_budget
        return episodes < self.cfg.n_episodes
