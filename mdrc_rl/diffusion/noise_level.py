"""Estimate the noise level of an observation when the attack scale is unknown.

Traffic states change little from one decision to the next compared with the noise of an
attack, so the squared difference between the observation and a reference (the last
recovered state) is the clean change plus the noise. With the clean change's mean square
``clean_change_ms`` measured on training data,
``sigma^2 ~ mean((obs - reference)^2) - clean_change_ms`` over the existing channels.

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> ref = torch.randn(64, 12, 2, generator=g)
    >>> obs = ref + 0.8 * torch.randn(64, 12, 2, generator=g)
    >>> round(float(estimate_noise_level(obs, ref, clean_change_ms=0.0).mean()), 1)
    0.8
"""

from __future__ import annotations

import torch


def estimate_noise_level(
    observation: torch.Tensor,
    reference: torch.Tensor,
    clean_change_ms: float,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample noise std (B,) of ``observation`` (B, 12, F) given ``reference`` (B, 12, F)."""
    mask = torch.ones(observation.shape[:-1], dtype=observation.dtype, device=observation.device) if valid is None else valid.to(observation.dtype)
    mask = mask.unsqueeze(-1).expand_as(observation)
    square = ((observation - reference) ** 2 * mask).flatten(1).sum(-1)
    count = mask.flatten(1).sum(-1).clamp(min=1)
    return (square / count - float(clean_change_ms)).clamp(min=0).sqrt()
