"""The shared episode loop of the stages that act from CREST resets (DART, DAgger, filtered BC).

Episode i starts at reset i of a :class:`~crest_train.states.reset_source.ResetSource` built from
the config: a verified train-split state (cycled in order, or drawn toward the parent audit's
fragile cells with ``cfg.fragility_weighted``), perturbed by ``cfg.reset_family`` at a sigma
drawn from ``cfg.reset_sigma_dist`` (default ``choice`` over ``cfg.reset_sigmas``) with seed
``stable_seed(ctx.seed, i, "reset")``. It runs for the state's remaining steps plus
``cfg.buffer_steps`` or until the predicate fires. At every step a subclass's ``step_rule``
chooses the executed action and the recorded label; at the end ``keep`` decides whether the
episode is kept. Every draw of episode i comes from its own generators (its reset's sigma and
perturbation seeds, and ``stable_seed(ctx.seed, name, i)`` for the rule's noise), so episodes
run side by side in the env pool (``ctx.pool``: the run's executor, env workers included) and
give the same data on every executor and every batch size (a learner that acts, DAgger's or
filtered BC's, sees the batch of the pool's envs, so its data is the same for the same
``audit.n_envs``). The resets actually run are recorded in ``last_resets`` (state_id, sigma,
seed, ...), which ``Stage.train`` puts in the info.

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

import copy
import uuid
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from crest_train import faults
from crest_train.algos.base import Stage, StageContext
from crest_train.audit.executor import InProcessEnvs
from crest_train.states.candidates import Candidate
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.reset_source import source_from_cfg
from crest_train.states.seeds import stable_seed

IMAGE_PREFIX = "observation.images."
"""Camera image keys: ``observation.images.<camera>``, uint8 (H, W, 3) per frame."""


class ResetStage(Stage):
    """A stage whose data are episodes from perturbed CREST resets.

    Subclasses give :meth:`step_rule` (executed action, label at a step, run beside the env:
    in an env worker under ``audit.executor=process``/``ray``) with its :meth:`rule_params`, and
    may override :meth:`keep` (whether a finished episode enters the data).
    """

    @staticmethod
    def step_rule(env, expert, learner, rng, params: dict) -> tuple[np.ndarray, np.ndarray]:
        """(executed action (7,), label (7,)) at the env's current state.

        Args:
            env: the episode's env (the expert reads it).
            expert: the episode's labeller (``reset()``, ``action(env) -> (7,)``).
            learner: the policy's action (7,) at this step when :attr:`policy_acts`, else None.
            rng: the episode's generator (``stable_seed(stage seed, name, episode)``).
            params: :meth:`rule_params` (plain values: it travels to the env workers).
        """
        raise NotImplementedError

    def rule_params(self, ctx: StageContext) -> dict:
        """The values :meth:`step_rule` reads (e.g. the action noise, DAgger's beta)."""
        return {}

    def keep(self, success: bool) -> bool:
        """Whether a finished episode is added to the data (all, by default)."""
        return True

    def collect(self, ctx: StageContext) -> tuple[dict[str, np.ndarray], dict]:
        """Episodes from perturbed resets until ``n_episodes`` or the label budget is spent.

        Episodes run in lockstep batches of the pool's envs (``ctx.pool``; without one, a
        single env of ``ctx.make_env``). Episode ``i`` draws only from its own generators
        (its reset's, and ``stable_seed(ctx.seed, name, i)`` for the step rule), so its rows
        depend on neither the batch nor the executor; the episodes are counted in order and
        the label budget is checked before each, as one after the other would: a batch's
        episodes past the budget are run and dropped.
        """
        cfg = self.cfg
        own = ctx.pool is None
        pool = InProcessEnvs([ctx.make_env()], owns=True) if own else ctx.pool
        self._keys = self.row_keys(ctx)
        source = source_from_cfg(cfg, ctx.resets, ctx.seed, ctx.fragility)
        self.last_resets = []
        parts: dict[str, list[np.ndarray]] = {}
        steps = episodes = successes = kept = labels = 0
        expert = _Shipped(ctx.expert)
        bar = tqdm(total=cfg.n_episodes, desc=f"{self.name} episodes", disable=not ctx.progress)
        try:
            for b0 in range(0, cfg.n_episodes, len(pool)):
                if cfg.label_budget and labels >= cfg.label_budget:
                    break
                eps = list(range(b0, min(b0 + len(pool), cfg.n_episodes)))
                specs = [source.spec(ep) for ep in eps]
                results = self._run_batch(ctx, pool, source, eps, specs, expert)
                for spec, (rows, success) in zip(specs, results, strict=True):
                    if cfg.label_budget and labels >= cfg.label_budget:
                        break
                    episodes += 1
                    self.last_resets.append(spec.record())
                    steps += len(rows["action"])
                    successes += int(success)
                    if self.keep(success):
                        kept += 1
                        labels += len(rows["action"])
                        self._append(parts, rows, spec.index)
                    bar.update(1)
                    faults.point("collect.episode")
        finally:
            bar.close()
            if own:
                pool.close()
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

    def _run_batch(self, ctx, pool, source, eps, specs, expert) -> list[tuple[dict, bool]]:
        """Episodes ``eps`` on envs 0..n-1 of ``pool``; (rows, success) per episode, in order.

        Without a learner each episode runs whole in its env's worker (one call); with one,
        the policy acts here on the (n, ...) batch at every step and the envs step there.
        """
        from crest_train.audit.rollout import stack_obs

        n, acts = len(eps), self.policy_acts and ctx.policy is not None
        params, images = self.rule_params(ctx), self._reads_images(ctx)
        args = []
        for env_id, (ep, spec) in enumerate(zip(eps, specs, strict=True)):
            cand = source.resets[spec.candidate]
            args.append(
                _EpisodeArg(
                    cand=cand,
                    family=source.family,
                    sigma=spec.sigma,
                    perturb_seed=spec.seed,
                    horizon=cand.remaining + self.cfg.buffer_steps,
                    seed=stable_seed(ctx.seed, self.name, ep),
                    keys=self._keys,
                    images=images,
                    rule=type(self).step_rule,
                    params=params,
                    expert=expert.to(pool, env_id),
                    stepwise=acts,
                    name=self.name,
                )
            )
        try:
            replies = pool.apply(_episode_start, list(enumerate(args)))
        except BaseException:
            expert.lost()
            raise
        out: list = [None] * n
        obs: list = [None] * n
        for i, (kind, value) in enumerate(replies):
            if kind == "done":
                out[i] = value
            else:
                obs[i] = value
        if acts:
            ctx.policy.reset(n)
        alive = [i for i in range(n) if out[i] is None]
        template = next((o for o in obs if o is not None), None)
        while alive:
            batch = stack_obs([o if o is not None else template for o in obs])
            actions = np.asarray(ctx.policy.act(batch), dtype=np.float64)
            try:
                replies = pool.apply(_episode_step, [(i, actions[i]) for i in alive])
            except BaseException:
                expert.lost()
                raise
            for i, (kind, value) in zip(alive, replies, strict=True):
                if kind == "done":
                    out[i] = value
                else:
                    obs[i] = value
            alive = [i for i in alive if out[i] is None]
        return out

    last_resets: list[dict] | None = None
    """The resets of the episodes the last ``collect`` ran (``ResetSpec.record`` dicts)."""

    expert_labels = True
    """Whether the recorded labels are the expert's (False: the policy's own actions)."""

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

    @staticmethod
    def _append(parts: dict, rows: dict, ep: int) -> None:
        """Add an episode's rows (``_stacked``'s arrays) with its episode and frame indices."""
        n = len(rows["action"])
        for k, v in rows.items():
            parts.setdefault(k, []).append(v)
        parts.setdefault("episode_index", []).append(np.full(n, ep, dtype=np.int64))
        parts.setdefault("frame_index", []).append(np.arange(n, dtype=np.int64))


class _Shipped:
    """The stage's labeller, sent to each env's worker once per stage (kept in its slot).

    A copy per env: labellers hold per-episode state (a scripted expert's phase, the tracked
    demo), and episodes of one batch run side by side.
    """

    def __init__(self, expert):
        self.expert, self.token = expert, uuid.uuid4().hex
        self._sent: set[tuple[int, int]] = set()

    def to(self, pool, env_id: int) -> tuple[str, object]:
        """(token, labeller or None when the env already holds this stage's)."""
        key = (id(pool), env_id)
        if key in self._sent:
            return self.token, None
        self._sent.add(key)
        return self.token, self.expert

    def lost(self) -> None:
        """A call failed (a worker may have restarted): send the labeller again next time."""
        self._sent.clear()


@dataclass(frozen=True)
class _EpisodeArg:
    """What an env's worker needs to run one collection episode (all of it pickles)."""

    cand: Candidate
    family: str
    sigma: float
    perturb_seed: int
    horizon: int
    seed: int
    keys: tuple[str, ...] | None
    images: bool
    rule: object
    params: dict
    expert: tuple[str, object]
    stepwise: bool
    name: str


@dataclass
class _Episode:
    """An episode in progress, kept in its env's slot between steps."""

    arg: _EpisodeArg
    expert: object
    rng: np.random.Generator
    obs: dict
    keys: tuple[str, ...]
    rows: dict
    cameras: tuple = ()
    t: int = 0


def _labeller(slot: dict, shipped: tuple[str, object]):
    token, expert = shipped
    if expert is not None:
        slot["labeller"] = (token, copy.deepcopy(expert))
    held = slot.get("labeller")
    if held is None or held[0] != token:
        raise RuntimeError("collection: the env's worker holds no labeller of this stage")
    return held[1]


def _episode_start(env, slot: dict, arg: _EpisodeArg) -> tuple[str, object]:
    """Reset, perturb and start episode ``arg`` on ``env``; a learner-free one runs to its end.

    Returns:
        ``("obs", observation)`` (the learner acts next) or ``("done", (rows, success))``.
    """
    expert = _labeller(slot, arg.expert)
    cameras = getattr(env, "cameras", ())
    if cameras and not arg.images:
        env.cameras = ()  # nothing reads them: same physics, no renders
    try:
        env.restore(arg.cand.state)
        if arg.sigma > 0:
            PERTURBATIONS.get(arg.family)(env, arg.sigma, np.random.default_rng(arg.perturb_seed))
        if hasattr(expert, "start"):  # a demo-tracking labeller follows the state's demo
            expert.start(arg.cand)
        expert.reset()
        obs = env.observation()
        keys = arg.keys if arg.keys is not None else tuple(obs)
        missing = [k for k in keys if k not in obs]
        if missing:
            raise ValueError(
                f"{arg.name}: the stage env observes no {', '.join(missing)}, which the demo "
                f"data (the policy's inputs) has; it observes {', '.join(obs)} (task.cameras?)"
            )
    except BaseException:
        env.cameras = cameras
        raise
    rows: dict = {k: [] for k in keys}
    rows["action"] = []
    rng = np.random.default_rng(arg.seed)
    slot["episode"] = _Episode(arg, expert, rng, obs, keys, rows, cameras)
    if arg.stepwise:
        return "obs", obs
    while True:
        kind, value = _episode_step(env, slot, None)
        if kind == "done":
            return kind, value


def _episode_step(env, slot: dict, learner) -> tuple[str, object]:
    """One step of the env's episode: the rule's executed action and label, then the step."""
    e: _Episode = slot["episode"]
    try:
        executed, label = e.arg.rule(env, e.expert, learner, e.rng, e.arg.params)
        for k in e.keys:
            e.rows[k].append(e.obs[k])
        e.rows["action"].append(np.asarray(label, dtype=np.float64))
        e.obs = env.step(np.clip(executed, -1.0, 1.0))
        e.t += 1
        success = bool(env.success())
    except BaseException:
        env.cameras = e.cameras
        raise
    if not success and e.t < e.arg.horizon:
        return "obs", e.obs
    env.cameras = e.cameras
    del slot["episode"]
    return "done", (_stacked(e.rows), success)


def _stacked(rows: dict) -> dict[str, np.ndarray]:
    """An episode's rows as arrays: images uint8 (T, H, W, 3), every other key float32 (T, D)."""
    return {
        k: np.stack(v).astype(np.uint8 if k.startswith(IMAGE_PREFIX) else np.float32)
        for k, v in rows.items()
    }
