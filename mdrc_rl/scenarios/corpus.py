"""A source corpus of procedurally generated SUMO cities, made with SUMO's own tools.

:func:`generate_corpus` writes ``networks`` cities under one folder, each its own folder
``<name>/`` with ``<name>.net.xml`` (``netgenerate``: a grid, a spider or a random network,
then ``netconvert`` to put signals on every junction of three or more roads),
``<name>.rou.xml`` (``randomTrips.py --validate``: routed trips, their rate changing
within the episode) and ``<name>.sumocfg`` (the two, and the episode window). The
manifest ``corpus.json`` names, per city, its generator kind and every parameter, its
files' sha256, what the env made of its signals (when a ``check`` is given), the corpus
seed and SUMO's version; it is written last and atomically, so a corpus with a manifest is
complete.

Everything random is drawn from a :class:`random.Random` seeded with ``(seed, index,
attempt)``, and the tools get explicit seeds from it, so the same seed gives the same files
byte for byte. The tools' headers carry a timestamp, which is taken out (their option
lists, with relative paths, stay).

The kinds take turns by index (grid, spider, random), so every corpus of three or more
cities has each. A city whose signals the env cannot map at all is drawn again with the
next attempt (``attempt`` + 1, a new draw of every parameter); after ``MAX_ATTEMPTS`` the
index is dropped and listed under ``dropped``.

The corpus is generated, so it holds none of the held-out RESCO networks of sumo-rl
(docs/meta_learning.md, "The source corpus").

Examples:
    >>> recipe = draw_recipe(0, 1)
    >>> recipe["kind"], recipe["name"], draw_recipe(0, 1) == recipe
    ('spider', 'corpus0_001_spider', True)
    >>> sorted(recipe["demand"])[:3]
    ['arrivals', 'fringe_factor', 'load']
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import math
import os
import random
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from mdrc_rl.io import safe_name, write_json_atomic, write_text_atomic
from mdrc_rl.scenarios.netconvert import BASE_OPTIONS, sumo_tool

#: Bump when the same seed would give other files.
CORPUS_VERSION = 1
KINDS = ("grid", "spider", "rand")
MANIFEST = "corpus.json"
#: Draws per index before the index is dropped.
MAX_ATTEMPTS = 3
#: Vehicles per hour per signalized junction at load 1.0 (about where MaxPressure stops
#: keeping up; measured in docs/meta_learning.md, "The source corpus").
SATURATED_RATE = 400.0
#: The most vehicles per hour a city is given, so a big network's episode stays short.
MAX_RATE = 3600.0
#: A timestamp in a SUMO tool's header comment (``<!-- generated on <time> by Eclipse SUMO ...``).
_HEADER_TIME = re.compile(rb"<!-- generated on [^\n]*? by Eclipse SUMO")

CityCheck = Callable[[Path], dict]
"""What the env makes of a city: ``check(sumocfg) -> {"mapped": int, ...}``; raises ``ValueError`` on a refusal."""


# ------------------------------------------------------------------------ the recipe of one city
def _rng(seed: int, index: int, attempt: int) -> random.Random:
    return random.Random(f"mdrc-corpus:{seed}:{index}:{attempt}")


def draw_recipe(seed: int, index: int, attempt: int = 0) -> dict:
    """Every parameter of city ``index`` of the corpus of ``seed``: kind, network, demand, tool seed.

    The kind is ``KINDS[index % 3]``; every other value is drawn from ``(seed, index, attempt)``.
    """
    rng = _rng(seed, index, attempt)
    kind = KINDS[index % len(KINDS)]
    network = {"lanes": rng.randint(1, 3), "speed": round(rng.uniform(8.0, 20.0), 1)}
    if kind == "grid":
        # Without attached roads the border junctions have three arms (T-junctions).
        network |= {"x_number": rng.randint(2, 4), "y_number": rng.randint(2, 4),
                    "x_length": rng.randrange(100, 401, 10), "y_length": rng.randrange(100, 401, 10),
                    "attach_length": 0 if rng.random() < 0.3 else rng.randrange(100, 301, 10)}  # fmt: skip
    elif kind == "spider":
        # The centre has `arms` arms (3: a T-like junction, 5 or 6: more than four approaches);
        # without attached roads the outer ring's junctions have three.
        network |= {"arms": rng.randint(3, 6), "circles": rng.randint(1, 3), "radius": rng.randrange(100, 251, 10),
                    "attach_length": 0 if rng.random() < 0.4 else rng.randrange(100, 251, 10)}  # fmt: skip
    else:
        network |= {"iterations": rng.randint(8, 25), "min_distance": rng.randrange(100, 151, 10),
                    "max_distance": rng.randrange(250, 401, 10), "on_grid": rng.random() < 0.3,
                    "neighbors": [rng.randint(5, 15), rng.randint(5, 15), rng.randint(0, 3), rng.randint(0, 1)]}  # fmt: skip
    # No dedicated turn lanes (netgenerate --turn-lanes): 5 of 6 such cities of a first corpus
    # deadlocked under MaxPressure at light load (docs/meta_learning.md, "The source corpus").
    network["random_lanes"] = network["lanes"] > 1 and rng.random() < 0.3
    # Load 1.0 is about saturated under MaxPressure; log-uniform, so light and heavy traffic are as common.
    load = round(math.exp(rng.uniform(math.log(0.15), math.log(1.3))), 3)
    segments = rng.randint(3, 6)
    shape = rng.choice(("peak", "rise", "fall", "random"))
    profile = _profile(shape, segments, rng)
    demand = {"load": load, "shape": shape, "profile": profile, "arrivals": rng.choice(("uniform", "binomial")),
              "fringe_factor": rng.choice((1, 5, 10, 20)), "min_distance": rng.randrange(100, 301, 50)}  # fmt: skip
    return {"name": f"corpus{seed}_{index:03d}_{kind}", "index": index, "attempt": attempt, "kind": kind,
            "tool_seed": rng.randrange(2**31), "network": network, "demand": demand}  # fmt: skip


def _profile(shape: str, segments: int, rng: random.Random) -> list[float]:
    """Rate multipliers of the episode's equal segments, mean 1."""
    if shape == "peak":
        top = rng.randrange(segments)
        raw = [1.0 + 1.5 * math.exp(-((i - top) ** 2) / 2.0) for i in range(segments)]
    elif shape == "rise":
        raw = [0.5 + i / max(segments - 1, 1) for i in range(segments)]
    elif shape == "fall":
        raw = [1.5 - i / max(segments - 1, 1) for i in range(segments)]
    else:
        raw = [rng.uniform(0.4, 1.6) for _ in range(segments)]
    mean = sum(raw) / len(raw)
    return [round(r / mean, 3) for r in raw]


