"""Advanced-CoLight's Q-network: graph attention over each intersection's nearest neighbours.

CoLight (Wei et al., 2019): every intersection embeds its own observation, then attends
over its ``k`` nearest intersections (itself included, k = 5 by default) with multi-head
dot-product attention; the attended embedding gives the phase Q-values. The neighbour
lists come from intersection positions and are fixed per city, so they are stored with
the network (and in its checkpoints).

Examples:
    >>> import torch
    >>> positions = torch.tensor([[0., 0.], [300., 0.], [0., 300.], [900., 900.]])
    >>> nearest_neighbours(positions, k=2).tolist()
    [[0, 1], [1, 0], [2, 0], [3, 1]]
    >>> net = CoLightQNet(nearest_neighbours(positions, 2), n_phases=4, n_features=2)
    >>> net(torch.randn(3, 4, 12, 2), torch.zeros(3, 4, 8)).shape
    torch.Size([3, 4, 4])
"""

from __future__ import annotations

import torch
from torch import nn

from mdrc_rl.controllers.inputs import check_finite
from mdrc_rl.layout import MAX_PHASES, N_CHANNELS


def nearest_neighbours(positions: torch.Tensor, k: int = 5) -> torch.Tensor:
    """Indices (N, k') of each intersection's k nearest, itself first; k' = min(k, N)."""
    if positions.ndim != 2 or positions.shape[-1] != 2:
        raise ValueError(f"positions must be (N, 2), got {tuple(positions.shape)}")
    dist = torch.cdist(positions.double(), positions.double())
    # Itself first even where two junctions coincide; ties broken by index (stable sort).
    dist.fill_diagonal_(-1.0)
    return dist.argsort(dim=-1, stable=True)[:, : min(k, positions.shape[0])]


class CoLightQNet(nn.Module):
    """Q-values (…, N, P) from observations (…, N, 12, F) and phases (…, N, 8).

    Args:
        neighbours: (N, k) neighbour indices, row i starting with i.
        n_phases: P.
        n_features: F.
        embed_dim: Observation embedding width.
        n_heads: Attention heads.
        head_dim: Width per head.
        obs_scale: Multiplies the sensor values before the first layer.
    """

    def __init__(
        self,
        neighbours: torch.Tensor,
        n_phases: int,
        n_features: int,
        embed_dim: int = 32,
        n_heads: int = 5,
        head_dim: int = 16,
        obs_scale: float = 0.1,
    ) -> None:
        super().__init__()
        self.register_buffer("neighbours", neighbours.long())
        self.n_heads, self.head_dim = n_heads, head_dim
        self.obs_scale = float(obs_scale)
        self.embed = nn.Sequential(
            nn.Linear(N_CHANNELS * n_features + MAX_PHASES, embed_dim),
            nn.ReLU(),
            nn.Linear(embed_dim, embed_dim),
            nn.ReLU(),
        )
        self.query = nn.Linear(embed_dim, n_heads * head_dim)
        self.key = nn.Linear(embed_dim, n_heads * head_dim)
        self.value = nn.Linear(embed_dim, n_heads * head_dim)
        self.out = nn.Sequential(nn.Linear(n_heads * head_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, n_phases))

    def attention(self, observation: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
        """Attention weights (…, N, heads, k) of every intersection over its neighbours."""
        return self._attend(observation, phase)[1]

    def _attend(self, observation, phase):
        n = observation.shape[-3]
        if n != self.neighbours.shape[0]:
            raise ValueError(
                f"this network was built for {self.neighbours.shape[0]} intersections, got {n}"
            )
        check_finite(observation, "Advanced-CoLight (CoLightQNet)")
        flat = observation.flatten(-2) * self.obs_scale
        h = self.embed(torch.cat([flat, phase], dim=-1))  # (..., N, E)
        heads = (*h.shape[:-1], self.n_heads, self.head_dim)
        q = self.query(h).view(heads)  # (..., N, H, D)
        k = self.key(h).view(heads)[..., self.neighbours, :, :]  # (..., N, K, H, D)
        v = self.value(h).view(heads)[..., self.neighbours, :, :]
        logits = torch.einsum("...nhd,...nkhd->...nhk", q, k) / self.head_dim**0.5
        weights = logits.softmax(dim=-1)
        mixed = torch.einsum("...nhk,...nkhd->...nhd", weights, v).flatten(-2)
        return mixed, weights

    def forward(self, observation: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
        return self.out(self._attend(observation, phase)[0])
