"""Which detector channels of a real signal make each of the 12 movement channels.

The project's layout (:mod:`mdrc_rl.layout`) has 12 channels per intersection, approach
W, E, N, S x turn L, T, R, ``index = 3 * approach + turn``. An approach is named by the side
of the junction that traffic arrives *from* (``envs/topology.py``: traffic of approach W
travels east). So a controller's compass movements map as

    EB (eastbound) -> W,   WB -> E,   SB (southbound) -> N,   NB -> S.

A channel's count is the sum of its detectors' actuations; ``valid`` says which channels
have at least one detector. A channel without one is padded with zeros, like a missing
approach in a simulated city.

Signal 6387 (UDOT, 1600 N (SR-241) & 1200 W, Orem). Twelve lane-count detectors in four
blocks of three, each block one approach's lanes ``[L, T, TR]`` (TR: a shared through/right
lane). What is known and what is inferred:

- Known (UDOT's own unit test for the file): detectors 22 (T, lane 1) and 23 (TR, lane 2)
  are the westbound approach, through phase 2; UDOT's WB through total is their sum.
- Inferred: that each block is ``[L, T, TR]`` (so 21 is the WB left), and the compass of the
  other three blocks. UDOT numbers its detectors by approach in the phase order 2, 6, 4, 8
  (signal 7115: NB ph 2, SB ph 6, EB ph 4, WB ph 8). With WB on phase 2 the opposite
  direction, EB, is phase 6 and the next block (30-32); phases 4 and 8 then follow
  clockwise as at 7115 (ph 4 is 90 degrees clockwise of ph 2's heading): NB (39-41), then
  SB (48-50). Nothing in the sources states this; treat those labels as a guess.
- The shared TR lane counts through and right-turning vehicles alike, so it is summed into
  T (UDOT's turning-movement convention, which gives its check total 2494) and the R
  channels have no detector: ``valid`` is False there.

Signal 7115 (UDOT, Redwood Road & 7000 South, West Jordan) has a detector table naming
direction, movement and lane of each lane-by-lane count (LLC) channel: all 12 movements are
measured, and each has its NEMA phase (right turns go with their through phase, and may
also turn on red).

Examples:
    >>> from mdrc_rl.layout import CHANNEL_NAMES
    >>> [(name, d) for name, d in zip(CHANNEL_NAMES, SIGNAL_7115.detectors)][:3]
    [('W_L', (47, 48)), ('W_T', (49, 50)), ('W_R', (51,))]
    >>> sum(SIGNAL_6387.valid), sum(SIGNAL_7115.valid)
    (8, 12)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

from mdrc_rl.layout import CHANNEL_NAMES

#: The NEMA phases a controller log can hold.
NEMA_PHASES = tuple(range(1, 9))


class MovementMap(NamedTuple):
    """The detectors summed into each of the 12 movement channels of one signal.

    Attributes:
        signal: The signal's identifier as its logs spell it.
        detectors: Per channel (layout order), the detector channels summed into it;
            empty where the movement is not measured.
        phases: Per channel, the NEMA phase (1-8) that serves it, 0 where unknown.
    """

    signal: str
    detectors: tuple[tuple[int, ...], ...]
    phases: tuple[int, ...]

    @property
    def valid(self) -> tuple[bool, ...]:
        """Per channel, whether any detector measures it."""
        return tuple(bool(d) for d in self.detectors)

    @property
    def channels(self) -> tuple[int, ...]:
        """Every detector channel the map reads, sorted."""
        return tuple(sorted(c for d in self.detectors for c in d))


def movement_map(
    signal: str,
    detectors: Mapping[str, Sequence[int]],
    phases: Mapping[str, int] | None = None,
) -> MovementMap:
    """Build a :class:`MovementMap` from channel names such as ``"W_L"``.

    Args:
        signal: The signal's identifier.
        detectors: Channel name -> the detector channels summed into it; channels not named
            have none.
        phases: Channel name -> the NEMA phase serving it; channels not named get 0.

    Raises:
        ValueError: an unknown channel name, a detector used by two channels, a detector
            number below 1, or a phase outside 1-8.

    Examples:
        >>> m = movement_map("1", {"E_T": [22, 23]}, {"E_T": 2})
        >>> m.detectors[4], m.phases[4], m.valid[:6]
        ((22, 23), 2, (False, False, False, False, True, False))
        >>> movement_map("1", {"E_T": [22], "E_R": [22]})
        Traceback (most recent call last):
        ...
        ValueError: detector 22 is summed into two channels (E_T and E_R); a detector counts for one movement
    """
    phases = dict(phases or {})
    for name in [*detectors, *phases]:
        if name not in CHANNEL_NAMES:
            raise ValueError(f"unknown channel {name!r}; expected one of {CHANNEL_NAMES}")
    owner: dict[int, str] = {}
    for name, channels in detectors.items():
        for channel in channels:
            if isinstance(channel, bool) or not isinstance(channel, int) or channel < 1:
                raise ValueError(f"detector channels are integers >= 1, got {channel!r} for {name}")
            if channel in owner:
                raise ValueError(
                    f"detector {channel} is summed into two channels ({owner[channel]} and "
                    f"{name}); a detector counts for one movement"
                )
            owner[channel] = name
    for name, phase in phases.items():
        if phase not in NEMA_PHASES:
            raise ValueError(f"phase of {name} must be a NEMA phase 1-8, got {phase!r}")
    return MovementMap(
        signal=str(signal),
        detectors=tuple(tuple(detectors.get(name, ())) for name in CHANNEL_NAMES),
        phases=tuple(phases.get(name, 0) for name in CHANNEL_NAMES),
    )


#: UDOT signal 6387: E (westbound) is confirmed; W, S, N are inferred (see the module's text).
SIGNAL_6387 = movement_map(
    "6387",
    {
        "W_L": (30,), "W_T": (31, 32),  # EB, inferred
        "E_L": (21,), "E_T": (22, 23),  # WB, confirmed (22 T lane 1, 23 TR lane 2)
        "N_L": (48,), "N_T": (49, 50),  # SB, inferred
        "S_L": (39,), "S_T": (40, 41),  # NB, inferred
    },
)  # fmt: skip

#: UDOT signal 7115: the lane-by-lane count channels of its detector table.
SIGNAL_7115 = movement_map(
    "7115",
    {
        "W_L": (47, 48), "W_T": (49, 50), "W_R": (51,),  # EB
        "E_L": (59, 60), "E_T": (61, 62), "E_R": (63,),  # WB
        "N_L": (35, 36), "N_T": (37, 38, 39), "N_R": (40,),  # SB
        "S_L": (23, 24), "S_T": (25, 26, 27), "S_R": (28,),  # NB
    },
    {
        "W_L": 7, "W_T": 4, "W_R": 4,
        "E_L": 3, "E_T": 8, "E_R": 8,
        "N_L": 1, "N_T": 6, "N_R": 6,
        "S_L": 5, "S_T": 2, "S_R": 2,
    },
)  # fmt: skip

#: The maps of the vendored signals, by identifier.
MOVEMENT_MAPS = {m.signal: m for m in (SIGNAL_6387, SIGNAL_7115)}
