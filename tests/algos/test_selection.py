"""Checkpoint selection on the validation split (``algos.selection``), without a simulator.

The rule on hand-made validation numbers and rows (hand-computed AUCs and drop bounds), the
split (whole demos, seeded, disjoint from the resets and the audit states), the config checks,
the snapshots (the fine-tuning is bitwise the unselected one) and ``Stage.train`` keeping what
its selector keeps. The real-simulator run is ``tests/app/test_selection_app.py``.
"""

from dataclasses import asdict, replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from crest_train.algos.base import Stage, StageContext
from crest_train.algos.selection import (
    ValSplit,
    checkpoint_steps,
    choose,
    load_weights,
    score,
    validation_split,
    weight_snapshots,
    weights,
    without_validation,
)
from crest_train.audit.seed_stats import clean_drop_upper
from crest_train.config import AlgoConfig, Config
from crest_train.errors import InputError
from crest_train.states.candidates import Candidate
from tests.algos.data import bc_data

torch.set_num_threads(1)


# ------------------------------------------------------------------------------ the rule


def cand(name: str, auc: float, held: bool) -> dict:
    return {"name": name, "auc": auc, "non_inferior": held}


def test_choose_keeps_the_best_auc_among_the_non_inferior():
    cands = [cand("step10", 0.70, True), cand("step20", 0.95, False), cand("step30", 0.80, True)]
    choice = choose(cands)
    assert choice["kept"] == 2 and choice["fallback"] is False  # 0.95 is inferior on R_0
    assert "0.800" in choice["reason"] and "2 of 3" in choice["reason"]


def test_choose_breaks_a_tie_toward_the_later_checkpoint_and_skips_nan():
    cands = [cand("a", 0.8, True), cand("b", 0.8, True), cand("c", float("nan"), True)]
    assert choose(cands)["kept"] == 1


def test_choose_falls_back_to_the_last_checkpoint_when_none_is_non_inferior():
    cands = [cand("a", 0.9, False), cand("b", 0.5, False), cand("c", 0.7, False)]
    choice = choose(cands)
    assert choice == {"kept": 2, "fallback": True, "reason": choice["reason"]}
    assert "none of the 3" in choice["reason"] and "last checkpoint" in choice["reason"]
    with pytest.raises(ValueError, match="no candidate"):
        choose([])


SIGMAS = (0.01, 0.03)


def rows_of(clean: list[bool], perturbed: float, n_seeds: int = 2) -> list[dict]:
    """Validation rows of one policy: clean outcome per state; a fraction of perturbed successes.

    State i succeeds at sigma > 0 for seed j when (i * n_seeds + j) is in the first
    ``perturbed`` share of the grid's (state, seed) pairs (the same share at each sigma).
    """
    n, rows = len(clean), []
    cut = round(perturbed * n * n_seeds)
    for i, ok in enumerate(clean):
        sid = f"lift/demo_{i}/tau0.5"
        rows.append({"state_id": sid, "sigma": 0.0, "seed_index": 0, "status": "ok", "success": ok})
        for s in SIGMAS:
            for j in range(n_seeds):
                win = i * n_seeds + j < cut
                rows.append(
                    {"state_id": sid, "sigma": s, "seed_index": j, "status": "ok", "success": win}
                )
    return rows


def test_score_gives_the_audits_auc_and_the_one_sided_clean_bound():
    base = rows_of([True] * 200, 0.5)
    same = score(rows_of([True] * 200, 0.5), base, 0.03, 0.05)
    # flat 0.5 beyond sigma 0: (0.01 (1 + 0.5) / 2 + 0.02 (0.5 + 0.5) / 2) / 0.03 = 0.58333
    assert same["auc"] == pytest.approx(0.0175 / 0.03) and same["r0"] == 1.0
    assert same["drop"] == 0.0 and same["non_inferior"] is True and same["n_paired"] == 200
    one = score(rows_of([False] + [True] * 199, 0.75), base, 0.03, 0.05)
    ref = clean_drop_upper(np.ones(200), np.r_[0.0, np.ones(199)])
    assert one["upper"] == pytest.approx(ref["upper"])
    assert one["upper"] == pytest.approx(0.0221, rel=1e-2)  # the Wilson bound of 1/200 (z 1.645)
    assert one["non_inferior"] is True and one["n_drop"] == 1  # 1/200: the bound is within 0.05
    ten = score(rows_of([False] * 10 + [True] * 190, 1.0), base, 0.03, 0.05)
    assert ten["upper"] > 0.05 and ten["non_inferior"] is False
    rise = score(rows_of([True] * 30, 0.0), rows_of([False] + [True] * 29, 0.0), 0.03, 0.05)
    assert rise["drop"] < 0 and rise["non_inferior"] is True  # a rise never fails


