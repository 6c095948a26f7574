"""Arm-level metrics over training seeds, and the clean-rate verdict (issue 18).

With ``train_seeds`` > 1 every chain is trained from the same base once per training seed:
round ``i`` of arm ``a`` is the stage ``<i>_<a>`` for seed 0 and ``<i>_<a>_s<k>`` for seed k
(``run_info.json``'s ``train_seeds`` maps stage -> seed). All seeds are audited on the same
matched states and noise seeds, so an arm's gain over the base, or over its initial-state twin
(``<i>_<a>_twin``, same seeds), is a mean over seeds of paired per-state gains, with a
two-level bootstrap interval over seeds and states (task-stratified on a suite;
:func:`~crest_train.audit.seed_stats.seed_state_bootstrap`).

A stage holds the clean rate when the one-sided 95% upper bound of its paired R_0 drop against
the base (Tango's score bound) is within ``audit.clean_margin``, or its R_0 did not fall
(:func:`clean_verdict`); an arm holds it when every training seed does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from crest_train.audit.seed_stats import (
    clean_held,
    seed_state_bootstrap,
    seed_state_gains,
)

TWIN = "_twin"
"""Stage-name suffix of an arm's initial-state twin (``config.ArmConfig``)."""

MIN_STATES_NOTE = 1.6448536269514722**2
"""z^2 at one-sided 95%: with no changed state the drop bound is z^2 / (n + z^2)."""


def min_states_for_margin(margin: float) -> int:
    """The fewest states whose bound can reach ``margin`` when no state changes (n >= z^2 (1-m)/m).

    Args:
        margin: the clean margin, a fraction in (0, 1).

    Returns:
        The smallest n with z^2 / (n + z^2) <= margin (52 at margin 0.05).
    """
    if not 0 < margin < 1:
        raise ValueError(f"min_states_for_margin: margin must be in (0, 1), got {margin}")
    return int(np.ceil(MIN_STATES_NOTE * (1 - margin) / margin - 1e-9))


def clean_verdict(evidence: dict | None, r0: float, b0: float, margin: float, tol: float) -> dict:
    """Whether a stage held the clean rate, by the one-sided margin rule where it can be computed.

    Args:
        evidence: ``metrics.clean_evidence`` of the stage (its ``drop`` is
            ``seed_stats.clean_drop_upper`` of the paired clean outcomes), or None.
        r0: the stage's R_0 (a fraction).
        b0: the base's R_0 (a fraction).
        margin: ``audit.clean_margin`` (a fraction).
        tol: ``audit.clean_tol``, the old two-sided rule, used only where no paired 0/1 clean
            outcomes exist (several clean rollouts per state, no common state).

    Returns:
        ``held``, ``rule`` (``"margin"`` or ``"tol"``), ``margin``; with the margin rule also
        ``upper`` (the bound), ``drop`` (point estimate; negative = a rise), ``n``, ``n_drop``,
        ``n_rise`` and ``min_states`` (the n below which an unchanged stage's bound exceeds
        the margin: there it holds only because nothing fell). With no paired evidence and
        ``r0`` or ``b0`` NaN (every clean row of the stage or the base errored) ``held`` is
        None (undefined) and ``reason`` says which.
    """
    d = (evidence or {}).get("drop")
    if d is None:
        if math.isnan(r0) or math.isnan(b0):
            which = "the base's" if math.isnan(b0) else "the stage's"
            reason = f"{which} R_0 is undefined (every clean row errored)"
            return {"held": None, "rule": "tol", "tol": tol, "reason": reason}
        return {"held": bool(abs(r0 - b0) <= tol + 1e-12), "rule": "tol", "tol": tol}
    out = {"held": clean_held(d["upper"], margin, drop=d["drop"]), "rule": "margin"}
    out |= {"margin": margin, "upper": d["upper"], "drop": d["drop"], "n": d["n"]}
    out |= {"n_drop": d["n_drop"], "n_rise": d["n_rise"]}
    if margin > 0:
        out["min_states"] = min_states_for_margin(margin)
    return out


def seed_chains(stages: Sequence[str], train_seeds: dict[str, int]) -> dict[str, dict[int, str]]:
    """Chain key (the seed-0 stage's name) -> {training seed: stage}, in stage order.

    Args:
        stages: the run's stages.
        train_seeds: stage -> training seed (``run_info.json``'s ``train_seeds``).
    """
    out: dict[str, dict[int, str]] = {}
    for s in stages:
        if s not in train_seeds:
            continue
        k = int(train_seeds[s])
        key = s if k == 0 else s.removesuffix(f"_s{k}")
        out.setdefault(key, {})[k] = s
    return out


def _tagged(crest: dict[str, list], by_seed: dict[int, str]) -> list[dict]:
    """Every seed's crest rows with its ``train_seed`` set (reused rows may lack it)."""
    return [{**r, "train_seed": k} for k, s in sorted(by_seed.items()) for r in crest[s]]


