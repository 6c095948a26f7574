"""A NaN / inf loss stops BC and every fine-tuning stage with one line naming stage and step.

Real models and losses (a ``crest_mlp`` policy and LeRobot's loss; residual RL's torchrl
``ClipPPOLoss``), fed non-finite batches; no simulator. Before the fix each loop trained on:
``train_bc`` returned NaN losses and NaN weights.
"""

import numpy as np
import pytest
import torch

from crest_train.algos import ALGOS
from crest_train.algos.base import StageContext
from crest_train.errors import InputError, NonFiniteLossError
from crest_train.policies import POLICIES
from crest_train.policies import bc as bc_module
from crest_train.policies.bc import train_bc
from tests.algos.data import ENV_STATE, STATE, bc_data

torch.set_num_threads(1)


def with_value(data: dict, key: str, value: float, column: int = 0) -> dict:
    """``data`` with every row's ``key[:, column]`` set to ``value`` (each batch sees it)."""
    out = {k: v.copy() for k, v in data.items()}
    out[key][:, column] = value
    return out


def policy():
    return POLICIES.make("crest_mlp", data=bc_data(), seed=0)


def weights(p) -> list[torch.Tensor]:
    return [t.detach().clone() for t in p.model.parameters()]


@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [("action", np.nan, "nan"), (STATE, np.inf, "nan"), (ENV_STATE, np.nan, "nan")],
)
def test_train_bc_stops_at_the_first_non_finite_loss(key, value, shown):
    p = policy()
    before = weights(p)
    bad = with_value(bc_data(), key, value)
    with pytest.raises(NonFiniteLossError) as err:
        train_bc(p, bad, steps=5, batch_size=8, progress=False, stage="0_base BC")
    msg = str(err.value)
    assert msg.startswith(f"0_base BC (crest_mlp): step 1 of 5: non-finite training loss ({shown})")
    assert "\n" not in msg and isinstance(err.value, InputError)  # the CLI prints one line
    after = weights(p)
    assert len(after) == len(before) > 0
    assert all(torch.equal(a, b) for a, b in zip(after, before, strict=True))  # no step taken


def test_train_bc_names_the_step_where_the_loss_turns_nan(monkeypatch):
    real = bc_module.WindowedData.sample
    calls = []

    def sample(self, rows):
        batch = real(self, rows)
        calls.append(1)
        if len(calls) == 3:
            batch["action"] = torch.full_like(batch["action"], float("nan"))
        return batch

    monkeypatch.setattr(bc_module.WindowedData, "sample", sample)
    with pytest.raises(NonFiniteLossError, match=r"^bc \(crest_mlp\): step 3 of 5: non-finite"):
        train_bc(policy(), bc_data(), steps=5, batch_size=8, progress=False)


def test_base_bc_stops_and_saves_no_checkpoint(tmp_path):
    from crest_train.algos.pretrain import train_base
    from crest_train.config import Config, PolicyConfig
    from crest_train.states.demo import Demo

    data = with_value(bc_data(1, 20), "action", np.nan, column=3)
    demo = Demo(
        name="demo_0",
        states=np.zeros((20, 5)),
        actions=data["action"].astype(np.float64),
        obs={STATE: data[STATE], ENV_STATE: data[ENV_STATE]},
        model_file="",
        rewards=np.zeros(20),
        dones=np.zeros(20, np.int64),
    )
    cfg = Config(policy=PolicyConfig(bc_steps=3, batch_size=8))
    ckpt = tmp_path / "checkpoints" / "0_base"
    with pytest.raises(NonFiniteLossError, match=r"^0_base BC \(crest_mlp\): step 1 of 3: "):
        train_base(cfg, [demo], ckpt, progress=False)
    assert not ckpt.exists() and not ckpt.with_suffix(".train.json").exists()


@pytest.mark.parametrize("name", ["bc", "dagger", "dart", "filtered_bc"])
def test_each_fine_tuning_stage_stops_on_a_non_finite_loss(name, monkeypatch):
    cls = ALGOS.get(name)
    stage = ALGOS.make(name, cls.config(finetune_steps=4, batch_size=16))
    new = with_value(bc_data(10, 40, seed=1), "action", np.nan, column=2)  # 400 of 440 rows

    def collect(ctx):  # the stage's collected data, NaN in every new row
        return new, {"env_steps": 400, "expert_labels": 400}

    monkeypatch.setattr(stage, "collect", collect)
    ctx = StageContext(
        policy=policy(),
        resets=[],
        make_env=None,
        expert=None,
        demo_data=bc_data(),
        seed=0,
        progress=False,
        stage_name=f"1_{name}",
    )
    pattern = rf"^1_{name} fine-tuning \(crest_mlp\): step 1 of 4: non-finite training loss"
    with pytest.raises(NonFiniteLossError, match=pattern):
        stage.train(ctx)


def _ppo_parts(reward_nan: bool):
    """A real residual actor, value net, ClipPPOLoss + GAE and a 16-frame batch from it."""
    from tensordict import TensorDict
    from torchrl.data import Unbounded

    from crest_train.algos.residual_ppo import HIDDEN, ValueNet, build_actor, ppo_loss
    from crest_train.policies.residual import ResidualNet

    torch.manual_seed(0)
    net = ResidualNet(19, 7, HIDDEN, obs_mean=np.zeros(19), obs_std=np.ones(19))
    actor = build_actor(net, Unbounded((7,), dtype=torch.float32))
    loss_module, gae = ppo_loss(actor, ValueNet(net))
    frames = 16
    batch = TensorDict({"observation": torch.randn(frames, 19)}, batch_size=[frames])
    with torch.no_grad():
        actor(batch)
    reward = torch.zeros(frames, 1)
    if reward_nan:
        reward[5] = float("nan")
    flag = torch.zeros(frames, 1, dtype=torch.bool)
    batch["next"] = TensorDict(
        {
            "observation": torch.randn(frames, 19),
            "reward": reward,
            "done": flag,
            "terminated": flag.clone(),
            "truncated": flag.clone(),
        },
        batch_size=[frames],
    )
    return loss_module, gae, batch


@pytest.mark.parametrize("reward_nan", [False, True])
def test_residual_ppo_stops_on_a_non_finite_loss(reward_nan):
    from crest_train.algos.residual_ppo import ppo_update
    from crest_train.algos.residual_rl import ResidualRLConfig

    loss_module, gae, batch = _ppo_parts(reward_nan)
    cfg = ResidualRLConfig(ppo_epochs=2, ppo_minibatch=8)
    optim = torch.optim.Adam(loss_module.parameters(), lr=1e-3)
    stats = {"grad_steps": 0}
    before = [t.detach().clone() for t in loss_module.parameters()]
    gen = torch.Generator().manual_seed(0)
    if not reward_nan:  # the same batch, finite: trains (the batch is a valid PPO batch)
        assert np.isfinite(ppo_update(cfg, batch, loss_module, gae, optim, gen, stats))
        assert stats["grad_steps"] == 4
        return
    with pytest.raises(NonFiniteLossError) as err:
        ppo_update(cfg, batch, loss_module, gae, optim, gen, stats, stage="1_residual_rl")
    msg = str(err.value)
    assert msg.startswith("1_residual_rl PPO: non-finite loss at grad step 1 (loss_objective=")
    assert "\n" not in msg and stats["grad_steps"] == 0
    after = list(loss_module.parameters())
    assert all(torch.equal(a, b) for a, b in zip(after, before, strict=True))
