"""The CityFlow -> SUMO converter: hand-built roadnets, and the reference conversions."""

from __future__ import annotations

import json
import subprocess
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import pytest
import sumolib

from mdrc_rl.envs.simulation import sumo_binary
from mdrc_rl.scenarios.cityflow import PlainFiles, build_net, convert_roadnet, write_plain_xml
from mdrc_rl.scenarios.cityflow_flow import expand_flow, write_routes
from mdrc_rl.scenarios.cityflow_signals import signal_program
from mdrc_rl.scenarios.synthetic import CAR, grid_flow, grid_roadnet
from mdrc_rl.scenarios.vendored import read_vendored

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
# Heading of a road: 0 east, 1 north, 2 west, 3 south; arm k lies in direction k from the centre.
ARM_XY = {0: (300, 0), 1: (0, 300), 2: (-300, 0), 3: (0, -300)}
TURNS = (("turn_left", 1), ("go_straight", 0), ("turn_right", 3))


def _lanes():
    # Distinct speeds per CityFlow lane expose the lane-order reversal.
    return [
        {"width": 3.5, "maxSpeed": 10.0},
        {"width": 3.2, "maxSpeed": 12.0},
        {"width": 3.0, "maxSpeed": 14.0},
    ]


def single_intersection() -> dict:
    """One signalized intersection ``center`` at (0, 0) with 4 arms ending in virtual nodes.

    Each movement uses its own CityFlow lane (0 left, 1 straight, 2 right) and connects to
    the outgoing road's lanes 0 and 2 only, so connections are not all-to-all.
    """
    roads, intersections, links = [], [], []
    for arm, (x, y) in ARM_XY.items():
        node = f"border_{arm}"
        intersections.append(
            {
                "id": node,
                "point": {"x": x, "y": y},
                "width": 0,
                "roads": [],
                "roadLinks": [],
                "virtual": True,
            }
        )
        roads.append(
            {
                "id": f"in_{arm}",
                "points": [{"x": x, "y": y}, {"x": 0, "y": 0}],
                "lanes": _lanes(),
                "startIntersection": node,
                "endIntersection": "center",
            }
        )
        roads.append(
            {
                "id": f"out_{arm}",
                "points": [{"x": 0, "y": 0}, {"x": x, "y": y}],
                "lanes": _lanes(),
                "startIntersection": "center",
                "endIntersection": node,
            }
        )
    for arm in range(4):
        heading = (arm + 2) % 4  # a vehicle coming from arm k drives towards the opposite side
        for lane, (turn, delta) in enumerate(TURNS):
            links.append(
                {
                    "type": turn,
                    "startRoad": f"in_{arm}",
                    "endRoad": f"out_{(heading + delta) % 4}",
                    "direction": heading,
                    "laneLinks": [
                        {"startLaneIndex": lane, "endLaneIndex": end, "points": []}
                        for end in (0, 2)
                    ],
                }
            )
    rights = [i for i, link in enumerate(links) if link["type"] == "turn_right"]

    def phase(*movements):
        green = [
            i for i, link in enumerate(links) if (link["direction"], link["type"]) in movements
        ]
        return {"time": 30, "availableRoadLinks": sorted(green + rights)}

    straight, left = "go_straight", "turn_left"
    phases = [
        {"time": 5, "availableRoadLinks": rights},
        phase((0, straight), (2, straight)),
        phase((1, straight), (3, straight)),
        phase((0, left), (2, left)),
        phase((1, left), (3, left)),
        phase((0, straight), (0, left)),
        phase((2, straight), (2, left)),
        phase((1, straight), (1, left)),
        phase((3, straight), (3, left)),
    ]
    intersections.append(
        {
            "id": "center",
            "point": {"x": 0, "y": 0},
            "width": 15,
            "roads": [],
            "roadLinks": links,
            "trafficLight": {"roadLinkIndices": list(range(12)), "lightphases": phases},
            "virtual": False,
        }
    )
    return {"intersections": intersections, "roads": roads}


