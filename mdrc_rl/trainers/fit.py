"""The one fit loop of the denoiser trainers: sample a batch of windows, the loss, a step.

Single-city training (an epoch's permutation in batches), the Reptile inner loop and the
pooled baseline (batches drawn with replacement) and few-shot adaptation all run
:func:`fit_steps`; they differ only in where their batches come from and what follows a
step (the single-city trainer's weight average). The batches are drawn lazily, as the loop
asks for them, from the same generator the loss draws its noise from, so a run is
reproducible from its seed.

Examples:
    >>> import torch
    >>> from mdrc_rl.diffusion import ConditionalDenoiser, make_schedule
    >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
    >>> model = DiffusionRecovery(ConditionalDenoiser(hidden_dim=16), ("pressure", "running"))
    >>> windows = (torch.randn(8, 10, 12, 2), torch.eye(8)[torch.zeros(8, 10, dtype=torch.long)], torch.ones(8, 12, dtype=torch.bool))
    >>> g = torch.Generator().manual_seed(0)
    >>> optimizer = torch.optim.Adam(model.denoiser.parameters(), lr=1e-3)
    >>> losses = fit_steps(model, optimizer, windows, random_batches(8, 4, 3, g), make_schedule("paper", 100), 4, g, 6.0)
    >>> len(losses)
    3
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import torch

from mdrc_rl.diffusion import non_markovian_loss
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.diffusion.schedules import NoiseSchedule


def random_batches(n: int, batch_size: int, steps: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """``steps`` batches of ``min(batch_size, n)`` window indices drawn with replacement."""
    for _ in range(steps):
        yield torch.randint(n, (min(batch_size, n),), generator=generator)


def epoch_batches(n: int, batch_size: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """One pass over ``n`` windows in a random order, in batches of ``batch_size`` (the last may be smaller)."""
    order = torch.randperm(n, generator=generator)
    for i in range(0, n, batch_size):
        yield order[i : i + batch_size]


def fit_steps(
    model: DiffusionRecovery,
    optimizer: torch.optim.Optimizer,
    windows: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    batches: Iterable[torch.Tensor],
    schedule: NoiseSchedule,
    history: int,
    generator: torch.Generator,
    clip: float,
    after_step: Callable[[], None] | None = None,
) -> list[float]:
    """One Adam step of the non-Markovian loss per batch; the losses.

    Args:
        model: The recovery model whose denoiser is trained (put in train mode here).
        optimizer: Over ``model.denoiser``'s parameters.
        windows: ``(scaled states (M, L, 12, F), phases (M, L, P), valid (M, 12))``.
        batches: Window indices per step, drawn as the loop asks for them.
        schedule: The model's noise schedule.
        history: Condition states at the start of a window.
        generator: What the loss draws its steps and noise from.
        clip: The bound of the sampled states (the model's ``sample_clip``).
        after_step: Called after each optimizer step (a weight average).
    """
    scaled, phases, valid = windows
    model.train()
    losses = []
    for idx in batches:
        loss = non_markovian_loss(model.denoiser, scaled[idx], phases[idx], valid[idx], schedule, history, generator, clip)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if after_step is not None:
            after_step()
        losses.append(loss.item())
    return losses
