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
from dataclasses import dataclass
from pathlib import Path

from mdrc_rl.scenarios.demand import DEFAULT_VCLASS, planned_vehicles

VEHICLES_HEADER = ("id", "depart", "vclass")
__all__ = ["DEFAULT_VCLASS", "VEHICLES_HEADER", "BuiltScenario", "episode_vehicles", "read_vehicles_csv", "write_vehicles_csv"]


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
        more_route_files: Further demand files after ``route_file`` (a city given by files).
        additional_files: SUMO additional files (``-a``), e.g. vTypes, detectors, programs.
        random_flows: ``(flow id, vclass)`` of flows whose vehicles depend on SUMO's seed;
            the env adds their vehicles to the plan as SUMO creates them.
        load_all_routes: Read the demand files whole at the start (``--route-steps 0``), so
            a file not sorted by departure loses nothing (cities given by files).
        source: The file the city was given by (``.sumocfg`` or ``.net.xml``), if any.
    """

    name: str
    net_file: Path
    route_file: Path
    begin: float
    duration: float
    vehicles_file: Path
    more_route_files: tuple[Path, ...] = ()
    additional_files: tuple[Path, ...] = ()
    random_flows: tuple[tuple[str, str], ...] = ()
    load_all_routes: bool = False
    source: Path | None = None

    @property
    def route_files(self) -> tuple[Path, ...]:
        """Every demand file, ``route_file`` first."""
        return (self.route_file, *self.more_route_files)

    @property
    def input_files(self) -> tuple[Path, ...]:
        """Every file SUMO reads: the network, the demand and the additional files."""
        return (self.net_file, *self.route_files, *self.additional_files)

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
    """``(id, depart text, vclass)`` of the vehicles of one routes file departing in ``[begin, end)``.

    See :func:`mdrc_rl.scenarios.demand.planned_vehicles`, which this reads one file with.

    Raises:
        ValueError: If a vehicle has a non-numeric departure (e.g. ``triggered``) or
            names an unknown vType, or the file holds flows whose vehicles depend on
            SUMO's seed (``probability``), which one file's plan cannot list.
    """
    plan = planned_vehicles([route_file], begin, end)
    if plan.random_flows:
        raise ValueError(
            f"{route_file}: flows {sorted(plan.random_flows)} are random (their vehicles depend "
            "on SUMO's seed); load the files with scenario_from_files, which tracks them"
        )
    return plan.vehicles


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
