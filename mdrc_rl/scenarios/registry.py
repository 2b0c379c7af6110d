"""The scenario registry: names, sizes and provenance of every benchmark.

``n_vehicles`` counts the vehicles planned within the episode ``[begin, begin + duration)``,
which is what the vehicles CSV of a build lists. New York's routes file runs past the hour
(departures up to 3865 s): ``newyork_1`` plans 15841 of its 16317 vehicles within the
episode, ``newyork_2`` 10627 of the 10921 it keeps (see :mod:`mdrc_rl.scenarios.newyork`).

Examples:
    >>> [info.name for info in list_scenarios()][:3]
    ['jinan_1', 'jinan_2', 'jinan_3']
    >>> get_scenario("cologne8").begin
    25200.0
    >>> print(format_scenario_table().splitlines()[0])
    name        intersections  vehicles  source
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ScenarioInfo:
    """What a scenario is, before it is built.

    Attributes:
        name: Registry name, e.g. ``"jinan_1"``.
        n_intersections: Signalized intersections (traffic lights) in the network.
        n_vehicles: Vehicles planned to depart within the episode.
        source: Short provenance, e.g. ``"CityFlow anon_3_4_jinan_real"``.
        description: One sentence about the scenario.
        begin: Simulation begin time (s).
        duration: Episode length (s).
        network: The road network; scenarios that share one differ only in demand, so a
            transfer to another city means another ``network``.
    """

    name: str
    n_intersections: int
    n_vehicles: int
    source: str
    description: str
    begin: float = 0.0
    duration: float = 3600.0
    network: str = ""

    def __post_init__(self) -> None:
        if not self.network:  # a scenario of its own network unless said otherwise
            object.__setattr__(self, "network", self.name)


_JINAN = "JiNan 3x4 grid, real-world demand (CityFlow roadnet_3_4), converted to SUMO"
_HANGZHOU = "Hangzhou 4x4 grid, real-world demand (CityFlow roadnet_4_4), converted to SUMO"
_NEWYORK = "Manhattan 28x7 grid from SUMO plain files"

_REGISTRY = (
    ScenarioInfo("jinan_1", 12, 6295, "CityFlow anon_3_4_jinan_real", _JINAN, network="jinan"),
    ScenarioInfo("jinan_2", 12, 4365, "CityFlow anon_3_4_jinan_real_2000", _JINAN, network="jinan"),
    ScenarioInfo("jinan_3", 12, 5494, "CityFlow anon_3_4_jinan_real_2500", _JINAN, network="jinan"),
    ScenarioInfo("hangzhou_1", 16, 2983, "CityFlow anon_4_4_hangzhou_real", _HANGZHOU, network="hangzhou"),
    ScenarioInfo("hangzhou_2", 16, 6984, "CityFlow anon_4_4_hangzhou_real_5816", _HANGZHOU, network="hangzhou"),
    ScenarioInfo(
        "newyork_1",
        196,
        15841,
        "LibSignal manhattan_28x7 (SUMO)",
        f"{_NEWYORK}, its full route file (16317 vehicles, 15841 in the hour)",
        network="newyork",
    ),
    ScenarioInfo(
        "newyork_2",
        196,
        10627,
        "LibSignal manhattan_28x7, 2/3 by id hash",
        f"{_NEWYORK}, the vehicles whose id hash falls in a fixed 2/3",
        network="newyork",
    ),
    ScenarioInfo(
        "cologne8",
        8,
        2046,
        "sumo-rl RESCO cologne8",
        "Cologne, 8 signalized intersections on real geometry, 07:00-08:00",
        begin=25200.0,
    ),
    ScenarioInfo(
        "grid2x2", 4, 370, "synthetic (mdrc_rl)", "Tiny 2x2 CityFlow-format grid for fast tests"
    ),
    ScenarioInfo(
        "grid1x1", 1, 190, "synthetic (mdrc_rl)",
        "One signalized intersection of the grid2x2 kind: the layout a single controller's log is replayed into",
    ),
)
_BY_NAME = {info.name: info for info in _REGISTRY}


def list_scenarios() -> list[ScenarioInfo]:
    """Every registered scenario, in registry order."""
    return list(_REGISTRY)


def get_scenario(name: str) -> ScenarioInfo:
    """The registry entry of ``name``.

    Raises:
        TypeError: If ``name`` is not a string.
        ValueError: If ``name`` is unknown; the message lists the valid names.

    Examples:
        >>> get_scenario("jinan_1").n_vehicles
        6295
    """
    if not isinstance(name, str):
        raise TypeError(f"scenario name must be a str, got {type(name).__name__} {name!r}")
    if name not in _BY_NAME:
        raise ValueError(
            f"unknown scenario {name!r}; expected one of {list(_BY_NAME)}, or a city's files "
            "(a path ending in .sumocfg, or .net.xml with routes)"
        )
    return _BY_NAME[name]


def format_scenario_table() -> str:
    """A plain-text table of name, intersections, vehicles and source, one row per scenario."""
    rows = [("name", "intersections", "vehicles", "source")]
    rows += [(i.name, str(i.n_intersections), str(i.n_vehicles), i.source) for i in _REGISTRY]
    widths = [max(len(row[c]) for row in rows) for c in range(3)]
    return "\n".join(
        f"{name:<{widths[0]}}  {inter:>{widths[1]}}  {veh:>{widths[2]}}  {source}".rstrip()
        for name, inter, veh, source in rows
    )
