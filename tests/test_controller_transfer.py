"""Zero-shot transfer of learned controllers to another city (``transfer_from``)."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

import mdrc_rl
from mdrc_rl import keys
from mdrc_rl.controllers import (
    CoLightQNet,
    FRAPQNet,
    learned,
    load_controller,
    make_controller,
    required_features,
)
from mdrc_rl.controllers.colight import nearest_neighbours
from mdrc_rl.controllers.learned import controller_checkpoint, shipped_checkpoint
from mdrc_rl.envs.topology import PHASES_4


def source_weights(controller: str, city: str) -> dict:
    """The shipped checkpoint as read by plain torch, independently of the loader under test."""
    return torch.load(shipped_checkpoint(controller, city), weights_only=True)


def fake_env(n_agents: int, features=("pressure", "running"), seed: int = 0) -> SimpleNamespace:
    """What the loader reads of an env, for the checks that need no simulation."""
    positions = torch.rand(n_agents, 2, generator=torch.Generator().manual_seed(seed)) * 1000
    return SimpleNamespace(
        n_agents=n_agents, positions=positions, features=tuple(features), phase_names=PHASES_4,
        scenario=SimpleNamespace(name="elsewhere"),
    )  # fmt: skip


def open_env(scenario: str, controller: str, **cfg):
    return mdrc_rl.make_env(scenario, episode_seconds=60, features=list(required_features(controller)), **cfg)


@pytest.mark.sumo
@pytest.mark.parametrize("city", ["jinan_1", "hangzhou_1"])
def test_mplight_runs_zero_shot_on_grid2x2_with_the_source_weights(city):
    data = source_weights("advanced_mplight", city)
    source = FRAPQNet(data["layout"]["phase_names"], len(data["layout"]["features"]), **data["model_kwargs"])
    source.load_state_dict(data["state_dict"])
    env = open_env("grid2x2", "advanced_mplight")
    try:
        assert data["n_agents"] != env.n_agents and data["scenario"] != env.scenario.name
        policy = make_controller("advanced_mplight", env, transfer_from=city)
        td = env.rollout(4, policy)  # the whole 60 s episode
    finally:
        env.close()
    action, q = td[keys.ACTION], td[keys.ACTION_VALUE]
    assert action.shape == (4, 4) and q.shape == (4, 4, 4)
    assert bool(((action >= 0) & (action < 4)).all())
    assert torch.equal(action, q.argmax(-1))
    with torch.no_grad():
        expected = source(td[keys.OBSERVATION], td[keys.PHASE])
    torch.testing.assert_close(q, expected)
    assert q.std() > 0  # a real Q-function, not a constant


@pytest.mark.sumo
def test_colight_transfer_recomputes_the_neighbour_table_and_keeps_the_weights():
    data = source_weights("advanced_colight", "jinan_1")
    env = open_env("cologne8", "advanced_colight")
    try:
        neighbours = nearest_neighbours(env.positions, k=5)
        policy = load_controller("advanced_colight", env=env, transfer_from="jinan_1")
        td = env.rollout(3, policy)
    finally:
        env.close()
    assert data["neighbours"].shape == (12, 5) and neighbours.shape == (8, 5)
    assert torch.equal(policy[0].module.neighbours, neighbours)
    expected_net = CoLightQNet(neighbours, n_phases=4, n_features=2, **data["model_kwargs"])
    weights = {k: v for k, v in data["state_dict"].items() if k != "neighbours"}
    expected_net.load_state_dict({**weights, "neighbours": neighbours})
    with torch.no_grad():
        expected = expected_net(td[keys.OBSERVATION], td[keys.PHASE])
    assert td[keys.ACTION].shape == (3, 8)
    torch.testing.assert_close(td[keys.ACTION_VALUE], expected)


@pytest.mark.sumo
def test_colight_refuses_a_city_with_fewer_intersections_than_neighbours():
    env = open_env("grid2x2", "advanced_colight")
    try:
        with pytest.raises(ValueError, match=r"at least 5 intersections for a zero-shot transfer.*has 4"):
            make_controller("advanced_colight", env, transfer_from="jinan_1")
    finally:
        env.close()


@pytest.mark.sumo
@pytest.mark.parametrize(
    ("cfg", "field"),
    [({"features": ["queue", "running"]}, "features"), ({"features": ["pressure", "running"], "n_phases": 8}, "phase_names")],
)
def test_another_layout_is_refused_even_with_transfer_from(cfg, field):
    env = mdrc_rl.make_env("grid2x2", episode_seconds=60, **cfg)
    try:
        with pytest.raises(ValueError, match=rf"another observation layout.*{field}"):
            load_controller("advanced_mplight", env=env, transfer_from="jinan_1")
    finally:
        env.close()


@pytest.mark.sumo
def test_without_transfer_from_the_old_refusals_stay():
    env = open_env("grid2x2", "advanced_mplight")
    try:
        with pytest.raises(ValueError, match=r"does not fit this env: scenario 'jinan_1' != env's 'grid2x2'"):
            load_controller("advanced_mplight", path=shipped_checkpoint("advanced_mplight", "jinan_1"), env=env)
        with pytest.raises(ValueError, match=r"no shipped advanced_mplight checkpoint.*transfer_from=<city>"):
            make_controller("advanced_mplight", env)
    finally:
        env.close()


def test_a_checkpoint_file_transfers_whatever_its_file_name(tmp_path):
    copy = shutil.copy(shipped_checkpoint("advanced_mplight", "hangzhou_1"), tmp_path / "mine.pt")
    env = fake_env(3)
    policy = load_controller("advanced_mplight", env=env, transfer_from=copy)
    obs, phase = torch.randn(3, 12, 2) * 5, torch.eye(8)[torch.tensor([0, 1, 2])]
    td = policy(TensorDict({keys.OBSERVATION: obs, keys.PHASE: phase}, batch_size=[]))
    data = source_weights("advanced_mplight", "hangzhou_1")
    source = FRAPQNet(PHASES_4, 2, **data["model_kwargs"])
    source.load_state_dict(data["state_dict"])
    torch.testing.assert_close(td[keys.ACTION_VALUE], source(obs, phase).detach())
    assert controller_checkpoint("advanced_mplight", "elsewhere", transfer_from=copy) == copy


def test_a_weight_that_depends_on_the_intersection_count_refuses_transfer(monkeypatch):
    class PerIntersectionBias(CoLightQNet):
        def __init__(self, neighbours, n_phases, n_features, **kwargs):
            super().__init__(neighbours, n_phases, n_features, **kwargs)
            self.bias = torch.nn.Parameter(torch.zeros(neighbours.shape[0], n_phases))

    monkeypatch.setattr(learned, "CoLightQNet", PerIntersectionBias)
    data = source_weights("advanced_colight", "jinan_1")
    data["state_dict"] = {**data["state_dict"], "bias": torch.zeros(12, 4)}
    with pytest.raises(ValueError, match=r"from 12 to 6 intersections.*'bias \(12, 4\) -> \(6, 4\)'.*depend on"):
        learned.transfer_q_network(data, fake_env(6), "c.pt")


def test_transfer_argument_errors():
    env = fake_env(4)
    with pytest.raises(ValueError, match="neither a checkpoint file nor a city with a shipped.*'jinan_1'"):
        load_controller("advanced_mplight", env=env, transfer_from="atlantis")
    with pytest.raises(ValueError, match="needs the env"):
        load_controller("advanced_mplight", transfer_from="jinan_1")
    with pytest.raises(ValueError, match="not both"):
        load_controller("advanced_mplight", path="x.pt", env=env, transfer_from="jinan_1")
    with pytest.raises(ValueError, match="not the env's 'elsewhere'"):
        load_controller("advanced_mplight", "grid2x2", env=env, transfer_from="jinan_1")
    with pytest.raises(ValueError, match="only to learned controllers.*'max_pressure' is rule-based"):
        make_controller("max_pressure", env, transfer_from="jinan_1")


def test_controller_checkpoint_names_the_file_a_controller_loads():
    assert controller_checkpoint("advanced_colight", "jinan_2") == shipped_checkpoint("advanced_colight", "jinan_2")
    transfer = controller_checkpoint("advanced_mplight", "grid2x2", transfer_from="hangzhou_1")
    assert transfer == shipped_checkpoint("advanced_mplight", "hangzhou_1") and transfer.is_file()
    assert controller_checkpoint("fixed_time", "grid2x2") is None
    with pytest.raises(ValueError, match="applies only to learned controllers"):
        controller_checkpoint("fixed_time", "grid2x2", transfer_from="jinan_1")
    with pytest.raises(ValueError, match="unknown controller"):
        controller_checkpoint("colight", "grid2x2")
