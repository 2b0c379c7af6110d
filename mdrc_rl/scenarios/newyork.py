"""New York: the Manhattan 28x7 grid from its SUMO plain files.

The network is built with ``netconvert`` from the vendored node, edge, connection and
tlLogic files (LibSignal's ``manhattan_28x7``); its 196 traffic lights keep their ids
(``intersection_{x}_{y}``) and their static 8-green program. Two demand levels:

- ``newyork_1``: the vendored ``manhattan_28x7.rou.xml`` unchanged (16317 vehicles, 15841
  departing within the 3600 s episode; the rest depart up to 3865 s).
- ``newyork_2``: the vehicles of that file whose id satisfies
  ``unit_hash("newyork_2", id) < 2/3`` (sha256-based, see
  :mod:`mdrc_rl.scenarios.selection`), in their original order, with the original vType:
  10921 vehicles, 10627 within the episode. The file has no lower-demand level of its own
  (the CityFlow "double" flow could not be obtained), so this one is derived.

Examples:
    >>> sorted(NEWYORK_FILES)
    ['con', 'edg', 'nod', 'rou', 'tll']
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from mdrc_rl.scenarios.cityflow import PlainFiles, build_net
from mdrc_rl.scenarios.selection import check_share, is_selected
from mdrc_rl.scenarios.sumo_xml import write_xml

NEWYORK_FILES = {
    ext: f"newyork/manhattan_28x7.{ext}.xml" for ext in ("nod", "edg", "con", "tll", "rou")
}
#: The share of vehicles ``newyork_2`` keeps, and the hash salt that picks them.
NEWYORK_2_SHARE = 2 / 3
NEWYORK_2_PURPOSE = "newyork_2"


def thin_routes(root: ET.Element, share: float, purpose: str) -> int:
    """Drop, in place, the vehicles of a ``<routes>`` tree that are not selected.

    Returns:
        The number of vehicles kept.

    Examples:
        >>> root = ET.fromstring('<routes><vehicle id="3" depart="0"/><vehicle id="7" depart="0"/></routes>')
        >>> thin_routes(root, 0.5, "demo"), [v.get("id") for v in root]
        (1, ['3'])
    """
    share = check_share(share, "share")
    dropped = [
        child
        for child in root
        if child.tag in ("vehicle", "trip") and not is_selected(purpose, child.get("id"), share)
    ]
    for child in dropped:
        root.remove(child)
    return sum(1 for child in root if child.tag in ("vehicle", "trip"))


def build_newyork(
    sources: dict[str, bytes], out_dir: Path, prefix: str, keep_share: float | None
) -> tuple[Path, Path]:
    """Write the New York network and routes into ``out_dir``.

    Args:
        sources: Verified contents keyed by the names in :data:`NEWYORK_FILES`.
        out_dir: Folder to write into.
        prefix: File name prefix.
        keep_share: ``None`` for the full demand, else the share to keep by id hash.

    Returns:
        ``(net_file, route_file)``.
    """
    plain = {}
    for ext in ("nod", "edg", "con", "tll"):
        plain[ext] = out_dir / f"{prefix}.{ext}.xml"
        plain[ext].write_bytes(sources[NEWYORK_FILES[ext]])
    net = build_net(
        PlainFiles(plain["nod"], plain["edg"], plain["con"], plain["tll"]),
        out_dir / f"{prefix}.net.xml",
    )
    routes = out_dir / f"{prefix}.rou.xml"
    if keep_share is None:
        routes.write_bytes(sources[NEWYORK_FILES["rou"]])
    else:
        root = ET.fromstring(sources[NEWYORK_FILES["rou"]])
        thin_routes(root, keep_share, NEWYORK_2_PURPOSE)
        write_xml(root, routes)
    return net, routes
