"""The phase layout as tensors: one matrix for the env, the mock, the offline controller and the attack."""

import pytest
import torch

from mdrc_rl.layout import PHASES_4, PHASES_8, phase_channels, phase_names
from mdrc_rl.phases import phase_availability, phase_matrix
from mdrc_rl.studies.recovery_report import replay_policy
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms.attacks.structured import phase_channel_matrix


def test_every_phase_row_serves_exactly_its_two_channels():
    matrix = phase_matrix(PHASES_8)
    assert matrix.shape == (8, 12)
    for row, name in zip(matrix, PHASES_8, strict=True):
        assert sorted(row.nonzero().flatten().tolist()) == sorted(phase_channels(name))


def test_a_phase_is_available_only_where_one_of_its_movements_exists():
    valid = torch.zeros(3, 12, dtype=torch.bool)
    valid[1, phase_channels("NT_ST")[0]] = True  # one through movement from the north
    valid[2] = True
    available = phase_availability(valid, phase_matrix(PHASES_4))
    assert available.tolist() == [[False] * 4, [False, True, False, False], [True] * 4]


def test_a_bad_phase_name_is_refused():
    with pytest.raises(ValueError, match="bad phase name"):
        phase_matrix(["WTET"])


def test_the_mock_env_the_attack_and_the_offline_controller_share_the_matrix():
    env = MockSignalEnv(n_agents=3)
    assert torch.equal(env.phase_matrix, phase_matrix(phase_names(4)))
    assert torch.equal(env.phase_available, phase_availability(env.valid, env.phase_matrix))
    assert torch.equal(phase_channel_matrix()[:4], env.phase_matrix)  # the 8-phase set begins with the 4-phase one
    data = {"controller": "advanced_max_pressure", "features": ("pressure", "running"), "valid": env.valid}
    module = replay_policy(data).module
    assert torch.equal(module.phase_available, env.phase_available)
