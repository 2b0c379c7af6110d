"""Training windows cut from a city's data: ``length`` consecutive decisions of one intersection.

What the recovery trainers store in their replay buffers (:mod:`mdrc_rl.trainers.fit`): a
TensorDict of batch (M,) with ``keys.WINDOW_STATES`` (M, L, 12, F), ``keys.WINDOW_PHASES``
(M, L, 8) and ``keys.WINDOW_VALID`` (M, 12). The windows come from the last ``buffer``
decisions of every intersection (the paper's buffer per intersection: the last episode
first, then the one before it, ...) and never cross an episode boundary. Their order is
fixed (episode from the last, then first decision, then intersection), because the trainers
address windows by index: the same data always gives the same windows in the same order.

Why not TorchRL's :class:`~torchrl.data.SliceSampler` over the rows of a buffer: it draws a
trajectory and a start per slice from the generator, which is another sequence of random
numbers than the trainers' (a permutation per epoch, or uniform indices over the windows),
so every trained model would change; and it has no notion of "the last ``buffer``
decisions". The windows are cut once, here, and sampled whole.

Examples:
    >>> import torch
    >>> data = {"states": torch.arange(2 * 5 * 3 * 12 * 1.0).view(2, 5, 3, 12, 1),
    ...         "phases": torch.zeros(2, 5, 3, 8), "valid": torch.ones(3, 12, dtype=torch.bool)}
    >>> w = decision_windows(data, length=4, buffer=7)   # 5 of the last episode, 2 of the first
    >>> w.batch_size, w["states"].shape
    (torch.Size([6]), torch.Size([6, 4, 12, 1]))
    >>> int(w["states"][0, 0, 0, 0]) == int(data["states"][1, 0, 0, 0, 0])   # the last episode first
    True
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict

from mdrc_rl import keys


def decision_windows(data: Mapping, length: int, buffer: int) -> TensorDict:
    """The windows of ``length`` decisions in the last ``buffer`` decisions per intersection.

    Args:
        data: A city's trajectories: ``states`` (E, T, N, 12, F), ``phases`` (E, T, N, 8),
            ``valid`` (N, 12) (what :func:`~mdrc_rl.collectors.load_training_data` and
            :meth:`~mdrc_rl.collectors.CityBuffer.trajectories` give).
        length: Decisions per window (``history + window``).
        buffer: The most recent decisions kept per intersection.

    Raises:
        ValueError: no window of ``length`` decisions fits.
    """
    states, phases, valid = data["states"], data["phases"], data["valid"].bool()
    out_s, out_p, out_v = [], [], []
    for e, first, take in buffer_segments(states.shape[:2], length, buffer):
        # (S, N, ..., L) -> (S * N, L, ...): start first, then intersection
        s = states[e, first:].unfold(0, length, 1)
        out_s.append(s.permute(0, 1, 4, 2, 3).reshape(-1, length, *states.shape[-2:]))
        p = phases[e, first:].unfold(0, length, 1)
        out_p.append(p.permute(0, 1, 3, 2).reshape(-1, length, phases.shape[-1]))
        out_v.append(valid.repeat(take - length + 1, 1))
    if not out_s:
        raise ValueError(f"no window of {length} decisions fits in {min(buffer, states.shape[0] * states.shape[1])} buffered decisions")
    s, p, v = torch.cat(out_s), torch.cat(out_p), torch.cat(out_v)
    return TensorDict({keys.WINDOW_STATES: s, keys.WINDOW_PHASES: p, keys.WINDOW_VALID: v}, batch_size=[s.shape[0]])


def buffer_segments(shape: tuple[int, int], length: int, buffer: int) -> list[tuple[int, int, int]]:
    """``(episode, first decision, decisions)`` of each episode's part of the buffer that holds a window, in window order.

    ``shape`` is (episodes, decisions per episode); the last episode comes first.

    Examples:
        >>> buffer_segments((2, 5), length=4, buffer=7)   # 5 decisions of episode 1, 2 of episode 0 (too few)
        [(1, 0, 5)]
    """
    episodes, steps = shape
    out, remaining, e = [], min(buffer, episodes * steps), episodes - 1
    while remaining > 0 and e >= 0:
        take = min(remaining, steps)
        if take >= length:
            out.append((e, steps - take, take))
        remaining -= take
        e -= 1
    return out


def window_starts(data: Mapping, length: int, buffer: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The episode and the first decision of every window of :func:`decision_windows`, in its order: two (M,) tensors.

    Examples:
        >>> data = {"states": torch.zeros(1, 6, 2, 12, 1)}
        >>> [t.tolist() for t in window_starts(data, length=5, buffer=6)]   # 2 starts x 2 intersections
        [[0, 0, 0, 0], [0, 0, 1, 1]]
    """
    nodes = data["states"].shape[2]
    episode, start = [], []
    for e, first, take in buffer_segments(data["states"].shape[:2], length, buffer):
        starts = torch.arange(first, first + take - length + 1).repeat_interleave(nodes)
        start.append(starts)
        episode.append(torch.full_like(starts, e))
    if not start:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    return torch.cat(episode), torch.cat(start)
