import subprocess
import sys

import numpy as np
import pytest

from crest_train.policies import Policy, ZeroPolicy, make_policy


def test_unknown_policy_lists_known_names():
    with pytest.raises(ValueError) as err:
        make_policy("foo")
    assert (
        str(err.value) == "unknown policy 'foo'; known: act, crest_mlp, diffusion, expert, "
        "openvla_oft_remote, remote, zero"
    )


def test_zero_policy_returns_zeros():
    policy = make_policy("zero")
    assert isinstance(policy, ZeroPolicy) and isinstance(policy, Policy)
    policy.reset(3)
    out = policy.act({"observation.state": np.ones((3, 9), np.float32)})
    assert out.shape == (3, 7) and out.dtype == np.float32 and not out.any()


def test_import_does_not_import_lerobot():
    code = "import sys, crest_train.policies; print('lerobot' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
