"""A city given by its SUMO files: a ``.sumocfg``, or a ``.net.xml`` with demand files.

``scenario_from_files`` reads what SUMO would read and returns a :class:`BuiltScenario`
that every command takes like a bundled one. SUMO reads the files where they are; only the
list of planned vehicles (``vehicles.csv``, see :mod:`mdrc_rl.scenarios.demand`) is
written, into the build cache under a key made of the files' sha256 and the episode
window, so editing a file gives a new plan.

From a ``.sumocfg``, the network (``net-file``), demand (``route-files``), additional files
(``additional-files``) and the episode window (``begin``, ``end``) are taken, with paths
relative to the ``.sumocfg`` as SUMO resolves them. Other options in it are not applied
(the env sets its own step length of 1 s, teleport threshold and seed) and are named in a
warning. ``routes`` replaces the ``.sumocfg``'s demand; ``begin``/``duration`` override its
window. Without an ``end``, an episode is 3,600 s.

Demand files are read whole at the start (``--route-steps 0``), so a file that is not
sorted by departure loses no vehicle (SUMO otherwise skips those, with a warning).

Examples:
    >>> is_scenario_file("city.sumocfg"), is_scenario_file("jinan_1")
    (True, False)
    >>> scenario_from_files("missing.sumocfg")
    Traceback (most recent call last):
    ...
    ValueError: scenario file missing.sumocfg does not exist
"""

from __future__ import annotations

import hashlib
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

from mdrc_rl.scenarios.built import BuiltScenario, write_vehicles_csv
from mdrc_rl.scenarios.cache import cached_build, resolve_cache_dir
from mdrc_rl.scenarios.demand import planned_vehicles
from mdrc_rl.scenarios.sumo_xml import check_city_xml

#: Endings of the files a city can be given by.
CONFIG_SUFFIX = ".sumocfg"
NET_SUFFIXES = (".net.xml", ".net.xml.gz")
#: Episode length when neither the ``.sumocfg`` nor the caller gives one.
DEFAULT_DURATION = 3600.0
#: Bump when the plan written for the same files changes.
PLAN_VERSION = 1
#: What SUMO strips around each name of a file list (``StringUtils::prune``).
_SUMO_BLANKS = " \t\n\r"
_READ_OPTIONS = ("net-file", "route-files", "additional-files", "begin", "end")
# Options that only shape SUMO's outputs or GUI; ignoring them changes no result.
_HARMLESS = ("configuration", "input", "time", "output", "report", "gui_only", "processing")


def is_scenario_file(spec) -> bool:
    """Whether ``spec`` names a city by file (a ``.sumocfg`` or ``.net.xml`` path)."""
    if isinstance(spec, Path):
        return True
    return isinstance(spec, str) and spec.endswith((CONFIG_SUFFIX, *NET_SUFFIXES))


def scenario_name(path: str | Path) -> str:
    """A city's name from its file: ``grid4x4`` for ``.../grid4x4.sumocfg`` or ``grid4x4.net.xml``.

    Examples:
        >>> scenario_name("nets/RESCO/grid4x4/grid4x4.sumocfg"), scenario_name("a/b.net.xml.gz")
        ('grid4x4', 'b')
    """
    name = Path(path).name
    for suffix in (CONFIG_SUFFIX, *NET_SUFFIXES):
        if name.endswith(suffix):
            return name[: -len(suffix)] or name
    return Path(path).stem


def _existing(path: Path, what: str) -> Path:
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    return path


