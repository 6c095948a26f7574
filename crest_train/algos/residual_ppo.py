"""The torchrl machinery of the ``residual_rl`` stage (imported lazily: torchrl takes ~8 s).

The env (:class:`ResidualEnv`, a torchrl ``EnvBase``) wraps one simulator: the frozen base policy
gives the base action, the agent's action is a residual, and the executed action is
``clip(base + residual_scale * residual, -1, 1)``. Episodes start at verified train-split states
(cycled in order) perturbed by ``cfg.reset_family`` at the curriculum's current sigma, and last
the state's remaining steps plus ``cfg.buffer_steps`` or until the task predicate fires; the
reward is 1 on that step, else 0. A torchrl ``Collector`` gathers ``rl_frames_per_batch`` frames
per batch; GAE and ``ClipPPOLoss`` update the residual (zero-initialised mean, so training starts
exactly at the frozen policy) and its value net. After each batch the sigma curriculum moves to
the next larger level of ``cfg.reset_sigmas`` when the success rate of the batch's finished
episodes at the current level reaches ``cfg.curriculum_threshold``. No expert labels are used.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from crest_train.algos.base import StageContext, StageResult
from crest_train.policies.residual import (
    OBS_KEYS,
    ResidualNet,
    ResidualPolicy,
    concat_obs,
    mlp_trunk,
)
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.seeds import stable_seed

GAMMA = 0.99
LAMBDA = 0.95
CLIP_EPSILON = 0.2
ENTROPY_COEFF = 1e-3
MAX_GRAD_NORM = 1.0
HIDDEN = 64


class SigmaCurriculum:
    """Reset sigma levels (ascending, the family's unit), advanced on high success.

    A batch is judged by its finished episodes that ran at the current level. The collector
    resets as soon as an episode ends, so the episode in flight at a level change still runs
    at the old level (it counts for that level only).

    Attributes:
        levels: Sorted distinct sigmas.
        threshold: Success rate at the current level that moves to the next level.
        index: Current level's index.
        trace: One dict per batch: ``batch``, ``sigma`` (the level the batch was judged at),
            ``success_rate`` (None when no episode at that level ended), ``episodes``,
            ``advanced``.
    """

    def __init__(self, sigmas, threshold: float):
        self.levels = sorted({float(s) for s in sigmas})
        self.threshold = float(threshold)
        self.index = 0
        self.trace: list[dict] = []

    @property
    def sigma(self) -> float:
        """The current level's sigma."""
        return self.levels[self.index]

    def update(self, batch: int, outcomes: list[tuple[float, bool]]) -> None:
        """Judge one batch from its finished episodes' (sigma, success) and maybe advance."""
        sigma = self.sigma
        here = [ok for s, ok in outcomes if s == sigma]
        rate = float(np.mean(here)) if here else None
        advance = rate is not None and rate >= self.threshold and self.index + 1 < len(self.levels)
        self.index += int(advance)
        self.trace.append(
            {
                "batch": batch,
                "sigma": sigma,
                "success_rate": rate,
                "episodes": len(here),
                "advanced": bool(advance),
            }
        )


class ResidualEnv(EnvBase):
    """One simulator behind the residual action space (torchrl env, batch size ``()``).

    Observation ``"observation"``: float32 (D,), the obs arrays of ``obs_keys`` concatenated.
    Action ``"action"``: float32 (7,), residual units. Reward float32 (1,): 1 on the step the
    task predicate fires, else 0. ``terminated`` on success, ``truncated`` at the horizon
    (the reset state's remaining steps + ``buffer_steps``).

    Attributes:
        outcomes: (sigma, success) of every episode finished since the last ``pop_outcomes``.
        episodes: Episodes started (resets drawn).
    """

    def __init__(self, sim, base, resets, cfg, curriculum: SigmaCurriculum, seed: int, scale):
        super().__init__(device="cpu", batch_size=())
        self.sim, self.base, self.resets, self.cfg = sim, base, list(resets), cfg
        self.curriculum, self.seed, self.scale = curriculum, seed, float(scale)
        self.perturb = PERTURBATIONS.get(cfg.reset_family)
        self.obs_keys, self.outcomes, self.episodes = OBS_KEYS, [], 0
        self._obs = sim.observation()
        self._make_specs(concat_obs(self._obs).shape[-1], sim.action_dim)

    def _make_specs(self, obs_dim: int, action_dim: int) -> None:
        self.observation_spec = Composite(observation=Unbounded((obs_dim,), dtype=torch.float32))
        self.action_spec = Unbounded((action_dim,), dtype=torch.float32)
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        flag = Categorical(2, (1,), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())

    def pop_outcomes(self) -> list[tuple[float, bool]]:
        """The finished episodes' (sigma, success) since the last call, then clears them."""
        out, self.outcomes = self.outcomes, []
        return out

    def _observation(self) -> torch.Tensor:
        return torch.as_tensor(concat_obs(self._obs, self.obs_keys))

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        """Restore the next reset state, perturb it at the curriculum's sigma, reset the base."""
        ep = self.episodes
        self.episodes += 1
        cand = self.resets[ep % len(self.resets)]
        self._sigma, self._t = self.curriculum.sigma, 0
        self._horizon = cand.remaining + self.cfg.buffer_steps
        self.sim.restore(cand.state)
        if self._sigma > 0:
            rng = np.random.default_rng(stable_seed(self.seed, "residual_rl", ep, "reset"))
            self.perturb(self.sim, self._sigma, rng)
        self.base.reset(1)
        self._obs = self.sim.observation()
        flag = torch.zeros(1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": self._observation(),
                "done": flag,
                "terminated": flag.clone(),
                "truncated": flag.clone(),
            },
            batch_size=(),
        )

    def base_action(self) -> np.ndarray:
        """The frozen base policy's action (7,) at the current observation."""
        batch = {k: np.asarray(v, np.float32)[None] for k, v in self._obs.items()}
        return np.asarray(self.base.act(batch)[0], np.float64)

    def _step(self, tensordict) -> TensorDict:
        """Execute ``clip(base + scale * residual, -1, 1)``; reward and flags of the step."""
        residual = tensordict["action"].detach().cpu().numpy().astype(np.float64)
        executed = np.clip(self.base_action() + self.scale * residual, -1.0, 1.0)
        self._obs = self.sim.step(executed)
        self._t += 1
        success = bool(self.sim.success())
        truncated = not success and self._t >= self._horizon
        if success or truncated:
            self.outcomes.append((self._sigma, success))
        return TensorDict(
            {
                "observation": self._observation(),
                "reward": torch.tensor([float(success)], dtype=torch.float32),
                "done": torch.tensor([success or truncated]),
                "terminated": torch.tensor([success]),
                "truncated": torch.tensor([truncated]),
            },
            batch_size=(),
        )

    def _set_seed(self, seed: int | None) -> None:
        """No-op: every draw comes from ``stable_seed(seed, ...)`` generators."""


