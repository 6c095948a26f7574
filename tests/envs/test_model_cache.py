"""Compiled models cached per XML: restores that switch models recompile nothing, collect nothing.

Lift samples its cube size when the model is built, so every scripted demo has its own model
XML. An env restored A, B, A, B, ... must give, bitwise, what a fresh env on the old path
(``model_cache_size = 0``: robosuite's ``reset_from_xml_string``, a recompile) restored once
gives (MuJoCo state, observations, success per step), compile each XML once per process (also
for other envs) and never run robosuite's ``MjSim.free`` (a full ``gc.collect()``) on the way.
The spies wrap the real functions (MuJoCo's compile, robosuite's ``reset_from_xml_string``,
``gc.collect``).
"""

import dataclasses
import gc

import mujoco
import numpy as np
import pytest

from crest_train.datasets.generate import generate_demos
from crest_train.envs.base import ENV_STATE_KEY, STATE_KEY
from crest_train.envs.robosuite_env import RobosuiteEnv, _alive, clear_shared_models
from crest_train.states.candidates import build_candidates
from crest_train.tasks import make_env, make_expert

SUFFIX = 40
"""Steps rolled out after each restore (of the demo's own expert actions)."""


def rollout(env: RobosuiteEnv, first: dict, actions: np.ndarray) -> list[tuple]:
    """(MuJoCo integration state, state obs, env-state obs, success) after restore and per step."""
    out = [(env.snapshot().mujoco, first[STATE_KEY], first[ENV_STATE_KEY], env.success())]
    for action in actions:
        obs = env.step(action)
        out.append((env.snapshot().mujoco, obs[STATE_KEY], obs[ENV_STATE_KEY], env.success()))
    return out


def assert_same(ref: list[tuple], got: list[tuple]) -> None:
    assert len(ref) == len(got)
    for t, (r, g) in enumerate(zip(ref, got, strict=True)):
        for i, name in enumerate(("mujoco state", STATE_KEY, ENV_STATE_KEY)):
            assert np.array_equal(r[i], g[i]), f"{name} differs at step {t}"
        assert r[3] == g[3], f"success differs at step {t}"


def model_arrays(env: RobosuiteEnv) -> dict[str, np.ndarray]:
    """Every array field of the compiled ``mjModel`` (sizes, options, body poses, ...)."""
    model = env.sim.model._model
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name)
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
    return out


def assert_same_model(ref: RobosuiteEnv, got: RobosuiteEnv) -> None:
    a, b = model_arrays(ref), model_arrays(got)
    assert a.keys() == b.keys()
    nan = {k for k in a if a[k].dtype.kind == "f"}  # mesh_polynormal holds NaNs (any compile)
    differ = [k for k in a if not np.array_equal(a[k], b[k], equal_nan=k in nan)]
    assert not differ, f"model fields differ from a fresh compile: {differ}"


def old_path_env(**kwargs) -> RobosuiteEnv:
    """A lift env without model caches: every XML change recompiles (robosuite's path)."""
    env = make_env("lift", **kwargs)
    env.model_cache_size = 0
    return env


@pytest.fixture(scope="module")
def starts():
    """Mid-task snapshots (tau 0.5) of 3 scripted lift demos, each with its own model XML."""
    demos = generate_demos(lambda: make_env("lift"), make_expert("lift"), 3, seed=3, progress=False)
    env = make_env("lift")
    cands = build_candidates(env, demos, [0.5], progress=False)
    env.close()
    out = [(c.state, d.actions[c.k : c.k + SUFFIX]) for c, d in zip(cands, demos, strict=True)]
    assert len({s.model_xml for s, _ in out}) == 3
    return out, demos


@pytest.fixture(scope="module")
def references(starts):
    """Each snapshot restored once in a fresh env on the old path (a recompile), rolled out."""
    refs = []
    for state, actions in starts[0]:
        env = old_path_env()
        refs.append(rollout(env, env.restore(state), actions))
        env.close()
    return refs


