"""The conditional noise predictor epsilon_theta(x_t, t, history, previous phase).

One intersection at a time, in the shared 12-channel layout, so one model serves every
city: the batch dim is (episodes x intersections) flattened. The current noisy state and
the diffusion step form the query of an attention over the last H recovered states of the
same intersection (each with a learned lag embedding); the attended history, the state,
the step and the previous phase then go through an MLP that predicts the noise. Channels
that do not exist at the intersection are zero and the predicted noise there is zeroed.

Examples:
    >>> import torch
    >>> net = ConditionalDenoiser(n_features=2)
    >>> x, hist = torch.randn(5, 12, 2), torch.randn(5, 4, 12, 2)
    >>> phase = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 3, 0]), 8).float()
    >>> net(x, torch.tensor([1, 10, 50, 99, 100]), hist, phase).shape
    torch.Size([5, 12, 2])
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

from mdrc_rl.checkpoint_checks import check_keys, check_size

N_CHANNELS = 12
#: Allowed range of each size setting. Checked before any layer is built, so settings read
#: from a checkpoint cannot make the loader allocate an enormous network.
SIZE_LIMITS: dict[str, tuple[int, int]] = {
    "n_features": (1, 64),
    "history": (1, 256),
    "n_phases": (1, 64),
    "embed_dim": (2, 4096),
    "hidden_dim": (1, 4096),
    "attention_dim": (1, 4096),
    "heads": (1, 64),
}


def check_denoiser_settings(settings: Mapping, source: str = "ConditionalDenoiser") -> dict[str, int]:
    """Check a full set of :class:`ConditionalDenoiser` settings against :data:`SIZE_LIMITS`.

    Args:
        settings: One value per key of :data:`SIZE_LIMITS`, no other key.
        source: Where the settings come from (a checkpoint file), for messages.

    Returns:
        The settings as ints.

    Raises:
        ValueError: a missing or unknown key, a value that is not an int or is out of
            range, an odd ``embed_dim`` or an ``attention_dim`` not divisible by ``heads``.

    Examples:
        >>> check_denoiser_settings({**dict.fromkeys(SIZE_LIMITS, 4), "hidden_dim": 10**9}, "m.pt")
        Traceback (most recent call last):
        ...
        ValueError: m.pt hidden_dim=1000000000 is out of range: expected an int in [1, 4096]
    """
    check_keys(settings, SIZE_LIMITS, source)
    sizes = {k: check_size(settings[k], k, *SIZE_LIMITS[k], source) for k in SIZE_LIMITS}
    if sizes["embed_dim"] % 2:
        # The sinusoidal step embedding has an even width.
        raise ValueError(f"{source} embed_dim={sizes['embed_dim']} must be even")
    if sizes["attention_dim"] % sizes["heads"]:
        raise ValueError(
            f"{source} attention_dim ({sizes['attention_dim']}) must be divisible by heads ({sizes['heads']})"
        )
    return sizes


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of integer steps (B,) (Transformer / DDPM style)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = t.float().unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConditionalDenoiser(nn.Module):
    """epsilon_theta for one intersection's (12, F) sensor state.

    Args:
        n_features: F, features per channel.
        history: H, recovered states it is conditioned on.
        n_phases: Width of the one-hot phase.
        embed_dim: State, step and phase embedding width (paper: 64).
        hidden_dim: MLP width (paper: 256).
        attention_dim: Attention width (paper: 64).
        heads: Attention heads.

    Raises:
        ValueError: a size out of :data:`SIZE_LIMITS` (see :func:`check_denoiser_settings`).
    """

    def __init__(
        self,
        n_features: int = 2,
        history: int = 4,
        n_phases: int = 8,
        embed_dim: int = 64,
        hidden_dim: int = 256,
        attention_dim: int = 64,
        heads: int = 4,
    ) -> None:
        super().__init__()
        sizes = check_denoiser_settings(
            {"n_features": n_features, "history": history, "n_phases": n_phases, "embed_dim": embed_dim,
             "hidden_dim": hidden_dim, "attention_dim": attention_dim, "heads": heads}
        )  # fmt: skip
        n_features, history, n_phases, embed_dim, hidden_dim, attention_dim, heads = sizes.values()
        self.n_features, self.history, self.n_phases = n_features, history, n_phases
        self.embed_dim = embed_dim
        width = N_CHANNELS * self.n_features
        self.state_in = nn.Sequential(nn.Linear(width + N_CHANNELS, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim))
        self.history_in = nn.Sequential(nn.Linear(width, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim))
        self.lag = nn.Parameter(torch.zeros(self.history, embed_dim))
        self.time_in = nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim))
        self.phase_in = nn.Linear(self.n_phases, embed_dim)
        self.to_query = nn.Linear(embed_dim, attention_dim)
        self.to_key = nn.Linear(embed_dim, attention_dim)
        self.to_value = nn.Linear(embed_dim, attention_dim)
        self.heads = heads
        self.head = nn.Sequential(
            nn.Linear(2 * embed_dim + attention_dim + embed_dim, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, width),
        )

    def condition(self, history: torch.Tensor, phase: torch.Tensor, valid: torch.Tensor | None = None) -> dict:
        """Everything that depends on the condition only, computed once per recovery.

        A sampler calls the network at many steps with the same history and phase; the
        attention keys and values and the phase embedding are the same at every step.
        """
        batch = history.shape[0]
        if history.shape[1:] != (self.history, N_CHANNELS, self.n_features):
            raise ValueError(
                f"expected history (B, {self.history}, 12, {self.n_features}), got {tuple(history.shape)}"
            )
        if valid is None:
            valid = torch.ones(batch, N_CHANNELS, dtype=history.dtype, device=history.device)
        memory = self.history_in(history.flatten(2)) + self.lag  # (B, H, E)
        k = self.to_key(memory).view(batch, self.history, self.heads, -1).transpose(1, 2)
        v = self.to_value(memory).view(batch, self.history, self.heads, -1).transpose(1, 2)
        phase = self.phase_in(phase[..., : self.n_phases].to(history.dtype))
        return {"k": k, "v": v, "phase": phase, "valid": valid.to(history.dtype)}

    def forward_conditioned(self, x_t: torch.Tensor, t: torch.Tensor, context: dict) -> torch.Tensor:
        """Predicted noise of x_t (B, 12, F) at steps t (B,) given :meth:`condition`'s output."""
        batch = x_t.shape[0]
        if x_t.shape[1:] != (N_CHANNELS, self.n_features):
            raise ValueError(f"expected x_t (B, 12, {self.n_features}), got {tuple(x_t.shape)}")
        valid = context["valid"]
        state = self.state_in(torch.cat([x_t.flatten(1), valid], dim=-1))  # (B, E)
        time = self.time_in(timestep_embedding(t, self.embed_dim))
        q = self.to_query(state + time).view(batch, self.heads, 1, -1)
        attended = torch.nn.functional.scaled_dot_product_attention(q, context["k"], context["v"]).reshape(batch, -1)
        out = self.head(torch.cat([state, attended, time, context["phase"]], dim=-1))
        return out.view(batch, N_CHANNELS, self.n_features) * valid.unsqueeze(-1)

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        history: torch.Tensor,
        phase: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted noise (B, 12, F) of x_t (B, 12, F) at steps t (B,), given the history
        (B, H, 12, F), the one-hot previous phase (B, n_phases) and valid channels (B, 12)."""
        if x_t.shape[1:] != (N_CHANNELS, self.n_features) or history.shape[1:] != (self.history, N_CHANNELS, self.n_features):
            raise ValueError(
                f"expected x_t (B, 12, {self.n_features}) and history (B, {self.history}, 12, "
                f"{self.n_features}), got {tuple(x_t.shape)} and {tuple(history.shape)}"
            )
        return self.forward_conditioned(x_t, t, self.condition(history, phase, valid))
