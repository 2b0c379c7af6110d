"""A command's config composed with Hydra: the shipped dataclasses and experiments, overrides applied.

The dataclasses are :mod:`mdrc_rl.configs` (the defaults); composing them needs what the
layers above the configs know (the bundled scenarios, the installed sumo-rl's files, whether
a value names a city's files), so it lives here. Hydra is initialised once per process.

Examples:
    >>> cfg = load_config("simulate", ["controller=fixed_time", "seed=3", "attack=mad", "attack.scale=4"])
    >>> cfg.controller.name, cfg.seed, cfg.scenario.name, cfg.attack.scale, cfg.defense.name
    ('fixed_time', 3, 'jinan_1', 4.0, 'none')
    >>> load_config("simulate", ["defense.steps=8"])
    Traceback (most recent call last):
    ...
    ValueError: bad override 'defense.steps=8' of `mdrc simulate`: ...
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mdrc_rl.configs import reason
from mdrc_rl.configs.commands import COMMANDS
from mdrc_rl.configs.groups import (
    ATTACK_OPTIONS,
    CONTROLLER_NAMES,
    DEFENSE_OPTIONS,
    ControllerConfig,
    DetectorConfig,
    ScenarioConfig,
)
from mdrc_rl.scenarios.files import is_scenario_file
from mdrc_rl.scenarios.registry import list_scenarios
from mdrc_rl.scenarios.vendored import sumo_rl_dir

__all__ = ["CONFIG_PATH_ENV", "command_names", "load_config", "register_command", "scenario_from_spec", "sumo_rl_file"]

#: Environment variable with extra config folders (e.g. holding ``scenario/my_city.yaml``).
CONFIG_PATH_ENV = "MDRC_CONFIG_PATH"
_GROUPS = {"attack": ATTACK_OPTIONS, "defense": DEFENSE_OPTIONS}
_registered = False
_hydra = None
#: Keys of an option that is null by default (no detector): Hydra cannot set a field of a
#: null node (OmegaConf asserts), so these overrides are applied after composing.
_QUOTES = ("'", '"')
_NULL_NODES = {"attack.detector": DetectorConfig}
#: Command config name -> its dataclass: the library's commands, and those registered since (the studies').
_COMMANDS: dict[str, type] = dict(COMMANDS)


def _register() -> None:
    """Put every group option and command config in Hydra's ConfigStore (once)."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    OmegaConf.register_new_resolver("sumo_rl", sumo_rl_file, replace=True)
    cs = ConfigStore.instance()
    for info in list_scenarios():
        cs.store(group="scenario", name=info.name, node=ScenarioConfig(name=info.name))
    for name in CONTROLLER_NAMES:
        cs.store(group="controller", name=name, node=ControllerConfig(name=name))
    for group, options in _GROUPS.items():
        for name, make in options.items():
            cs.store(group=group, name=name, node=make())
    for name, node in _COMMANDS.items():
        cs.store(name=name, node=node)
    _registered = True


def register_command(name: str, config: type) -> None:
    """Make ``load_config(name)`` compose ``config`` (a dataclass): how the studies' commands join.

    Raises:
        ValueError: ``name`` is already the config of another dataclass.
    """
    known = _COMMANDS.get(name)
    if known is config:
        return
    if known is not None:
        raise ValueError(f"command config {name!r} is {known.__qualname__} already; cannot register {config.__qualname__}")
    _COMMANDS[name] = config
    if _registered:
        from hydra.core.config_store import ConfigStore

        ConfigStore.instance().store(name=name, node=config)


def sumo_rl_file(relpath: str) -> str:
    """``${sumo_rl:nets/RESCO/grid4x4/grid4x4.sumocfg}``: a file of the installed sumo-rl package.

    Relative to the working directory when the package lies below it (a checkout's ``.venv``),
    absolute otherwise; the store keys of the runs that read it hold its content, not this path.
    """
    path = sumo_rl_dir() / relpath
    if not path.is_file():
        raise ValueError(f"${{sumo_rl:{relpath}}}: the installed sumo-rl has no {path}")
    try:
        return os.path.relpath(path) if path.resolve().is_relative_to(Path.cwd().resolve()) else str(path)
    except ValueError:  # another drive
        return str(path)