# ------------------------------------------------------------------------ the tools
def _run(cmd: list[str], cwd: Path, what: str) -> None:
    env = {**os.environ, "SUMO_HOME": str(sumo_tool("netgenerate").parent.parent)}
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise ValueError(f"{what} failed with exit code {proc.returncode} in {cwd}:\n{(proc.stderr or proc.stdout).strip()}")


def _netgenerate_options(recipe: dict) -> list[str]:
    n, kind = recipe["network"], recipe["kind"]
    if kind == "grid":
        shape = ["--grid", "--grid.x-number", n["x_number"], "--grid.y-number", n["y_number"], "--grid.x-length",
                 n["x_length"], "--grid.y-length", n["y_length"], "--grid.attach-length", n["attach_length"]]  # fmt: skip
    elif kind == "spider":
        shape = ["--spider", "--spider.arm-number", n["arms"], "--spider.circle-number", n["circles"],
                 "--spider.space-radius", n["radius"], "--spider.attach-length", n["attach_length"]]  # fmt: skip
    else:
        shape = ["--rand", "--rand.iterations", n["iterations"], "--rand.min-distance", n["min_distance"],
                 "--rand.max-distance", n["max_distance"],
                 *(f"--rand.neighbor-dist{k}={v}" for k, v in zip((3, 4, 5, 6), n["neighbors"], strict=True)),
                 *(["--rand.grid"] if n["on_grid"] else [])]  # fmt: skip
    rest = ["--default.lanenumber", n["lanes"], "--default.speed", n["speed"],
            *(["--random-lanenumber"] if n["random_lanes"] else []), "--default.junctions.type", "priority",
            "--no-turnarounds", "true", "--seed", recipe["tool_seed"]]  # fmt: skip
    return [str(x) for x in (*shape, *rest)]


