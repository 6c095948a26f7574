"""The shared episode loop of the stages that act from CREST resets (DART, DAgger, filtered BC).

Episode i starts at reset i of a :class:`~crest_train.states.reset_source.ResetSource` built from
the config: a verified train-split state (cycled in order, or drawn toward the parent audit's
fragile cells with ``cfg.fragility_weighted``), perturbed by ``cfg.reset_family`` at a sigma
drawn from ``cfg.reset_sigma_dist`` (default ``choice`` over ``cfg.reset_sigmas``) with seed
``stable_seed(ctx.seed, i, "reset")``. It runs for the state's remaining steps plus
``cfg.buffer_steps`` or until the predicate fires. At every step a subclass chooses the executed
action and the recorded label; at the end it decides whether the episode is kept. All draws come
from ``stable_seed(ctx.seed, ...)`` generators; the sigma is drawn from the stage's own stream,
the one its action noise comes from, in the same order as before the reset source existed, so
default configs give the same episodes bitwise. The resets actually run are recorded in
``last_resets`` (state_id, sigma, seed, ...), which ``Stage.train`` puts in the info.

Rows hold the observation keys of ``ctx.demo_data`` (the policy's inputs, so the new data
concatenates with the demos'; every key of the env's observation when the demo data has none):
state keys float32 (N, D), camera images ``observation.images.<camera>`` uint8 (N, H, W, 3) as
the env given by ``ctx.make_env`` renders them (the task's cameras: the images the policy sees).
The env renders its cameras only when something reads them: the rows (the demo data holds an
image key), the acting policy (DAgger's and filtered BC's, when its inputs hold one), or the
exports of ``algo.finetune=external``; otherwise its ``cameras`` are switched off for the
collection (``taskrun.images_off``'s way: the same physics, no renders).
"""

from __future__ import annotations

import numpy as np
from tqdm.auto import tqdm

from crest_train import faults
from crest_train.algos.base import Stage, StageContext
from crest_train.states.reset_source import source_from_cfg
from crest_train.states.seeds import stable_seed

IMAGE_PREFIX = "observation.images."
"""Camera image keys: ``observation.images.<camera>``, uint8 (H, W, 3) per frame."""


