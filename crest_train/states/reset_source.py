"""The reset source: verified train-split states x perturbed neighbourhoods, with seeds recorded.

A :class:`ResetSource` turns the verified states of the TRAIN split into an indexed stream of
resets. Reset ``i`` is a :class:`ResetSpec`: a state (cycled in order, or drawn by weight, e.g.
toward the audit's fragile (task, phase) cells, :func:`fragility_weights`), a sigma drawn from a
registered sigma distribution (:data:`SIGMA_DISTS`, in the family's unit: rad for
``robot_joint``) and the perturbation seed ``stable_seed(seed, i, "reset")``. The same
``(resets, family, sigma_dist, seed, weights)`` give the same specs bitwise in any process.

:meth:`ResetSource.spec` gives reset i (a JSON record through :meth:`ResetSpec.record`);
:meth:`ResetSource.apply` restores and perturbs an env for it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.registry import Registry
from crest_train.states.candidates import Candidate
from crest_train.states.ids import row_task
from crest_train.states.perturbations import PERTURBATIONS
from crest_train.states.seeds import stable_seed

# ---------------------------------------------------------------------------------------------
# sigma distributions


class SigmaDist:
    """A distribution over the perturbation scale sigma (the family's unit: rad for robot_joint).

    Attributes:
        low: smallest sigma it can draw.
        high: largest sigma it can draw.
    """

    low: float = 0.0
    high: float = 0.0

    def sample(self, rng: np.random.Generator) -> float:
        """One sigma drawn from ``rng`` (the family's unit)."""
        raise NotImplementedError

    def params(self) -> dict:
        """The distribution's parameters (for records)."""
        raise NotImplementedError


SIGMA_DISTS: Registry[type[SigmaDist]] = Registry("sigma distribution")
"""Name -> :class:`SigmaDist` class; ``SIGMA_DISTS.make(name, **params)`` builds one
(raises ValueError for an unknown name or parameters outside its domain)."""


@SIGMA_DISTS.register("choice")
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


@SIGMA_DISTS.register("uniform")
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


@SIGMA_DISTS.register("log_uniform")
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
        return SIGMA_DISTS.make("choice", values=cfg.reset_sigmas)
    low, high = (float(v) for v in cfg.reset_sigma_range)
    return SIGMA_DISTS.make(cfg.reset_sigma_dist, low=low, high=high)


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
        sigma_dist: a :class:`SigmaDist` (:data:`SIGMA_DISTS`).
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
        self.perturb = PERTURBATIONS.get(family)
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
        if i < 0:
            raise IndexError(f"reset index must be >= 0, got {i}")
        j = self.candidate_index(i)
        c = self.resets[j]
        if rng is None:
            rng = np.random.default_rng(stable_seed(self.seed, i, "sigma"))
        sigma = self.sigma_dist.sample(rng)
        seed = stable_seed(self.seed, i, "reset")
        return ResetSpec(i, j, c.state_id, c.task, float(c.phase), sigma, seed)

    def apply(self, env: SimEnv, spec: ResetSpec) -> dict[str, float]:
        """Restore ``env`` to the spec's state and perturb it in place.

        Args:
            env: an env of the state's task.
            spec: the reset (:meth:`spec`).

        Returns:
            The family's change measurements ({} when sigma is 0: the state is restored
            bitwise and no generator is drawn).
        """
        env.restore(self.resets[spec.candidate].state)
        if spec.sigma > 0:
            return self.perturb(env, spec.sigma, np.random.default_rng(spec.seed))
        return {}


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
