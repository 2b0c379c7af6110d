"""``build_scenario``: turn a registry name into SUMO files, through the build cache.

Every call reads (and so checksum-verifies) the scenario's source files, then returns the
cached build for its key or builds it. The key holds the sources' sha256, the converter
version, the installed SUMO version and the options that change the output
(``n_phases`` for CityFlow-converted networks, ``emergency_share`` for all).

``n_phases`` shapes only the static tlLogic written by the CityFlow converter (JiNan,
Hangzhou, grid2x2); the New York and Cologne8 networks keep their own programs. The env
sets signal states itself, so the static program matters only when a net runs on its own.

Examples:
    >>> from mdrc_rl.scenarios.registry import list_scenarios
    >>> sorted(_RECIPES) == sorted(info.name for info in list_scenarios())
    True
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from mdrc_rl.scenarios.built import BuiltScenario, episode_vehicles, write_vehicles_csv
from mdrc_rl.scenarios.cache import cached_build, resolve_cache_dir
from mdrc_rl.scenarios.cityflow import CONVERTER_VERSION, convert_roadnet
from mdrc_rl.scenarios.cityflow_flow import expand_flow, write_routes
from mdrc_rl.scenarios.cityflow_signals import check_n_phases
from mdrc_rl.scenarios.cologne import COLOGNE_FILES, build_cologne8
from mdrc_rl.scenarios.emergency import apply_emergency_share
from mdrc_rl.scenarios.newyork import NEWYORK_2_SHARE, NEWYORK_FILES, build_newyork
from mdrc_rl.scenarios.registry import get_scenario
from mdrc_rl.scenarios.selection import check_share
from mdrc_rl.scenarios.sumo_xml import write_xml
from mdrc_rl.scenarios.synthetic import grid_flow, grid_roadnet
from mdrc_rl.scenarios.vendored import read_sumo_rl_file, read_vendored

# Builder signature: (verified sources, output folder, file prefix, n_phases) -> (net, routes).
Builder = Callable[[dict[str, bytes], Path, str, int], tuple[Path, Path]]


@dataclass(frozen=True)
class _Recipe:
    vendored: tuple[str, ...]
    sumo_rl: tuple[str, ...]
    build: Builder
    uses_n_phases: bool
    # Sources made in code (the synthetic grid); hashed into the key like the files.
    generated: Callable[[], dict[str, bytes]] | None = None


def _cityflow_builder(load: Callable[[dict[str, bytes]], tuple[dict, list]]) -> Builder:
    """A builder converting the (roadnet, flow) pair that ``load`` gets from the sources."""

    def build(
        sources: dict[str, bytes], out: Path, prefix: str, n_phases: int
    ) -> tuple[Path, Path]:
        roadnet, flow = load(sources)
        net = convert_roadnet(roadnet, out, prefix, n_phases)
        routes = write_routes(expand_flow(flow), out / f"{prefix}.rou.xml")
        return net, routes

    return build


def _cityflow(
    roadnet: str, flow: str, generated: Callable[[], dict[str, bytes]] | None = None
) -> _Recipe:
    def load(sources: dict[str, bytes]) -> tuple[dict, list]:
        return json.loads(sources[roadnet]), json.loads(sources[flow])

    vendored = () if generated else (roadnet, flow)
    return _Recipe(vendored, (), _cityflow_builder(load), True, generated)


def _grid_sources() -> dict[str, bytes]:
    return {
        "synthetic/grid2x2_roadnet.json": json.dumps(grid_roadnet(), sort_keys=True).encode(),
        "synthetic/grid2x2_flow.json": json.dumps(grid_flow(), sort_keys=True).encode(),
    }


def _single_sources() -> dict[str, bytes]:
    return {
        "synthetic/grid1x1_roadnet.json": json.dumps(grid_roadnet(1), sort_keys=True).encode(),
        "synthetic/grid1x1_flow.json": json.dumps(grid_flow(1), sort_keys=True).encode(),
    }


def _newyork(keep_share: float | None) -> _Recipe:
    def build(
        sources: dict[str, bytes], out: Path, prefix: str, n_phases: int
    ) -> tuple[Path, Path]:
        return build_newyork(sources, out, prefix, keep_share)

    return _Recipe(tuple(NEWYORK_FILES.values()), (), build, uses_n_phases=False)


def _cologne_build(
    sources: dict[str, bytes], out: Path, prefix: str, n_phases: int
) -> tuple[Path, Path]:
    return build_cologne8(sources, out, prefix)


_JN, _HZ = "jinan/roadnet_3_4.json", "hangzhou/roadnet_4_4.json"
_RECIPES = {
    "jinan_1": _cityflow(_JN, "jinan/anon_3_4_jinan_real.json"),
    "jinan_2": _cityflow(_JN, "jinan/anon_3_4_jinan_real_2000.json"),
    "jinan_3": _cityflow(_JN, "jinan/anon_3_4_jinan_real_2500.json"),
    "hangzhou_1": _cityflow(_HZ, "hangzhou/anon_4_4_hangzhou_real.json"),
    "hangzhou_2": _cityflow(_HZ, "hangzhou/anon_4_4_hangzhou_real_5816.json"),
    "newyork_1": _newyork(None),
    "newyork_2": _newyork(NEWYORK_2_SHARE),
    "cologne8": _Recipe((), COLOGNE_FILES, _cologne_build, uses_n_phases=False),
    "grid2x2": _cityflow(
        "synthetic/grid2x2_roadnet.json", "synthetic/grid2x2_flow.json", _grid_sources
    ),
    "grid1x1": _cityflow(
        "synthetic/grid1x1_roadnet.json", "synthetic/grid1x1_flow.json", _single_sources
    ),
}


def _sumo_version() -> str:
    try:
        return importlib.metadata.version("eclipse-sumo")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _load_sources(recipe: _Recipe, data_dir: Path | None) -> dict[str, bytes]:
    sources = {name: read_vendored(name, data_dir) for name in recipe.vendored}
    sources.update({name: read_sumo_rl_file(name, data_dir) for name in recipe.sumo_rl})
    if recipe.generated is not None:
        sources.update(recipe.generated())
    return sources


def _build_files(
    recipe: _Recipe,
    sources: dict[str, bytes],
    name: str,
    n_phases: int,
    emergency_share: float | None,
    begin: float,
    end: float,
    out: Path,
) -> None:
    _, routes = recipe.build(sources, out, name, n_phases)
    if emergency_share is not None:
        root = ET.parse(routes).getroot()
        apply_emergency_share(root, emergency_share)
        write_xml(root, routes)
    write_vehicles_csv(episode_vehicles(routes, begin, end), out / f"{name}.vehicles.csv")


def build_scenario(
    name: str,
    cache_dir: str | Path | None = None,
    *,
    emergency_share: float | None = None,
    n_phases: int = 4,
    data_dir: str | Path | None = None,
) -> BuiltScenario:
    """Build (or fetch from the cache) the SUMO files of a registered scenario.

    Args:
        name: A registry name (:func:`list_scenarios`).
        cache_dir: Cache root; else ``$MDRC_CACHE_DIR``; else ``~/.cache/mdrc_rl``.
        emergency_share: If given, in (0, 1): the vehicles with
            ``unit_hash("emergency", id) < emergency_share`` become ``vClass="emergency"``
            (see :mod:`mdrc_rl.scenarios.emergency`). ``None``: no emergency vehicles.
        n_phases: 4 or 8 green phases in the static programs of CityFlow-converted nets.
        data_dir: Folder of the vendored data and manifest (tests); defaults to the package's.

    Returns:
        The built files.

    Raises:
        ValueError: For an unknown name, a bad option, a checksum mismatch or a failed
            netconvert run.
    """
    info = get_scenario(name)
    check_n_phases(n_phases)
    if emergency_share is not None:
        emergency_share = check_share(emergency_share, "emergency_share")
    recipe = _RECIPES[name]
    data_dir = None if data_dir is None else Path(data_dir)
    sources = _load_sources(recipe, data_dir)
    key = {
        "scenario": name,
        "converter": CONVERTER_VERSION,
        "sumo": _sumo_version(),
        "sources": {
            src: hashlib.sha256(content).hexdigest() for src, content in sorted(sources.items())
        },
        "n_phases": n_phases if recipe.uses_n_phases else None,
        "emergency_share": emergency_share,
        "episode": [info.begin, info.duration],
    }
    build = partial(
        _build_files,
        recipe,
        sources,
        name,
        n_phases,
        emergency_share,
        info.begin,
        info.begin + info.duration,
    )
    folder = cached_build(resolve_cache_dir(cache_dir), name, key, build)
    return BuiltScenario(
        name=name,
        net_file=folder / f"{name}.net.xml",
        route_file=folder / f"{name}.rou.xml",
        begin=info.begin,
        duration=info.duration,
        vehicles_file=folder / f"{name}.vehicles.csv",
    )