class ResetStage(Stage):
    """A stage whose data are episodes from perturbed CREST resets.

    Subclasses override :meth:`step_action` (executed action, label) and may override
    :meth:`keep` (whether a finished episode enters the data).
    """

    def step_action(self, ctx: StageContext, env, obs: dict, rng) -> tuple[np.ndarray, np.ndarray]:
        """(executed action (7,), label (7,)) at the env's current state."""
        raise NotImplementedError

    def keep(self, success: bool) -> bool:
        """Whether a finished episode is added to the data (all, by default)."""
        return True

    def collect(self, ctx: StageContext) -> tuple[dict[str, np.ndarray], dict]:
        """Episodes from perturbed resets until ``n_episodes`` or the label budget is spent."""
        cfg = self.cfg
        env = ctx.make_env()
        self._keys = self.row_keys(ctx)
        if getattr(env, "cameras", ()) and not self._reads_images(ctx):
            env.cameras = ()  # no row, policy or export reads them: same physics, no renders
        source = source_from_cfg(cfg, ctx.resets, ctx.seed, ctx.fragility)
        rng = np.random.default_rng(stable_seed(ctx.seed, self.name))
        self.last_resets = []
        parts: dict[str, list[np.ndarray]] = {}
        steps = episodes = successes = kept = labels = 0
        for ep in tqdm(
            range(cfg.n_episodes), desc=f"{self.name} episodes", disable=not ctx.progress
        ):
            if cfg.label_budget and labels >= cfg.label_budget:
                break
            episodes += 1
            spec = source.spec(ep, rng)  # sigma from the stage's stream (pre-source order)
            source.apply(env, spec)
            self.last_resets.append(spec.record())
            cand = source.resets[spec.candidate]
            if hasattr(ctx.expert, "start"):  # a demo-tracking labeller follows the state's demo
                ctx.expert.start(cand)
            ctx.expert.reset()
            self.start_episode(ctx)
            rows, success = self._episode(ctx, env, cand.remaining + cfg.buffer_steps, rng)
            steps += len(rows["action"])
            successes += int(success)
            if self.keep(success):
                kept += 1
                labels += len(rows["action"])
                self._append(parts, rows, ep)
            faults.point("collect.episode")
        env.close()
        if not parts:
            return {}, {"env_steps": steps, "expert_labels": 0, "episodes": episodes}
        data = {k: np.concatenate(v) for k, v in parts.items()}
        if cfg.label_budget:
            data = {k: v[: cfg.label_budget] for k, v in data.items()}
        budget = {
            "env_steps": steps,
            "expert_labels": int(data["action"].shape[0]) if self.expert_labels else 0,
            "episodes": episodes,
            "successes": successes,
            "kept_episodes": kept,
        }
        return data, budget

    last_resets: list[dict] | None = None
    """The resets of the episodes the last ``collect`` ran (``ResetSpec.record`` dicts)."""

    expert_labels = True
    """Whether the recorded labels are the expert's (False: the policy's own actions)."""

    def start_episode(self, ctx: StageContext) -> None:
        """Hook at each episode start (after the expert's reset)."""

    @staticmethod
    def row_keys(ctx: StageContext) -> tuple[str, ...] | None:
        """The observation keys the rows keep: the demo data's (None: every key observed)."""
        keys = tuple(k for k in (ctx.demo_data or {}) if k.startswith("observation."))
        return keys or None

    _keys: tuple[str, ...] | None = None

    policy_acts = False
    """Whether ``ctx.policy`` acts on the observations (DAgger, filtered BC; DART: the expert)."""

    def _reads_images(self, ctx: StageContext) -> bool:
        """Whether the collection reads camera images.

        True for ``algo.finetune=external`` (the exports carry them), when the rows keep an
        image key, or when the acting policy reads images (its ``config.input_features`` has
        one, or it has no LeRobot config to tell: a remote policy).
        """
        if getattr(self.cfg, "finetune", "inprocess") == "external" or self._keys is None:
            return True
        if any(k.startswith(IMAGE_PREFIX) for k in self._keys):
            return True
        if not self.policy_acts or ctx.policy is None:
            return False
        features = getattr(getattr(ctx.policy, "config", None), "input_features", None)
        return features is None or any(k.startswith(IMAGE_PREFIX) for k in features)

    def _episode(self, ctx, env, horizon: int, rng) -> tuple[dict, bool]:
        obs = env.observation()
        keys = self._keys if self._keys is not None else tuple(obs)
        missing = [k for k in keys if k not in obs]
        if missing:
            raise ValueError(
                f"{self.name}: the stage env observes no {', '.join(missing)}, which the demo "
                f"data (the policy's inputs) has; it observes {', '.join(obs)} (task.cameras?)"
            )
        rows: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        rows["action"] = []
        success = False
        for _ in range(horizon):
            executed, label = self.step_action(ctx, env, obs, rng)
            for k in keys:
                rows[k].append(obs[k])
            rows["action"].append(label)
            obs = env.step(np.clip(executed, -1.0, 1.0))
            if env.success():
                success = True
                break
        return rows, success

    @staticmethod
    def _append(parts: dict, rows: dict, ep: int) -> None:
        """Add an episode's rows: images uint8 (T, H, W, 3), every other key float32 (T, D)."""
        n = len(rows["action"])
        for k, v in rows.items():
            dtype = np.uint8 if k.startswith(IMAGE_PREFIX) else np.float32
            parts.setdefault(k, []).append(np.stack(v).astype(dtype))
        parts.setdefault("episode_index", []).append(np.full(n, ep, dtype=np.int64))
        parts.setdefault("frame_index", []).append(np.arange(n, dtype=np.int64))
