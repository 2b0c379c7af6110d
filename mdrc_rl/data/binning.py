"""Event logs cut into fixed time bins: detector counts per bin and each phase's state.

A window is ``seconds`` long from ``start`` (a ``datetime``, or seconds since the log's
first event) in bins of ``bin_s``. An event at time ``t`` falls in bin
``floor((t - start) / bin_s)``; times are compared in whole microseconds, so an event on a
bin's edge is never pushed into the neighbouring bin by floating-point rounding, and bins of
10 s sum exactly to the 1 s bins they hold.

Counts are of detector-on events (code 82): on the pulse-mode count channels of UDOT's
logs one actuation is one vehicle. A phase's state in a bin is its state at the bin's start:
the last of its begin-green (1), begin-yellow (8), begin-red-clearance (10) and
end-red-clearance (11) events at or before that instant.

Examples:
    >>> from mdrc_rl.data.events import read_event_log
    >>> from mdrc_rl.data.movements import SIGNAL_7115
    >>> from mdrc_rl.data.vendored import real_log_path
    >>> log = read_event_log(real_log_path("udot_7115"))
    >>> movement_counts(log, SIGNAL_7115, start=0.0, seconds=1860).sum(0).int().tolist()
    [141, 207, 51, 82, 127, 48, 60, 191, 46, 97, 94, 58]
    >>> phase_states(log, start=600.0, seconds=1).tolist()  # 08:10:00: phases 4 and 8 green
    [[0, 0, 0, 1, 0, 0, 0, 1]]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import datetime
from enum import IntEnum
from typing import NamedTuple

import torch

from mdrc_rl.data.events import (
    DETECTOR_ON,
    PHASE_BEGIN_GREEN,
    PHASE_BEGIN_RED_CLEARANCE,
    PHASE_BEGIN_YELLOW,
    PHASE_END_RED_CLEARANCE,
    EventLog,
)
from mdrc_rl.data.movements import NEMA_PHASES, MovementMap
from mdrc_rl.layout import N_CHANNELS


class PhaseState(IntEnum):
    """A NEMA phase's state, as stored in :func:`phase_states`' tensor."""

    #: No event of the phase yet at that instant.
    UNKNOWN = -1
    RED = 0
    GREEN = 1
    YELLOW = 2
    RED_CLEARANCE = 3


#: Event code -> the state it begins.
STATE_OF_CODE = {
    PHASE_BEGIN_GREEN: PhaseState.GREEN,
    PHASE_BEGIN_YELLOW: PhaseState.YELLOW,
    PHASE_BEGIN_RED_CLEARANCE: PhaseState.RED_CLEARANCE,
    PHASE_END_RED_CLEARANCE: PhaseState.RED,
}
#: State -> the state a phase must have been in before it (green, yellow, red clearance, red).
_STATE_BEFORE = {
    PhaseState.GREEN: PhaseState.RED,
    PhaseState.YELLOW: PhaseState.GREEN,
    PhaseState.RED_CLEARANCE: PhaseState.YELLOW,
    PhaseState.RED: PhaseState.RED_CLEARANCE,
}


class Window(NamedTuple):
    """A window of bins in whole microseconds since the log's start."""

    start_us: int
    bin_us: int
    n_bins: int