def _pooled_obs(env, slot: dict, arg) -> dict:
    return env.observation()


def _pooled_reset(env, slot: dict, arg) -> dict:
    state, family, sigma, seed = arg
    env.restore(state)
    if sigma > 0:
        PERTURBATIONS.get(family)(env, sigma, np.random.default_rng(seed))
    return env.observation()


def _pooled_step(env, slot: dict, action: np.ndarray) -> tuple[dict, bool]:
    obs = env.step(action)
    return obs, bool(env.success())


class PooledResidualEnv(EnvBase):
    """:class:`ResidualEnv` over the B envs of an env pool (torchrl env, batch size ``(B,)``).

    The envs live where the run's executor keeps them (this process, worker processes, Ray
    actors); the frozen base policy acts here on the (B, ...) batch of their observations and
    the executed actions step them side by side. Episode ``e`` (numbered in the order the envs
    reset: all B at the start, then each env when its episode ends, in env order) is reset
    ``e % len(resets)`` perturbed with ``stable_seed(seed, "residual_rl", e, "reset")``, as in
    :class:`ResidualEnv`; the rows depend on B (the collector's batches interleave B
    episodes), never on the executor.
    """

    def __init__(self, pool, base, resets, cfg, curriculum: SigmaCurriculum, seed: int, scale):
        n = len(pool)
        super().__init__(device="cpu", batch_size=(n,))
        self.pool, self.base, self.resets, self.cfg = pool, base, list(resets), cfg
        self.curriculum, self.seed, self.scale = curriculum, seed, float(scale)
        self.obs_keys, self.outcomes, self.episodes = OBS_KEYS, [], 0
        first = pool.apply(_pooled_obs, [(0, None)])[0]
        self._obs = [first] * n
        self._sigma, self._t, self._horizon = [0.0] * n, [0] * n, [0] * n
        obs_dim = concat_obs(first).shape[-1]
        self.observation_spec = Composite(
            observation=Unbounded((n, obs_dim), dtype=torch.float32), shape=(n,)
        )
        self.action_spec = Unbounded((n, 7), dtype=torch.float32)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32)
        flag = Categorical(2, (n, 1), dtype=torch.bool)
        self.full_done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,)
        )

    def pop_outcomes(self) -> list[tuple[float, bool]]:
        """The finished episodes' (sigma, success) since the last call, then clears them."""
        out, self.outcomes = self.outcomes, []
        return out

    def _observation(self) -> torch.Tensor:
        return torch.as_tensor(np.stack([concat_obs(o, self.obs_keys) for o in self._obs]))

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        """Reset the envs the ``_reset`` mask names (all without one), in env order."""
        n = len(self.pool)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        ids = list(range(n)) if mask is None else [int(i) for i in torch.nonzero(mask.reshape(n))]
        items = []
        for i in ids:
            ep = self.episodes
            self.episodes += 1
            cand = self.resets[ep % len(self.resets)]
            self._sigma[i], self._t[i] = self.curriculum.sigma, 0
            self._horizon[i] = cand.remaining + self.cfg.buffer_steps
            seed = stable_seed(self.seed, "residual_rl", ep, "reset")
            items.append((i, (cand.state, self.cfg.reset_family, self._sigma[i], seed)))
        for i, obs in zip(ids, self.pool.apply(_pooled_reset, items), strict=True):
            self._obs[i] = obs
        if len(ids) == n:
            self.base.reset(n)
        else:
            self.base.reset_envs(ids)
        flag = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": self._observation(),
                "done": flag,
                "terminated": flag.clone(),
                "truncated": flag.clone(),
            },
            batch_size=(n,),
        )

    def _step(self, tensordict) -> TensorDict:
        """Execute ``clip(base + scale * residual, -1, 1)`` in every env; rewards and flags."""
        n = len(self.pool)
        residual = tensordict["action"].detach().cpu().numpy().astype(np.float64)
        batch = {
            k: np.stack([np.asarray(o[k], np.float32) for o in self._obs]) for k in self._obs[0]
        }
        base = np.asarray(self.base.act(batch), np.float64)
        executed = np.clip(base + self.scale * residual, -1.0, 1.0)
        results = self.pool.apply(_pooled_step, [(i, executed[i]) for i in range(n)])
        success, truncated = [], []
        for i, (obs, ok) in enumerate(results):
            self._obs[i] = obs
            self._t[i] += 1
            cut = not ok and self._t[i] >= self._horizon[i]
            if ok or cut:
                self.outcomes.append((self._sigma[i], ok))
            success.append(ok)
            truncated.append(cut)
        s, tr = torch.tensor(success).reshape(n, 1), torch.tensor(truncated).reshape(n, 1)
        return TensorDict(
            {
                "observation": self._observation(),
                "reward": s.to(torch.float32),
                "done": s | tr,
                "terminated": s,
                "truncated": tr,
            },
            batch_size=(n,),
        )

    def _set_seed(self, seed: int | None) -> None:
        """No-op: every draw comes from ``stable_seed(seed, ...)`` generators."""