@pytest.fixture
def spies(monkeypatch):
    """Counts of MuJoCo's compile, robosuite's ``reset_from_xml_string`` and ``gc.collect``.

    Starts with no shared compiled models; ``spies.update(...)`` zeroes counts.
    """
    from robosuite.environments.base import MujocoEnv

    counts = {"compile": 0, "reset_from_xml": 0, "collect": 0}
    compile_, reset_from_xml, collect = (
        mujoco.MjModel.from_xml_string,
        MujocoEnv.reset_from_xml_string,
        gc.collect,
    )

    def counting_compile(*args, **kwargs):
        counts["compile"] += 1
        return compile_(*args, **kwargs)

    def counting_reset_from_xml(self, xml):
        counts["reset_from_xml"] += 1
        return reset_from_xml(self, xml)

    def counting_collect(*args, **kwargs):
        counts["collect"] += 1
        return collect(*args, **kwargs)

    monkeypatch.setattr(mujoco.MjModel, "from_xml_string", staticmethod(counting_compile))
    monkeypatch.setattr(MujocoEnv, "reset_from_xml_string", counting_reset_from_xml)
    monkeypatch.setattr(gc, "collect", counting_collect)
    clear_shared_models()
    yield counts
    clear_shared_models()


def zero(counts: dict) -> None:
    counts.update(dict.fromkeys(counts, 0))


def test_cycling_restores_are_bitwise_and_compile_each_model_once(starts, references, spies):
    snaps = starts[0]
    env = make_env("lift")
    zero(spies)
    for n, i in enumerate([0, 1, 0, 1, 2, 0, 2, 1]):
        state, actions = snaps[i]
        assert_same(references[i], rollout(env, env.restore(state), actions))
        if n == 1:  # A, B compiled; from here on every model is one this env compiled before
            assert spies["compile"] == 2
    assert spies == {"compile": 3, "reset_from_xml": 0, "collect": 0}  # not even make()'s sim
    assert len(env._model_sims) == 3
    env.close()


def test_another_envs_models_are_copied_not_compiled(starts, references, spies):
    snaps = starts[0]
    first = make_env("lift")
    for state, _ in snaps:
        first.restore(state)
    first.close()
    env = make_env("lift")
    zero(spies)
    for i in (2, 0, 1, 0):
        state, actions = snaps[i]
        assert_same(references[i], rollout(env, env.restore(state), actions))
    assert spies == {"compile": 0, "reset_from_xml": 0, "collect": 0}
    env.close()


def test_switched_model_equals_a_fresh_compile(starts, spies):
    snaps = starts[0]
    fresh = old_path_env()
    fresh.restore(snaps[0][0])
    env = make_env("lift")
    for i in (0, 1, 0):
        env.restore(snaps[i][0])
    assert env.sim is env._model_sims[snaps[0][0].model_xml].sim
    assert_same_model(fresh, env)
    fresh.close()
    env.close()


def test_cache_size_zero_is_the_old_path(starts, references, spies):
    """Negative control of the spies: recompile and robosuite's free (collect) per switch."""
    snaps = starts[0]
    env = old_path_env()
    zero(spies)
    for i in (0, 1, 0):
        state, actions = snaps[i]
        assert_same(references[i], rollout(env, env.restore(state), actions))
    assert spies == {"compile": 3, "reset_from_xml": 3, "collect": 3}
    assert not env._model_sims
    env.close()


@pytest.mark.parametrize("shared", [8, 0])
def test_eviction_frees_without_collect_and_stays_bitwise(starts, references, spies, shared):
    snaps = starts[0]
    env = make_env("lift")
    env.model_cache_size = 2
    env.shared_model_cache_size = shared
    zero(spies)
    seen = []
    for i in (0, 1, 2, 0, 1):  # each restore evicts the env's least recently used sim
        state, actions = snaps[i]
        assert_same(references[i], rollout(env, env.restore(state), actions))
        seen.append(env.sim)
        assert len(env._model_sims) <= 2
    assert spies["compile"] == (3 if shared else 5) and spies["collect"] == 0
    assert [_alive(s) for s in seen] == [False, False, False, True, True]
    env.close()
    assert not any(_alive(s) for s in seen)


def test_close_frees_every_cached_model(starts, spies):
    env = make_env("lift")
    for state, _ in starts[0]:
        env.restore(state)
    sims = [entry.sim for entry in env._model_sims.values()]
    assert len(sims) == 3 and all(map(_alive, sims))
    env.close()
    assert not any(map(_alive, sims)) and not env._model_sims


