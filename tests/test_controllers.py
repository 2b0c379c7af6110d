"""Rule-based controllers' decisions on crafted states."""

import pytest
import torch

from mdrc_rl import phases
from mdrc_rl.controllers import AdvancedMaxPressure, FixedTime, MaxPressure
from mdrc_rl.envs.topology import channel_index, phase_names


def phase_matrix(n_phases=4):
    return phases.phase_matrix(phase_names(n_phases))


def obs_with(channel_values: dict, n_agents=1, n_features=2, feature=0):
    obs = torch.zeros(n_agents, 12, n_features)
    for (agent, name), value in channel_values.items():
        obs[agent, channel_index(name[0], name[2]), feature] = value
    return obs


def test_max_pressure_picks_the_largest_phase_pressure():
    mp = MaxPressure(phase_matrix(), pressure_index=0)
    obs = obs_with({(0, "W_T"): 3.0, (0, "E_T"): 1.0, (0, "N_L"): 5.0, (1, "S_T"): 2.0}, n_agents=2)
    scores, action = mp(obs)
    assert scores[0].tolist() == [4.0, 0.0, 0.0, 5.0]
    assert action.tolist() == [3, 1]


def test_max_pressure_never_picks_an_unavailable_phase():
    available = torch.tensor([[True, True, False, True]])
    mp = MaxPressure(phase_matrix(), 0, phase_available=available)
    obs = obs_with({(0, "W_T"): -3.0, (0, "N_T"): -1.0, (0, "N_L"): -2.0})
    assert mp(obs)[1].tolist() == [1]  # phase 2 (score 0) is masked out


def test_advanced_max_pressure_keeps_phase_while_running_demand_is_high():
    amp = AdvancedMaxPressure(phase_matrix(), pressure_index=0, running_index=1)
    phase = torch.zeros(1, 8)
    phase[0, 0] = 1.0  # WT_ET is green
    pressure = obs_with({(0, "N_T"): 4.0})
    running = obs_with({(0, "W_T"): 4.0}, feature=1)
    assert amp(pressure + running, phase)[1].tolist() == [0]  # 4 running >= 4 pressure
    running = obs_with({(0, "W_T"): 3.0}, feature=1)
    assert amp(pressure + running, phase)[1].tolist() == [1]  # switch to NT_ST


def test_fixed_time_follows_the_benchmark_cycle():
    ft = FixedTime(phase_matrix(), decision_interval=15)
    obs = torch.zeros(1, 12, 1)
    actions = [int(ft(obs, torch.tensor(t))[1]) for t in range(0, 255, 15)]
    # First green 15 s, then 25 s green + 5 s yellow per phase: two decisions each.
    assert actions == [0, 1, 1, 2, 2, 3, 3, 0, 0, 1, 1, 2, 2, 3, 3, 0, 0]


def test_fixed_time_skips_phases_without_movements_and_batches():
    available = torch.tensor([[True, True, True, True], [True, False, True, False]])
    ft = FixedTime(phase_matrix(), 15, phase_available=available)
    obs = torch.zeros(3, 2, 12, 1)
    _, action = ft(obs, torch.tensor([0, 15, 45]))
    assert action.tolist() == [[0, 0], [1, 2], [2, 0]]


def test_fixed_time_rejects_misaligned_intervals():
    with pytest.raises(ValueError, match="do not fall on decisions"):
        FixedTime(phase_matrix(), decision_interval=20)