def test_score_on_errored_clean_rows_is_not_non_inferior():
    base = rows_of([True] * 5, 0.5)
    bad = [{**r, "status": "error", "success": False} if r["sigma"] == 0 else r for r in base]
    out = score(bad, base, 0.03, 0.05)
    assert out["non_inferior"] is False and "no state" in out["why"] and out["errors"] == 5


def test_best_auc_among_non_inferior_on_rows():
    """The whole rule on rows: the highest-AUC candidate lost clean states, the next is kept."""
    base = rows_of([True] * 200, 0.4)
    scored = [
        {"name": "step10", **score(rows_of([True] * 200, 0.6), base, 0.03, 0.05)},
        {"name": "step20", **score(rows_of([False] * 20 + [True] * 180, 1.0), base, 0.03, 0.05)},
        {"name": "step30", **score(rows_of([True] * 200, 0.5), base, 0.03, 0.05)},
    ]
    assert scored[1]["auc"] > scored[0]["auc"] > scored[2]["auc"]
    assert choose(scored)["kept"] == 0


# ----------------------------------------------------------------------------- the split


def state(demo: str, phase: float) -> Candidate:
    return Candidate(f"lift/{demo}/tau{phase:g}", "lift", demo, phase, 10, 20, None)


TRAIN = [state(f"demo_{d}", p) for d in range(10) for p in (0.25, 0.5, 0.75) if (d + p) != 3.5]
"""30 phases of 10 train demos less one (demo_3 at 0.5 failed verification): 29 states."""
AUDIT = [state(f"demo_{d}", p) for d in range(10, 14) for p in (0.25, 0.5, 0.75)]


def test_validation_split_takes_whole_demos_in_a_seeded_order():
    split = validation_split(TRAIN, 7, seed=0, task="lift")
    assert len(split.states) >= 7 and len(split.demos) == 3  # 3 states a demo (2 for demo_3)
    assert {c.demo for c in split.states} == set(split.demos)
    assert [c for c in TRAIN if c.demo in split.demos] == list(split.states)  # whole demos
    assert validation_split(TRAIN, 7, seed=0, task="lift") == split  # same seed, same split
    others = {validation_split(TRAIN, 7, seed=s, task="lift").demos for s in range(1, 6)}
    assert others - {split.demos}  # the seed draws the demos
    assert split.record()["state_ids"] == [c.state_id for c in split.states]
    assert validation_split(TRAIN, 0, seed=0, task="lift") == ValSplit()


def test_validation_states_are_never_resets_nor_audit_states():
    split = validation_split(TRAIN, 10, seed=3, task="lift")
    demos = [SimpleNamespace(name=f"demo_{d}") for d in range(10)]
    resets, starts = without_validation(TRAIN, demos, split)
    val = {c.state_id for c in split.states}
    assert val and not val & {c.state_id for c in resets}
    assert not val & {c.state_id for c in AUDIT}
    assert len(resets) + len(split.states) == len(TRAIN)
    assert {d.name for d in starts} == {f"demo_{d}" for d in range(10)} - set(split.demos)
    assert without_validation(TRAIN, demos, None) == (TRAIN, demos)
    assert without_validation(TRAIN, demos, ValSplit()) == (TRAIN, demos)


def test_a_split_that_leaves_no_reset_state_is_refused():
    with pytest.raises(InputError, match=r"algo\.val_states=29: .* leaves no reset state"):
        validation_split(TRAIN, 29, seed=0, task="lift")


# ---------------------------------------------------------------------------- the config


