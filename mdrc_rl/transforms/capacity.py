"""What the lanes behind a movement channel can physically hold: the bounds of its readings.

A lane of length L holds at most ``floor(L / spacing) + 1`` vehicles: the fronts of queued
vehicles are at least one vehicle length plus the standstill gap apart, and SUMO counts a
vehicle on the lane its front is on. ``spacing`` is :data:`MIN_SPACING_M` = 5 m by default,
below every vehicle of the shipped scenarios (SUMO's default car and the CityFlow cities'
5 m + 2.5 m gap take 7.5 m, Cologne's 4.3 m cars 6.8 m, buses 14.5 m), so no real reading
ever exceeds the bound; a city whose signal lanes carry motorcycles or bicycles needs a
smaller one.

A channel's *incoming* capacity sums its incoming lanes (a lane shared by several channels
in the same shares as the sensors split its vehicles), its *outgoing* capacity the lanes of
the roads it feeds. Each feature's bounds follow from its definition
(:mod:`mdrc_rl.envs.features`):

- ``running``, ``queue``, ``count``: [0, incoming];
- ``outgoing_queue``: [0, outgoing];
- ``pressure``, ``raw_pressure`` (incoming queue minus an outgoing one): [-outgoing, incoming].

Examples:
    >>> import torch
    >>> lane_capacity([100.0, 7.0])
    array([21.,  2.])
    >>> low, high = channel_bounds(("pressure", "running"), torch.full((1, 12), 21.0), torch.full((1, 12), 40.0))
    >>> low[0, 0].tolist(), high[0, 0].tolist()
    ([-40.0, 0.0], [21.0, 21.0])
"""

from __future__ import annotations

import functools
import gzip
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mdrc_rl.diffusion.recovery import COUNT_FEATURES
from mdrc_rl.layout import N_CHANNELS

#: Least road length one vehicle takes in a queue (its length plus the gap to the next), m.
MIN_SPACING_M = 5.0
#: Features that compare an incoming queue with an outgoing one (they may be negative).
SIGNED_FEATURES = ("pressure", "raw_pressure")
#: Counts on the outgoing lanes.
OUTGOING_FEATURES = ("outgoing_queue",)


def lane_capacity(lengths, spacing: float = MIN_SPACING_M) -> np.ndarray:
    """Most vehicles lanes of these lengths (m) can hold; inf where the length is unknown (nan)."""
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 metres, got {spacing}")
    lengths = np.asarray(lengths, dtype=float)
    return np.where(np.isnan(lengths), np.inf, np.floor(lengths / spacing) + 1.0)


def channel_bounds(features: Sequence[str], incoming, outgoing=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(low, high), each float (N, 12, F): the range each feature of each channel can take.

    Args:
        features: The F feature names.
        incoming: (N, 12) vehicles the channel's incoming lanes hold.
        outgoing: (N, 12) vehicles the lanes it feeds hold; None: unbounded.
    """
    incoming = torch.as_tensor(incoming, dtype=torch.float32)
    outgoing = torch.full_like(incoming, float("inf")) if outgoing is None else torch.as_tensor(outgoing, dtype=torch.float32)
    low, high = [], []
    for name in features:
        if name in SIGNED_FEATURES:
            low.append(-outgoing)
            high.append(incoming)
        elif name in COUNT_FEATURES:
            low.append(torch.zeros_like(incoming))
            high.append(outgoing if name in OUTGOING_FEATURES else incoming)
        else:  # a feature this module does not know: no physical bound
            low.append(torch.full_like(incoming, float("-inf")))
            high.append(torch.full_like(incoming, float("inf")))
    return torch.stack(low, dim=-1), torch.stack(high, dim=-1)


def env_bounds(env, features: Sequence[str], spacing: float = MIN_SPACING_M) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The bounds of a :class:`~mdrc_rl.envs.TrafficSignalEnv`'s readings; None for any other env.

    Incoming lanes are the env's sensor lanes (their lengths as SUMO reported them);
    outgoing lane lengths are read from the scenario's network file.
    """
    sensors, scenario = vars(env).get("sensors"), vars(env).get("scenario")
    if sensors is None or not hasattr(sensors, "w_in") or getattr(scenario, "net_file", None) is None:
        return None
    n = sensors.w_in.shape[0] // N_CHANNELS
    incoming = sensors.w_in @ lane_capacity(sensors.in_lane_lengths, spacing)
    net = net_lane_lengths(str(scenario.net_file))
    cap_out = lane_capacity([net.get(lane, np.nan) for lane in sensors.out_lanes], spacing)
    known = np.isfinite(cap_out)
    outgoing = sensors.w_out_sum @ np.where(known, cap_out, 0.0)
    outgoing[(sensors.w_out_sum @ (~known).astype(float)) > 0] = np.inf  # a lane of unknown length
    return channel_bounds(features, incoming.reshape(n, N_CHANNELS), outgoing.reshape(n, N_CHANNELS))


@functools.lru_cache(maxsize=8)
def _read_lane_lengths(path: str, _mtime_ns: int) -> dict[str, float]:
    opener = gzip.open if path.endswith(".gz") else open
    lengths = {}
    with opener(path, "rb") as fh:
        for _, elem in ET.iterparse(fh):
            if elem.tag == "lane" and "length" in elem.attrib:
                lengths[elem.attrib["id"]] = float(elem.attrib["length"])
            elif elem.tag == "edge":
                elem.clear()
    return lengths


def net_lane_lengths(path: str | Path) -> dict[str, float]:
    """Length (m) of every lane of a SUMO ``.net.xml`` (or ``.net.xml.gz``), by lane id."""
    path = Path(path)
    return _read_lane_lengths(str(path), path.stat().st_mtime_ns)