def read_sumocfg(path: str | Path) -> dict:
    """The network, demand, additional files and window a ``.sumocfg`` names.

    Returns:
        ``{"net": Path, "routes": [Path], "additional": [Path], "begin": float | None,
        "end": float | None, "ignored": [option names not applied]}``.

    Raises:
        ValueError: The file is not XML, names no network, names a file that does not
            exist, or has a non-numeric begin/end. File lists are split as SUMO splits
            them: at commas, so a name may hold spaces.
    """
    path = Path(path)
    check_city_xml(path, "scenario file")
    root = ET.parse(path).getroot()
    values, ignored = {}, []
    for element in root.iter():
        if element.get("value") is None:
            continue
        if element.tag in _READ_OPTIONS:
            values[element.tag] = element.get("value")
        else:
            ignored.append(element.tag)
    if "net-file" not in values:
        raise ValueError(f"{path} names no net-file; expected <net-file value=...> in <input>")

    def files(option: str) -> list[Path]:
        # As SUMO splits a file list: at commas, each name stripped; a space is part of a name.
        names = [n.strip(_SUMO_BLANKS) for n in values.get(option, "").split(",") if n.strip(_SUMO_BLANKS)]
        return [_existing(path.parent / name, f"{path}: {option} entry") for name in names]

    window = {}
    for option in ("begin", "end"):
        text = values.get(option)
        try:
            window[option] = None if text is None else float(text)
        except ValueError:
            raise ValueError(f"{path}: {option} is {text!r}; expected seconds") from None
    return {"net": files("net-file")[0], "routes": files("route-files"), "additional": files("additional-files"),
            **window, "ignored": ignored}  # fmt: skip


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def scenario_from_files(
    path: str | Path,
    routes: Sequence[str | Path] = (),
    *,
    begin: float | None = None,
    duration: float | None = None,
    additional: Sequence[str | Path] = (),
    name: str | None = None,
    cache_dir: str | Path | None = None,
) -> BuiltScenario:
    """A scenario from a ``.sumocfg``, or a ``.net.xml`` and its demand files.

    Args:
        path: The ``.sumocfg`` or the ``.net.xml``.
        routes: Demand files (routes, trips, flows); required with a ``.net.xml``, and
            replacing the ``.sumocfg``'s ``route-files`` when given with one.
        begin: Simulation begin (s); else the ``.sumocfg``'s, else 0.
        duration: Episode length (s); else ``end - begin`` of the ``.sumocfg``, else 3,600.
        additional: More SUMO additional files, after the ``.sumocfg``'s.
        name: The scenario's name; else from the file name.
        cache_dir: Where the plan of vehicles is written (see :mod:`.cache`).

    Raises:
        ValueError: A file is missing, of an unknown kind, malformed or declares a DTD, a
            network's root is not ``<net>``, a path holds a comma, a network comes
            without demand, the window is empty, or no vehicle is planned in it. The
            message names the file.
    """
    path = Path(path)
    if not is_scenario_file(str(path)):
        raise ValueError(f"scenario file {path} must end in {CONFIG_SUFFIX} or {' / '.join(NET_SUFFIXES)}")
    _existing(path, "scenario file")
    routes = [_existing(Path(r), "demand file") for r in routes]
    extra = [_existing(Path(a), "additional file") for a in additional]
    if path.name.endswith(CONFIG_SUFFIX):
        cfg = read_sumocfg(path)
        if cfg["ignored"]:
            unused = sorted(set(cfg["ignored"]) - set(_HARMLESS))
            if unused:
                warnings.warn(f"{path}: options {unused} are not applied (the env sets its own SUMO options)",
                              stacklevel=2)  # fmt: skip
        net, routes, extra = cfg["net"], routes or cfg["routes"], [*cfg["additional"], *extra]
        cfg_begin, cfg_end = cfg["begin"], cfg["end"]
    else:
        net, cfg_begin, cfg_end = path, None, None
    if not routes:
        raise ValueError(f"{path}: no demand; give route, trip or flow files (routes=[...] / scenario.routes=[...])")
    begin = float(begin if begin is not None else cfg_begin if cfg_begin is not None else 0.0)
    if duration is None:
        duration = cfg_end - begin if cfg_end is not None else DEFAULT_DURATION
    duration = float(duration)
    if not duration > 0:
        raise ValueError(f"{path}: the episode [{begin}, {begin + duration}) is empty; expected a duration > 0 s")
    name = name or scenario_name(path)
    demand = [*routes, *extra]
    for file in (net, *demand):
        check_city_xml(file, "network" if file == net else "demand file" if file in routes else "additional file",
                       root="net" if file == net else None)  # fmt: skip
        if "," in str(file):  # SUMO's file lists are comma-separated: it would read two files
            raise ValueError(f"{file}: SUMO cannot be given a file whose path holds a comma; rename it")
    plan = planned_vehicles(demand, begin, begin + duration)
    if not plan.vehicles and not plan.random_flows:
        raise ValueError(f"{path}: no vehicle departs within [{begin}, {begin + duration}) in {[str(d) for d in demand]}")
    key = {
        "plan_version": PLAN_VERSION,
        "files": {str(p.resolve()): _sha256(p) for p in (net, *demand)},
        "episode": [begin, duration],
    }

    def build(out: Path) -> None:
        write_vehicles_csv(plan.vehicles, out / "vehicles.csv")

    folder = cached_build(resolve_cache_dir(cache_dir) / "files", name, key, build)
    return BuiltScenario(
        name=name,
        net_file=net,
        route_file=routes[0],
        begin=begin,
        duration=duration,
        vehicles_file=folder / "vehicles.csv",
        more_route_files=tuple(routes[1:]),
        additional_files=tuple(extra),
        random_flows=tuple(sorted(plan.random_flows.items())),
        load_all_routes=True,
        source=path,
    )