def junction_arms(net: Path) -> dict[str, int]:
    """Per junction of a network (not internal, not a dead end): how many roads enter it."""
    root = ET.parse(net).getroot()
    kinds = {j.get("id"): j.get("type") for j in root.iter("junction")}
    arms = Counter(e.get("to") for e in root.iter("edge") if e.get("function") is None)
    return {j: arms[j] for j, kind in sorted(kinds.items()) if kind not in ("internal", "dead_end") and arms[j]}


def _signals(net: Path) -> list[str]:
    return sorted(t.get("id") for t in ET.parse(net).getroot().iter("tlLogic"))


def _build_network(recipe: dict, folder: Path) -> Path:
    """``netgenerate`` the network, then ``netconvert`` it with a signal on every junction of three or more roads."""
    name = recipe["name"]
    raw = folder / f"{name}.raw.net.xml"
    _run([str(sumo_tool("netgenerate")), *_netgenerate_options(recipe), "--output-file", raw.name], folder, "netgenerate")
    signalized = sorted(j for j, k in junction_arms(raw).items() if k >= 3)
    if not signalized:
        raise ValueError("no junction with three or more roads")
    net = folder / f"{name}.net.xml"
    # Relative names only: the tools write their options into the file, and the files must not depend on `out`.
    _run([str(sumo_tool("netconvert")), *BASE_OPTIONS, "--sumo-net-file", raw.name, "--tls.set", ",".join(signalized),
          "--tls.default-type", "static", "--output-file", net.name], folder, "netconvert")  # fmt: skip
    raw.unlink()
    return net


def _demand_rate(recipe: dict, signals: int) -> float:
    """Vehicles per hour over the whole city at the recipe's load (before the profile)."""
    # Not per lane: the entries and the turns, not the lanes, limited the first corpus (3-lane grids gridlocked).
    return min(recipe["demand"]["load"] * SATURATED_RATE * signals, MAX_RATE)


def _build_demand(recipe: dict, folder: Path, net: Path, duration: float) -> tuple[Path, dict]:
    """``randomTrips.py --validate``: routed trips whose rate follows the profile; returns the file and what was asked."""
    d, name = recipe["demand"], recipe["name"]
    rate = _demand_rate(recipe, len(_signals(net)))
    periods = [round(3600.0 / (rate * m), 3) for m in d["profile"]]
    routes, trips = folder / f"{name}.rou.xml", folder / f"{name}.trips.xml"
    tool = sumo_tool("netgenerate").parent.parent / "tools" / "randomTrips.py"
    cmd = [sys.executable, str(tool), "--net-file", net.name, "--output-trip-file", trips.name, "--route-file", routes.name,
           "--seed", str(recipe["tool_seed"]), "--begin", "0", "--end", f"{duration:g}", "--period", *map(str, periods),
           "--fringe-factor", str(d["fringe_factor"]), "--min-distance", str(d["min_distance"]), "--validate",
           "--trip-attributes", 'departLane="best" departSpeed="max"', "--prefix", "v",
           *(["--binomial", "4"] if d["arrivals"] == "binomial" else [])]  # fmt: skip
    _run(cmd, folder, "randomTrips.py")
    trips.unlink(missing_ok=True)
    for extra in folder.glob("*.alt.xml"):
        extra.unlink()
    if not routes.is_file():
        raise ValueError("randomTrips.py wrote no routes")
    vehicles = sum(1 for _ in ET.parse(routes).getroot().iter("vehicle"))
    if not vehicles:
        raise ValueError("randomTrips.py found no route")
    return routes, {"vehicles_per_hour": round(rate, 1), "periods": periods, "vehicles": vehicles}


def _strip_timestamps(path: Path) -> None:
    data = path.read_bytes()
    cleaned = _HEADER_TIME.sub(b"<!-- generated by Eclipse SUMO", data)
    if cleaned != data:
        path.write_bytes(cleaned)


