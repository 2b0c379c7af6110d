"""The one fit loop of the denoiser trainers: sample a batch of windows, the loss, a step.

Single-city training (an epoch's permutation in batches), the Reptile inner loop and the
pooled baseline (batches drawn with replacement) and few-shot adaptation all run
:func:`fit_steps`; they differ only in where their batches come from and what follows a
step (the single-city trainer's weight average). A city's windows (a TensorDict of batch
(M,) cut by :func:`mdrc_rl.collectors.windows.decision_windows`, in model units) are the
storage of a TorchRL :class:`~torchrl.data.ReplayBuffer` (:func:`window_buffer`) whose
sampler draws from the same generator the loss draws its noise from, lazily, as the loop
asks for batches, so a run is reproducible from its seed: with replacement
``torch.randint(n, (b,), generator=g)`` per batch, an epoch ``torch.randperm(n, generator=g)``
in slices (:class:`EpochSampler`), the draws the trainers made before they sampled through
TorchRL (``tests/test_fit.py`` holds them to it, and to the models they trained).

Examples:
    >>> import torch
    >>> from mdrc_rl.diffusion import ConditionalDenoiser, make_schedule
    >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
    >>> from tensordict import TensorDict
    >>> model = DiffusionRecovery(ConditionalDenoiser(hidden_dim=16), ("pressure", "running"))
    >>> windows = TensorDict({"states": torch.randn(8, 10, 12, 2), "phases": torch.eye(8)[torch.zeros(8, 10, dtype=torch.long)],
    ...                       "valid": torch.ones(8, 12, dtype=torch.bool)}, batch_size=[8])
    >>> g = torch.Generator().manual_seed(0)
    >>> optimizer = torch.optim.Adam(model.denoiser.parameters(), lr=1e-3)
    >>> losses = fit_steps(model, optimizer, random_batches(windows, 4, 3, g), make_schedule("paper", 100), 4, g, 6.0)
    >>> len(losses)
    3
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler, ReplayBuffer, SamplerWithoutReplacement, TensorStorage

from mdrc_rl import keys
from mdrc_rl.diffusion import non_markovian_loss
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.diffusion.schedules import NoiseSchedule


class EpochSampler(SamplerWithoutReplacement):
    """TorchRL's sampler without replacement, drawing each pass's permutation when its first batch is asked for.

    :class:`~torchrl.data.SamplerWithoutReplacement` draws the next permutation as soon as
    the last batch of a pass is handed out, before the loss of that batch draws its noise
    from the same generator: the noise, and every trained model, would change. This one
    draws it lazily, so a pass takes exactly ``torch.randperm(n, generator=g)`` and then
    nothing until the next pass begins; the last batch of a pass may be smaller
    (``drop_last`` is not offered), and iterating a replay buffer over it gives one pass.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import ReplayBuffer, TensorStorage
        >>> data = TensorDict({"i": torch.arange(5)}, batch_size=[5])
        >>> rb = ReplayBuffer(storage=TensorStorage(data), sampler=EpochSampler(), batch_size=2,
        ...                   generator=torch.Generator().manual_seed(0))
        >>> order = torch.randperm(5, generator=torch.Generator().manual_seed(0)).tolist()
        >>> [b["i"].tolist() for b in rb] == [order[:2], order[2:4], order[4:]]
        True
        >>> [len(b) for b in rb]   # the next pass: a fresh permutation
        [2, 2, 1]
    """

    def __init__(self) -> None:
        super().__init__(drop_last=False, shuffle=True)

    def _single_sample(self, len_storage: int, batch_size: int) -> torch.Tensor:
        index, rest = self._sample_list[:batch_size], self._sample_list[batch_size:]
        self.ran_out = rest.numel() == 0
        # None: the next sample() draws a fresh permutation then, not now
        self._sample_list = None if self.ran_out else rest
        self._remaining_batches = -(rest.numel() // -batch_size)
        return index


def window_buffer(windows: TensorDictBase, batch_size: int, generator: torch.Generator, replacement: bool) -> ReplayBuffer:
    """A :class:`~torchrl.data.ReplayBuffer` over a :class:`~torchrl.data.TensorStorage` of ``windows``.

    Its sampler draws from ``generator`` itself (the same object, not a copy), so batches
    and the loss's noise come from one stream: with ``replacement``,
    :class:`~torchrl.data.RandomSampler` (``torch.randint(n, (b,))`` per batch), else an
    :class:`EpochSampler` (``torch.randperm(n)`` per pass). ``b = min(batch_size, n)``.

    Examples:
        >>> from tensordict import TensorDict
        >>> windows = TensorDict({"states": torch.randn(5, 10, 12, 2)}, batch_size=[5])
        >>> window_buffer(windows, 16, torch.Generator().manual_seed(0), replacement=True).sample()["states"].shape
        torch.Size([5, 10, 12, 2])
    """
    sampler = RandomSampler() if replacement else EpochSampler()
    n = windows.batch_size[0]
    return ReplayBuffer(storage=TensorStorage(windows), sampler=sampler, batch_size=min(batch_size, n), generator=generator)


def random_batches(windows: TensorDictBase, batch_size: int, steps: int, generator: torch.Generator) -> Iterator[TensorDictBase]:
    """``steps`` batches of ``min(batch_size, n)`` windows drawn with replacement (through a replay buffer)."""
    buffer = window_buffer(windows, batch_size, generator, replacement=True)
    for _ in range(steps):
        yield buffer.sample()


def epoch_batches(windows: TensorDictBase, batch_size: int, generator: torch.Generator) -> Iterator[TensorDictBase]:
    """One pass over the windows in a random order, in batches of ``batch_size`` (the last may be smaller)."""
    yield from window_buffer(windows, batch_size, generator, replacement=False)


def fit_steps(
    model: DiffusionRecovery,
    optimizer: torch.optim.Optimizer,
    batches: Iterable[TensorDictBase],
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
        batches: A batch of windows per step (``keys.WINDOW_*``: scaled states (B, L, 12, F),
            phases (B, L, 8), valid (B, 12)), drawn as the loop asks for them.
        schedule: The model's noise schedule.
        history: Condition states at the start of a window.
        generator: What the loss draws its steps and noise from.
        clip: The bound of the sampled states (the model's ``sample_clip``).
        after_step: Called after each optimizer step (a weight average).
    """
    model.train()
    losses = []
    for batch in batches:
        states, phases, valid = batch[keys.WINDOW_STATES], batch[keys.WINDOW_PHASES], batch[keys.WINDOW_VALID]
        loss = non_markovian_loss(model.denoiser, states, phases, valid, schedule, history, generator, clip)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if after_step is not None:
            after_step()
        losses.append(loss.item())
    return losses
