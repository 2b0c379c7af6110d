"""``decisions_changed`` of the closed loop: the second controller call, exact and skipped when it cannot differ."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from mdrc_rl import keys
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure
from mdrc_rl.layout import PHASES_4
from mdrc_rl.phases import phase_matrix
from mdrc_rl.runs.episode import _ChangedDecisions
from mdrc_rl.runs.fidelity import action_on as _action_on

N = 5


def _policy() -> TensorDictModule:
    module = AdvancedMaxPressure(phase_matrix(PHASES_4), pressure_index=0, running_index=1)
    return TensorDictModule(module, in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=[keys.ACTION_VALUE, keys.ACTION])


def _decided(policy, observation: torch.Tensor, received: torch.Tensor) -> TensorDict:
    phase = torch.zeros(N, 8)
    phase[torch.arange(N), torch.arange(N) % 4] = 1.0
    agents = {"observation": observation, "observation_received": received, "phase": phase}
    return policy(TensorDict({keys.AGENTS: TensorDict(agents, batch_size=(N,))}, batch_size=()))


class _Counting(TensorDictModule):
    """The same controller through a subclass, so it takes the TensorDict path, counting its calls."""

    calls = 0

    def forward(self, td, *args, **kwargs):
        type(self).calls += 1
        return super().forward(td, *args, **kwargs)


def test_the_module_path_is_the_tensordict_path():
    gen = torch.Generator().manual_seed(0)
    policy = _policy()
    td = _decided(policy, torch.randn(N, 12, 2, generator=gen) * 4, torch.randn(N, 12, 2, generator=gen) * 4)
    received = td.get(keys.OBSERVATION_RECEIVED)
    expected = policy(td.clone(False).set(keys.OBSERVATION, received)).get(keys.ACTION)
    assert torch.equal(_action_on(policy, td, received), expected)
    assert torch.equal(_action_on(TensorDictSequential(policy), td, received), expected)  # the TensorDict path


def test_a_passed_on_reading_is_not_asked_again():
    counting = _Counting(_policy().module, in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=[keys.ACTION_VALUE, keys.ACTION])
    observation = torch.rand(N, 12, 2)
    td = _decided(counting, observation, observation.clone())  # the same bits in another tensor
    changed, before = _ChangedDecisions(), _Counting.calls
    changed.update(counting, td)
    assert (changed.changed, changed.total, _Counting.calls - before) == (0, N, 0)
    observation[0, 0, 1] = 0.0  # in place: the observation td holds
    signed = observation.clone()
    signed[0, 0, 1] = -0.0  # an equal value in other bits: asked again
    changed.update(counting, td.set(keys.OBSERVATION_RECEIVED, signed))
    assert (changed.total, _Counting.calls - before) == (2 * N, 1)
