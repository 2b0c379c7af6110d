"""Advanced-MPLight's Q-network: FRAP-style phase competition, shared by all intersections.

FRAP (Zheng et al., 2019) scores a phase by letting it compete with every other phase:

1. each of the 8 non-right movements gets a demand embedding from its features (here
   efficient pressure, running vehicles and whether the movement is green now);
2. a phase's embedding is the sum of its movements' embeddings;
3. for every ordered pair (p, q), p != q, a pair embedding from [e_p, e_q] is weighted by a
   learned embedding of the pair's *relation* (whether p and q share a movement), and the
   weighted pair scores summed over q give Q(p).

All weights are shared over movements, phases and intersections, so the network is
equivariant to relabelling the approaches (turning the junction by 90 degrees permutes
the Q-values in the same way) and one network serves every intersection and city.

Examples:
    >>> import torch
    >>> net = FRAPQNet(phase_names=("WT_ET", "NT_ST", "WL_EL", "NL_SL"), n_features=2)
    >>> obs, phase = torch.randn(5, 12, 2), torch.eye(8)[torch.tensor([0, 1, 2, 3, 0])]
    >>> net(obs, phase).shape
    torch.Size([5, 4])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mdrc_rl.controllers.inputs import check_finite
from mdrc_rl.layout import N_CHANNELS, TURNS, phase_channels

#: The 8 movements that phases switch (right turns are always green).
MOVEMENTS = tuple(c for c in range(N_CHANNELS) if TURNS[c % 3] != "R")


class FRAPQNet(nn.Module):
    """Phase-competition Q-network over (…, 12, F) observations and (…, 8) phase one-hots.

    Args:
        phase_names: The env's phases, e.g. ``("WT_ET", "NT_ST", "WL_EL", "NL_SL")``.
        n_features: F, sensor features per channel.
        embed_dim: Movement and phase embedding width.
        hidden_dim: Width of the pair-competition layers.
        obs_scale: Multiplies the sensor values before the first layer (vehicle counts of
            tens become values of order one).
    """

    def __init__(
        self,
        phase_names: Sequence[str],
        n_features: int,
        embed_dim: int = 16,
        hidden_dim: int = 32,
        obs_scale: float = 0.1,
    ) -> None:
        super().__init__()
        self.phase_names = tuple(phase_names)
        self.obs_scale = float(obs_scale)
        n_phases = len(self.phase_names)
        members = torch.zeros(n_phases, len(MOVEMENTS))
        for p, name in enumerate(self.phase_names):
            for c in phase_channels(name):
                members[p, MOVEMENTS.index(c)] = 1.0
        self.register_buffer("members", members)  # (P, 8)
        # Relation of each ordered pair: 0 = share no movement, 1 = share one; the diagonal
        # is masked out of the sum.
        shared = (members @ members.T > 0).long()
        self.register_buffer("relation", shared)
        self.register_buffer("off_diagonal", 1.0 - torch.eye(n_phases))
        self.demand = nn.Sequential(nn.Linear(n_features + 1, embed_dim), nn.ReLU())
        self.pair = nn.Sequential(
            nn.Linear(2 * embed_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU()
        )
        self.relation_embed = nn.Embedding(2, hidden_dim)
        self.score = nn.Linear(hidden_dim, 1)

    def forward(self, observation: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
        check_finite(observation, "Advanced-MPLight (FRAPQNet)")
        n_phases = self.members.shape[0]
        moves = observation[..., MOVEMENTS, :] * self.obs_scale  # (..., 8, F)
        current = phase[..., :n_phases]  # (..., P)
        green_now = (current @ self.members).clamp(max=1.0).unsqueeze(-1)  # (..., 8, 1)
        demand = self.demand(torch.cat([moves, green_now], dim=-1))  # (..., 8, E)
        phase_embed = self.members @ demand  # (..., P, E)
        e_p = phase_embed.unsqueeze(-2).expand(*phase_embed.shape[:-2], n_phases, n_phases, -1)
        e_q = phase_embed.unsqueeze(-3).expand_as(e_p)
        pair = self.pair(torch.cat([e_p, e_q], dim=-1)) * self.relation_embed(self.relation)
        scores = self.score(pair).squeeze(-1) * self.off_diagonal  # (..., P, P)
        return scores.sum(dim=-1)
