"""Rule-based controllers as the benchmarks define them (DESIGN.md).

Each is a plain ``nn.Module`` over tensors; :func:`mdrc_rl.controllers.make_controller`
wraps it in a ``TensorDictModule`` that reads the observation keys and writes
``("agents", "action_value")`` (the score of every phase) and ``("agents", "action")``,
so an attack or recovery transform can sit in front of it unchanged. Inputs may carry
any leading batch dims before the agent dim. Those that read sensor values refuse
non-finite ones (:func:`~mdrc_rl.controllers.inputs.check_finite`); FixedTime reads only the
clock.

Examples:
    >>> import torch
    >>> phase_matrix = torch.tensor([[0., 1, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0],   # WT_ET
    ...                              [0., 0, 0, 0, 0, 0, 0, 1, 0, 0, 1, 0]])  # NT_ST
    >>> mp = MaxPressure(phase_matrix, pressure_index=0)
    >>> obs = torch.zeros(1, 12, 1); obs[0, 7, 0] = 5.0      # north straight queue
    >>> mp(obs)[1]
    tensor([1])
"""

from __future__ import annotations

import torch
from torch import nn

from mdrc_rl.controllers.inputs import check_finite


def phase_scores(per_channel: torch.Tensor, phase_matrix: torch.Tensor) -> torch.Tensor:
    """Sum a per-channel quantity (..., N, 12) over each phase's channels -> (..., N, P).

    A phase's pressure as MaxPressure and Advanced-MaxPressure compare it (and its running
    demand, for the latter's keep rule); :mod:`mdrc_rl.runs.fidelity` measures recoveries by it.
    """
    return per_channel @ phase_matrix.T


class _MaskedPhases(nn.Module):
    def __init__(self, phase_matrix: torch.Tensor, phase_available: torch.Tensor | None) -> None:
        super().__init__()
        self.register_buffer("phase_matrix", phase_matrix.float())
        if phase_available is None:
            phase_available = torch.ones(1, phase_matrix.shape[0], dtype=torch.bool)
        self.register_buffer("phase_available", phase_available.bool())

    def _mask(self, scores: torch.Tensor) -> torch.Tensor:
        return scores.masked_fill(~self.phase_available, float("-inf"))


class MaxPressure(_MaskedPhases):
    """Every decision, the phase with the largest summed movement pressure.

    A movement's pressure is its incoming queue minus the summed queue of its outgoing
    road's lanes (feature ``raw_pressure``).

    Args:
        phase_matrix: (P, 12) 1 where a phase gives a channel green.
        pressure_index: Position of the pressure feature in the observation's last dim.
        phase_available: Optional (N, P) mask of phases that serve any movement.
    """

    def __init__(self, phase_matrix, pressure_index: int, phase_available=None) -> None:
        super().__init__(phase_matrix, phase_available)
        self.pressure_index = int(pressure_index)

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        check_finite(observation, type(self).__name__)
        scores = self._mask(phase_scores(observation[..., self.pressure_index], self.phase_matrix))
        return scores, scores.argmax(dim=-1)


class AdvancedMaxPressure(_MaskedPhases):
    """Advanced-MaxPressure (Zhang et al., Advanced-XLight).

    Phases compete on *efficient* pressure (incoming queue minus the mean queue of the
    downstream lanes), and the current phase is kept while its running demand (moving
    vehicles within 167 m on its movements) is at least the largest phase pressure.

    Args:
        phase_matrix: (P, 12) 1 where a phase gives a channel green.
        pressure_index: Position of the ``pressure`` feature.
        running_index: Position of the ``running`` feature.
        phase_available: Optional (N, P) mask of phases that serve any movement.
    """

    def __init__(self, phase_matrix, pressure_index: int, running_index: int, phase_available=None):
        super().__init__(phase_matrix, phase_available)
        self.pressure_index = int(pressure_index)
        self.running_index = int(running_index)

    def forward(self, observation: torch.Tensor, phase: torch.Tensor):
        check_finite(observation, type(self).__name__)
        n_phases = self.phase_matrix.shape[0]
        scores = self._mask(phase_scores(observation[..., self.pressure_index], self.phase_matrix))
        current = phase[..., :n_phases].argmax(dim=-1)
        running = phase_scores(observation[..., self.running_index], self.phase_matrix)
        current_running = running.gather(-1, current.unsqueeze(-1)).squeeze(-1)
        keep = current_running >= scores.max(dim=-1).values
        return scores, torch.where(keep, current, scores.argmax(dim=-1))


class FixedTime(_MaskedPhases):
    """The phases in turn: ``green`` s of green and ``yellow`` s of yellow each.

    The very first green is ``first_green`` s (the benchmarks: 25 + 5 s, a 120 s cycle
    over four phases, first green 15 s). Phases that serve no movement at an intersection
    (missing approaches) are skipped there. Reads the episode clock ``sim_time``.

    Args:
        phase_matrix: (P, 12) 1 where a phase gives a channel green.
        decision_interval: Seconds between decisions; every phase boundary must fall on one.
        phase_available: Optional (N, P) mask of phases that serve any movement.
    """

    def __init__(
        self,
        phase_matrix,
        decision_interval: int = 15,
        green: int = 25,
        yellow: int = 5,
        first_green: int = 15,
        phase_available=None,
    ) -> None:
        super().__init__(phase_matrix, phase_available)
        slot = green + yellow
        if slot % decision_interval or first_green % decision_interval:
            raise ValueError(
                f"fixed-time slots of {green}+{yellow} s with a first green of {first_green} s "
                f"do not fall on decisions every {decision_interval} s"
            )
        self.slot = slot
        self.shift = slot - first_green
        # Per agent, the available phases in order, padded by repeating them.
        order = []
        for row in self.phase_available:
            idx = row.nonzero().flatten()
            order.append(idx if idx.numel() else torch.zeros(1, dtype=torch.long))
        width = max(len(o) for o in order)
        self.register_buffer("n_available", torch.tensor([len(o) for o in order]))
        self.register_buffer("order", torch.stack([o.repeat(width)[:width] for o in order]))

    def forward(self, observation: torch.Tensor, sim_time: torch.Tensor):
        n_agents = observation.shape[-3]
        slot_index = torch.div(sim_time.long() + self.shift, self.slot, rounding_mode="floor")
        batch = slot_index.shape
        slot_index = slot_index.unsqueeze(-1).expand(*batch, n_agents)
        position = slot_index % self.n_available.expand(n_agents)
        order = self.order.expand(*batch, n_agents, self.order.shape[-1])
        action = order.gather(-1, position.unsqueeze(-1)).squeeze(-1)
        scores = torch.nn.functional.one_hot(action, self.phase_matrix.shape[0]).float()
        return scores, action
