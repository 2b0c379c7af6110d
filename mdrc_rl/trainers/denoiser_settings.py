"""The settings every denoiser training shares (single-city, Reptile, few-shot), and the model they build.

Defaults are the paper's table (DESIGN.md): batch 16, Adam 3e-4, buffer 240 per
intersection, condition length 4, non-Markovian window 6, T = 100 with the paper's
schedule, embed 64 / hidden 256 / attention 64 with 4 heads.

Examples:
    >>> DenoiserSettings().history, DenoiserSettings().diffusion_steps
    (4, 100)
    >>> DenoiserSettings(heads=3)
    Traceback (most recent call last):
    ...
    ValueError: attention_dim (64) must be a multiple of heads (3)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery

SCHEDULES = ("paper", "linear", "cosine")


@dataclass
class DenoiserSettings:
    """Model and optimisation settings shared by the recovery trainers."""

    batch_size: int = 16
    """Windows per gradient step."""
    lr: float = 3e-4
    """Adam learning rate."""
    buffer_per_intersection: int = 240
    """Most recent decisions kept per intersection."""
    history: int = 4
    """Condition states."""
    window: int = 6
    """Future steps of the non-Markovian loss."""
    schedule: str = "paper"
    """paper, linear or cosine."""
    diffusion_steps: int = 100
    """T."""
    embed_dim: int = 64
    """State / step / phase embedding width."""
    hidden_dim: int = 256
    """MLP width."""
    attention_dim: int = 64
    """Attention width."""
    heads: int = 4
    """Attention heads."""
    seed: int = 0
    """Seed of initialisation, sampling of batches, steps and noise."""
    logger: str = "wandb"
    """wandb (offline by default), csv or none."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        bounds = {"batch_size": (1, 65_536), "buffer_per_intersection": (2, 10_000_000), "history": (1, 64),
                  "window": (1, 64), "diffusion_steps": (1, 1000), "embed_dim": (1, 4096), "hidden_dim": (1, 4096),
                  "attention_dim": (1, 4096), "heads": (1, 64)}  # fmt: skip
        for key, (low, high) in bounds.items():
            check_int(self, key, low, high)
        if self.history + self.window > self.buffer_per_intersection:
            raise ValueError(f"history + window ({self.history + self.window}) must fit in buffer_per_intersection "
                             f"({self.buffer_per_intersection})")  # fmt: skip
        if self.attention_dim % self.heads:
            raise ValueError(f"attention_dim ({self.attention_dim}) must be a multiple of heads ({self.heads})")
        if not 0.0 < float(self.lr) < 1.0:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be an integer in [0, 2**63), got {self.seed!r}")

    def new_model(self, features: Sequence[str], scaling: dict) -> DiffusionRecovery:
        """A fresh :class:`DiffusionRecovery` with this architecture and the data's scaling.

        The denoiser's initial weights come from ``torch.manual_seed(seed)``.
        """
        torch.manual_seed(self.seed)
        denoiser = ConditionalDenoiser(
            n_features=len(features), history=self.history, embed_dim=self.embed_dim,
            hidden_dim=self.hidden_dim, attention_dim=self.attention_dim, heads=self.heads,
        )  # fmt: skip
        return DiffusionRecovery(
            denoiser, tuple(features), self.schedule, self.diffusion_steps,
            scaling["mean"], scaling["scale"], scaling["clean_change_ms"], scaling["sample_clip"],
        )  # fmt: skip


def check_int(settings, key: str, low: int, high: int) -> None:
    """``ValueError`` unless ``settings.<key>`` is an integer (not a bool) in ``[low, high]``."""
    value = getattr(settings, key)
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{key} must be an integer in [{low}, {high}], got {value!r}")
