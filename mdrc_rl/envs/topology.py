"""Movement channels of a signalized intersection, found from geometry.

Every intersection is described by 12 *movement channels* in the order W, E, N, S
(approach) x L, T, R (turn): ``index = 3 * approach + turn``. The approach of an incoming
edge is where its traffic comes *from*: traffic arriving from the west heads east. Which
approach an edge is, and which turn a link makes, are read from lane headings, never from
link order, so the same code serves the converted CityFlow grids, the Manhattan grid and
Cologne's irregular junctions.

This module is pure Python (no SUMO): the env feeds it headings read through libsumo. The
layout itself (channel names, phase sets) lives in :mod:`mdrc_rl.layout`.

Examples:
    >>> links = [
    ...     LinkGeometry(0, "w_in_0", "e_out_0", "w_in", "e_out", 0.0, 0.0),    # W straight
    ...     LinkGeometry(1, "w_in_0", "n_out_0", "w_in", "n_out", 0.0, 90.0),   # W left
    ...     LinkGeometry(2, "n_in_0", "e_out_0", "n_in", "e_out", -90.0, 0.0),  # N left
    ... ]
    >>> topo = movement_topology("J", links)
    >>> [CHANNEL_NAMES[c] for c in topo.link_channel]
    ['W_T', 'W_L', 'N_L']
    >>> topo.valid.nonzero()[0].tolist()
    [0, 1, 6]
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from mdrc_rl.layout import (
    APPROACHES,
    CHANNEL_NAMES,
    MAX_PHASES,
    N_CHANNELS,
    PHASES_4,
    PHASES_8,
    TURNS,
    channel_index,
    phase_channels,
    phase_names,
)

#: The layout names are re-exported for older imports; they are defined in mdrc_rl.layout.
__all__ = [
    "APPROACHES",
    "CHANNEL_NAMES",
    "MAX_PHASES",
    "N_CHANNELS",
    "PHASES_4",
    "PHASES_8",
    "TURNS",
    "LinkGeometry",
    "MovementTopology",
    "assign_approaches",
    "channel_index",
    "classify_turn",
    "heading_of",
    "mapping_problem",
    "movement_topology",
    "phase_channels",
    "phase_names",
]

#: Heading of travel (degrees, counter-clockwise from east) of traffic from each approach.
_APPROACH_HEADING = {"W": 0.0, "E": 180.0, "N": -90.0, "S": 90.0}


@dataclass(frozen=True)
class LinkGeometry:
    """One controlled link of a traffic light, as SUMO reports it.

    Attributes:
        index: The link's index in the traffic light's state string.
        in_lane: Incoming lane id.
        out_lane: Outgoing lane id.
        in_edge: Incoming edge id.
        out_edge: Outgoing edge id.
        in_heading: Direction of travel at the end of the incoming lane, degrees CCW from east.
        out_heading: Direction of travel at the start of the outgoing lane.
    """

    index: int
    in_lane: str
    out_lane: str
    in_edge: str
    out_edge: str
    in_heading: float
    out_heading: float


@dataclass(frozen=True)
class MovementTopology:
    """Where each movement channel of one intersection reads and what each link is.

    Attributes:
        tls_id: Traffic light id.
        n_links: Length of the traffic light's state string.
        link_channel: Channel of each controlled link (-1 for a link we could not classify).
        link_in_lane: Incoming lane of each controlled link ("" where the index is unused).
        channel_in_lanes: Per channel, the incoming lanes that serve it.
        channel_out_edges: Per channel, the outgoing edges it feeds.
        valid: Boolean mask (12,) of channels that exist here.
        index_channels: Per state index, every channel its links serve (sorted; empty
            where the index is unused). More than one where SUMO drives several
            movements with one signal; ``link_channel`` then holds only the last one,
            and :func:`mapping_problem` reports the signal.
    """

    tls_id: str
    n_links: int
    link_channel: tuple[int, ...]
    link_in_lane: tuple[str, ...]
    channel_in_lanes: tuple[tuple[str, ...], ...]
    channel_out_edges: tuple[tuple[str, ...], ...]
    valid: np.ndarray
    index_channels: tuple[tuple[int, ...], ...] = ()

    def green_state(self, phase_name: str) -> str:
        """The SUMO state string while a phase is green.

        ``G`` for the phase's movements, ``g`` (green, yield) for right turns, which are
        always allowed, and for the other movements of a *shared* lane that carries a
        phase movement (a vehicle waiting to turn would otherwise block the lane for the
        movement that has green), ``r`` otherwise.

        Examples:
            >>> links = [LinkGeometry(0, "a", "b", "w", "e", 0.0, 0.0),
            ...          LinkGeometry(1, "c", "d", "n", "e", -90.0, 0.0),
            ...          LinkGeometry(2, "a", "s", "w", "s", 0.0, -90.0),
            ...          LinkGeometry(3, "a", "n", "w", "n", 0.0, 90.0)]
            >>> movement_topology("J", links).green_state("WT_ET")   # lane a also turns left
            'Grgg'
        """
        return "".join(self._green_links(phase_name))

    def yellow_state(self, old_phase: str, new_phase: str) -> str:
        """The state string of the yellow between two greens.

        Links green in both phases keep their green, those that lose green show ``y``,
        those about to get green wait at red; right turns stay ``g``.

        Examples:
            >>> links = [LinkGeometry(0, "a", "b", "w", "e", 0.0, 0.0),
            ...          LinkGeometry(1, "c", "d", "n", "e", -90.0, 0.0),
            ...          LinkGeometry(2, "a", "s", "w", "s", 0.0, -90.0)]
            >>> movement_topology("J", links).yellow_state("WT_ET", "NL_SL")
            'yrg'
        """
        old, new = self._green_links(old_phase), self._green_links(new_phase)
        return "".join(
            n if n != "r" and o != "r" else ("y" if o != "r" else "r")
            for o, n in zip(old, new, strict=True)
        )

    def _green_links(self, phase_name: str) -> list[str]:
        green = set(phase_channels(phase_name))
        state = ["r"] * self.n_links
        served_lanes = set()
        for i, channel in enumerate(self.link_channel):
            if channel < 0:
                continue
            if TURNS[channel % 3] == "R":
                state[i] = "g"
            elif channel in green:
                state[i] = "G"
                served_lanes.add(self.link_in_lane[i])
        for i, lane in enumerate(self.link_in_lane):
            if state[i] == "r" and lane in served_lanes and self.link_channel[i] >= 0:
                state[i] = "g"
        return state


def _angle_diff(a: float, b: float) -> float:
    """Signed difference b - a wrapped into (-180, 180]."""
    d = (b - a + 180.0) % 360.0 - 180.0
    return 180.0 if d == -180.0 else d


def classify_turn(in_heading: float, out_heading: float) -> str:
    """``L``, ``T`` or ``R`` from the change of heading (u-turns count as left).

    Examples:
        >>> classify_turn(0.0, 90.0), classify_turn(0.0, 10.0), classify_turn(0.0, -80.0)
        ('L', 'T', 'R')
    """
    d = _angle_diff(in_heading, out_heading)
    if abs(d) <= 45.0:
        return "T"
    return "L" if d > 0 else "R"


def assign_approaches(edge_headings: dict[str, float]) -> dict[str, str]:
    """Give each incoming edge an approach, one edge per approach where possible.

    Edges are matched to W/E/N/S minimising the summed angular error, so two roads that
    both lean north-west at an irregular junction still get distinct approaches. Beyond
    four incoming edges, the extra ones share the approach nearest to them.

    Examples:
        >>> assign_approaches({"a": 10.0, "b": 170.0, "c": 95.0})
        {'a': 'W', 'b': 'E', 'c': 'S'}
    """
    edges = sorted(edge_headings)

    def cost(edge: str, approach: str) -> float:
        return abs(_angle_diff(_APPROACH_HEADING[approach], edge_headings[edge]))

    best: tuple[float, tuple[str, ...]] = (math.inf, ())
    primary = edges
    if len(edges) > len(APPROACHES):
        # The four edges closest to some cardinal direction get matched first.
        primary = sorted(edges, key=lambda e: min(cost(e, a) for a in APPROACHES))[:4]
    for perm in itertools.permutations(APPROACHES, len(primary)):
        total = sum(cost(e, a) for e, a in zip(primary, perm, strict=True))
        if total < best[0] - 1e-9:
            best = (total, perm)
    result = dict(zip(primary, best[1], strict=True))
    for edge in edges:
        if edge not in result:
            result[edge] = min(APPROACHES, key=lambda a: cost(edge, a))
    return dict(sorted(result.items()))


def movement_topology(tls_id: str, links: list[LinkGeometry]) -> MovementTopology:
    """Build the channel layout of one traffic light from its controlled links.

    A traffic light without links gets an empty layout (no channel exists), which
    :func:`mapping_problem` reports, so a caller can list every unmappable signal at once.
    """
    n_links = max((link.index for link in links), default=-1) + 1
    in_headings: dict[str, float] = {}
    for link in links:
        in_headings.setdefault(link.in_edge, link.in_heading)
    approach_of = assign_approaches(in_headings)

    link_channel = [-1] * n_links
    link_in_lane = [""] * n_links
    in_lanes: list[list[str]] = [[] for _ in range(N_CHANNELS)]
    out_edges: list[list[str]] = [[] for _ in range(N_CHANNELS)]
    index_channels: list[set[int]] = [set() for _ in range(n_links)]
    for link in links:
        turn = classify_turn(link.in_heading, link.out_heading)
        channel = channel_index(approach_of[link.in_edge], turn)
        link_channel[link.index] = channel
        index_channels[link.index].add(channel)
        link_in_lane[link.index] = link.in_lane
        if link.in_lane not in in_lanes[channel]:
            in_lanes[channel].append(link.in_lane)
        if link.out_edge not in out_edges[channel]:
            out_edges[channel].append(link.out_edge)
    valid = np.array([bool(lanes) for lanes in in_lanes])
    return MovementTopology(
        tls_id=tls_id,
        n_links=n_links,
        link_channel=tuple(link_channel),
        link_in_lane=tuple(link_in_lane),
        channel_in_lanes=tuple(tuple(x) for x in in_lanes),
        channel_out_edges=tuple(tuple(x) for x in out_edges),
        valid=valid,
        index_channels=tuple(tuple(sorted(x)) for x in index_channels),
    )


def mapping_problem(topology: MovementTopology, n_phases: int = 4) -> str | None:
    """Why a signal cannot be run with the benchmark phases, or ``None`` where it can.

    The reasons, checked in this order:

    - it controls no links (nothing to switch);
    - none of the phases of :func:`phase_names` gives green to an existing movement: its
      links are all right turns (always ``g``, so there is nothing to decide);
    - one index of its state string drives links of several channels (one signal head
      for, say, a whole approach): the benchmark phases switch those channels separately,
      and no state string can give one of them green and keep another red.

    A signal where only some phases are available (a T-junction has no ``NT_ST`` without
    a north or south through movement) is mappable: the unavailable phases are masked.

    Examples:
        >>> right_only = [LinkGeometry(0, "w_0", "s_0", "w", "s", 0.0, -90.0)]
        >>> mapping_problem(movement_topology("J", right_only))
        'no benchmark phase (WT_ET, NT_ST, WL_EL, NL_SL) gives green to an existing movement; it controls only right turns (W_R)'
        >>> mapping_problem(movement_topology("J", []))
        'it controls no links'
        >>> straight = [LinkGeometry(0, "w_0", "e_0", "w", "e", 0.0, 0.0)]
        >>> mapping_problem(movement_topology("J", straight)) is None
        True
    """
    names = phase_names(n_phases)
    if not topology.valid.any():
        return "it controls no links"
    green = {c for name in names for c in phase_channels(name)}
    if not any(topology.valid[c] for c in green):
        present = ", ".join(CHANNEL_NAMES[c] for c in np.flatnonzero(topology.valid))
        return (
            f"no benchmark phase ({', '.join(names)}) gives green to an existing movement; "
            f"it controls only right turns ({present})"
        )
    shared = [
        f"index {index} ({' '.join(CHANNEL_NAMES[c] for c in channels)})"
        for index, channels in enumerate(topology.index_channels)
        if len(channels) > 1
    ]
    if shared:
        return (
            "one state index drives several movements, which the benchmark phases "
            f"switch separately: {', '.join(shared)}"
        )
    return None


def heading_of(shape: list[tuple[float, float]], at_end: bool) -> float:
    """Heading (degrees CCW from east) of a polyline's last or first segment."""
    if len(shape) < 2:
        raise ValueError(f"a lane shape needs two points, got {shape!r}")
    (x0, y0), (x1, y1) = (shape[-2], shape[-1]) if at_end else (shape[0], shape[1])
    return math.degrees(math.atan2(y1 - y0, x1 - x0))
