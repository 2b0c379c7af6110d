"""A real controller log as the TensorDict of observations the rest of mdrc_rl reads.

One intersection, one row per time bin: batch ``(T,)``, with the ``"agents"`` group of
shape ``(T, 1)``, as a rollout of a one-intersection env would stack its steps. The one
feature per channel is the bin's detector count (the ``count`` feature of a simulated city
counts vehicles present, not arrivals, so the two are not the same quantity).

Examples:
    >>> from mdrc_rl import keys
    >>> from mdrc_rl.data.events import read_event_log
    >>> from mdrc_rl.data.movements import SIGNAL_7115
    >>> from mdrc_rl.data.vendored import real_log_path
    >>> td = to_tensordict(read_event_log(real_log_path("udot_7115")), SIGNAL_7115, 0.0, 1860, bin_s=60)
    >>> td.batch_size, td[keys.OBSERVATION].shape, td[keys.SIGNAL_STATE].shape
    (torch.Size([31]), torch.Size([31, 1, 12, 1]), torch.Size([31, 1, 8]))
"""

from __future__ import annotations

from datetime import datetime

import torch
from tensordict import TensorDict

from mdrc_rl import keys
from mdrc_rl.data.binning import (
    STATE_OF_CODE,
    PhaseState,
    bin_starts,
    movement_counts,
    phase_states,
)
from mdrc_rl.data.events import EventLog
from mdrc_rl.data.movements import MovementMap
from mdrc_rl.layout import N_CHANNELS, PHASES_8, phase_channels


def has_phase_events(log: EventLog) -> bool:
    """Whether the log records phase changes (events 1, 8, 10 or 11)."""
    return bool(torch.isin(log.code, torch.tensor(list(STATE_OF_CODE))).any())


def to_tensordict(
    log: EventLog,
    channel_map: MovementMap,
    start: datetime | float,
    seconds: float,
    bin_s: float = 1.0,
    phases: bool | None = None,
    infer_initial: bool = False,
) -> TensorDict:
    """Counts per bin and channel, the valid mask and (when there are any) the phase states.

    Args:
        log: The event log.
        channel_map: The signal's :class:`~mdrc_rl.data.movements.MovementMap`.
        start: The window's start: a ``datetime`` or seconds since ``log.start``.
        seconds: The window's length, a whole number of bins.
        bin_s: The bin width in seconds.
        phases: Whether to add :data:`~mdrc_rl.keys.SIGNAL_STATE`; ``None`` adds it when the
            log has phase events.
        infer_initial: Passed to :func:`~mdrc_rl.data.binning.phase_states`.

    Returns:
        A TensorDict of batch ``(T,)`` with :data:`~mdrc_rl.keys.BIN_START` float64 (T,),
        :data:`~mdrc_rl.keys.OBSERVATION` float32 (T, 1, 12, 1) (counts),
        :data:`~mdrc_rl.keys.VALID` bool (T, 1, 12) and, if asked for,
        :data:`~mdrc_rl.keys.SIGNAL_STATE` int64 (T, 1, 8).

    Raises:
        ValueError: the map is for another signal, or a bad window.

    Examples:
        >>> from datetime import datetime
        >>> from mdrc_rl import keys
        >>> from mdrc_rl.data.events import read_event_log
        >>> from mdrc_rl.data.movements import SIGNAL_6387
        >>> from mdrc_rl.data.vendored import real_log_path
        >>> log = read_event_log(real_log_path("udot_6387"))
        >>> td = to_tensordict(log, SIGNAL_6387, datetime(2023, 6, 14, 16), 3600)
        >>> keys.SIGNAL_STATE in td.keys(True), td[keys.VALID][0, 0].tolist()[:6]
        (False, [True, True, False, True, True, False])
    """
    counts = movement_counts(log, channel_map, start, seconds, bin_s)
    n_bins = counts.shape[0]
    td = TensorDict({keys.BIN_START: bin_starts(log, start, seconds, bin_s)}, batch_size=(n_bins,))
    td[keys.AGENTS] = TensorDict({}, batch_size=(n_bins, 1))
    td[keys.OBSERVATION] = counts.reshape(n_bins, 1, -1, 1)
    td[keys.VALID] = torch.tensor(channel_map.valid).expand(n_bins, 1, -1).clone()
    if phases or (phases is None and has_phase_events(log)):
        state = phase_states(log, start, seconds, bin_s, infer_initial=infer_initial)
        td[keys.SIGNAL_STATE] = state.unsqueeze(1)
    return td


def layout_phases(states: torch.Tensor, signal: MovementMap) -> torch.Tensor:
    """(T, 8) NEMA phase states -> (T, 8) one-hot of the layout phase whose channels best match those in green.

    A channel is green when the NEMA phase serving it (``signal.phases``) is; the layout phase sharing most
    channels with them is the one marked (none where no phase is green).
    """
    serving = torch.tensor(signal.phases)
    out = torch.zeros(states.shape[0], len(PHASES_8))
    members = [set(phase_channels(p)) for p in PHASES_8]
    for t in range(states.shape[0]):
        green = {
            c
            for c in range(N_CHANNELS)
            if serving[c] > 0 and states[t, serving[c] - 1] == PhaseState.GREEN
        }
        overlap = [len(green & m) for m in members]
        if max(overlap) > 0:
            out[t, overlap.index(max(overlap))] = 1.0
    return out
