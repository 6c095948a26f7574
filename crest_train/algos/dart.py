"""DART from CREST resets (Laskey et al. 2017, with the verified set as the reset source).

From verified train-split states, perturbed by the audit's family at a sigma drawn per episode,
the expert acts with Gaussian noise injected into the executed arm actions while its clean
actions are recorded as labels. The labelled states are aggregated with the demos and the policy
is fine-tuned.
"""

from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from crest_train.algos import register_algo
from crest_train.algos.base import Stage, StageContext
from crest_train.audit.perturbations import make_perturbation
from crest_train.audit.seeds import stable_seed


@register_algo("dart")
class DART(Stage):
    """DART stage.

    cfg fields: ``n_episodes``, ``reset_family``, ``reset_sigmas`` (drawn uniformly per
    episode; unit of the family), ``action_noise`` (std on arm action dims, action units),
    ``buffer_steps``, ``finetune_steps``, ``batch_size``, ``lr``.
    """

    def collect(self, ctx: StageContext) -> tuple[dict[str, np.ndarray], dict]:
        """Noisy-expert episodes from perturbed CREST resets, labelled with clean actions."""
        cfg = self.cfg
        env = ctx.make_env()
        perturb = make_perturbation(cfg.reset_family)
        rng = np.random.default_rng(stable_seed(ctx.seed, "dart"))
        parts: dict[str, list[np.ndarray]] = {}
        steps = 0
        episodes = 0
        for ep in tqdm(range(cfg.n_episodes), desc="dart episodes", disable=not ctx.progress):
            if cfg.label_budget and steps >= cfg.label_budget:
                break
            episodes += 1
            cand = ctx.resets[ep % len(ctx.resets)]
            sigma = float(rng.choice(cfg.reset_sigmas))
            env.restore(cand.state)
            if sigma > 0:
                perturb(env, sigma, np.random.default_rng(stable_seed(ctx.seed, ep, "reset")))
            n = self._episode(env, ctx.expert, cand.remaining + cfg.buffer_steps, rng, ep, parts)
            steps += n
        env.close()
        data = {k: np.concatenate(v) for k, v in parts.items()}
        if cfg.label_budget:
            data = {k: v[: cfg.label_budget] for k, v in data.items()}
        n = int(data["action"].shape[0])
        return data, {"env_steps": steps, "expert_labels": n, "episodes": episodes}

    def _episode(self, env, expert, horizon: int, rng, ep: int, parts: dict) -> int:
        expert.reset()
        obs = env.observation()
        rows: dict[str, list[np.ndarray]] = {k: [] for k in obs}
        labels = []
        for _ in range(horizon):
            label = np.asarray(expert.action(env), dtype=np.float64)
            for k, v in obs.items():
                rows[k].append(v)
            labels.append(label)
            executed = label.copy()
            executed[:-1] += rng.normal(0.0, self.cfg.action_noise, size=label.size - 1)
            obs = env.step(np.clip(executed, -1.0, 1.0))
            if env.success():
                break
        n = len(labels)
        for k, v in rows.items():
            parts.setdefault(k, []).append(np.stack(v).astype(np.float32))
        parts.setdefault("action", []).append(np.stack(labels).astype(np.float32))
        parts.setdefault("episode_index", []).append(np.full(n, ep, dtype=np.int64))
        parts.setdefault("frame_index", []).append(np.arange(n, dtype=np.int64))
        return n
