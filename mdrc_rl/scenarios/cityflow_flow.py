"""Convert a CityFlow flow file (JSON) into a SUMO routes file.

Each flow entry emits one vehicle at ``startTime`` and then one every ``interval`` s while
the time is at most ``endTime`` (in the benchmark files ``startTime == endTime``: one
vehicle each). Vehicle ``k`` of entry ``i`` is ``flow_{i}_{k}``. Vehicles are written
sorted by departure (ties keep entry order), as SUMO requires.

Vehicle parameters map per entry: ``length``, ``width``, ``minGap``, ``maxPosAcc`` ->
``accel``, ``maxNegAcc`` -> ``decel``, ``maxSpeed``; driver imperfection is off
(``sigma="0"``); CityFlow's ``headwayTime`` is not mapped (SUMO keeps its ``tau`` of
1 s). One vType per distinct parameter set, ``cityflow_0``, ``cityflow_1``, ... in order
of first use. Vehicles enter on the best lane for their route at the highest safe speed
(``departLane="best"``, ``departSpeed="max"``), closest to CityFlow's insertion.

Examples:
    >>> vehicle = {"length": 5.0, "width": 2.0, "maxPosAcc": 2.0, "maxNegAcc": 4.5,
    ...            "minGap": 2.5, "maxSpeed": 11.111}
    >>> flow = [{"vehicle": vehicle, "route": ["a", "b"], "interval": 10, "startTime": 0, "endTime": 25}]
    >>> [(v.id, v.depart) for v in expand_flow(flow)]
    [('flow_0_0', 0.0), ('flow_0_1', 10.0), ('flow_0_2', 20.0)]
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

from mdrc_rl.scenarios.sumo_xml import format_number, write_xml

# Hard stop against a typo (interval 0.0001 over an hour) filling the disk.
_MAX_VEHICLES_PER_ENTRY = 1_000_000


class PlannedVehicle(NamedTuple):
    """One vehicle expanded from a flow entry."""

    id: str
    depart: float
    route: tuple[str, ...]
    params: tuple[tuple[str, str], ...]


def vtype_params(vehicle: dict) -> tuple[tuple[str, str], ...]:
    """SUMO vType attributes of a CityFlow ``vehicle`` block, as sorted (name, text) pairs.

    Examples:
        >>> dict(vtype_params({"length": 5, "width": 2, "maxPosAcc": 2, "maxNegAcc": 4.5,
        ...                    "minGap": 2.5, "maxSpeed": 11.111}))["decel"]
        '4.5'
    """
    mapping = {
        "length": "length",
        "width": "width",
        "minGap": "minGap",
        "maxPosAcc": "accel",
        "maxNegAcc": "decel",
        "maxSpeed": "maxSpeed",
    }
    missing = sorted(k for k in mapping if k not in vehicle)
    if missing:
        raise ValueError(f"CityFlow vehicle block lacks {missing}; got keys {sorted(vehicle)}")
    return tuple(sorted((sumo, format_number(vehicle[cf])) for cf, sumo in mapping.items()))


def expand_flow(flow: list[dict]) -> list[PlannedVehicle]:
    """Expand flow entries into vehicles sorted by departure time.

    Raises:
        ValueError: For an empty route, ``endTime < startTime``, or a non-positive
            ``interval`` on an entry that repeats.
    """
    if not isinstance(flow, list):
        raise TypeError(f"a CityFlow flow must be a list of entries, got {type(flow).__name__}")
    vehicles = []
    for i, entry in enumerate(flow):
        start, end = float(entry["startTime"]), float(entry["endTime"])
        route = tuple(entry["route"])
        if not route:
            raise ValueError(f"flow entry {i} has an empty route")
        if end < start:
            raise ValueError(f"flow entry {i} has endTime {end} < startTime {start}")
        interval = float(entry.get("interval", 0))
        if end > start and interval <= 0:
            raise ValueError(
                f"flow entry {i} repeats ({start}..{end}) but has interval {interval}; expected > 0"
            )
        count = 1 if end == start else int((end - start) // interval) + 1
        if count > _MAX_VEHICLES_PER_ENTRY:
            raise ValueError(
                f"flow entry {i} would emit {count} vehicles; expected at most {_MAX_VEHICLES_PER_ENTRY}"
            )
        params = vtype_params(entry["vehicle"])
        # Multiplying (not accumulating) keeps departures exact for fractional intervals.
        vehicles.extend(
            PlannedVehicle(f"flow_{i}_{k}", start + k * interval, route, params)
            for k in range(count)
        )
    # Python's sort is stable: equal departures keep entry order.
    vehicles.sort(key=lambda v: v.depart)
    return vehicles


def write_routes(vehicles: list[PlannedVehicle], path: str | Path) -> Path:
    """Write vehicles (already sorted) and their vTypes as a SUMO routes file."""
    root = ET.Element("routes")
    type_ids: dict[tuple, str] = {}
    for vehicle in vehicles:
        if vehicle.params not in type_ids:
            type_ids[vehicle.params] = f"cityflow_{len(type_ids)}"
            ET.SubElement(
                root,
                "vType",
                {
                    "id": type_ids[vehicle.params],
                    "vClass": "passenger",
                    "sigma": "0",
                    **dict(vehicle.params),
                },
            )
    for vehicle in vehicles:
        element = ET.SubElement(
            root,
            "vehicle",
            {
                "id": vehicle.id,
                "type": type_ids[vehicle.params],
                "depart": format_number(vehicle.depart),
                "departLane": "best",
                "departSpeed": "max",
            },
        )
        ET.SubElement(element, "route", {"edges": " ".join(vehicle.route)})
    return write_xml(root, path)
