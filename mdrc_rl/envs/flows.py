"""Vehicle flows at both ends of every road of the controlled intersections: the conservation sensors.

A road is a SUMO edge that feeds a controlled intersection's approach or that one of its
movements feeds. Two detectors sit on every road, as a deployment has them: an **entry**
(exit/advance) loop at its upstream end and a **stop-bar** loop at its downstream end. Over
each decision interval they count

- ``entered``: vehicles that came onto the road across its upstream end (from the junction
  before it);
- ``left``: vehicles that left it across its downstream end (into the junction after it);

and at the decision the road holds ``on`` vehicles. What no loop sees is counted apart, so
that every term of the balance is known here and a deployment's blind spots can be measured:
``departed`` (inserted on the road: a parking place or a border source), ``arrived`` (ended
its trip on it), ``teleported_in`` / ``teleported_out`` (SUMO's jam teleports). Over any
interval, exactly::

    on(t1) - on(t0) = entered - left + departed - arrived + teleported_in - teleported_out

The loops are emulated from SUMO's vehicle lists each simulated second (one subscription) (a vehicle counts where
it first appears on, or disappears from, the road), so they count without error; a real loop's
miss rate is not modelled. The road relations (``upstream``, ``downstream``, ``approach``) say
which intersection is at either end: ``-1`` where none is controlled (a border road, or one
reached through an unsignalized junction), the roads a conservation check cannot close. Two more
say what feeds a road: ``feeders``, a bit mask of the upstream intersection's movement channels
(bit ``c`` for channel ``c`` of :mod:`mdrc_rl.layout`) whose vehicles it receives, and ``lanes``,
its number of lanes (the ``pressure`` feature subtracts the mean queue per lane of what a movement
feeds: the loops bound it by the vehicles per lane there, :class:`~mdrc_rl.transforms.ConservationFloor`).

Examples:
    >>> from mdrc_rl.envs.traffic_signal_env import TrafficSignalEnv
    >>> env = TrafficSignalEnv("grid2x2", episode_seconds=60, road_flows=True)
    >>> td = env.rollout(2, break_when_any_done=False)
    >>> roads = td["next", "roads"]
    >>> gone = roads["left"] + roads["arrived"] + roads["teleported_out"]
    >>> came = roads["entered"] + roads["departed"] + roads["teleported_in"]
    >>> bool((roads["on"][1] - roads["on"][0] == came[1] - gone[1]).all())
    True
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from mdrc_rl.envs.topology import MovementTopology

#: The per-interval counts of every road, in this order (the ``"roads"`` group's entries besides ``on``).
COUNTS = ("entered", "left", "departed", "arrived", "teleported_in", "teleported_out")
#: The static relations of every road: the controlled intersection at each end (-1: none), the approach, the
#: upstream intersection's channels that feed it (a bit mask, 0: none) and its lanes (0: not known).
RELATIONS = ("upstream", "downstream", "approach", "feeders", "lanes")


class RoadFlowSensors:
    """Counts, per simulated second, the vehicles crossing each end of every road.

    Args:
        topologies: One :class:`MovementTopology` per controlled intersection, in env order.
        edge_lanes: The lanes of every road a movement feeds (None: ``lanes`` reads 0).

    Attributes:
        edges: The roads' SUMO edge ids, sorted.
        upstream: (R,) int64, the intersection whose movements feed the road, -1 if none.
        downstream: (R,) int64, the intersection the road is an approach of, -1 if none.
        approach: (R,) int64, that approach (0-3: W, E, N, S), -1 if none.
        feeders: (R,) int64, bit ``c`` set where channel ``c`` of the upstream intersection feeds the road.
        lanes: (R,) int64, the road's lanes (0 where not known).
    """

    def __init__(self, topologies: Sequence[MovementTopology], edge_lanes: Mapping[str, Sequence[str]] | None = None) -> None:
        up: dict[str, int] = {}
        down: dict[str, tuple[int, int]] = {}
        feeders: dict[str, int] = {}
        for i, topo in enumerate(topologies):
            for c, lanes in enumerate(topo.channel_in_lanes):
                for edge in {lane.rsplit("_", 1)[0] for lane in lanes}:  # a SUMO lane id is <edge>_<index>
                    down[edge] = (i, c // 3)
            for c, edges in enumerate(topo.channel_out_edges):
                for edge in edges:
                    up[edge] = i
                    feeders[edge] = feeders.get(edge, 0) | (1 << c)
        self.edges = tuple(sorted(set(up) | set(down)))
        self.upstream = np.array([up.get(e, -1) for e in self.edges], dtype=np.int64)
        self.downstream = np.array([down.get(e, (-1, -1))[0] for e in self.edges], dtype=np.int64)
        self.approach = np.array([down.get(e, (-1, -1))[1] for e in self.edges], dtype=np.int64)
        self.feeders = np.array([feeders.get(e, 0) for e in self.edges], dtype=np.int64)
        edge_lanes = edge_lanes or {}
        self.lanes = np.array([len(edge_lanes.get(e, ())) for e in self.edges], dtype=np.int64)
        self._on: list[set[str]] = [set() for _ in self.edges]
        self._last: list[tuple[str, ...]] = [() for _ in self.edges]
        self._counts = np.zeros((len(COUNTS), len(self.edges)), dtype=np.int64)

    @property
    def n_roads(self) -> int:
        return len(self.edges)

    def start(self, sumo) -> None:
        """Subscribe to every road's vehicle list and take the vehicles on it now as the start; counts at zero.

        A subscription delivers all roads' lists in one call per step (``observe``); SUMO drops
        it when the simulation restarts, so every episode subscribes again.
        """
        self._list = sumo.constants.LAST_STEP_VEHICLE_ID_LIST
        for edge in self.edges:
            sumo.edge.subscribe(edge, [self._list])
        self._last = [tuple(sumo.edge.getLastStepVehicleIDs(e)) for e in self.edges]
        self._on = [set(ids) for ids in self._last]
        self._counts[:] = 0

    def observe(self, sumo, departed: Iterable[str], arrived: Iterable[str]) -> None:
        """After one ``simulationStep``: classify every vehicle that came onto or left each road.

        Args:
            sumo: The libsumo module.
            departed: The step's departed vehicles (``simulation.getDepartedIDList()``).
            arrived: The step's arrived vehicles (``simulation.getArrivedIDList()``).
        """
        simulation = sumo.simulation
        departed, arrived = set(departed), set(arrived)
        tp_out = set(simulation.getStartingTeleportIDList())
        tp_in = set(simulation.getEndingTeleportIDList())
        counts = self._counts
        lists = sumo.edge.getAllSubscriptionResults()
        last = self._last
        for r, edge in enumerate(self.edges):
            ids = lists[edge][self._list]
            if ids == last[r]:  # the same vehicles in the same order: nothing came or went
                continue
            last[r] = ids
            now = set(ids)
            before = self._on[r]
            if now != before:
                for vid in now - before:
                    counts[2 if vid in departed else 4 if vid in tp_in else 0, r] += 1
                for vid in before - now:
                    counts[3 if vid in arrived else 5 if vid in tp_out else 1, r] += 1
                self._on[r] = now

    def read(self) -> dict[str, np.ndarray]:
        """The interval's counts and the vehicles on each road now, (R,) each; starts the next interval."""
        out = {name: self._counts[k].copy() for k, name in enumerate(COUNTS)}
        out["on"] = np.array([len(s) for s in self._on], dtype=np.int64)
        self._counts[:] = 0
        return out

    def relations(self) -> dict[str, np.ndarray]:
        """The static road relations, (R,) int64 each (copies)."""
        return {name: getattr(self, name).copy() for name in RELATIONS}
