"""The reset source: verified train-split states x perturbed neighbourhoods, with seeds recorded.

A :class:`ResetSource` turns the verified states of the TRAIN split into an indexed stream of
resets. Reset ``i`` is a :class:`ResetSpec`: a state (cycled in order, or drawn by weight, e.g.
toward the audit's fragile (task, phase) cells, :func:`fragility_weights`), a sigma drawn from a
registered sigma distribution (:func:`make_sigma_dist`, in the family's unit: rad for
``robot_joint``) and the perturbation seed ``stable_seed(seed, i, "reset")``. The same
``(resets, family, sigma_dist, seed, weights)`` give the same specs bitwise in any process.

It is usable as a dataset of specs (``len``, ``[]``, :meth:`ResetSource.specs`), as a torchrl
``TensorDictReplayBuffer`` (:meth:`ResetSource.to_replay_buffer`) and as JSON records
(:meth:`ResetSource.to_records`); :meth:`ResetSource.apply` restores and perturbs an env for a
spec or a sampled buffer row.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.candidates import Candidate
from crest_train.states.ids import row_task
from crest_train.states.perturbations import make_perturbation
from crest_train.states.seeds import stable_seed

# ---------------------------------------------------------------------------------------------
# sigma distributions


class SigmaDist:
    """A distribution over the perturbation scale sigma (the family's unit: rad for robot_joint).

    Attributes:
        name: the registry name.
        low: smallest sigma it can draw.
        high: largest sigma it can draw.
    """

    name = "sigma_dist"
    low: float = 0.0
    high: float = 0.0

    def sample(self, rng: np.random.Generator) -> float:
        """One sigma drawn from ``rng`` (the family's unit)."""
        raise NotImplementedError

    def params(self) -> dict:
        """The distribution's parameters (for records)."""
        raise NotImplementedError


_DISTS: dict[str, Callable[..., SigmaDist]] = {}


def register_sigma_dist(name: str) -> Callable[[type[SigmaDist]], type[SigmaDist]]:
    """Class decorator registering a :class:`SigmaDist` under ``name``."""

    def deco(cls: type[SigmaDist]) -> type[SigmaDist]:
        if name in _DISTS:
            raise ValueError(f"sigma distribution '{name}' registered twice")
        cls.name = name
        _DISTS[name] = cls
        return cls

    return deco


def known_sigma_dists() -> list[str]:
    """Sorted registered sigma-distribution names."""
    return sorted(_DISTS)


def make_sigma_dist(name: str, **params) -> SigmaDist:
    """The sigma distribution ``name`` with ``params``; an unknown name lists the known ones.

    Raises:
        ValueError: unknown name, or parameters outside the distribution's domain.
    """
    if name not in _DISTS:
        raise ValueError(
            f"unknown sigma distribution '{name}'; known: {', '.join(known_sigma_dists())}"
        )
    return _DISTS[name](**params)


@register_sigma_dist("choice")
@dataclass(frozen=True)
class ChoiceSigma(SigmaDist):
    """Uniform over a list of sigmas: ``float(rng.choice(values))`` (the pre-source DART draw).

    Attributes:
        values: the sigmas (>= 0, the family's unit), duplicates weigh more.
    """

    values: tuple[float, ...]

    def __init__(self, values: Sequence[float]):
        vals = tuple(float(v) for v in values)
        if not vals or any(not v >= 0 for v in vals):
            raise ValueError(f"choice: values must be non-empty and >= 0, got {list(vals)}")
        object.__setattr__(self, "values", vals)

    @property
    def low(self) -> float:  # type: ignore[override]
        """Smallest value."""
        return min(self.values)

    @property
    def high(self) -> float:  # type: ignore[override]
        """Largest value."""
        return max(self.values)

    def sample(self, rng: np.random.Generator) -> float:
        """One of ``values``, uniformly (one ``rng.choice`` call)."""
        return float(rng.choice(list(self.values)))

    def params(self) -> dict:
        """``{"values": [...]}``."""
        return {"values": list(self.values)}


def _check_range(name: str, low: float, high: float, positive: bool = False) -> None:
    ok = (low > 0 if positive else low >= 0) and low <= high and math.isfinite(high)
    if not ok:
        need = "0 < low <= high" if positive else "0 <= low <= high"
        raise ValueError(f"{name}: need {need}, got low={low}, high={high}")


@register_sigma_dist("uniform")
@dataclass(frozen=True)
class UniformSigma(SigmaDist):
    """sigma ~ U[low, high) (one ``rng.uniform`` call; the family's unit).

    Attributes:
        low: lower bound, >= 0.
        high: upper bound, >= low (low == high gives the constant low).
    """

    low: float = 0.0
    high: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))
        _check_range("uniform", self.low, self.high)

    def sample(self, rng: np.random.Generator) -> float:
        """One draw in [low, high)."""
        return float(rng.uniform(self.low, self.high))

    def params(self) -> dict:
        """``{"low": .., "high": ..}``."""
        return {"low": self.low, "high": self.high}