def test_selection_config_is_checked_at_composition():
    assert AlgoConfig().select_checkpoints == 0 and AlgoConfig().val_states == 0
    AlgoConfig(select_checkpoints=3, val_states=10)
    with pytest.raises(ValueError, match=r"algo\.select_checkpoints: must be 0 \(off\) or 2"):
        AlgoConfig(select_checkpoints=1, val_states=10)
    with pytest.raises(ValueError, match=r"algo\.select_checkpoints: must be 0 \(off\) or 2"):
        AlgoConfig(select_checkpoints=5, val_states=10, finetune_steps=4)
    with pytest.raises(ValueError, match=r"algo\.select_checkpoints: needs a validation split"):
        AlgoConfig(select_checkpoints=2)
    with pytest.raises(ValueError, match=r"algo\.select_checkpoints: needs algo\.finetune"):
        AlgoConfig(select_checkpoints=2, val_states=5, finetune="external")
    with pytest.raises(ValueError, match=r"algo\.val_states: must be >= 0"):
        AlgoConfig(val_states=-1)


def test_selection_fields_at_their_defaults_leave_the_identity_as_it_was():
    from crest_train.provenance import identity_fields

    algo = identity_fields(asdict(Config()))["algo"]
    assert "select_checkpoints" not in algo and "val_states" not in algo


# ------------------------------------------------------------------------- the snapshots


def test_checkpoint_steps_are_evenly_spaced_and_end_at_the_last_step():
    assert checkpoint_steps(2000, 0) == [] and checkpoint_steps(2000, 1) == []
    assert checkpoint_steps(2000, 2) == [1000, 2000]
    assert checkpoint_steps(1000, 3) == [333, 666, 1000]
    assert checkpoint_steps(3, 3) == [1, 2, 3]


def policy():
    from crest_train.policies import POLICIES

    return POLICIES.make("crest_mlp", data=bc_data(), seed=0)


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_snapshots_leave_the_fine_tuning_bitwise_as_it_was():
    from crest_train.policies.bc import train_bc

    plain, snapped = policy(), policy()
    train_bc(plain, bc_data(), steps=6, batch_size=8, seed=1, progress=False)
    other = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
    with weight_snapshots(snapped, [3, 6]) as snaps:
        train_bc(snapped, bc_data(), steps=6, batch_size=8, seed=1, progress=False)
        other.step()  # another optimizer's steps are not counted
    assert sorted(snaps) == [3, 6]
    assert same(weights(plain), weights(snapped)) and same(snaps[6], weights(snapped))
    assert not same(snaps[3], snaps[6])
    load_weights(snapped, snaps[3])
    assert same(weights(snapped), snaps[3]) and not snapped.model.training


class _Fixed(Stage):
    """A stage that collects nothing: fine-tunes on the demos only."""

    name = "fixed"

    def collect(self, ctx):
        return {}, {"env_steps": 0, "expert_labels": 0}


class _FirstSelector:
    """Keeps the earliest snapshot; records what it was given."""

    def select(self, policy, snapshots, stage, envs):
        self.seen = (sorted(snapshots), stage, envs)
        load_weights(policy, snapshots[min(snapshots)])
        return {"kept": f"step{min(snapshots)}", "kept_policy_id": policy.policy_id}


def test_stage_train_ends_with_the_snapshot_its_selector_keeps():
    cfg = AlgoConfig(finetune_steps=4, batch_size=8, select_checkpoints=2, val_states=1)
    ctx = StageContext(policy(), [], None, None, bc_data(), seed=0, progress=False)
    selector, pool = _FirstSelector(), object()
    res = _Fixed(cfg).train(replace(ctx, selector=selector, pool=pool, stage_name="1_fixed"))
    assert selector.seen == ([2, 4], "1_fixed", pool)
    assert res.info["selection"] == {"kept": "step2", "kept_policy_id": res.policy.policy_id}
    plain = _Fixed(replace(cfg, select_checkpoints=0)).train(replace(ctx, policy=policy()))
    assert "selection" not in plain.info and plain.policy.policy_id != res.policy.policy_id
    with pytest.raises(ValueError, match="no validation selector"):
        _Fixed(cfg).train(replace(ctx, policy=policy(), pool=pool))