def window(log: EventLog, start: datetime | float, seconds: float, bin_s: float = 1.0) -> Window:
    """Check a window against the log and express it in microseconds.

    Raises:
        ValueError: ``seconds`` or ``bin_s`` is not a positive number, ``seconds`` is not a
            whole number of bins, or the window lies wholly outside the log's events.

    Examples:
        >>> import torch
        >>> from datetime import datetime
        >>> log = EventLog("x.csv", "1", datetime(2023, 6, 14), torch.tensor([0.0, 7200.0]),
        ...                torch.zeros(2), torch.zeros(2))
        >>> window(log, datetime(2023, 6, 14, 1), 3600, bin_s=60)
        Window(start_us=3600000000, bin_us=60000000, n_bins=60)
        >>> window(log, 0.0, 25, bin_s=10)
        Traceback (most recent call last):
        ...
        ValueError: seconds=25 is not a whole number of bins of 10 s
    """
    for name, value in (("seconds", seconds), ("bin_s", bin_s)):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or value <= 0
        ):
            raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
    start_us = round(log.seconds_since_start(start) * 1e6)
    span_us, bin_us = round(seconds * 1e6), round(bin_s * 1e6)
    if bin_us < 1:
        raise ValueError(f"bin_s must be at least one microsecond, got {bin_s!r}")
    if span_us % bin_us:
        raise ValueError(f"seconds={seconds!r} is not a whole number of bins of {bin_s!r} s")
    if start_us > round(log.end * 1e6) or start_us + span_us <= 0:
        raise ValueError(
            f"the window [{start_us / 1e6}, {(start_us + span_us) / 1e6}) s lies outside "
            f"{log.source}'s events (0 to {log.end} s after {log.start})"
        )
    return Window(start_us, bin_us, span_us // bin_us)


def bin_starts(
    log: EventLog, start: datetime | float, seconds: float, bin_s: float = 1.0
) -> torch.Tensor:
    """The start of each bin, seconds since the log's start, float64 (T,).

    Examples:
        >>> from mdrc_rl.data.events import read_event_log
        >>> from mdrc_rl.data.vendored import real_log_path
        >>> log = read_event_log(real_log_path("udot_7115"))
        >>> bin_starts(log, 60.0, 30, bin_s=10).tolist()
        [60.0, 70.0, 80.0]
    """
    w = window(log, start, seconds, bin_s)
    return (w.start_us + torch.arange(w.n_bins, dtype=torch.int64) * w.bin_us).to(
        torch.float64
    ) / 1e6


def _micros(log: EventLog) -> torch.Tensor:
    return torch.round(log.time * 1e6).to(torch.int64)


def detector_counts(
    log: EventLog,
    detectors: Sequence[int],
    start: datetime | float,
    seconds: float,
    bin_s: float = 1.0,
) -> torch.Tensor:
    """Detector-on events per bin and detector, float32 (T, len(detectors)).

    Args:
        log: The event log.
        detectors: The detector channels, one column each in this order.
        start: The window's start: a ``datetime`` or seconds since ``log.start``.
        seconds: The window's length, a whole number of bins.
        bin_s: The bin width in seconds.

    Raises:
        ValueError: a bad window (:func:`window`) or a detector listed twice.

    Examples:
        >>> from datetime import datetime
        >>> from mdrc_rl.data.events import read_event_log
        >>> from mdrc_rl.data.vendored import real_log_path
        >>> log = read_event_log(real_log_path("udot_6387"))
        >>> detector_counts(log, [21, 22, 23], datetime(2023, 6, 14, 16), 3600).sum(0).tolist()
        [50.0, 120.0, 156.0]
    """
    detectors = [int(d) for d in detectors]
    if len(set(detectors)) != len(detectors):
        raise ValueError(f"detectors must be distinct, got {detectors}")
    w = window(log, start, seconds, bin_s)
    n_cols = len(detectors)
    column = torch.full((max([*detectors, int(log.param.max())]) + 1,), -1, dtype=torch.int64)
    column[torch.tensor(detectors, dtype=torch.int64)] = torch.arange(n_cols)
    offset = _micros(log) - w.start_us
    keep = (
        (log.code == DETECTOR_ON)
        & (offset >= 0)
        & (offset < w.n_bins * w.bin_us)
        & (column[log.param] >= 0)
    )
    cells = (offset[keep] // w.bin_us) * n_cols + column[log.param[keep]]
    return (
        torch.bincount(cells, minlength=w.n_bins * n_cols)
        .reshape(w.n_bins, n_cols)
        .to(torch.float32)
    )


def movement_counts(
    log: EventLog,
    channel_map: MovementMap,
    start: datetime | float,
    seconds: float,
    bin_s: float = 1.0,
) -> torch.Tensor:
    """Detector-on events per bin in each of the 12 movement channels, float32 (T, 12).

    A channel's count is the sum over its detectors in ``channel_map``; a channel with no
    detector (``channel_map.valid`` False) is 0 throughout.

    Args:
        log: The event log.
        channel_map: The signal's :class:`~mdrc_rl.data.movements.MovementMap`.
        start: The window's start: a ``datetime`` or seconds since ``log.start``.
        seconds: The window's length, a whole number of bins.
        bin_s: The bin width in seconds.

    Raises:
        ValueError: the map is for another signal, or a bad window (:func:`window`).

    Examples:
        >>> from datetime import datetime
        >>> from mdrc_rl.data.events import read_event_log
        >>> from mdrc_rl.data.movements import SIGNAL_6387
        >>> from mdrc_rl.data.vendored import real_log_path
        >>> log = read_event_log(real_log_path("udot_6387"))
        >>> counts = movement_counts(log, SIGNAL_6387, datetime(2023, 6, 14, 16), 3600, bin_s=60)
        >>> counts.shape, counts[:, 4].sum().item()  # E_T: westbound through, detectors 22 + 23
        (torch.Size([60, 12]), 276.0)
    """
    if channel_map.signal != log.signal:
        raise ValueError(
            f"the movement map is for signal {channel_map.signal!r}, but {log.source} "
            f"is a log of signal {log.signal!r}"
        )
    channels = channel_map.channels
    counts = detector_counts(log, channels, start, seconds, bin_s)
    summing = torch.zeros(len(channels), N_CHANNELS)
    for movement, detectors in enumerate(channel_map.detectors):
        for detector in detectors:
            summing[channels.index(detector), movement] = 1.0
    return counts @ summing


def phase_states(
    log: EventLog,
    start: datetime | float,
    seconds: float,
    bin_s: float = 1.0,
    infer_initial: bool = False,
) -> torch.Tensor:
    """Each NEMA phase's state at the start of each bin, int64 (T, 8) of :class:`PhaseState`.

    Column ``p - 1`` is phase ``p``. The state is the one begun by the phase's last event
    1, 8, 10 or 11 at or before the bin's start (of events at the same instant, the later
    in the file); before its first such event a phase is ``UNKNOWN``.

    Args:
        log: The event log.
        start: The window's start: a ``datetime`` or seconds since ``log.start``.
        seconds: The window's length, a whole number of bins.
        bin_s: The bin width in seconds.
        infer_initial: Before a phase's first event, give the state that must have preceded
            it in the cycle green -> yellow -> red clearance -> red -> green (a phase whose
            first event is a yellow was green), instead of ``UNKNOWN``.

    Raises:
        ValueError: a bad window (:func:`window`).

    Examples:
        >>> from mdrc_rl.data.events import read_event_log
        >>> from mdrc_rl.data.vendored import real_log_path
        >>> log = read_event_log(real_log_path("udot_7115"))
        >>> phase_states(log, 0.0, 1).tolist()  # 08:00:00, before any phase event
        [[-1, -1, -1, -1, -1, -1, -1, -1]]
        >>> phase_states(log, 0.0, 1, infer_initial=True).tolist()  # 4 and 8 turn yellow at 08:00:20.5
        [[0, 0, 0, 1, 0, 0, 0, 1]]
    """
    w = window(log, start, seconds, bin_s)
    instants = w.start_us + torch.arange(w.n_bins, dtype=torch.int64) * w.bin_us
    state = torch.full_like(log.code, int(PhaseState.UNKNOWN))
    for code, begun in STATE_OF_CODE.items():
        state[log.code == code] = int(begun)
    is_phase_event = state != PhaseState.UNKNOWN
    micros = _micros(log)
    out = torch.full((w.n_bins, len(NEMA_PHASES)), int(PhaseState.UNKNOWN), dtype=torch.int64)
    for column, phase in enumerate(NEMA_PHASES):
        mine = is_phase_event & (log.param == phase)
        if not mine.any():
            continue
        times, states = micros[mine], state[mine]
        last = torch.searchsorted(times, instants, right=True) - 1
        before = _STATE_BEFORE[PhaseState(int(states[0]))] if infer_initial else PhaseState.UNKNOWN
        out[:, column] = torch.where(last >= 0, states[last.clamp(min=0)], int(before))
    return out
