"""The observation layout every city shares: 12 movement channels and at most 8 phases.

Per intersection, 12 *movement channels* in the order W, E, N, S (approach) x L, T, R
(turn): ``index = 3 * approach + turn``. A phase is a set of channels named like
``"WT_ET"``; right turns belong to no phase (they are always allowed).

Pure Python, importing nothing from mdrc_rl, so envs, controllers and transforms can all
stand on it (``envs/topology.py`` finds which channel a SUMO link is; this module only
says what the channels are).

Examples:
    >>> N_CHANNELS, CHANNEL_NAMES[channel_index("N", "L")]
    (12, 'N_L')
    >>> [CHANNEL_NAMES[c] for c in phase_channels("NT_ST")]
    ['N_T', 'S_T']
"""

from __future__ import annotations

APPROACHES = ("W", "E", "N", "S")
TURNS = ("L", "T", "R")
N_CHANNELS = len(APPROACHES) * len(TURNS)
CHANNEL_NAMES = tuple(f"{a}_{t}" for a in APPROACHES for t in TURNS)

#: Phases as sets of movement channels, in the benchmarks' order.
PHASES_4 = ("WT_ET", "NT_ST", "WL_EL", "NL_SL")
PHASES_8 = PHASES_4 + ("WL_WT", "EL_ET", "SL_ST", "NL_NT")
#: Width of the one-hot phase observation, whatever the phase set.
MAX_PHASES = len(PHASES_8)


def channel_index(approach: str, turn: str) -> int:
    """Index of a movement channel, ``3 * approach + turn``.

    Examples:
        >>> channel_index("E", "T")
        4
    """
    if approach not in APPROACHES or turn not in TURNS:
        raise ValueError(
            f"unknown movement {approach!r}/{turn!r}; expected approach in {APPROACHES} "
            f"and turn in {TURNS}"
        )
    return 3 * APPROACHES.index(approach) + TURNS.index(turn)


def phase_channels(phase_name: str) -> tuple[int, ...]:
    """Channels given green by a phase named like ``"WT_ET"``.

    Examples:
        >>> phase_channels("WL_EL")
        (0, 3)
    """
    channels = []
    for part in phase_name.split("_"):
        if len(part) != 2:
            raise ValueError(f"bad phase name {phase_name!r}; expected parts like 'WT'")
        channels.append(channel_index(part[0], part[1]))
    return tuple(channels)


def phase_names(n_phases: int) -> tuple[str, ...]:
    """The phase set for ``n_phases`` (4 or 8).

    Examples:
        >>> phase_names(4)
        ('WT_ET', 'NT_ST', 'WL_EL', 'NL_SL')
    """
    if n_phases == 4:
        return PHASES_4
    if n_phases == 8:
        return PHASES_8
    raise ValueError(f"n_phases must be 4 or 8, got {n_phases!r}")
