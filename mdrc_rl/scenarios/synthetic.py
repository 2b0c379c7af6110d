"""``grid2x2``: a tiny synthetic CityFlow scenario for fast tests.

Four signalized intersections on a 2x2 grid, 300 m apart and centred on the origin (so
half the coordinates are negative), with a virtual border node 300 m beyond each of the 8
grid ends. Every road has 3 lanes (CityFlow order: left, straight, right) of 4 m at
11.111 m/s, and every movement connects its lane to all 3 lanes of the outgoing road, as in
the JiNan/Hangzhou benchmark files. Names follow CityFlow: ``intersection_{x}_{y}`` and
``road_{x}_{y}_{heading}`` with heading 0 = east, 1 = north, 2 = west, 3 = south.

Demand (fixed, no randomness), within 0..3599 s:
- the 8 straight routes across the grid, one vehicle every 120 s each (repeated entries:
  ``interval=120``, ``endTime > startTime``), 30 vehicles per route;
- 8 routes that turn once (left at the first intersection from each border), one vehicle
  every 240 s each, 15 per route;
- 10 single vehicles (``startTime == endTime``) of a longer, slower type on the straight
  routes, so the routes file has two vTypes.

Examples:
    >>> roadnet = grid_roadnet()
    >>> sum(not i["virtual"] for i in roadnet["intersections"]), len(roadnet["roads"])
    (4, 24)
    >>> from mdrc_rl.scenarios.cityflow_flow import expand_flow
    >>> len(expand_flow(grid_flow()))
    370
"""

from __future__ import annotations

from itertools import product

SPACING = 300.0
_STEP = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}
#: The benchmarks' passenger car as a CityFlow vehicle (also used by the converter tests).
CAR = {
    "length": 5.0,
    "width": 2.0,
    "maxPosAcc": 2.0,
    "maxNegAcc": 4.5,
    "usualPosAcc": 2.0,
    "usualNegAcc": 4.5,
    "minGap": 2.5,
    "maxSpeed": 11.111,
    "headwayTime": 2,
}
_BUS = {**CAR, "length": 12.0, "maxPosAcc": 1.2, "maxSpeed": 8.333}
# Green movements of CityFlow phases 1..8, as (heading of the incoming road, turn).
_PHASES = (
    {(0, "go_straight"), (2, "go_straight")},  # WT_ET
    {(1, "go_straight"), (3, "go_straight")},  # NT_ST
    {(0, "turn_left"), (2, "turn_left")},  # WL_EL
    {(1, "turn_left"), (3, "turn_left")},  # NL_SL
    {(0, "go_straight"), (0, "turn_left")},  # WT_WL
    {(2, "go_straight"), (2, "turn_left")},  # ET_EL
    {(1, "go_straight"), (1, "turn_left")},  # ST_SL
    {(3, "go_straight"), (3, "turn_left")},  # NT_NL
)


def _nodes(n: int = 2) -> dict[tuple[int, int], bool]:
    """Grid position -> virtual, for interior (1..n) and border (0 or n + 1) positions."""
    inner = range(1, n + 1)
    nodes = {(x, y): False for x, y in product(inner, repeat=2)}
    for k in inner:
        nodes.update({(0, k): True, (n + 1, k): True, (k, 0): True, (k, n + 1): True})
    return nodes


def _point(x: int, y: int, n: int = 2) -> dict[str, float]:
    return {"x": (x - (n + 1) / 2) * SPACING, "y": (y - (n + 1) / 2) * SPACING}


def _road_id(x: int, y: int, heading: int) -> str:
    return f"road_{x}_{y}_{heading}"


def _road_links(x: int, y: int, n: int = 2) -> list[dict]:
    links = []
    for heading in range(4):
        dx, dy = _STEP[heading]
        incoming = _road_id(x - dx, y - dy, heading)
        # Lane 0 turns left, 1 goes straight, 2 turns right (CityFlow's inner-to-outer order).
        for lane, (turn, out_heading) in enumerate(
            (
                ("turn_left", (heading + 1) % 4),
                ("go_straight", heading),
                ("turn_right", (heading + 3) % 4),
            )
        ):
            outgoing = _road_id(x, y, out_heading)
            links.append(
                {
                    "type": turn,
                    "startRoad": incoming,
                    "endRoad": outgoing,
                    "direction": heading,
                    "laneLinks": [
                        {
                            "startLaneIndex": lane,
                            "endLaneIndex": end,
                            "points": [_point(x, y, n), _point(x, y, n)],
                        }
                        for end in range(3)
                    ],
                }
            )
    return links


