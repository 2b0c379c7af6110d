"""A city's training data for the recovery trainers: scaled, and scored.

A source is read with :func:`mdrc_rl.collectors.buffers.load_training_data` (a city buffer
folder or a trajectory file); both give the same dict (``scenario``, ``features``, ``states`` (E, T, N, 12, F), ``phases``,
``valid``), cut into windows by :func:`~mdrc_rl.trainers.recovery_trainer.training_windows`.
"""

from __future__ import annotations

import torch

#: Noise of the held-out fidelity check (sensor units): the paper's attack scale.
HELD_OUT_NOISE = 3.5


def city_windows(windows: dict[str, torch.Tensor], scaling: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(scaled states, phases, valid)`` of windows in a model's units (missing channels 0)."""
    scaled = (windows["states"] - scaling["mean"]) / scaling["scale"]
    return scaled * windows["valid"].view(-1, 1, 12, 1), windows["phases"], windows["valid"]


def held_out_fidelity(model, windows: dict[str, torch.Tensor], limit: int = 512, generator: torch.Generator | None = None) -> dict:
    """One-step recovery of a held-out city's states under Gaussian noise 3.5.

    For up to ``limit`` windows of ``history + 1`` clean decisions, the last state gets
    N(0, 3.5^2) noise on its existing channels and is denoised with the clean history and
    the oracle noise level. Returns the MAE (sensor units, existing channels) of the noisy
    and of the recovered state against the clean one: a cheap, fixed check of how theta
    transfers, logged every meta-epoch (the closed-loop evaluation is ``mdrc meta-report``).
    """
    states, phases, valid = windows["states"][:limit], windows["phases"][:limit], windows["valid"][:limit]
    history, clean = states[:, :-1], states[:, -1]
    mask = valid.unsqueeze(-1).to(states.dtype).expand_as(clean)
    noise = torch.randn(clean.shape, generator=generator) * HELD_OUT_NOISE * mask
    noisy = clean + noise
    recovered = model.denoise(noisy, history, phases[:, -1], valid, noise_std=HELD_OUT_NOISE)
    count = mask.sum().clamp(min=1)
    return {
        "noisy_mae": float(((noisy - clean).abs() * mask).sum() / count),
        "recovered_mae": float(((recovered - clean).abs() * mask).sum() / count),
    }
