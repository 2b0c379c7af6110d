"""Hand-made single-junction networks for tests (a helper module, not a test file).

One signalized node ``C`` at the origin with straight arms. Each arm ``a`` has an outer
node at the given point and the edges ``a_in`` (towards ``C``) and ``a_out`` (away from
it), where a connection uses them, so the compass heading of every road is known from the points alone: an arm to the
west, ``(-100, 0)``, brings traffic heading east, which is the W approach. Connections
are given explicitly (``from edge, to edge, from lane, to lane``), so which lane serves
which movement is known too; a connection can be ``uncontrolled`` (not switched by the
signal). Nets are built with the project's own netconvert options
(:func:`mdrc_rl.scenarios.netconvert.run_netconvert`).

Examples:
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> net = build_junction(folder, {"w": (-100, 0), "e": (100, 0)},
    ...                      [Connection("w_in", "e_out"), Connection("e_in", "w_out")])
    >>> net.name
    'junction.net.xml'
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

from mdrc_rl.scenarios.built import BuiltScenario, episode_vehicles, write_vehicles_csv
from mdrc_rl.scenarios.netconvert import run_netconvert

#: Compass points of the arms used in the tests.
WEST, EAST, NORTH, SOUTH = (-100.0, 0.0), (100.0, 0.0), (0.0, 100.0), (0.0, -100.0)
FOUR_ARMS = {"w": WEST, "e": EAST, "n": NORTH, "s": SOUTH}


@dataclass(frozen=True)
class Connection:
    """One movement through ``C``: lane ``from_lane`` of ``from_edge`` to ``to_lane`` of ``to_edge``."""

    from_edge: str
    to_edge: str
    from_lane: int = 0
    to_lane: int = 0
    uncontrolled: bool = False


def _xml(tag: str, **attrs) -> str:
    return f"<{tag} " + " ".join(f"{k}={quoteattr(str(v))}" for k, v in attrs.items()) + "/>"


def build_junction(
    folder: Path,
    arms: dict[str, tuple[float, float]],
    connections: list[Connection],
    lanes: dict[str, int] | None = None,
    node_type: str = "traffic_light",
    name: str = "junction",
    signal_indices: list[list[Connection]] | None = None,
) -> Path:
    """Write the plain XML of a one-junction network into ``folder`` and build its ``.net.xml``.

    Args:
        folder: Where the files go.
        arms: Arm name -> outer node position (metres; y points north).
        connections: Every allowed movement through ``C`` (nothing else is guessed).
        lanes: Lanes of ``<arm>_in`` per arm (default 1); outgoing edges have one lane,
            except where a connection names a higher ``to_lane``.
        node_type: SUMO node type of ``C``.
        name: Base name of the files.
        signal_indices: Optionally, which controlled connections each index of the
            signal's state string drives (SUMO lets one index drive several).

    Returns:
        The ``.net.xml``.
    """
    folder = Path(folder)
    lanes = lanes or {}
    out_lanes = {f"{a}_out": 1 for a in arms}
    for c in connections:
        out_lanes[c.to_edge] = max(out_lanes[c.to_edge], c.to_lane + 1)
    nodes = [_xml("node", id="C", x=0.0, y=0.0, type=node_type)]
    nodes += [_xml("node", id=a, x=x, y=y, type="priority") for a, (x, y) in arms.items()]
    # Only edges some connection uses: netconvert would guess movements for any other.
    used = {c.from_edge for c in connections} | {c.to_edge for c in connections}
    edges = []
    for a in arms:
        if f"{a}_in" in used:
            edges.append(_xml("edge", id=f"{a}_in", **{"from": a}, to="C", numLanes=lanes.get(a, 1), speed=13.9))
        if f"{a}_out" in used:
            edges.append(_xml("edge", id=f"{a}_out", **{"from": "C"}, to=a, numLanes=out_lanes[f"{a}_out"], speed=13.9))
    cons = []
    for c in connections:
        attrs = {"from": c.from_edge, "to": c.to_edge, "fromLane": c.from_lane, "toLane": c.to_lane}
        if c.uncontrolled:
            attrs["uncontrolled"] = "true"
        cons.append(_xml("connection", **attrs))
    files = {"nod": ("nodes", nodes), "edg": ("edges", edges), "con": ("connections", cons)}
    for ext, (root, lines) in files.items():
        text = f"<{root}>\n" + "".join(f"    {line}\n" for line in lines) + f"</{root}>\n"
        (folder / f"{name}.{ext}.xml").write_text(text, encoding="utf-8")
    args = [
        "--node-files", f"{name}.nod.xml",
        "--edge-files", f"{name}.edg.xml",
        "--connection-files", f"{name}.con.xml",
    ]  # fmt: skip
    if signal_indices is not None:
        state = "r" * len(signal_indices)
        lines = [f'<tlLogic id="C" type="static" programID="0" offset="0"><phase duration="30" state="{state}"/></tlLogic>']
        for index, group in enumerate(signal_indices):
            for c in group:
                attrs = {"from": c.from_edge, "to": c.to_edge, "fromLane": c.from_lane, "toLane": c.to_lane}
                lines.append(_xml("connection", **attrs, tl="C", linkIndex=index))
        (folder / f"{name}.tll.xml").write_text("<tlLogics>\n" + "\n".join(lines) + "\n</tlLogics>\n", encoding="utf-8")
        args += ["--tllogic-files", f"{name}.tll.xml"]
    net = folder / f"{name}.net.xml"
    run_netconvert(args, net, cwd=folder)
    return net


def sumo_links(net: Path) -> dict[str, list]:
    """Per traffic light, its controlled links as :class:`~mdrc_rl.envs.topology.LinkGeometry`, read through libsumo.

    For nets an env may refuse (an unmappable signal); it opens and closes its own simulation.
    """
    from mdrc_rl.envs.simulation import SumoSimulation
    from mdrc_rl.envs.topology import LinkGeometry, heading_of

    sim = SumoSimulation()
    sim.start(["sumo", "-n", str(net), "--no-step-log", "true", "--no-warnings", "true"], (net,))
    try:
        sumo, result = sim.sumo, {}
        for tls in sumo.trafficlight.getIDList():
            result[tls] = [
                LinkGeometry(
                    index, i, o, sumo.lane.getEdgeID(i), sumo.lane.getEdgeID(o),
                    heading_of(sumo.lane.getShape(i), at_end=True), heading_of(sumo.lane.getShape(o), at_end=False),
                )  # fmt: skip
                for index, group in enumerate(sumo.trafficlight.getControlledLinks(tls))
                for i, o, _via in group
            ]
        return result
    finally:
        sim.close()


def write_routes(path: Path, routes: list[tuple[str, ...]], per_route: int = 3, headway: float = 4.0) -> Path:
    """A routes file of explicit ``<vehicle>``\\ s: ``per_route`` on each edge list, ``headway`` s apart.

    Vehicle ``r{i}_{k}`` is the ``k``-th on route ``i``; all routes start at time 0.
    """
    lines = ["<routes>"]
    vehicles = []
    for i, edges in enumerate(routes):
        lines.append(f'    <route id="r{i}" edges="{" ".join(edges)}"/>')
        vehicles += [(k * headway, f"r{i}_{k}", f"r{i}") for k in range(per_route)]
    for depart, vid, route in sorted(vehicles):
        lines.append(f'    <vehicle id="{vid}" route="{route}" depart="{depart:g}" departLane="best"/>')
    lines.append("</routes>")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return Path(path)


def built_scenario(net: Path, routes: Path, duration: float = 300.0, begin: float = 0.0) -> BuiltScenario:
    """A :class:`BuiltScenario` of a hand-made net, with its planned-vehicles CSV beside the routes."""
    vehicles = write_vehicles_csv(
        episode_vehicles(routes, begin, begin + duration), Path(routes).with_suffix(".csv")
    )
    return BuiltScenario(Path(net).name.split(".")[0], Path(net), Path(routes), begin, duration, vehicles)


@contextlib.contextmanager
def open_env(scenario: BuiltScenario, **kwargs):
    """A :class:`~mdrc_rl.envs.TrafficSignalEnv` on ``scenario``, closed on exit (one per process)."""
    from mdrc_rl.envs import TrafficSignalEnv

    env = TrafficSignalEnv(scenario, **kwargs)
    try:
        yield env
    finally:
        env.close()
