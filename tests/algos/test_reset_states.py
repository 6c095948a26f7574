"""The reset-state sources: CREST, initial states, mixed, and phase-targeted resets."""

from types import SimpleNamespace

import pytest

from crest_train.config import AlgoConfig, ArmConfig, Config
from crest_train.errors import InputError
from crest_train.states.candidates import Candidate
from crest_train.states.verified import RESET_STATES, at_phases, mixed_resets


def _cand(demo: str, phase: float) -> Candidate:
    return Candidate(f"lift/{demo}/tau{phase:g}", "lift", demo, phase, 10, 20, None)


CREST = [_cand("d0", 0.5), _cand("d1", 0.5), _cand("d0", 0.75), _cand("d1", 0.75)]
DEMOS = [
    SimpleNamespace(name=n, length=20, init_snapshot=SimpleNamespace(task="lift"))
    for n in ("d0", "d1")
]


def _kinds(resets):
    return "".join("S" if c.state_id.endswith("/start") else "C" for c in resets)


def test_mixed_interleaves_initial_states_at_the_fraction():
    half = mixed_resets(CREST, DEMOS, AlgoConfig(resets="mixed"))  # default f = 0.5
    assert _kinds(half) == "CSCSCSCS"  # ceil(4 / 0.5) = 8 slots, every second an initial state
    assert [c.state_id for c in half if c in CREST] == [c.state_id for c in CREST]
    assert [c.demo for c in half if c not in CREST] == ["d0", "d1", "d0", "d1"]
    quarter = AlgoConfig(resets="mixed", mixed_initial_fraction=0.25)
    # ceil(3 / 0.75) = 4 slots: floor((i + 1) / 4) > floor(i / 4) first at i = 3
    assert _kinds(mixed_resets(CREST[:3], DEMOS, quarter)) == "CCCS"
    assert _kinds(mixed_resets(CREST, DEMOS, AlgoConfig(mixed_initial_fraction=0.0))) == "CCCC"
    assert _kinds(mixed_resets(CREST, DEMOS, AlgoConfig(mixed_initial_fraction=1.0))) == "SS"
    assert RESET_STATES.get("mixed") is mixed_resets


def test_phase_targeted_resets():
    assert at_phases(CREST, []) == CREST
    assert [c.phase for c in at_phases(CREST, [0.75])] == [0.75, 0.75]
    with pytest.raises(InputError, match=r"algo.reset_phases=\[0.25\]: no verified train state"):
        at_phases(CREST, [0.25])


def test_reset_config_checks_and_arm_names():
    with pytest.raises(ValueError, match="config error: algo.mixed_initial_fraction"):
        AlgoConfig(mixed_initial_fraction=1.5)
    with pytest.raises(ValueError, match="config error: algo.reset_phases"):
        AlgoConfig(reset_phases=[1.0])
    assert ArmConfig(algo="dart", resets="mixed").name == "dart_mixed"
    assert ArmConfig(algo="dart", resets="initial_states").name == "dart_twin"
    with pytest.raises(ValueError, match="config error: arms.twin: arm 'dart' names twin 'nope'"):
        Config(arms=[ArmConfig(algo="dart", twin="nope")])
