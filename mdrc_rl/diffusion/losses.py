"""The non-Markovian training loss: recover a window of future states from one's own history.

A window holds H condition states and W future states of one intersection. Each future
state is noised to a random step t, its noise predicted given the current history, and
the history is shifted with the *reconstruction from x_t* (not the clean state), so the
model learns to recover from histories that are themselves recovered. The loss is the
noise MSE over existing channels, averaged over the W steps.
"""

from __future__ import annotations

import torch

from mdrc_rl.diffusion.samplers import q_sample
from mdrc_rl.diffusion.schedules import NoiseSchedule

#: Default bound of reconstructions fed back as history (normalised units): an x_0 estimate
#: from a step near T can be far off, and the history should stay plausible. The trainer
#: passes a bound from the data instead (1.5 x the largest scaled value).
RECONSTRUCTION_CLIP = 6.0


def non_markovian_loss(
    model,
    states: torch.Tensor,
    phases: torch.Tensor,
    valid: torch.Tensor,
    schedule: NoiseSchedule,
    history: int = 4,
    generator: torch.Generator | None = None,
    clip: float = RECONSTRUCTION_CLIP,
) -> torch.Tensor:
    """Mean noise-prediction MSE over the W = L - H future steps of each window.

    Args:
        model: ``model(x_t, t, history, phase, valid) -> eps``.
        states: (B, L, 12, F) normalised clean states, L = H + W consecutive decisions.
        phases: (B, L, P) one-hot phase in force at each state (the previous action).
        valid: (B, 12) existing channels.
        schedule: Noise schedule.
        history: H.
        generator: Random source for steps and noise.
        clip: Bound of the reconstructions fed back as history.
    """
    batch, length = states.shape[:2]
    if length <= history:
        raise ValueError(f"windows of {length} states leave no future step after a history of {history}")
    ab = schedule.alphas_cumprod.to(states.device)
    mask = valid.to(states.dtype).unsqueeze(-1)
    hist = states[:, :history]
    total = states.new_zeros(())
    for j in range(history, length):
        x0 = states[:, j]
        t = torch.randint(1, schedule.steps + 1, (batch,), generator=generator).to(states.device)
        noise = torch.randn(x0.shape, generator=generator).to(states.device) * mask
        x_t = q_sample(x0, ab[t], noise)
        pred_epsilon = model(x_t, t, hist, phases[:, j], valid)
        total = total + (((pred_epsilon - noise) * mask) ** 2).sum() / (mask.sum() * x0.shape[-1]).clamp(min=1)
        a = ab[t].view(-1, 1, 1)
        reconstruction = ((x_t - (1 - a).sqrt() * pred_epsilon) / a.sqrt()).clamp(-clip, clip)
        hist = torch.cat([hist[:, 1:], (reconstruction * mask).unsqueeze(1)], dim=1)
    return total / (length - history)