def test_hard_reset_keeps_the_cache(starts, references, spies):
    """A seeded reset (robosuite's hard reset: a new model) neither frees nor collects."""
    snaps = starts[0]
    env = make_env("lift")
    env.restore(snaps[0][0])
    env.restore(snaps[1][0])
    expected = old_path_env()
    expected_obs = expected.reset(12345)
    expected.close()
    zero(spies)
    obs = env.reset(12345)
    assert np.array_equal(obs[STATE_KEY], expected_obs[STATE_KEY])
    assert np.array_equal(obs[ENV_STATE_KEY], expected_obs[ENV_STATE_KEY])
    assert spies["collect"] == 0 and spies["compile"] == 1  # the reset's own model
    for i in (0, 1):
        state, actions = snaps[i]
        assert_same(references[i], rollout(env, env.restore(state), actions))
    assert spies["compile"] == 1
    env.close()


def test_demo_start_and_flat_reset_through_the_cache(starts, spies):
    """``reset_to_demo_start`` / ``reset_to_flat`` on cached models equal the old path's."""
    snaps, demos = starts
    env = make_env("lift")
    for state, _ in snaps:
        env.restore(state)
    for demo in (demos[0], demos[1], demos[0]):
        fresh = old_path_env()
        ref = fresh.reset_to_demo_start(demo.states[0], demo.model_file)
        got = env.reset_to_demo_start(demo.states[0], demo.model_file)
        for key in (STATE_KEY, ENV_STATE_KEY):
            assert np.array_equal(ref[key], got[key])
        assert_same_model(fresh, env)
        ref = [fresh.step(a) for a in demo.actions[:10]]
        got = [env.step(a) for a in demo.actions[:10]]
        for r, g in zip(ref, got, strict=True):
            assert np.array_equal(r[STATE_KEY], g[STATE_KEY])
        fresh.close()
    fresh = old_path_env()
    k = 30
    ref = fresh.reset_to_flat(demos[1].states[k], demos[1].model_file)
    got = env.reset_to_flat(demos[1].states[k], demos[1].model_file)
    assert np.array_equal(ref[STATE_KEY], got[STATE_KEY])
    assert np.array_equal(ref[ENV_STATE_KEY], got[ENV_STATE_KEY])
    fresh.close()
    env.close()


def test_door_body_poses_return_to_the_compiled_ones(spies):
    """Door places the door through ``model.body_pos``; a snapshot without body poses restored
    on a cached model (whose poses an earlier restore changed) sees the compiled poses.

    Door's XML is the same for every seed: distinct keys of one model come from trailing
    newlines (the same compiled model).
    """
    env = make_env("door")
    env.reset(1)
    snap = env.snapshot()
    env.close()
    xml = snap.model_xml
    full_a = dataclasses.replace(snap, model_xml=xml + "\n")
    bare = {k: v for k, v in snap.extras.items() if not k.startswith("model.")}
    bare_a = dataclasses.replace(full_a, extras=bare)
    b = dataclasses.replace(snap, model_xml=xml + "\n\n")
    actions = np.zeros((15, 7))
    fresh = make_env("door")
    fresh.model_cache_size = 0
    ref = rollout(fresh, fresh.restore(bare_a), actions)  # compiles: the compiled poses
    env = make_env("door")
    env.restore(full_a)  # compiles A, then writes the placed door pose into its model
    placed = env.sim.model.body_pos.copy()
    env.restore(b)
    got = rollout(env, env.restore(bare_a), actions)  # cached A, compiled poses back
    assert env.sim is env._model_sims[full_a.model_xml].sim
    assert not np.array_equal(placed, env.sim.model.body_pos)  # the placement was undone
    assert_same_model(fresh, env)
    assert_same(ref, got)
    fresh.close()
    env.close()


@pytest.mark.usefixtures("offscreen_gl")
def test_images_after_a_switch_equal_a_fresh_env(starts, spies):
    """Each cached sim keeps its own offscreen context; images stay those of a fresh env."""
    snaps = starts[0]
    kw = {"cameras": ("agentview", "wrist"), "camera_size": 32}
    fresh = old_path_env(**kw)
    ref = fresh.restore(snaps[0][0])
    env = make_env("lift", **kw)
    for i in (0, 1, 0):
        got = env.restore(snaps[i][0])
    for key in env.image_keys:
        assert np.array_equal(ref[key], got[key]), key
    step_ref, step_got = fresh.step(snaps[0][1][0]), env.step(snaps[0][1][0])
    for key in env.image_keys:
        assert np.array_equal(step_ref[key], step_got[key]), key
    fresh.close()
    env.close()