def command_names() -> list[str]:
    """The commands that have a config (``train_controller``, not ``train-controller``): the library's and those registered."""
    return sorted(_COMMANDS)


def load_config(command: str, overrides: Sequence[str] = ()) -> DictConfig:
    """Compose a command's config with Hydra ``key=value`` overrides.

    Raises:
        ValueError: unknown command, group option or key, or a value of the wrong type;
            the message names the override.
    """
    from hydra import compose
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    _register()
    if command not in command_names():
        raise ValueError(f"no config for command {command!r}; expected one of {command_names()}")
    overrides = _with_search_path([_scenario_file_override(o) for o in overrides])
    later = [o for o in overrides if o.lstrip("+~").split("=", 1)[0].startswith(tuple(_NULL_NODES))]
    overrides = [o for o in overrides if o not in later]
    _initialise_hydra()
    try:
        cfg = compose(config_name=command, overrides=overrides)
        OmegaConf.resolve(cfg)  # interpolations such as ${sumo_rl:...} fail here, not midway through a run
    except (HydraException, OmegaConfBaseException) as err:
        bad = _culprit(err, overrides)
        where = f"override {bad!r}" if bad else f"overrides {overrides}"
        raise ValueError(f"bad {where} of `mdrc {command.replace('_', '-')}`: {reason(err)}") from err
    OmegaConf.set_readonly(cfg, False)
    for override in later:
        _set_in_null_node(cfg, override, command)
    return cfg


def scenario_from_spec(spec: str) -> dict:
    """A city given as a scenario spec, ``name:key=value,...``, read as ``scenario=<name> scenario.<key>=<value>`` reads it.

    ``name`` is a bundled scenario, a city's files or an option of ``$MDRC_CONFIG_PATH``; the
    settings are checked (``mdrc collect --scenarios``, ``mdrc meta-train --sources``).

    Examples:
        >>> scenario_from_spec("grid2x2:unmappable=skip")["unmappable"]
        'skip'

    Raises:
        ValueError: naming the spec: an unknown city or key, or a bad value.
    """
    from mdrc_rl.configs.checks import check_scenario

    bad = f"bad scenario spec {spec!r} (name:key=value,...)"
    name, _, changes = str(spec).partition(":")
    changes = [c for c in changes.split(",") if c]
    keys = [f.name for f in dataclasses.fields(ScenarioConfig) if f.name != "name"]
    for change in changes:
        if change.partition("=")[0] not in keys or "=" not in change:
            raise ValueError(f"{bad}: {change!r} is not key=value with a key among {keys}")
    try:
        scenario = OmegaConf.to_container(load_config("collect", [f"scenario={name}", *(f"scenario.{c}" for c in changes)]).scenario,
                                          resolve=True)  # fmt: skip
        check_scenario(scenario)
    except ValueError as err:  # the Hydra error itself: the override's command is not the one typed
        raise ValueError(f"{bad}: {reason(err.__cause__) if err.__cause__ is not None else err}") from err
    return scenario