def _light_phases(links: list[dict]) -> list[dict]:
    rights = [i for i, link in enumerate(links) if link["type"] == "turn_right"]
    phases = [{"time": 5, "availableRoadLinks": rights}]
    for movements in _PHASES:
        green = [
            i for i, link in enumerate(links) if (link["direction"], link["type"]) in movements
        ]
        phases.append({"time": 30, "availableRoadLinks": sorted(green + rights)})
    return phases


def grid_roadnet(n: int = 2) -> dict:
    """The CityFlow roadnet JSON (as a dict) of the n x n grid (``grid2x2``; ``grid1x1``: one intersection)."""
    nodes = _nodes(n)
    roads = []
    for (x, y), virtual in nodes.items():
        for heading, (dx, dy) in _STEP.items():
            target = (x + dx, y + dy)
            if target in nodes and not (virtual and nodes[target]):
                roads.append(
                    {
                        "id": _road_id(x, y, heading),
                        "points": [_point(x, y, n), _point(*target, n)],
                        "lanes": [{"width": 4, "maxSpeed": 11.111}] * 3,
                        "startIntersection": f"intersection_{x}_{y}",
                        "endIntersection": f"intersection_{target[0]}_{target[1]}",
                    }
                )
    intersections = []
    for (x, y), virtual in nodes.items():
        node_id = f"intersection_{x}_{y}"
        links = [] if virtual else _road_links(x, y, n)
        intersections.append(
            {
                "id": node_id,
                "point": _point(x, y, n),
                "width": 0 if virtual else 15,
                "roads": [
                    r["id"]
                    for r in roads
                    if node_id in (r["startIntersection"], r["endIntersection"])
                ],
                "roadLinks": links,
                "trafficLight": {
                    "roadLinkIndices": list(range(len(links))),
                    "lightphases": [] if virtual else _light_phases(links),
                },
                "virtual": virtual,
            }
        )
    return {"intersections": intersections, "roads": roads}


def _straight_routes(n: int = 2) -> list[list[str]]:
    routes = []
    for k in range(1, n + 1):
        routes.append([_road_id(x, k, 0) for x in range(0, n + 1)])  # eastbound on row k
        routes.append([_road_id(x, k, 2) for x in range(n + 1, 0, -1)])  # westbound
        routes.append([_road_id(k, y, 1) for y in range(0, n + 1)])  # northbound on column k
        routes.append([_road_id(k, y, 3) for y in range(n + 1, 0, -1)])  # southbound
    return routes


def _turning_routes(n: int = 2) -> list[list[str]]:
    """From every border road, left at the first intersection, then on to the border."""
    nodes = _nodes(n)
    routes = []
    for route in _straight_routes(n):
        first = route[0]
        x, y, heading = (int(part) for part in first.split("_")[1:])
        dx, dy = _STEP[heading]
        x, y = x + dx, y + dy  # the first intersection
        heading = (heading + 1) % 4
        path = [first]
        while not nodes[(x, y)]:
            path.append(_road_id(x, y, heading))
            dx, dy = _STEP[heading]
            x, y = x + dx, y + dy
        routes.append(path)
    return routes


def _entry(vehicle: dict, route: list[str], start: float, end: float, interval: float) -> dict:
    return {
        "vehicle": dict(vehicle),
        "route": route,
        "interval": interval,
        "startTime": start,
        "endTime": end,
    }


def grid_flow(n: int = 2) -> list[dict]:
    """The CityFlow flow JSON (as a list) of the n x n grid."""
    flow = [_entry(CAR, r, 7 * j, 3599, 120) for j, r in enumerate(_straight_routes(n))]
    flow += [_entry(CAR, r, 60 + 11 * j, 3599, 240) for j, r in enumerate(_turning_routes(n))]
    singles = _straight_routes(n)
    flow += [_entry(_BUS, singles[j % len(singles)], 300 * j + 45, 300 * j + 45, 1.0) for j in range(10)]
    return flow