def seed_gain(
    rows_arm: Sequence[dict],
    rows_other: Sequence[dict],
    upper: float,
    n_boot: int,
    clean_only: bool = False,
) -> dict:
    """Mean over training seeds of the paired AUC gain arm - other, seed-and-state interval.

    ``clean_only``: on the states both solve clean in each seed (the clean-conditioned gain;
    the kept states differ by seed, so the bootstrap is nested). A gain that cannot be computed
    is ``{"error": <one line>}``.
    """
    try:
        g = seed_state_gains(rows_arm, rows_other, upper, clean_only=clean_only)
    except ValueError as err:
        return {"error": str(err)}
    tasks = g["tasks"] if len(set(g["tasks"].tolist())) > 1 else None
    design = "nested" if clean_only else "crossed"
    r = seed_state_bootstrap(
        g["gains"], g["train_seeds"], g["states"], tasks, n_boot=n_boot, design=design
    )
    r["per_seed"] = {str(k): v for k, v in r["per_seed"].items()}
    r["left_out_states"] = g["left_out_states"]
    return r


def arm_seed_metrics(
    crest: dict[str, list],
    per: dict,
    stages: Sequence[str],
    train_seeds: dict[str, int],
    upper: float,
    n_boot: int = 10_000,
    twins: dict[str, str] | None = None,
) -> dict:
    """Per chain with training seeds: gains over the base and the twin, gap closed, clean rate.

    Args:
        crest: stage -> its crest rows; ``stages[0]`` is the base.
        per: stage -> its metrics (``gap_closed``, ``clean_verdict`` already set).
        stages: the run's stages.
        train_seeds: stage -> training seed.
        upper: AUC range [0, upper], in sigma's unit.
        n_boot: bootstrap draws.
        twins: stage -> its explicitly named twin stage (default ``<stage>_twin``).

    Returns:
        Chain key -> ``stages`` (seed order), ``n_seeds``, ``gain_base`` and
        ``conditioned_base`` (:func:`seed_gain`), ``gap_closed`` (``mean``, None unless every
        seed's is defined; ``per_seed``), ``clean`` (``held``: every seed held; ``held_seeds``,
        ``n_seeds``; ``undefined_seeds``, when some seed's verdict is undefined), and with a
        twin chain ``twin``, ``vs_twin``, ``conditioned_twin`` (``wins`` in each: the
        seed-level count of seeds the arm beats its twin).
    """
    chains = seed_chains(stages, train_seeds)
    base = crest[stages[0]]
    out = {}
    for key, by_seed in chains.items():
        names = [by_seed[k] for k in sorted(by_seed)]
        rows = _tagged(crest, by_seed)
        m: dict = {"stages": names, "n_seeds": len(names)}
        m["gain_base"] = seed_gain(rows, base, upper, n_boot)
        m["conditioned_base"] = seed_gain(rows, base, upper, n_boot, clean_only=True)
        gaps = [per[s].get("gap_closed") for s in names]
        gaps = [None if g is None or math.isnan(g) else g for g in gaps]  # NaN: undefined
        ok = [g for g in gaps if g is not None]  # one seed undefined: the mean is undefined
        mean = float(np.mean(ok)) if ok and len(ok) == len(gaps) else None
        m["gap_closed"] = {"mean": mean, "per_seed": gaps}
        verdicts = [(per[s].get("clean_verdict") or {}).get("held") for s in names]
        held = [bool(v) for v in verdicts]
        m["clean"] = {"held": all(held), "held_seeds": sum(held), "n_seeds": len(held)}
        if any(v is None for v in verdicts):  # a seed's R_0 (or the base's) all errored
            m["clean"]["undefined_seeds"] = sum(v is None for v in verdicts)
        twin = (twins or {}).get(key, key + TWIN)
        if twin in chains:
            trows = _tagged(crest, chains[twin])
            m["twin"] = twin
            m["vs_twin"] = seed_gain(rows, trows, upper, n_boot)
            m["conditioned_twin"] = seed_gain(rows, trows, upper, n_boot, clean_only=True)
        out[key] = m
    return out


def _headline(m: dict) -> float:
    c = m.get("conditioned_base") or {}
    g = c if "estimate" in c else (m.get("gain_base") or {})
    x = float(g.get("estimate", float("-inf")))
    return float("-inf") if math.isnan(x) else x


def rank_arms(arms: dict) -> dict:
    """Chains that hold the clean rate on every seed, by mean clean-conditioned gain (best first).

    Returns ``{"held": [key, ...], "not_held": [key, ...]}``.
    """
    held = [k for k, m in arms.items() if m["clean"]["held"]]
    held.sort(key=lambda k: -_headline(arms[k]))
    return {"held": held, "not_held": [k for k in arms if k not in held]}
