"""Cologne8: the RESCO scenario shipped in the ``sumo-rl`` package.

The network and trips are taken unchanged from the installed ``sumo-rl`` 1.4.5
(``nets/RESCO/cologne8/``), checked against the sha256 values in ``data/checksums.json``.
The trips (2046, ``<trip from= to=>``, routed by SUMO at insertion) depart between 25200 and
28798 s, so the episode is ``begin=25200`` for 3600 s. The 8 traffic lights keep their
RESCO ids (e.g. ``247379907``, ``cluster_1098574052_1098574061_247379905``).

Examples:
    >>> [Path(p).name for p in COLOGNE_FILES]
    ['cologne8.net.xml', 'cologne8.rou.xml']
"""

from __future__ import annotations

from pathlib import Path

COLOGNE_FILES = ("nets/RESCO/cologne8/cologne8.net.xml", "nets/RESCO/cologne8/cologne8.rou.xml")


def build_cologne8(sources: dict[str, bytes], out_dir: Path, prefix: str) -> tuple[Path, Path]:
    """Write the verified Cologne8 network and trips into ``out_dir``.

    Returns:
        ``(net_file, route_file)``.
    """
    net, routes = out_dir / f"{prefix}.net.xml", out_dir / f"{prefix}.rou.xml"
    net.write_bytes(sources[COLOGNE_FILES[0]])
    routes.write_bytes(sources[COLOGNE_FILES[1]])
    return net, routes