def build_actor(net: ResidualNet, action_spec):
    """The torchrl Gaussian actor over residuals around ``net`` (loc, scale)."""
    from torchrl.modules import IndependentNormal, ProbabilisticActor

    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


class ValueNet(nn.Module):
    """State value ``obs (..., D) -> (..., 1)``, standardising with ``net``'s obs stats."""

    def __init__(self, net: ResidualNet, hidden: int = HIDDEN):
        super().__init__()
        self.register_buffer("obs_mean", net.obs_mean.clone())
        self.register_buffer("obs_std", net.obs_std.clone())
        self.body = nn.Sequential(mlp_trunk(net.obs_dim, hidden), nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """V(obs), (..., 1), discounted sparse-success units."""
        return self.body((obs - self.obs_mean) / self.obs_std)


def obs_stats(data: dict[str, np.ndarray], keys=OBS_KEYS) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (D,) of the concatenated demo observations (std floored at 1e-3 -> 1)."""
    x = concat_obs(data, keys).astype(np.float64)
    std = x.std(axis=0)
    return x.mean(axis=0), np.where(std < 1e-3, 1.0, std)


NAME = "residual_rl"
"""The stage's name in every ``stable_seed``."""


def initial_policy(cfg, ctx: StageContext) -> ResidualPolicy:
    """The policy to train: ctx's own if residual (continued, not nested), else a fresh one.

    A fresh residual wraps ``ctx.policy`` as its frozen base, has zero mean, the demos' obs
    stats and scale ``cfg.residual_scale``; its weights are seeded by ``ctx.seed``.
    """
    if isinstance(ctx.policy, ResidualPolicy):
        return ctx.policy
    mean, std = obs_stats(ctx.demo_data)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(stable_seed(ctx.seed, NAME, "init"))
        net = ResidualNet(len(mean), 7, HIDDEN, obs_mean=mean, obs_std=std)
    return ResidualPolicy(ctx.policy, net, cfg.residual_scale)


def make_residual_env(cfg, ctx: StageContext, policy: ResidualPolicy, curriculum):
    """The residual env: over the run's env pool, or over a fresh simulator.

    ``ctx.pool`` set: :class:`PooledResidualEnv` on its envs; else :class:`ResidualEnv` on
    ``ctx.make_env()``.
    """
    if ctx.pool is not None:
        return PooledResidualEnv(
            ctx.pool, policy.base, ctx.resets, cfg, curriculum, ctx.seed, policy.scale
        )
    return ResidualEnv(
        ctx.make_env(), policy.base, ctx.resets, cfg, curriculum, ctx.seed, policy.scale
    )


def train_residual(cfg, ctx: StageContext) -> StageResult:
    """PPO on the residual under a forked, seeded torch RNG; policy, budget and info."""
    policy = initial_policy(cfg, ctx)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(stable_seed(ctx.seed, NAME, "torch"))
        info, budget = _train(cfg, ctx, policy)
    return StageResult(policy, budget, info)


def make_collector(cfg, env: ResidualEnv, actor):
    """A direct torchrl ``Collector``: ``rl_frames`` rounded up to whole batches."""
    from torchrl.collectors import Collector

    fpb = cfg.rl_frames_per_batch
    return Collector(
        env,
        actor,
        frames_per_batch=fpb,
        total_frames=math.ceil(cfg.rl_frames / fpb) * fpb,
        # not recurrent: True/None would add (or warn about) an InitTracker the actor never reads
        auto_register_policy_transforms=False,
    )


def _train(cfg, ctx: StageContext, policy: ResidualPolicy) -> tuple[dict, dict]:
    curriculum = SigmaCurriculum(cfg.reset_sigmas, cfg.curriculum_threshold)
    env = make_residual_env(cfg, ctx, policy, curriculum)
    actor = build_actor(policy.net, env.action_spec)
    loss_module, gae = ppo_loss(actor, ValueNet(policy.net))
    optim = torch.optim.Adam(loss_module.parameters(), lr=cfg.rl_lr)
    collector = make_collector(cfg, env, actor)
    gen = torch.Generator().manual_seed(stable_seed(ctx.seed, NAME, "minibatch"))
    stats = {"frames": 0, "grad_steps": 0, "collect_s": 0.0, "update_s": 0.0}
    losses, outcomes = [], []
    t0 = time.perf_counter()
    for i, batch in enumerate(collector):
        stats["collect_s"] += time.perf_counter() - t0
        stats["frames"] += batch.numel()
        t1 = time.perf_counter()
        losses.append(
            ppo_update(cfg, batch, loss_module, gae, optim, gen, stats, ctx.stage_name or NAME)
        )
        stats["update_s"] += time.perf_counter() - t1
        done = env.pop_outcomes()
        outcomes += done
        curriculum.update(i, done)
        t0 = time.perf_counter()
    collector.shutdown()
    if isinstance(env, ResidualEnv):
        env.sim.close()  # a pool's envs stay the run's
    return _report(stats, losses, outcomes, curriculum)


def ppo_loss(actor, value_net: ValueNet):
    """(ClipPPOLoss, GAE) over the actor and a ValueOperator around ``value_net``."""
    from torchrl.modules import ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    critic = ValueOperator(value_net, in_keys=["observation"])
    gae = GAE(gamma=GAMMA, lmbda=LAMBDA, value_network=critic, average_gae=True)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=CLIP_EPSILON, entropy_coeff=ENTROPY_COEFF)
    return loss, gae