def sumocfg_text(net: str, routes: str, begin: float, end: float) -> str:
    """A ``.sumocfg`` naming the network, the demand and the episode window (paths relative to it).

    Examples:
        >>> print(sumocfg_text("a.net.xml", "a.rou.xml", 0, 3600))  # doctest: +ELLIPSIS
        <?xml version="1.0" encoding="UTF-8"?>
        <configuration>
            <input>
                <net-file value="a.net.xml"/>
        ...
                <end value="3600"/>
        ...
    """
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n<configuration>\n    <input>\n'
            f'        <net-file value="{net}"/>\n        <route-files value="{routes}"/>\n    </input>\n'
            f'    <time>\n        <begin value="{begin:g}"/>\n        <end value="{end:g}"/>\n    </time>\n'
            f"</configuration>\n")  # fmt: skip


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build_city(recipe: dict, folder: Path, duration: float = 3600.0) -> dict:
    """Write one city of ``recipe`` into ``folder`` (emptied first); its manifest entry without the check.

    Raises:
        ValueError: a tool failed, or the network has no signal or the demand no route.
    """
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    name = recipe["name"]
    net = _build_network(recipe, folder)
    routes, asked = _build_demand(recipe, folder, net, duration)
    cfg = folder / f"{name}.sumocfg"
    write_text_atomic(cfg, sumocfg_text(net.name, routes.name, 0.0, duration))
    for path in (net, routes):
        _strip_timestamps(path)
    arms = junction_arms(net)
    signals = _signals(net)
    shapes = Counter(arms.get(s, 0) for s in signals)
    return {**recipe, "demand": {**recipe["demand"], **asked}, "sumocfg": f"{name}/{cfg.name}",
            "signals": {"count": len(signals), "arms": {str(k): v for k, v in sorted(shapes.items())}},
            "files": {p.name: sha256(p) for p in (net, routes, cfg)}}  # fmt: skip