def _set_in_null_node(cfg: DictConfig, override: str, command: str) -> None:
    """Apply ``[+]attack.detector.recall=0.8`` or ``attack.detector={recall: 0.8}`` (a null node made its defaults first)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    bad = f"bad override {override!r} of `mdrc {command.replace('_', '-')}`"
    try:
        parsed = OverridesParser.create().parse_overrides([override])[0]
    except HydraException as err:
        raise ValueError(f"{bad}: {reason(err)}") from err
    key = parsed.key_or_group
    node_key = next(k for k in _NULL_NODES if key == k or key.startswith(k + "."))
    parent, _, field = node_key.rpartition(".")
    owner = OmegaConf.select(cfg, parent)
    if owner is None or field not in owner:
        name = owner.get("name") if isinstance(owner, DictConfig) else None
        raise ValueError(f"{bad}: {parent} {name!r} has no {field} (it applies to sensor-failure attacks)")
    if parsed.is_delete():
        owner[field] = None
        return
    try:
        if owner[field] is None:
            owner[field] = _NULL_NODES[node_key]()
        OmegaConf.update(cfg, key, parsed.value(), merge=True)
    except (OmegaConfBaseException, ValueError, TypeError) as err:
        raise ValueError(f"{bad}: {reason(err)}; expected fields {sorted(OmegaConf.structured(_NULL_NODES[node_key]()))}") from err


def _initialise_hydra() -> None:
    """Initialise Hydra on the package's configs once per process (it takes most of a compose).

    Hydra keeps one global instance; it is initialised again only when something else
    (another library, a test) cleared it or initialised it elsewhere.
    """
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    global _hydra
    instance = GlobalHydra.instance()
    if _hydra is not None and instance.is_initialized() and instance.hydra is _hydra:
        return
    instance.clear()
    initialize_config_module(config_module="mdrc_rl.configs", version_base="1.3")  # not a `with`: it stays
    _hydra = instance.hydra


def _scenario_file_override(override: str) -> str:
    """``scenario=city.sumocfg`` means the city's files, not an option of the scenario group; the path is quoted.

    Examples:
        >>> _scenario_file_override("scenario=nets/grid.sumocfg"), _scenario_file_override("scenario=jinan_1")
        ("scenario.name='nets/grid.sumocfg'", 'scenario=jinan_1')
    """
    key, eq, value = override.partition("=")
    if eq and key in ("scenario", "scenario.name") and is_scenario_file(value.strip("'\"")):
        return f"scenario.name={value if value[:1] in _QUOTES else _quoted(value)}"
    return override


def _quoted(value: str) -> str:
    """A path as a quoted Hydra string, so any character in it (non-ASCII, spaces, ``,``) is taken as it is.

    In a quoted Hydra string only a quote, the backslashes before it and those at the end
    are escaped; ``${...}`` still resolves (``${sumo_rl:...}``).

    Examples:
        >>> print(_quoted("/tmp/ü city/a.sumocfg"), _quoted("it's.sumocfg"))
        '/tmp/ü city/a.sumocfg' 'it\\'s.sumocfg'
    """
    escaped = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", value)
    return "'" + re.sub(r"(\\+)$", lambda m: m.group(1) * 2, escaped) + "'"


def _with_search_path(overrides: list[str]) -> list[str]:
    """Add the folders of ``$MDRC_CONFIG_PATH`` (``os.pathsep``-separated) to Hydra's search path.

    A folder holding ``scenario/my_city.yaml`` makes ``scenario=my_city`` work. An explicit
    ``hydra.searchpath=[...]`` override wins over the variable.
    """
    value = os.environ.get(CONFIG_PATH_ENV, "")
    if not value or any(o.startswith("hydra.searchpath") for o in overrides):
        return overrides
    folders = [Path(d).expanduser().resolve() for d in value.split(os.pathsep) if d]
    for folder in folders:
        if not folder.is_dir():
            raise ValueError(f"${CONFIG_PATH_ENV} names {folder}, which is not a folder; expected config folders")
    return [*overrides, "hydra.searchpath=[" + ",".join(f"'file://{f}'" for f in folders) + "]"]


def _culprit(err: BaseException, overrides: Sequence[str]) -> str | None:
    """The override an error is about, when its message names one."""
    text = reason(err)
    for o in overrides:
        key = o.lstrip("+~").split("=", 1)[0]
        if o in text or f"'{key}'" in text or f"{key}=" in text or f"key: {key}" in text:
            return o
    return None