def ppo_update(cfg, batch, loss_module, gae, optim, gen, stats, stage: str = NAME) -> float:
    """GAE on the batch, then ``ppo_epochs`` x minibatch PPO steps; mean total loss.

    Raises:
        NonFiniteLossError: a minibatch's loss is NaN or infinite (one line naming ``stage``,
            the grad step and the loss terms), before that step changes any weight.
    """
    with torch.no_grad():
        gae(batch)
    flat = batch.reshape(-1)
    totals = []
    for _ in range(cfg.ppo_epochs):
        for idx in torch.randperm(flat.numel(), generator=gen).split(cfg.ppo_minibatch):
            out = loss_module(flat[idx])
            loss = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            if not torch.isfinite(loss.detach()):
                _non_finite(stage, stats["grad_steps"] + 1, out)
            optim.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(loss_module.parameters(), MAX_GRAD_NORM)
            optim.step()
            stats["grad_steps"] += 1
            totals.append(float(loss.detach()))
    return float(np.mean(totals))


def _non_finite(stage: str, step: int, out) -> None:
    from crest_train.errors import NonFiniteLossError

    keys = ("loss_objective", "loss_critic", "loss_entropy")
    terms = ", ".join(f"{k}={float(out[k].detach()):.4g}" for k in keys)
    raise NonFiniteLossError(
        f"{stage} PPO: non-finite loss at grad step {step} ({terms}); stopped (check the "
        "data for NaN / inf and lower algo.rl_lr)"
    )


def _report(stats, losses, outcomes, curriculum) -> tuple[dict, dict]:
    """(info, budget) of a finished training run."""
    budget = {
        "env_steps": stats["frames"],
        "expert_labels": 0,
        "grad_steps": stats["grad_steps"],
        "episodes": len(outcomes),
        "successes": int(sum(ok for _, ok in outcomes)),
    }
    info = {
        "curriculum": curriculum.trace,
        "final_sigma": curriculum.sigma,
        "losses": losses,
        "final_loss": losses[-1] if losses else float("nan"),
        "collect_s": stats["collect_s"],
        "update_s": stats["update_s"],
        "frames_per_s": stats["frames"] / max(stats["collect_s"], 1e-9),
    }
    return info, budget
