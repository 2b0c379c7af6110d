"""`mdrc train-controller --resume` is exact across a hard target-network update."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueModule
from torchrl.objectives import DQNLoss, HardUpdate

from mdrc_rl.trainers import ControllerTrainConfig, ControllerTrainer
from mdrc_rl.trainers.controller_dqn import set_target_update_counter, target_update_counter


def tiny_updater(interval: int) -> tuple[DQNLoss, HardUpdate]:
    """A DQNLoss with a delayed (target) copy of a 3 -> 2 linear Q-network."""
    torch.manual_seed(0)
    value = TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["action_value"])
    policy = TensorDictSequential(value, QValueModule(spec=Categorical(2), action_value_key="action_value"))
    loss = DQNLoss(policy, action_space="categorical", delay_value=True)
    return loss, HardUpdate(loss, value_network_update_interval=interval)


def online_equals_target(loss: DQNLoss) -> bool:
    online = loss.value_network_params.flatten_keys(".")
    target = loss.target_value_network_params.flatten_keys(".")
    return all(torch.equal(online[k], target[k]) for k in online.keys(True, True))


def test_restored_counter_is_the_one_hard_update_acts_on():
    loss, updater = tiny_updater(interval=3)
    updater.step(), updater.step()  # two of three steps: the copy is due at the next one
    saved = target_update_counter(updater)
    assert saved == 2
    fresh_loss, fresh = tiny_updater(interval=3)
    set_target_update_counter(fresh, saved)
    with torch.no_grad():
        for param in fresh_loss.value_network_params.values(True, True):
            param.add_(1.0)
    assert not online_equals_target(fresh_loss)
    fresh.step()
    assert online_equals_target(fresh_loss) and target_update_counter(fresh) == 0


def test_counter_that_cannot_be_read_or_restored_is_an_error():
    with pytest.raises(TypeError, match="no integer 'counter'"):
        target_update_counter(SimpleNamespace(_steps=0))
    with pytest.raises(TypeError, match="no integer 'counter'"):
        set_target_update_counter(SimpleNamespace(_steps=0, value_network_update_interval=3), 1)
    _, updater = tiny_updater(interval=3)
    for bad in (3, -1, 1.0, True):
        with pytest.raises(ValueError, match=r"an int in \[0, 3\)"):
            set_target_update_counter(updater, bad)


def config(out_dir, rounds: int) -> ControllerTrainConfig:
    # 6 rounds, a hard target update every 4: the copy after round index 3 happens after
    # a stop at 3 rounds, i.e. in the resumed run.
    return ControllerTrainConfig(
        scenario="grid2x2", controller="advanced_mplight", rounds=rounds, episode_seconds=60,
        updates_per_round=5, target_update_rounds=4, out_dir=str(out_dir), logger="none",
        progress=False,
    )  # fmt: skip


def parameters(trainer: ControllerTrainer) -> dict[str, torch.Tensor]:
    """Online and target network parameters (the loss holds both) and the Q-network's."""
    loss = {f"loss.{k}": v.detach().clone() for k, v in trainer.loss.state_dict().items()}
    net = {f"q_net.{k}": v.detach().clone() for k, v in trainer.q_net.state_dict().items()}
    return {**loss, **net}


def target_parameters(trainer: ControllerTrainer) -> dict[str, torch.Tensor]:
    flat = trainer.loss.target_value_network_params.flatten_keys(".")
    return {k: v.detach().clone() for k, v in flat.items()}


@pytest.mark.sumo
def test_resume_across_a_target_update_matches_the_uninterrupted_run(tmp_path):
    full = ControllerTrainer(config(tmp_path / "full", rounds=6))
    try:
        full.train()
        expected, expected_target = parameters(full), target_parameters(full)
        expected_counter = target_update_counter(full.target_updater)
    finally:
        full.close()
    first = ControllerTrainer(config(tmp_path / "resumed", rounds=3))
    try:
        first.train()  # "killed" after round 3 of 6
        target_at_stop = target_parameters(first)
    finally:
        first.close()
    resumed = ControllerTrainer(config(tmp_path / "resumed", rounds=6))
    try:
        resumed.train(resume=True)
        got = parameters(resumed)
        got_counter = target_update_counter(resumed.target_updater)
    finally:
        resumed.close()
    assert resumed.round == 6
    # The uninterrupted run copied the online network into the target after the stop point.
    assert any(not torch.equal(target_at_stop[k], v) for k, v in expected_target.items())
    assert any("target" in k for k in expected), sorted(expected)
    assert got.keys() == expected.keys()
    differ = [key for key, value in expected.items() if not torch.equal(got[key], value)]
    assert not differ, f"parameters differ from the uninterrupted run: {differ}"
    assert got_counter == expected_counter == 2