@register_sigma_dist("log_uniform")
@dataclass(frozen=True)
class LogUniformSigma(SigmaDist):
    """sigma = 0 with probability ``p_zero``, else log(sigma) ~ U[log low, log high).

    Every draw consumes two numbers of ``rng`` (the zero coin, then the log-uniform), so the
    stream's position does not depend on the outcome.

    Attributes:
        low: lower bound, > 0 (the family's unit).
        high: upper bound, >= low.
        p_zero: probability of an unperturbed reset (sigma exactly 0), in [0, 1].
    """

    low: float = 1e-3
    high: float = 0.1
    p_zero: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))
        _check_range("log_uniform", self.low, self.high, positive=True)
        if not 0.0 <= self.p_zero <= 1.0:
            raise ValueError(f"log_uniform: p_zero is a probability, got {self.p_zero}")

    def sample(self, rng: np.random.Generator) -> float:
        """0.0 with probability ``p_zero``, else a log-uniform draw in [low, high]."""
        coin = rng.random()
        x = float(np.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        return 0.0 if coin < self.p_zero else min(max(x, self.low), self.high)

    def params(self) -> dict:
        """``{"low": .., "high": .., "p_zero": ..}``."""
        return {"low": self.low, "high": self.high, "p_zero": self.p_zero}


def sigma_dist_from_cfg(cfg) -> SigmaDist:
    """The sigma distribution an ``AlgoConfig`` asks for.

    ``choice`` draws from ``cfg.reset_sigmas``; ``uniform`` / ``log_uniform`` over
    ``cfg.reset_sigma_range`` ([low, high], the family's unit).
    """
    if cfg.reset_sigma_dist == "choice":
        return make_sigma_dist("choice", values=cfg.reset_sigmas)
    low, high = (float(v) for v in cfg.reset_sigma_range)
    return make_sigma_dist(cfg.reset_sigma_dist, low=low, high=high)


# ---------------------------------------------------------------------------------------------
# fragility weights


def fragility_key(task: str, phase: float) -> str:
    """The ``"task/phase"`` key of a cell, phase as ``f"{phase:g}"`` (e.g. ``lift/0.5``)."""
    return f"{task}/{float(phase):g}"


def fragility_weights(
    resets: Sequence[Candidate], fragility: dict[str, float], floor: float = 0.1
) -> np.ndarray:
    """Per-reset sampling weights toward the states where the current policy fails.

    weight_j = ``floor`` + failure rate of reset j's ``task/phase`` cell (a cell missing from
    ``fragility`` gets the mean failure rate of the dict, 0 if it is empty), normalised to sum 1.

    Args:
        resets: the verified train states.
        fragility: ``"task/phase"`` -> failure rate in [0, 1] (:func:`fragility_from_rows`).
        floor: weight every state keeps (> 0), so robust cells are still visited.

    Returns:
        float64 array (len(resets),), non-negative, sums to 1.

    Raises:
        ValueError: no resets, floor <= 0, or a rate outside [0, 1].
    """
    if not resets:
        raise ValueError("fragility_weights: no resets")
    if not floor > 0:
        raise ValueError(f"fragility_weights: floor must be > 0, got {floor}")
    bad = {k: v for k, v in fragility.items() if not 0.0 <= float(v) <= 1.0}
    if bad:
        raise ValueError(f"fragility_weights: failure rates must be in [0, 1], got {bad}")
    mean = float(np.mean(list(fragility.values()))) if fragility else 0.0
    rate = np.array(
        [float(fragility.get(fragility_key(c.task, c.phase), mean)) for c in resets],
        dtype=np.float64,
    )
    w = floor + rate
    return w / w.sum()


def fragility_from_rows(rows: Sequence[dict], stage: str, sigma_min: float = 1e-9) -> dict:
    """``"task/phase"`` -> failure rate of ``stage``'s CREST audit rows at sigma > ``sigma_min``.

    Counts rows with ``kind == "crest"``, ``stage == stage``, ``status == "ok"`` (error rows
    are left out, as in the audit's rates) and ``sigma > sigma_min``; the task is the row's
    ``task`` field, else the ``state_id`` prefix; the phase is the row's ``phase``.

    Args:
        rows: audit rows (``rows.jsonl`` dicts).
        stage: the stage whose audit is read (the parent of the stage being trained).
        sigma_min: sigmas at or below it count as clean (family unit).

    Returns:
        ``{"task/phase": failures / rows}`` for every cell with at least one row.
    """
    acc: dict[str, list[int]] = {}
    for r in rows:
        if r.get("kind") != "crest" or r.get("stage") != stage:
            continue
        if r.get("status", "ok") != "ok" or not float(r["sigma"]) > sigma_min:
            continue
        task = row_task(r)
        n_fail = acc.setdefault(fragility_key(task, float(r["phase"])), [0, 0])
        n_fail[0] += not bool(r["success"])
        n_fail[1] += 1
    return {k: f / n for k, (f, n) in acc.items()}


# ---------------------------------------------------------------------------------------------
# the source


@dataclass(frozen=True)
class ResetSpec:
    """One reset: which state, how hard it is perturbed, with which seed.

    Attributes:
        index: the reset's index i in the source.
        candidate: index of the state in the source's ``resets``.
        state_id: the state's ``<task>/<demo>/tau<phase>``.
        task: the state's task.
        phase: the state's tau in [0, 1].
        sigma: perturbation scale (the family's unit: rad for robot_joint); 0 = unperturbed.
        seed: the perturbation generator's seed, ``stable_seed(source seed, i, "reset")``.
    """

    index: int
    candidate: int
    state_id: str
    task: str
    phase: float
    sigma: float
    seed: int

    def record(self) -> dict:
        """The spec as a JSON-ready dict."""
        return asdict(self)


class ResetSource:
    """Verified states x a perturbation family x a sigma distribution, indexed and seeded.

    Reset i takes state ``i % len(resets)`` (``weights`` None) or a draw with probabilities
    ``weights`` from ``default_rng(stable_seed(seed, i, "state"))``; its sigma is drawn from
    ``sigma_dist`` with ``default_rng(stable_seed(seed, i, "sigma"))`` (or a caller's
    generator, see :meth:`spec`); its perturbation seed is ``stable_seed(seed, i, "reset")``.

    Args:
        resets: verified train-split states (never the audit split).
        family: a registered perturbation family name.
        sigma_dist: a :class:`SigmaDist` (:func:`make_sigma_dist`).
        seed: root seed of every draw.
        weights: optional per-reset weights > 0 (e.g. :func:`fragility_weights`); normalised.
    """

    def __init__(
        self,
        resets: Sequence[Candidate],
        family: str,
        sigma_dist: SigmaDist,
        seed: int,
        weights: Sequence[float] | np.ndarray | None = None,
    ):
        if not resets:
            raise ValueError("ResetSource: no reset states")
        self.resets = list(resets)
        self.family = family
        self.perturb = make_perturbation(family)
        self.sigma_dist = sigma_dist
        self.seed = int(seed)
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != (len(self.resets),) or not (w > 0).all():
                raise ValueError(
                    f"ResetSource: weights need shape ({len(self.resets)},) and be > 0 "
                    "(drop a state instead of giving it weight 0)"
                )
            weights = w / w.sum()
        self.weights = weights

    # -- the dataset view ---------------------------------------------------------------------

    def candidate_index(self, i: int) -> int:
        """The state index of reset i (cycled, or drawn by weight)."""
        if self.weights is None:
            return i % len(self.resets)
        rng = np.random.default_rng(stable_seed(self.seed, i, "state"))
        return int(rng.choice(len(self.resets), p=self.weights))

    def spec(self, i: int, rng: np.random.Generator | None = None) -> ResetSpec:
        """Reset i.

        Args:
            i: the reset's index (>= 0).
            rng: draw sigma from this generator instead of the per-index one (the training
                stages pass their own stream, so the default ``choice`` reproduces the
                pre-source DART draws bitwise); the spec is then no longer a function of i
                alone, but its sigma and seed are recorded in it.
        """
        return self._spec(i, self.candidate_index(i), rng)

    def _spec(self, i: int, j: int, rng: np.random.Generator | None = None) -> ResetSpec:
        if i < 0:
            raise IndexError(f"reset index must be >= 0, got {i}")
        c = self.resets[j]
        if rng is None:
            rng = np.random.default_rng(stable_seed(self.seed, i, "sigma"))
        sigma = self.sigma_dist.sample(rng)
        seed = stable_seed(self.seed, i, "reset")
        return ResetSpec(i, j, c.state_id, c.task, float(c.phase), sigma, seed)

    def specs(self, n: int) -> list[ResetSpec]:
        """Resets 0..n-1."""
        return [self.spec(i) for i in range(n)]

    def __len__(self) -> int:
        """The number of distinct states (one pass over them by cycling)."""
        return len(self.resets)

    def __iter__(self):
        """Resets 0..len-1 (one pass: every state once when cycling)."""
        return (self.spec(i) for i in range(len(self)))

    def __getitem__(self, i: int) -> ResetSpec:
        """Reset i (any i >= 0; a negative i counts back from ``len``)."""
        if i < 0:
            i += len(self)
        return self.spec(i)

    def to_records(self, n: int) -> list[dict]:
        """Resets 0..n-1 as JSON-ready dicts (:meth:`ResetSpec.record`)."""
        return [s.record() for s in self.specs(n)]

    # -- the replay-buffer view ---------------------------------------------------------------

    def to_table(self, n: int):
        """The rows of :meth:`to_replay_buffer`: n resets as a TensorDict of batch size n.

        Row i is reset i with its state cycled (``i % len(resets)``) even when the source has
        weights: the weighting then lives in the ``weight`` column (w_j / rows of state j, so
        the rows of state j together weigh w_j), for a prioritised sampler. Sigma and seed are
        reset i's either way (their draws do not depend on the state).

        Keys: ``reset_index``, ``candidate``, ``seed`` (int64), ``sigma``, ``phase``
        (float64), and, with weights, ``weight`` (float64). (``index`` is left to torchrl: the
        storage index it writes into extended and sampled rows.)
        """
        import torch
        from tensordict import TensorDict

        if n < 1:
            raise ValueError(f"to_table: n must be >= 1, got {n}")
        specs = [self._spec(i, i % len(self.resets)) for i in range(n)]
        cols = {
            "reset_index": torch.tensor([s.index for s in specs], dtype=torch.int64),
            "candidate": torch.tensor([s.candidate for s in specs], dtype=torch.int64),
            "sigma": torch.tensor([s.sigma for s in specs], dtype=torch.float64),
            "seed": torch.tensor([s.seed for s in specs], dtype=torch.int64),
            "phase": torch.tensor([s.phase for s in specs], dtype=torch.float64),
        }
        if self.weights is not None:
            cand = np.array([s.candidate for s in specs])
            count = np.bincount(cand, minlength=len(self.resets))
            cols["weight"] = torch.tensor(self.weights[cand] / count[cand], dtype=torch.float64)
        return TensorDict(cols, batch_size=[n])

    def to_replay_buffer(self, n: int, generator=None, batch_size: int | None = None):
        """The n rows of :meth:`to_table` in a torchrl ``TensorDictReplayBuffer``.

        Storage ``LazyTensorStorage(n)``, writer ``TensorDictRoundRobinWriter``, sampler
        ``SamplerWithoutReplacement`` (no weights: epochs over the rows in a seeded random
        order) or a :func:`weighted_sampler_cls` sampler on the ``weight`` column (weights:
        draws with replacement, state j with probability w_j once n >= len(resets); the
        weights can be changed later with ``rb.update_priority(index, weight)``).

        Args:
            n: number of rows stored (its capacity), >= len(resets) with weights.
            generator: ``torch.Generator`` driving the sampler; None gives one seeded with
                ``stable_seed(seed, "replay_buffer")``, so sampling is reproducible either way.
            batch_size: default batch size of ``rb.sample()``.

        Returns:
            The filled buffer; :meth:`apply` takes one of its sampled rows.
        """
        import torch
        from torchrl.data import (
            LazyTensorStorage,
            SamplerWithoutReplacement,
            TensorDictReplayBuffer,
            TensorDictRoundRobinWriter,
        )

        if self.weights is not None and n < len(self.resets):
            raise ValueError(
                f"to_replay_buffer: with weights n must cover every state "
                f"(>= {len(self.resets)}), got {n}"
            )
        if generator is None:
            generator = torch.Generator().manual_seed(stable_seed(self.seed, "replay_buffer"))
        weighted = self.weights is not None
        sampler = weighted_sampler_cls()(n) if weighted else SamplerWithoutReplacement()
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(n),
            sampler=sampler,
            writer=TensorDictRoundRobinWriter(),
            priority_key="weight",
            batch_size=batch_size,
            generator=generator,
        )
        rb.extend(self.to_table(n))
        return rb

    def spec_from_row(self, row) -> ResetSpec:
        """The :class:`ResetSpec` of one table / buffer row (a 0-dim TensorDict or a dict)."""
        j = int(row["candidate"])
        c = self.resets[j]
        i, sigma, seed = int(row["reset_index"]), float(row["sigma"]), int(row["seed"])
        return ResetSpec(i, j, c.state_id, c.task, float(c.phase), sigma, seed)

    # -- applying a reset ---------------------------------------------------------------------

    def apply(self, env: SimEnv, spec) -> dict[str, float]:
        """Restore ``env`` to the spec's state and perturb it in place.

        Args:
            env: an env of the state's task.
            spec: a :class:`ResetSpec`, or a row of :meth:`to_table` / a sampled buffer row.

        Returns:
            The family's change measurements ({} when sigma is 0: the state is restored
            bitwise and no generator is drawn).
        """
        if not isinstance(spec, ResetSpec):
            spec = self.spec_from_row(spec)
        env.restore(self.resets[spec.candidate].state)
        if spec.sigma > 0:
            return self.perturb(env, spec.sigma, np.random.default_rng(spec.seed))
        return {}


