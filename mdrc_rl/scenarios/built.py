"""A built scenario's files, and its list of planned vehicles.

Besides the network and routes, every build writes ``vehicles.csv``: one row per vehicle
that departs within the episode, ``[begin, begin + duration)``, sorted by departure (ties in
route-file order), with header ``id,depart,vclass``. ``depart`` is the departure text
exactly as in the routes file; ``vclass`` is SUMO's vClass of the vehicle's type
(``passenger`` where the type sets none). Vehicles departing at or after the episode end
(New York's routes run to 3865 s) stay in the routes file but are not listed: the ATT
definition only counts vehicles planned within the episode.

Examples:
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> csv_file = write_vehicles_csv([("a", "0", "passenger"), ("b", "2.5", "emergency")], folder / "v.csv")
    >>> read_vehicles_csv(csv_file)
    [('a', 0.0, 'passenger'), ('b', 2.5, 'emergency')]
"""

from __future__ import annotations

import csv
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

VEHICLES_HEADER = ("id", "depart", "vclass")
#: SUMO's vClass when a vType sets none.
DEFAULT_VCLASS = "passenger"


@dataclass(frozen=True)
class BuiltScenario:
    """The files of one built scenario, ready to load in SUMO.

    Attributes:
        name: The registry name.
        net_file: The ``.net.xml``.
        route_file: The routes file (``.rou.xml``).
        begin: Simulation begin time (s).
        duration: Episode length (s); the episode is ``[begin, begin + duration)``.
        vehicles_file: The planned-vehicles CSV (see the module docstring).
    """

    name: str
    net_file: Path
    route_file: Path
    begin: float
    duration: float
    vehicles_file: Path

    @property
    def end(self) -> float:
        """Simulation end time, ``begin + duration``."""
        return self.begin + self.duration

    def planned_departures(self) -> list[tuple[str, float, str]]:
        """``(id, depart, vclass)`` for every vehicle planned within the episode."""
        return read_vehicles_csv(self.vehicles_file)


def episode_vehicles(
    route_file: str | Path, begin: float, end: float
) -> list[tuple[str, str, str]]:
    """``(id, depart text, vclass)`` of the ``<vehicle>``/``<trip>`` elements departing in ``[begin, end)``.

    Raises:
        ValueError: If a vehicle has a non-numeric departure (e.g. ``triggered``) or
            names an unknown vType, or the file holds ``<flow>`` elements (not supported).
    """
    root = ET.parse(route_file).getroot()
    vclass = {"DEFAULT_VEHTYPE": DEFAULT_VCLASS}
    vclass.update({t.get("id"): t.get("vClass", DEFAULT_VCLASS) for t in root.iter("vType")})
    if root.find("flow") is not None:
        raise ValueError(
            f"{route_file}: <flow> elements are not supported; expected vehicles or trips"
        )
    rows = []
    for element in root:
        if element.tag not in ("vehicle", "trip"):
            continue
        vid, depart_text = element.get("id"), element.get("depart", "")
        try:
            depart = float(depart_text)
        except ValueError:
            raise ValueError(
                f"{route_file}: vehicle {vid!r} has depart {depart_text!r}; expected seconds"
            ) from None
        type_id = element.get("type", "DEFAULT_VEHTYPE")
        if type_id not in vclass:
            raise ValueError(f"{route_file}: vehicle {vid!r} has unknown type {type_id!r}")
        if begin <= depart < end:
            rows.append((depart, vid, depart_text, vclass[type_id]))
    rows.sort(key=lambda row: row[0])
    return [(vid, text, cls) for _, vid, text, cls in rows]


def write_vehicles_csv(rows: list[tuple[str, str, str]], path: str | Path) -> Path:
    """Write ``(id, depart text, vclass)`` rows under the ``id,depart,vclass`` header."""
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(VEHICLES_HEADER)
        writer.writerows(rows)
    return path


def read_vehicles_csv(path: str | Path) -> list[tuple[str, float, str]]:
    """Read a vehicles CSV into ``(id, depart, vclass)`` tuples.

    Raises:
        ValueError: If the header is not ``id,depart,vclass``.
    """
    with Path(path).open(newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        header = tuple(next(reader, ()))
        if header != VEHICLES_HEADER:
            raise ValueError(f"{path}: header {header}; expected {VEHICLES_HEADER}")
        return [(vid, float(depart), vclass) for vid, depart, vclass in reader]
