"""Static SUMO signal programs for CityFlow intersections.

CityFlow's ``lightphases[0]`` is the 5 s yellow / all-red phase; phases 1..8 are greens.
The 4-phase setup uses 1..4 = WT_ET, NT_ST, WL_EL, NL_SL; the 8-phase one adds
5..8 = WT_WL, ET_EL, ST_SL, NT_NL (approach letter, then T = through / L = left).

SUMO link index ``k`` is the k-th laneLink when the intersection's ``roadLinks`` and each
one's ``laneLinks`` are walked in file order (the converter pins these indices in the
tlLogic file). The program is, for each green phase ``i``: ``green_time`` s of green (``G``
for the phase's movements), then ``yellow_time`` s of yellow in which the links that go
from green in phase ``i`` to red in phase ``i+1`` (cyclically) show ``y``. Right turns show
``g`` (green, yield to foes) in every phase, yellow included, as in CityFlow, where they
are part of every phase. Program phase ``2*(i-1)`` is CityFlow phase ``i``'s green and
``2*(i-1)+1`` its yellow.

Examples:
    >>> links = [{"type": "go_straight", "laneLinks": [{}, {}]}, {"type": "turn_right", "laneLinks": [{}]}]
    >>> phases = [{"availableRoadLinks": [1]}] + [{"availableRoadLinks": [0, 1]}] + [{"availableRoadLinks": [1]}] * 3
    >>> [(p.name, p.duration, p.state) for p in signal_program(links, phases, n_phases=4)][:3]
    [('WT_ET', 25.0, 'GGg'), ('WT_ET_yellow', 5.0, 'yyg'), ('NT_ST', 25.0, 'rrg')]
"""

from __future__ import annotations

from typing import NamedTuple

#: CityFlow green phase names, phase 1 first.
PHASE_NAMES = ("WT_ET", "NT_ST", "WL_EL", "NL_SL", "WT_WL", "ET_EL", "ST_SL", "NT_NL")
SUPPORTED_N_PHASES = (4, 8)


class SignalPhase(NamedTuple):
    """One phase of a static program: SUMO phase name, duration (s) and state string."""

    name: str
    duration: float
    state: str


def check_n_phases(n_phases: int) -> int:
    """Validate the number of green phases.

    Examples:
        >>> check_n_phases(8)
        8
    """
    if isinstance(n_phases, bool) or not isinstance(n_phases, int):
        raise TypeError(f"n_phases must be an int, got {type(n_phases).__name__} {n_phases!r}")
    if n_phases not in SUPPORTED_N_PHASES:
        raise ValueError(f"n_phases must be one of {SUPPORTED_N_PHASES}, got {n_phases}")
    return n_phases


def _state(road_links: list[dict], green: set[int], yellow: set[int] = frozenset()) -> str:
    """One character per laneLink: right turns 'g', ``green`` 'G', ``yellow`` 'y', else 'r'."""
    chars = []
    for index, link in enumerate(road_links):
        if link["type"] == "turn_right":
            char = "g"
        elif index in green:
            char = "G"
        elif index in yellow:
            char = "y"
        else:
            char = "r"
        chars.append(char * len(link["laneLinks"]))
    return "".join(chars)


def signal_program(
    road_links: list[dict],
    lightphases: list[dict],
    n_phases: int = 4,
    green_time: float = 25.0,
    yellow_time: float = 5.0,
) -> list[SignalPhase]:
    """The static program of one intersection, green and yellow phases interleaved.

    Args:
        road_links: The intersection's CityFlow ``roadLinks``.
        lightphases: Its ``trafficLight.lightphases`` (index 0 = the yellow phase).
        n_phases: 4 or 8 green phases (CityFlow phases 1..n_phases).
        green_time: Seconds of each green.
        yellow_time: Seconds of each yellow.

    Returns:
        ``2 * n_phases`` phases: green 1, yellow 1, green 2, ...

    Raises:
        ValueError: If there are fewer than ``n_phases + 1`` lightphases, or a phase
            names a road link that does not exist.
    """
    check_n_phases(n_phases)
    if len(lightphases) < n_phases + 1:
        raise ValueError(
            f"need {n_phases + 1} CityFlow lightphases (yellow + {n_phases} greens), "
            f"got {len(lightphases)}"
        )
    greens = []
    for number in range(1, n_phases + 1):
        available = set(lightphases[number]["availableRoadLinks"])
        bad = sorted(i for i in available if not 0 <= i < len(road_links))
        if bad:
            raise ValueError(
                f"lightphase {number} names road links {bad}; expected indices < {len(road_links)}"
            )
        # Right turns are allowed in every phase regardless of the list.
        greens.append({i for i in available if road_links[i]["type"] != "turn_right"})
    program = []
    for i, green in enumerate(greens):
        following = greens[(i + 1) % n_phases]
        name = PHASE_NAMES[i]
        program.append(SignalPhase(name, float(green_time), _state(road_links, green)))
        # Movements green in both phases keep their green through the yellow.
        yellow = _state(road_links, green & following, green - following)
        program.append(SignalPhase(f"{name}_yellow", float(yellow_time), yellow))
    return program