# ------------------------------------------------------------------------ the corpus
def sumo_version() -> str:
    """The installed ``eclipse-sumo`` package's version (``unknown`` when it is not installed as one)."""
    try:
        return importlib.metadata.version("eclipse-sumo")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def generate_corpus(
    out: str | Path,
    networks: int = 30,
    seed: int = 0,
    *,
    duration: float = 3600.0,
    check: CityCheck | None = None,
    probe: CityCheck | None = None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Generate ``networks`` cities under ``out`` and write ``out/corpus.json``; returns the manifest.

    Args:
        out: The corpus folder (created; a city folder of the same name is replaced).
        networks: How many cities (indices 0 .. networks - 1).
        seed: The corpus seed: the same seed gives the same files.
        duration: Episode length (s): the ``.sumocfg``'s end and the demand's.
        check: What the env makes of a city (``mdrc_rl.envs.inspect.city_mapping`` in its own
            process); a city it refuses or where no signal maps is drawn again. None: unchecked.
        probe: One closed-loop episode of a city that passed ``check``; what it returns is kept
            under ``probe`` (a city is not drawn again for it). None: no episode.
        progress: Called with each city's manifest entry (or ``{"dropped": ...}``) as it is done.

    Raises:
        ValueError: ``networks`` < 1, or ``duration`` not positive.
    """
    if isinstance(networks, bool) or not isinstance(networks, int) or networks < 1:
        raise ValueError(f"networks must be an integer >= 1, got {networks!r}")
    if not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cities, dropped = [], []
    for index in range(networks):
        reasons = []
        for attempt in range(MAX_ATTEMPTS):
            recipe = draw_recipe(seed, index, attempt)
            folder = out / recipe["name"]
            try:
                entry = build_city(recipe, folder, duration)
                if check is not None:
                    entry["mapping"] = check(folder / f"{recipe['name']}.sumocfg")
                    if not entry["mapping"].get("mapped"):
                        raise ValueError("no signal maps to the 12 movement channels")
            except ValueError as err:
                reasons.append({"attempt": attempt, "reason": str(err).strip().splitlines()[0][:300]})
                shutil.rmtree(folder, ignore_errors=True)
                continue
            if probe is not None:
                entry["probe"] = probe(folder / f"{recipe['name']}.sumocfg")
            entry["rejected_attempts"] = reasons
            cities.append(entry)
            break
        else:
            dropped.append({"index": index, "attempts": reasons})
        if progress is not None:
            progress(cities[-1] if not dropped or dropped[-1]["index"] != index else {"dropped": dropped[-1]})
    manifest = {
        "corpus_version": CORPUS_VERSION,
        "seed": seed,
        "networks": networks,
        "episode": {"begin": 0.0, "end": float(duration)},
        "sumo_version": sumo_version(),
        "checked": check is not None,
        "cities": cities,
        "dropped": dropped,
    }
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


def corpus_sumocfgs(folder: str | Path) -> list[Path]:
    """The ``.sumocfg`` of every city of a corpus, in index order, from its manifest.

    Each city is read by its name only, as ``<folder>/<name>/<name>.sumocfg``, so a manifest
    cannot point outside its folder.

    Raises:
        ValueError: ``folder`` holds no ``corpus.json``, or one that is not a manifest of
            cities with plain names, or a city's ``.sumocfg`` is missing.
    """
    import json

    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise ValueError(f"{folder} holds no {MANIFEST}; make one with mdrc corpus --out {folder}")
    try:
        cities = json.loads(path.read_text())["cities"]
        names = [safe_name(c["name"], f"a city name in {path}") for c in cities]
    except (ValueError, TypeError, KeyError) as err:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not a corpus manifest (a 'cities' list with plain 'name's): {err}") from err
    configs = [Path(folder) / name / f"{name}.sumocfg" for name in names]
    missing = [str(c) for c in configs if not c.is_file()]
    if missing:
        raise ValueError(f"{path} lists cities whose .sumocfg is missing: {missing[:3]}{' ...' if len(missing) > 3 else ''}")
    return configs


def format_corpus(manifest: dict) -> str:
    """One line per city of a manifest: kind, signals (mapped / skipped), junction arms, channels, demand, probe.

    ``arms`` counts the signals by how many roads enter them, ``channels`` the mapped ones by
    how many of the 12 channels they have, and ``valid`` is the share of the mapped signals'
    12 channels that exist. ``ATT`` (s) and ``arrived`` (the share of planned vehicles) are the
    probe episode's, where one was run.

    Examples:
        >>> city = {"name": "corpus0_000_grid", "kind": "grid", "signals": {"count": 4, "arms": {"3": 4}},
        ...         "mapping": {"mapped": 4, "skipped": {}, "channels": {"8": 4}, "valid_channels": 32},
        ...         "demand": {"vehicles_per_hour": 900.0, "vehicles": 899, "shape": "peak"}}
        >>> print(format_corpus({"cities": [city], "dropped": []}))
        city              kind  signals  mapped  skipped  arms  channels  valid  veh/h  vehicles  profile  ATT  arrived
        corpus0_000_grid  grid        4       4        0  3:4   8:4         67%    900       899  peak       -        -
    """
    head = ["city", "kind", "signals", "mapped", "skipped", "arms", "channels", "valid", "veh/h", "vehicles", "profile",
            "ATT", "arrived"]  # fmt: skip
    rows = []
    for c in manifest["cities"]:
        m = c.get("mapping")
        checked = [str(m["mapped"]), str(len(m["skipped"])), " ".join(f"{k}:{v}" for k, v in m["channels"].items()),
                   f"{m['valid_channels'] / (12 * m['mapped']):.0%}"] if m else ["-"] * 4  # fmt: skip
        rows.append([c["name"], c["kind"], str(c["signals"]["count"]), *checked[:2],
                     " ".join(f"{k}:{v}" for k, v in c["signals"]["arms"].items()), *checked[2:],
                     f"{c['demand']['vehicles_per_hour']:.0f}", str(c["demand"]["vehicles"]), c["demand"]["shape"],
                     *([f"{c['probe']['att']:.0f}", f"{c['probe']['arrived']:.0%}"] if "probe" in c else ["-", "-"])])  # fmt: skip
    widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
    right = {2, 3, 4, 7, 8, 9, 11, 12}
    lines = ["  ".join(c.rjust(w) if j in right else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True))).rstrip()
             for r in [head, *rows]]  # fmt: skip
    lines += [f"dropped index {d['index']}: " + "; ".join(a["reason"] for a in d["attempts"]) for d in manifest["dropped"]]
    return "\n".join(lines)
