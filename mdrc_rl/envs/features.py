"""Per-movement sensor features read from SUMO.

Feature names (DESIGN.md, observation layout), per movement channel:

- ``pressure``: efficient pressure, the movement's incoming queue minus the mean queue of
  the lanes of the road it feeds (Advanced-XLight's definition).
- ``running``: moving vehicles (speed >= 0.1 m/s) within 167 m of the stop line.
- ``queue``: halting vehicles (speed < 0.1 m/s, SUMO's definition) on the incoming lanes.
- ``count``: all vehicles on the incoming lanes.
- ``raw_pressure``: incoming queue minus the *summed* queue of the outgoing road's lanes,
  the quantity classic MaxPressure compares.
- ``outgoing_queue``: mean queue per lane of the outgoing road.

A lane that serves several movements (a shared straight/right lane) contributes its
vehicles to each of them in equal shares, so totals over an approach stay exact.

Examples:
    >>> check_features(["pressure", "running"])
    ('pressure', 'running')
    >>> check_features(["speed"])
    Traceback (most recent call last):
    ...
    ValueError: unknown feature 'speed'; expected some of ('pressure', 'running', 'queue', 'count', 'raw_pressure', 'outgoing_queue')
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mdrc_rl.configs.checks import check_features
from mdrc_rl.envs.topology import MovementTopology
from mdrc_rl.layout import N_CHANNELS

DEFAULT_FEATURES = ("pressure", "running")
#: Distance from the stop line within which moving vehicles count as "running".
RUNNING_RANGE_M = 167.0


class MovementSensors:
    """Reads the lanes behind every channel and aggregates them into (N, 12, F).

    Lane quantities are read once per lane per decision (lanes shared by two
    intersections or movements are not read twice) and mixed into channels with sparse
    weight matrices built once, so a decision costs a handful of numpy products.

    Args:
        topologies: One :class:`MovementTopology` per intersection, in env order.
        features: Feature names, see the module docstring.
        lane_lengths: Length of every incoming lane, for the 167 m "running" window.
        edge_lanes: Lanes of every outgoing edge.
    """

    def __init__(
        self,
        topologies: Sequence[MovementTopology],
        features: Sequence[str],
        lane_lengths: dict[str, float],
        edge_lanes: dict[str, tuple[str, ...]],
    ) -> None:
        self.features = check_features(features)
        self.n_agents = len(topologies)
        in_lanes = sorted({lane for t in topologies for ls in t.channel_in_lanes for lane in ls})
        out_lanes = sorted(
            {lane for t in topologies for es in t.channel_out_edges for e in es for lane in edge_lanes[e]}
        )
        self.in_lanes = tuple(in_lanes)
        self.out_lanes = tuple(out_lanes)
        self.in_lane_lengths = np.array([lane_lengths[lane] for lane in in_lanes])
        in_pos = {lane: i for i, lane in enumerate(in_lanes)}
        out_pos = {lane: i for i, lane in enumerate(out_lanes)}
        rows = self.n_agents * N_CHANNELS
        # How many channels of the same intersection each incoming lane serves.
        self.w_in = np.zeros((rows, len(in_lanes)))
        # Each intersection's incoming and outgoing lanes, every lane once.
        self.a_in = np.zeros((self.n_agents, len(in_lanes)))
        self.a_out = np.zeros((self.n_agents, len(out_lanes)))
        self.w_out_mean = np.zeros((rows, len(out_lanes)))
        self.w_out_sum = np.zeros((rows, len(out_lanes)))
        for a, topo in enumerate(topologies):
            share: dict[str, int] = {}
            for lanes in topo.channel_in_lanes:
                for lane in lanes:
                    share[lane] = share.get(lane, 0) + 1
                    self.a_in[a, in_pos[lane]] = 1.0
            for edges in topo.channel_out_edges:
                for lane in (x for e in edges for x in edge_lanes[e]):
                    self.a_out[a, out_pos[lane]] = 1.0
            for c in range(N_CHANNELS):
                row = a * N_CHANNELS + c
                for lane in topo.channel_in_lanes[c]:
                    self.w_in[row, in_pos[lane]] += 1.0 / share[lane]
                lanes_out = [lane for e in topo.channel_out_edges[c] for lane in edge_lanes[e]]
                for lane in lanes_out:
                    self.w_out_mean[row, out_pos[lane]] += 1.0 / len(lanes_out)
                    # Summed over each outgoing road's lanes, averaged over the roads.
                    n_edges = len(topo.channel_out_edges[c])
                    self.w_out_sum[row, out_pos[lane]] += 1.0 / n_edges

    def aggregate(
        self,
        in_halting: np.ndarray,
        in_count: np.ndarray,
        in_running: np.ndarray,
        out_halting: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Mix per-lane readings into every feature, each of shape (N, 12).

        Two per-intersection totals, shape (N,), come along for rewards:
        ``intersection_queue`` (halting vehicles on its incoming lanes) and
        ``intersection_pressure`` (halting on its incoming lanes minus halting on its
        outgoing lanes, each lane counted once: MPLight's pressure).

        Args:
            in_halting: Halting vehicles per incoming lane, in ``self.in_lanes`` order.
            in_count: Vehicles per incoming lane.
            in_running: Moving vehicles within 167 m of the stop line per incoming lane.
            out_halting: Halting vehicles per outgoing lane, in ``self.out_lanes`` order.
        """
        queue = self.w_in @ in_halting
        out_mean = self.w_out_mean @ out_halting
        values = {
            "queue": queue,
            "count": self.w_in @ in_count,
            "running": self.w_in @ in_running,
            "pressure": queue - out_mean,
            "raw_pressure": queue - self.w_out_sum @ out_halting,
            "outgoing_queue": out_mean,
        }
        out = {k: v.reshape(self.n_agents, N_CHANNELS) for k, v in values.items()}
        out["intersection_queue"] = self.a_in @ in_halting
        out["intersection_pressure"] = self.a_in @ in_halting - self.a_out @ out_halting
        return out

    def stack(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """The observation (N, 12, F) of the configured features."""
        return np.stack([values[f] for f in self.features], axis=-1)

    def read(self, sumo) -> dict[str, np.ndarray]:
        """Read the lanes through a libsumo module; every feature as (N, 12)."""
        lane = sumo.lane
        vehicle = sumo.vehicle
        n_in = len(self.in_lanes)
        in_halting = np.empty(n_in)
        in_count = np.empty(n_in)
        in_running = np.zeros(n_in)
        for i, lane_id in enumerate(self.in_lanes):
            in_halting[i] = lane.getLastStepHaltingNumber(lane_id)
            ids = lane.getLastStepVehicleIDs(lane_id)
            in_count[i] = len(ids)
            if len(ids) > in_halting[i]:
                start = self.in_lane_lengths[i] - RUNNING_RANGE_M
                in_running[i] = sum(
                    1
                    for v in ids
                    if vehicle.getSpeed(v) >= 0.1 and vehicle.getLanePosition(v) >= start
                )
        out_halting = np.array([lane.getLastStepHaltingNumber(x) for x in self.out_lanes], float)
        return self.aggregate(in_halting, in_count, in_running, out_halting)