def net_connections(net) -> set[tuple[str, str, int, int]]:
    return {
        (
            c.getFrom().getID(),
            c.getTo().getID(),
            c.getFromLane().getIndex(),
            c.getToLane().getIndex(),
        )
        for edge in net.getEdges()
        for conns in edge.getOutgoing().values()
        for c in conns
    }


def expected_connections(roadnet: dict) -> list[tuple[str, str, int, int]]:
    lanes = {r["id"]: len(r["lanes"]) for r in roadnet["roads"]}
    return [
        (
            link["startRoad"],
            link["endRoad"],
            lanes[link["startRoad"]] - 1 - ll["startLaneIndex"],
            lanes[link["endRoad"]] - 1 - ll["endLaneIndex"],
        )
        for node in roadnet["intersections"]
        for link in node["roadLinks"]
        for ll in link["laneLinks"]
    ]


@pytest.fixture(scope="module")
def single_net(tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    roadnet = single_intersection()
    return roadnet, sumolib.net.readNet(
        str(convert_roadnet(roadnet, out, "single")), withPrograms=True
    )


def test_every_lane_link_is_one_connection_with_reversed_lanes(single_net):
    roadnet, net = single_net
    expected = expected_connections(roadnet)
    assert len(expected) == len(set(expected)) == 24
    assert net_connections(net) == set(expected)
    # CityFlow's straight lane 1 from in_2 (heading east) feeds out_0's CityFlow lanes 0 and 2.
    assert ("in_2", "out_0", 1, 2) in expected and ("in_2", "out_0", 1, 0) in expected
    # The left-turn lane (CityFlow 0) is SUMO's left-most lane 2.
    assert ("in_2", "out_1", 2, 2) in expected


def test_lane_speeds_and_widths_follow_reversed_order(single_net):
    _, net = single_net
    lanes = net.getEdge("in_0").getLanes()
    assert [round(lane.getSpeed(), 3) for lane in lanes] == [14.0, 12.0, 10.0]
    assert [round(lane.getWidth(), 3) for lane in lanes] == [3.0, 3.2, 3.5]


def test_virtual_nodes_unsignalized_and_coordinates_kept(single_net):
    _, net = single_net
    assert [tls.getID() for tls in net.getTrafficLights()] == ["center"]
    assert net.getNode("center").getType() == "traffic_light"
    for arm, (x, y) in ARM_XY.items():
        node = net.getNode(f"border_{arm}")
        assert node.getType() == "dead_end"
        assert node.getCoord() == pytest.approx((x, y))  # negative ones too: no offset
    assert net.getLocationOffset() == pytest.approx((0.0, 0.0))


def test_tls_link_indices_follow_lane_link_order(single_net):
    roadnet, net = single_net
    by_index = {
        idx: (i.getEdge().getID(), o.getEdge().getID(), i.getIndex(), o.getIndex())
        for i, o, idx in net.getTLS("center").getConnections()
    }
    assert [by_index[k] for k in range(len(by_index))] == expected_connections(roadnet)


def test_static_program_green_then_real_yellow(single_net):
    roadnet, net = single_net
    links = next(i for i in roadnet["intersections"] if i["id"] == "center")["roadLinks"]
    right = [
        k for k, link in enumerate(links) for _ in link["laneLinks"] if link["type"] == "turn_right"
    ]
    (program,) = net.getTLS("center").getPrograms().values()
    phases = [(p.duration, p.state) for p in program.getPhases()]
    assert [d for d, _ in phases] == [25, 5] * 4
    link_of = [k for k, link in enumerate(links) for _ in link["laneLinks"]]
    for g in range(4):
        green, yellow = phases[2 * g][1], phases[2 * g + 1][1]
        nxt = phases[(2 * g + 2) % 8][1]
        assert all(
            green[i] == "g" and yellow[i] == "g" for i, k in enumerate(link_of) if k in right
        )
        for i in range(len(green)):
            if green[i] == "G":
                assert yellow[i] == ("G" if nxt[i] == "G" else "y")
            else:
                assert yellow[i] in "rg"
        assert "y" in yellow and set(green) <= set("Grg")
    # Phase 1 (WT_ET) greens the straights of the east- and westbound approaches only.
    straight_ew = {
        k
        for k, link in enumerate(links)
        if link["type"] == "go_straight" and link["direction"] in (0, 2)
    }
    assert {link_of[i] for i, c in enumerate(phases[0][1]) if c == "G"} == straight_ew


def test_eight_phase_option(tmp_path):
    roadnet = single_intersection()
    plain = write_plain_xml(roadnet, tmp_path, "eight", n_phases=8)
    logic = ET.parse(plain.tllogic).getroot().find("tlLogic")
    names = [p.get("name") for p in logic.findall("phase")]
    assert names[::2] == ["WT_ET", "NT_ST", "WL_EL", "NL_SL", "WT_WL", "ET_EL", "ST_SL", "NT_NL"]
    assert names[1] == "WT_ET_yellow"


def test_bad_options_and_inputs_are_refused(tmp_path):
    roadnet = single_intersection()
    with pytest.raises(ValueError, match="n_phases"):
        write_plain_xml(roadnet, tmp_path, "x", n_phases=6)
    with pytest.raises(ValueError, match="lightphases"):
        signal_program(roadnet["intersections"][-1]["roadLinks"], [], n_phases=4)
    broken = dict(
        roadnet, roads=[dict(roadnet["roads"][0], endIntersection="nowhere")] + roadnet["roads"][1:]
    )
    with pytest.raises(ValueError, match="nowhere"):
        write_plain_xml(broken, tmp_path, "x")


def test_netconvert_failure_reports_stderr(tmp_path):
    plain = write_plain_xml(single_intersection(), tmp_path, "bad")
    plain.nodes.write_text("<nodes><node id='a' x='zero' y='0'/></nodes>")
    with pytest.raises(ValueError, match="netconvert failed") as info:
        build_net(PlainFiles(*plain), tmp_path / "bad.net.xml")
    assert "zero" in str(info.value) or "Error" in str(info.value)


def test_repeated_flows_expanded_and_sorted():
    flow = [
        {"vehicle": CAR, "route": ["in_2", "out_0"], "interval": 10, "startTime": 5, "endTime": 25},
        {"vehicle": CAR, "route": ["in_0", "out_2"], "interval": 1.0, "startTime": 0, "endTime": 0},
        {
            "vehicle": CAR,
            "route": ["in_1", "out_3"],
            "interval": 2.5,
            "startTime": 10,
            "endTime": 15,
        },
    ]
    vehicles = expand_flow(flow)
    assert [v.id for v in vehicles] == [
        "flow_1_0",
        "flow_0_0",
        "flow_2_0",
        "flow_2_1",
        "flow_0_1",
        "flow_2_2",
        "flow_0_2",
    ]
    # endTime is inclusive; equal departures keep entry order (flow_0 before flow_2 at 15 s).
    assert [v.depart for v in vehicles] == [0, 5, 10, 12.5, 15, 15, 25]
    with pytest.raises(ValueError, match="interval"):
        expand_flow([dict(flow[0], interval=0)])
    with pytest.raises(ValueError, match="endTime"):
        expand_flow([dict(flow[0], startTime=30)])


def test_vehicle_parameters_and_vtypes(tmp_path):
    truck = dict(CAR, length=12.0, maxPosAcc=1.0, maxNegAcc=3.0, minGap=3.0, maxSpeed=8.0)
    flow = [
        {"vehicle": CAR, "route": ["in_2", "out_0"], "interval": 1, "startTime": 0, "endTime": 0},
        {"vehicle": truck, "route": ["in_0", "out_2"], "interval": 1, "startTime": 3, "endTime": 3},
        {
            "vehicle": dict(CAR),
            "route": ["in_1", "out_3"],
            "interval": 1,
            "startTime": 1,
            "endTime": 1,
        },
    ]
    root = ET.parse(write_routes(expand_flow(flow), tmp_path / "r.rou.xml")).getroot()
    vtypes = {t.get("id"): t.attrib for t in root.findall("vType")}
    assert len(vtypes) == 2
    car, big = vtypes["cityflow_0"], vtypes["cityflow_1"]
    assert (
        car["length"],
        car["minGap"],
        car["accel"],
        car["decel"],
        car["maxSpeed"],
        car["sigma"],
    ) == ("5", "2.5", "2", "4.5", "11.111", "0")
    assert (big["length"], big["accel"], big["decel"], big["maxSpeed"]) == ("12", "1", "3", "8")
    vehicles = root.findall("vehicle")
    assert [(v.get("id"), v.get("depart"), v.get("type")) for v in vehicles] == [
        ("flow_0_0", "0", "cityflow_0"),
        ("flow_2_0", "1", "cityflow_0"),
        ("flow_1_0", "3", "cityflow_1"),
    ]
    assert vehicles[0].find("route").get("edges") == "in_2 out_0"


def test_grid_runs_in_sumo_without_errors(tmp_path):
    """A subprocess smoke check (not libsumo): the synthetic grid loads and runs."""
    net = convert_roadnet(grid_roadnet(), tmp_path, "grid")
    routes = write_routes(expand_flow(grid_flow()), tmp_path / "grid.rou.xml")
    proc = subprocess.run(
        [sumo_binary(), "-n", str(net), "-r", str(routes), "-e", "600", "--no-step-log"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Error" not in proc.stderr and "Warning" not in proc.stderr


# --- Reference conversions in ../shared/data (skipped when absent) ---------------------------

REFERENCES = {
    "jinan": (
        "jinan/roadnet_3_4.json",
        "jinan/anon_3_4_jinan_real.json",
        "jinan/sumo_vlmtraffic/jinan",
    ),
    "hangzhou": (
        "hangzhou/roadnet_4_4.json",
        "hangzhou/anon_4_4_hangzhou_real.json",
        "hangzhou/sumo_libsignal/hangzhou_4x4_gudang_18041610_1h",
    ),
}


def _reference(stem: str, ext: str) -> ET.Element:
    path = SHARED_DATA / f"{stem}.{ext}.xml"
    if not path.is_file():
        pytest.skip(f"reference conversion {path} not present (../shared is absent)")
    return ET.parse(path).getroot()


def _route_multiset(root: ET.Element) -> Counter:
    return Counter(
        (float(v.get("depart")), v.find("route").get("edges")) for v in root.iter("vehicle")
    )


@pytest.fixture(scope="module", params=sorted(REFERENCES))
def converted(request, tmp_path_factory):
    roadnet_name, flow_name, stem = REFERENCES[request.param]
    _reference(stem, "nod")
    out = tmp_path_factory.mktemp(request.param)
    roadnet = json.loads(read_vendored(roadnet_name))
    net = sumolib.net.readNet(str(convert_roadnet(roadnet, out, request.param)))
    routes = write_routes(expand_flow(json.loads(read_vendored(flow_name))), out / "r.rou.xml")
    return stem, net, ET.parse(routes).getroot()


def test_reference_signalized_junctions(converted):
    stem, net, _ = converted
    reference = {
        n.get("id")
        for n in _reference(stem, "nod")
        if n.get("type", "").startswith("traffic_light")
    }
    assert {tls.getID() for tls in net.getTrafficLights()} == reference
    assert len(reference) in (12, 16)


def test_reference_connection_set(converted):
    stem, net, _ = converted
    reference = {
        (c.get("from"), c.get("to"), int(c.get("fromLane")), int(c.get("toLane")))
        for c in _reference(stem, "con").iter("connection")
    }
    assert net_connections(net) == reference


def test_reference_vehicles(converted):
    stem, _, routes = converted
    assert _route_multiset(routes) == _route_multiset(_reference(stem, "rou"))
