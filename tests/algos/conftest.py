"""The lift stage context the algo tests share: scripted demos, their verified states, a policy."""

import functools

import pytest


@functools.cache
def _lift_context(n_demos: int, demo_seed: int, seed: int, bc_steps: int, expert: bool):
    from crest_train.algos.base import StageContext
    from crest_train.datasets.generate import bc_arrays, generate_demos
    from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
    from crest_train.policies import POLICIES
    from crest_train.policies.bc import train_bc
    from crest_train.states.verified import verified_set
    from crest_train.tasks import make_env, make_expert

    demos = generate_demos(
        lambda: make_env("lift"), make_expert("lift"), n_demos, seed=demo_seed, progress=False
    )
    _, _, resets = verified_set(make_env("lift"), demos, [0.5, 0.75], 10, progress=False)
    assert resets, "no verified lift state to reset to"
    data = bc_arrays(demos, (STATE_KEY, ENV_STATE_KEY))
    policy = None
    if bc_steps:
        policy = POLICIES.make("crest_mlp", data=data, seed=0)
        train_bc(policy, data, steps=bc_steps, batch_size=64, seed=0, progress=False)
    ctx = StageContext(
        policy=policy,
        resets=resets,
        make_env=lambda: make_env("lift"),
        expert=make_expert("lift") if expert else None,
        demo_data=data,
        seed=seed,
        progress=False,
    )
    return ctx, demos


@pytest.fixture(scope="session")
def lift_context():
    """``(n_demos, demo_seed, seed, bc_steps=0, expert=True) -> (StageContext, demos)``.

    Built once per argument set in the session (tests derive variants with ``replace``).
    """

    def make(n_demos: int, demo_seed: int, seed: int, bc_steps: int = 0, expert: bool = True):
        return _lift_context(n_demos, demo_seed, seed, bc_steps, expert)

    return make
