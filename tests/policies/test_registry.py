import subprocess
import sys

import numpy as np
import pytest

from crest_train.policies import POLICIES, TRAINABLE, Policy, ZeroPolicy
from crest_train.policies.serve import NOT_SERVABLE


def test_unknown_policy_lists_known_names():
    with pytest.raises(ValueError) as err:
        POLICIES.make("foo")
    assert str(err.value) == f"unknown policy 'foo'; known: {', '.join(POLICIES.known())}"
    assert {"expert", "zero"} | TRAINABLE | set(NOT_SERVABLE) <= set(POLICIES.known())


@pytest.mark.parametrize("name", POLICIES.known())
def test_every_policy_is_documented(name):
    assert POLICIES.get(name).__doc__


@pytest.mark.parametrize("name", sorted(TRAINABLE))
def test_lerobot_policies_need_data(name):
    with pytest.raises(TypeError, match="data"):
        POLICIES.make(name)


def test_zero_policy_returns_zeros():
    policy = POLICIES.make("zero")
    assert isinstance(policy, ZeroPolicy) and isinstance(policy, Policy)
    policy.reset(3)
    out = policy.act({"observation.state": np.ones((3, 9), np.float32)})
    assert out.shape == (3, 7) and out.dtype == np.float32 and not out.any()


def test_import_does_not_import_lerobot():
    code = "import sys, crest_train.policies; print('lerobot' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