@functools.cache
def weighted_sampler_cls() -> type:
    """A torchrl ``Sampler`` drawing rows with replacement, P(row) proportional to its weight.

    What ``PrioritizedSampler(alpha=1, beta=0, eps=0)`` does, in plain torch
    (``torch.multinomial`` with the buffer's generator): torchrl's prioritised sampler needs
    its compiled segment trees, which this install's ``torchrl._torchrl`` extension does not
    load (built for another torch). The weights are the ``priority_key`` column written on
    ``extend`` (``ReplayBuffer.update_priority``); unwritten rows weigh 0.
    (A class made on first use, so importing this module does not import torchrl.)
    """
    import torch
    from torchrl.data.replay_buffers.samplers import Sampler

    class WeightedSampler(Sampler):
        """Rows drawn with replacement with probability weight / sum of weights.

        A sampled batch carries ``sample_probability`` (that probability, per row).
        """

        def __init__(self, max_capacity: int):
            self._weight = torch.zeros(max_capacity, dtype=torch.float64)

        def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
            n = len(storage)
            if n == 0:
                raise RuntimeError("WeightedSampler: empty storage")
            w = self._weight[:n]
            if not w.sum() > 0:
                raise RuntimeError("WeightedSampler: all weights are 0")
            index = torch.multinomial(w, batch_size, replacement=True, generator=self._rng)
            return index, {"sample_probability": w[index] / w.sum()}

        def update_priority(self, index, priority, *, storage=None) -> None:
            index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
            value = torch.as_tensor(priority, dtype=torch.float64).reshape(-1)
            if (value < 0).any():
                raise ValueError("WeightedSampler: weights must be >= 0")
            self._weight[index] = value.expand(index.shape) if value.numel() == 1 else value

        def _empty(self) -> None:
            self._weight.zero_()

        def state_dict(self) -> dict:
            return {"weight": self._weight.clone()}

        def load_state_dict(self, state_dict: dict) -> None:
            self._weight = state_dict["weight"].clone()

        def dumps(self, path) -> None:
            from pathlib import Path

            Path(path).mkdir(parents=True, exist_ok=True)
            torch.save(self.state_dict(), Path(path) / "weighted_sampler.pt")

        def loads(self, path) -> None:
            from pathlib import Path

            self.load_state_dict(torch.load(Path(path) / "weighted_sampler.pt"))

    return WeightedSampler


def source_from_cfg(
    cfg, resets: Sequence[Candidate], seed: int, fragility: dict[str, float] | None = None
) -> ResetSource:
    """The reset source an ``AlgoConfig`` asks for.

    Family ``cfg.reset_family``, sigma from :func:`sigma_dist_from_cfg`, and, when
    ``cfg.fragility_weighted`` and ``fragility`` is given, weights
    ``fragility_weights(resets, fragility, cfg.fragility_floor)``.

    Raises:
        ValueError: ``cfg.fragility_weighted`` without a ``fragility`` dict.
    """
    weights = None
    if getattr(cfg, "fragility_weighted", False):
        if fragility is None:
            raise ValueError(
                "algo.fragility_weighted needs the parent audit's fragility (ctx.fragility)"
            )
        weights = fragility_weights(resets, fragility, cfg.fragility_floor)
    return ResetSource(resets, cfg.reset_family, sigma_dist_from_cfg(cfg), seed, weights)
