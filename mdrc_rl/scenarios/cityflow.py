"""Convert a CityFlow roadnet (JSON) into a SUMO network.

The converter writes SUMO plain XML (nodes, edges, connections, tlLogic) and runs
``netconvert`` on it. What it preserves, and why each rule exists:

- Lane order. CityFlow lane 0 is the left-most (inner) lane, SUMO lane 0 the right-most,
  so ``sumo_lane = n_lanes - 1 - cityflow_lane``, for lane attributes and connections.
- Movements. Every CityFlow laneLink becomes exactly one SUMO connection, and netconvert is
  told not to invent any (no turnarounds; edges into border nodes end in dead ends).
- Nodes. Virtual (border) intersections become ``dead_end`` nodes (``priority`` if they
  have road links); the others become ``traffic_light`` nodes whose TLS id is the CityFlow
  intersection id. Coordinates are kept as given, negative ones included.
- Geometry. Edge shapes are the road ``points``; SUMO's default ``spreadType="right"``
  places the lanes to the right of the shape, as CityFlow does. Lane speed and width come
  from the road's ``lanes``.
- Signals. The tlLogic file pins every link index to the laneLink order and holds the
  static program of :mod:`mdrc_rl.scenarios.cityflow_signals`.

Examples:
    >>> road = {"lanes": [{"width": 4, "maxSpeed": 11.1}] * 3}
    >>> [sumo_lane(road, lane) for lane in range(3)]
    [2, 1, 0]
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

from mdrc_rl.scenarios.cityflow_signals import check_n_phases, signal_program
from mdrc_rl.scenarios.netconvert import run_netconvert
from mdrc_rl.scenarios.sumo_xml import format_number, write_xml

#: Bump when the converter's output changes, so cached builds are redone.
CONVERTER_VERSION = "1"


class PlainFiles(NamedTuple):
    """Paths of the four SUMO plain XML files written for one roadnet."""

    nodes: Path
    edges: Path
    connections: Path
    tllogic: Path


def sumo_lane(road: dict, cityflow_lane: int) -> int:
    """SUMO lane index of a CityFlow lane index on ``road`` (the order is reversed)."""
    n_lanes = len(road["lanes"])
    if not 0 <= cityflow_lane < n_lanes:
        raise ValueError(
            f"lane index {cityflow_lane} out of range for road {road.get('id')!r} with {n_lanes} lanes"
        )
    return n_lanes - 1 - cityflow_lane


def is_signalized(intersection: dict) -> bool:
    """True for intersections that get a traffic light: non-virtual, with road links.

    Examples:
        >>> is_signalized({"virtual": True, "roadLinks": []})
        False
    """
    return not intersection.get("virtual", False) and bool(intersection.get("roadLinks"))


def _check_roadnet(roadnet: dict) -> tuple[dict, dict]:
    if not isinstance(roadnet, dict) or "intersections" not in roadnet or "roads" not in roadnet:
        raise ValueError("a CityFlow roadnet must be a dict with 'intersections' and 'roads'")
    intersections = {i["id"]: i for i in roadnet["intersections"]}
    roads = {r["id"]: r for r in roadnet["roads"]}
    for road in roads.values():
        for end in ("startIntersection", "endIntersection"):
            if road[end] not in intersections:
                raise ValueError(f"road {road['id']!r} names unknown {end} {road[end]!r}")
        if not road["lanes"]:
            raise ValueError(f"road {road['id']!r} has no lanes")
    return intersections, roads


def _node_xml(intersections: dict) -> ET.Element:
    root = ET.Element("nodes")
    for node_id, node in intersections.items():
        attrs = {
            "id": node_id,
            "x": format_number(node["point"]["x"]),
            "y": format_number(node["point"]["y"]),
        }
        if is_signalized(node):
            attrs.update(type="traffic_light", tl=node_id)
        else:
            attrs["type"] = "priority" if node.get("roadLinks") else "dead_end"
        ET.SubElement(root, "node", attrs)
    return root


def _edge_xml(roads: dict) -> ET.Element:
    root = ET.Element("edges")
    for road_id, road in roads.items():
        lanes = road["lanes"]
        edge = ET.SubElement(
            root,
            "edge",
            {
                "id": road_id,
                "from": road["startIntersection"],
                "to": road["endIntersection"],
                "numLanes": str(len(lanes)),
                "speed": format_number(max(lane["maxSpeed"] for lane in lanes)),
                "shape": " ".join(
                    f"{format_number(p['x'])},{format_number(p['y'])}" for p in road["points"]
                ),
            },
        )
        for cf_index, lane in enumerate(lanes):
            ET.SubElement(
                edge,
                "lane",
                {
                    "index": str(sumo_lane(road, cf_index)),
                    "speed": format_number(lane["maxSpeed"]),
                    "width": format_number(lane["width"]),
                },
            )
    return root


def lane_connections(intersection: dict, roads: dict) -> list[tuple[str, str, int, int]]:
    """SUMO ``(from, to, fromLane, toLane)`` of every laneLink, in link-index order.

    Raises:
        ValueError: If a road link names an unknown road.
    """
    result = []
    for link in intersection.get("roadLinks", []):
        for end in ("startRoad", "endRoad"):
            if link[end] not in roads:
                raise ValueError(
                    f"intersection {intersection['id']!r} links unknown road {link[end]!r}"
                )
        start, stop = roads[link["startRoad"]], roads[link["endRoad"]]
        for lane_link in link["laneLinks"]:
            result.append(
                (
                    start["id"],
                    stop["id"],
                    sumo_lane(start, lane_link["startLaneIndex"]),
                    sumo_lane(stop, lane_link["endLaneIndex"]),
                )
            )
    return result


def write_plain_xml(
    roadnet: dict, out_dir: str | Path, prefix: str, n_phases: int = 4
) -> PlainFiles:
    """Write the four plain XML files of a CityFlow roadnet.

    Args:
        roadnet: The parsed roadnet JSON.
        out_dir: Existing folder to write into.
        prefix: File name prefix, e.g. ``"jinan"`` gives ``jinan.nod.xml`` and so on.
        n_phases: 4 or 8 green phases in the static programs.

    Returns:
        The written paths.
    """
    check_n_phases(n_phases)
    intersections, roads = _check_roadnet(roadnet)
    out_dir = Path(out_dir)
    connections = ET.Element("connections")
    tls = ET.Element("tlLogics")
    links_with_tl = []
    for node_id, node in intersections.items():
        links = lane_connections(node, roads)
        for from_edge, to_edge, from_lane, to_lane in links:
            ET.SubElement(
                connections,
                "connection",
                {
                    "from": from_edge,
                    "to": to_edge,
                    "fromLane": str(from_lane),
                    "toLane": str(to_lane),
                },
            )
        if is_signalized(node):
            logic = ET.SubElement(
                tls,
                "tlLogic",
                {
                    "id": node_id,
                    "type": "static",
                    "programID": "0",
                    "offset": "0",
                },
            )
            phases = node.get("trafficLight", {}).get("lightphases", [])
            for phase in signal_program(node["roadLinks"], phases, n_phases):
                ET.SubElement(
                    logic,
                    "phase",
                    {
                        "duration": format_number(phase.duration),
                        "state": phase.state,
                        "name": phase.name,
                    },
                )
            links_with_tl.extend((node_id, index, link) for index, link in enumerate(links))
    # Pinning link indices keeps them in CityFlow laneLink order; netconvert's own order
    # (clockwise by edge) would not match the program's state strings.
    for node_id, index, (from_edge, to_edge, from_lane, to_lane) in links_with_tl:
        ET.SubElement(
            tls,
            "connection",
            {
                "from": from_edge,
                "to": to_edge,
                "fromLane": str(from_lane),
                "toLane": str(to_lane),
                "tl": node_id,
                "linkIndex": str(index),
            },
        )
    return PlainFiles(
        write_xml(_node_xml(intersections), out_dir / f"{prefix}.nod.xml"),
        write_xml(_edge_xml(roads), out_dir / f"{prefix}.edg.xml"),
        write_xml(connections, out_dir / f"{prefix}.con.xml"),
        write_xml(tls, out_dir / f"{prefix}.tll.xml"),
    )


def build_net(plain: PlainFiles, net_file: str | Path) -> Path:
    """Run netconvert on plain XML files (CityFlow-made or vendored) into ``net_file``.

    Raises:
        ValueError: If netconvert fails (the message holds its stderr).
    """
    net_file = Path(net_file)
    run_netconvert(
        [
            "--node-files",
            str(plain.nodes),
            "--edge-files",
            str(plain.edges),
            "--connection-files",
            str(plain.connections),
            "--tllogic-files",
            str(plain.tllogic),
        ],
        net_file,
    )
    return net_file


def convert_roadnet(roadnet: dict, out_dir: str | Path, prefix: str, n_phases: int = 4) -> Path:
    """Convert a CityFlow roadnet into ``out_dir / f"{prefix}.net.xml"``.

    The plain XML files are left beside it, for inspection.

    Returns:
        The path of the network file.
    """
    plain = write_plain_xml(roadnet, out_dir, prefix, n_phases)
    return build_net(plain, Path(out_dir) / f"{prefix}.net.xml")
