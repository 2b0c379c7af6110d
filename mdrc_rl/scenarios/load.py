"""``load_scenario``: a bundled scenario by name, or a city given by files, as a :class:`BuiltScenario`.

A scenario is given as one of:

- a registry name (``"jinan_1"``; ``mdrc scenarios`` lists them), built through the cache;
- a path to a ``.sumocfg``, or to a ``.net.xml`` with ``routes``
  (:func:`~mdrc_rl.scenarios.files.scenario_from_files`);
- a mapping with those fields (``name``, and for files ``routes``, ``begin``, ``duration``),
  as the ``scenario`` config group holds them;
- a :class:`BuiltScenario`, used as it is.

Examples:
    >>> load_scenario("grid2x2").name
    'grid2x2'
    >>> load_scenario({"name": "atlantis"})
    Traceback (most recent call last):
    ...
    ValueError: unknown scenario 'atlantis'; ...
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from mdrc_rl.configs.groups import UNMAPPABLE
from mdrc_rl.io import safe_name
from mdrc_rl.scenarios.build import build_scenario
from mdrc_rl.scenarios.built import BuiltScenario
from mdrc_rl.scenarios.files import is_scenario_file, scenario_from_files, scenario_name

#: Fields of a scenario mapping that only a city given by files takes.
FILE_FIELDS = ("routes", "begin", "duration", "additional")
#: Fields of a scenario mapping that any city takes (kept by :func:`scenario_setting` when set).
_SET_FIELDS = ("emergency_share", "unmappable")


def load_scenario(
    spec,
    cache_dir: str | Path | None = None,
    *,
    emergency_share: float | None = None,
    n_phases: int = 4,
) -> BuiltScenario:
    """The built files of a scenario given by name, by file, by mapping or already built.

    Raises:
        TypeError: ``spec`` is none of those.
        ValueError: Unknown name, missing or malformed files, or options that do not apply
            (``emergency_share`` is for bundled scenarios; ``routes``/``begin``/``duration``
            for cities given by files).
    """
    if isinstance(spec, BuiltScenario):
        if emergency_share is not None:
            raise ValueError("emergency_share applies when the scenario is given by name")
        return spec
    options: dict = {}
    if isinstance(spec, Mapping):
        options = {k: v for k, v in spec.items() if k != "name" and v not in (None, [], ())}
        unknown = sorted(set(options) - {*FILE_FIELDS, "emergency_share", "unmappable"})
        if unknown:
            raise ValueError(f"unknown scenario settings {unknown}; expected name, emergency_share or {list(FILE_FIELDS)}")
        if "emergency_share" in options:
            if emergency_share is not None:
                raise ValueError("emergency_share is given twice (in the scenario and as an argument)")
            emergency_share = options.pop("emergency_share")
        options.pop("unmappable", None)
        spec = spec.get("name")
    if isinstance(spec, Path) or is_scenario_file(spec):
        if emergency_share is not None:
            raise ValueError(f"emergency_share applies to bundled scenarios, not to the files {spec}")
        return scenario_from_files(spec, cache_dir=cache_dir, **options)
    if not isinstance(spec, str):
        raise TypeError(f"a scenario is a name, a .sumocfg/.net.xml path or a mapping, got {type(spec).__name__} {spec!r}")
    if options:
        raise ValueError(f"settings {sorted(options)} apply to a city given by files, not to the bundled {spec!r}")
    return build_scenario(spec, cache_dir, emergency_share=emergency_share, n_phases=n_phases)


def scenario_label(scenario) -> str:
    """A scenario's short name: its registry name, or the stem of the file it is given by.

    Examples:
        >>> scenario_label({"name": "nets/RESCO/grid4x4/grid4x4.sumocfg"}), scenario_label("jinan_1")
        ('grid4x4', 'jinan_1')
    """
    if isinstance(scenario, BuiltScenario):
        return scenario.name
    name = str(scenario["name"] if isinstance(scenario, Mapping) else scenario)
    # The label names folders and files (out_dir/<city>/, a buffer, a shipped model): one plain file name.
    return safe_name(scenario_name(name) if is_scenario_file(name) else name, "scenario")


def scenario_setting(scenario: Mapping):
    """A ``scenario`` config as the trainers take it: a bundled name, or a mapping of its set fields.

    A bundled scenario at its defaults is its name (what a run's state and folders have always
    held); ``emergency_share`` and ``unmappable`` are kept when set, a city's files always.

    Examples:
        >>> scenario_setting({"name": "jinan_1", "routes": [], "begin": None, "unmappable": "error"})
        'jinan_1'
        >>> scenario_setting({"name": "jinan_1", "routes": [], "unmappable": "skip"})
        {'name': 'jinan_1', 'unmappable': 'skip'}
        >>> scenario_setting({"name": "city.net.xml", "routes": ["a.rou.xml"], "begin": None})
        {'name': 'city.net.xml', 'routes': ['a.rou.xml']}
    """
    kept = {k: scenario[k] for k in _SET_FIELDS if scenario.get(k) not in (None, UNMAPPABLE[0])}
    if not is_scenario_file(scenario["name"]):
        if any(scenario.get(k) not in (None, []) for k in FILE_FIELDS):
            raise ValueError(f"scenario settings {list(FILE_FIELDS)} apply to a city given by files, not to {scenario['name']!r}")
        return {"name": scenario["name"], **kept} if kept else scenario["name"]
    files = {k: v for k, v in scenario.items() if k in ("name", *FILE_FIELDS) and v not in (None, [])}
    return {**files, **kept}


def given_by_files(scenario) -> bool:
    """Whether a scenario (a name, a path or a mapping) is a city given by its files, not a bundled one.

    Examples:
        >>> given_by_files("jinan_1"), given_by_files({"name": "jinan_1", "unmappable": "skip"}), given_by_files("a.sumocfg")
        (False, False, True)
    """
    name = scenario["name"] if isinstance(scenario, Mapping) else scenario
    return isinstance(name, Path) or is_scenario_file(str(name))


def scenario_unmappable(scenario) -> str:
    """What the env does with a scenario's signals the layout cannot map (``scenario.unmappable``, default ``error``)."""
    return scenario.get("unmappable", UNMAPPABLE[0]) if isinstance(scenario, Mapping) else UNMAPPABLE[0]
