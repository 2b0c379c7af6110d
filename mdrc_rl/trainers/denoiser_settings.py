"""The model a denoiser training builds from its settings (:class:`~mdrc_rl.configs.training.DenoiserSettings`).

Examples:
    >>> from mdrc_rl.configs.training import DenoiserSettings
    >>> scaling = {"mean": torch.zeros(2), "scale": 1.0, "clean_change_ms": 1.0, "sample_clip": 10.0}
    >>> new_model(DenoiserSettings(hidden_dim=8), ("pressure", "running"), scaling).features
    ('pressure', 'running')
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mdrc_rl.configs.training import DenoiserSettings, check_int
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery

__all__ = ["DenoiserSettings", "check_int", "new_model"]


def new_model(settings: DenoiserSettings, features: Sequence[str], scaling: dict) -> DiffusionRecovery:
    """A fresh :class:`DiffusionRecovery` with this architecture and the data's scaling.

    The denoiser's initial weights come from ``torch.manual_seed(seed)``.
    """
    torch.manual_seed(settings.seed)
    denoiser = ConditionalDenoiser(
        n_features=len(features), history=settings.history, embed_dim=settings.embed_dim,
        hidden_dim=settings.hidden_dim, attention_dim=settings.attention_dim, heads=settings.heads,
    )  # fmt: skip
    return DiffusionRecovery(
        denoiser, tuple(features), settings.schedule, settings.diffusion_steps,
        scaling["mean"], scaling["scale"], scaling["clean_change_ms"], scaling["sample_clip"],
    )  # fmt: skip
