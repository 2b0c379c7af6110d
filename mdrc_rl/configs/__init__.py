"""The commands' configs: Hydra structured configs shipped in the package.

Every default is a dataclass field (:mod:`mdrc_rl.configs.groups`,
:mod:`mdrc_rl.configs.commands`), registered in Hydra's ConfigStore; the report grids are
experiment YAML files of this package (``experiment/``). Nothing is read from the working
directory, so an installed ``mdrc`` works anywhere.

Examples:
    >>> cfg = load_config("simulate", ["controller=fixed_time", "seed=3", "attack=mad", "attack.scale=4"])
    >>> cfg.controller.name, cfg.seed, cfg.scenario.name, cfg.attack.scale, cfg.defense.name
    ('fixed_time', 3, 'jinan_1', 4.0, 'none')
    >>> option_from_spec("attack", "mad:scale=4.0,queries=64")["queries"]
    64
    >>> load_config("simulate", ["defense.steps=8"])
    Traceback (most recent call last):
    ...
    ValueError: bad override 'defense.steps=8' of `mdrc simulate`: ...
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mdrc_rl.configs.groups import (
    ATTACK_OPTIONS,
    CONTROLLER_NAMES,
    DEFENSE_OPTIONS,
    ControllerConfig,
    ScenarioConfig,
)

__all__ = ["ATTACK_OPTIONS", "DEFENSE_OPTIONS", "command_names", "env_kwargs", "load_config", "option_from_spec", "resolve_option"]

#: Environment variable with extra config folders (e.g. holding ``scenario/my_city.yaml``).
CONFIG_PATH_ENV = "MDRC_CONFIG_PATH"
_GROUPS = {"attack": ATTACK_OPTIONS, "defense": DEFENSE_OPTIONS}
_registered = False


def _register() -> None:
    """Put every group option and command config in Hydra's ConfigStore (once)."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    from mdrc_rl.configs.commands import COMMANDS, training_commands
    from mdrc_rl.scenarios.registry import list_scenarios

    OmegaConf.register_new_resolver("sumo_rl", sumo_rl_file, replace=True)
    cs = ConfigStore.instance()
    for info in list_scenarios():
        cs.store(group="scenario", name=info.name, node=ScenarioConfig(name=info.name))
    for name in CONTROLLER_NAMES:
        cs.store(group="controller", name=name, node=ControllerConfig(name=name))
    for group, options in _GROUPS.items():
        for name, make in options.items():
            cs.store(group=group, name=name, node=make())
    for name, node in {**COMMANDS, **training_commands()}.items():
        cs.store(name=name, node=node)
    _registered = True


def sumo_rl_file(relpath: str) -> str:
    """``${sumo_rl:nets/RESCO/grid4x4/grid4x4.sumocfg}``: a file of the installed sumo-rl package.

    Relative to the working directory when the package lies below it (a checkout's ``.venv``),
    so the configs that name it, and the store keys made from them, are the same in every clone.
    """
    from mdrc_rl.scenarios.vendored import sumo_rl_dir

    path = sumo_rl_dir() / relpath
    if not path.is_file():
        raise ValueError(f"${{sumo_rl:{relpath}}}: the installed sumo-rl has no {path}")
    try:
        return os.path.relpath(path) if path.resolve().is_relative_to(Path.cwd().resolve()) else str(path)
    except ValueError:  # another drive
        return str(path)


def command_names() -> list[str]:
    """The commands that have a config (``train_controller``, not ``train-controller``)."""
    from mdrc_rl.configs.commands import COMMANDS

    return sorted([*COMMANDS, "train_controller", "train_recovery", "meta_train", "finetune"])


def _reason(err: BaseException) -> str:
    """The innermost useful message of a Hydra / OmegaConf error chain."""
    parts = []
    while err is not None:
        text = str(err).split("\nConfig search path")[0].strip()
        if text and text != "None" and "$VALUE" not in text and text not in parts:
            parts.append(text)
        err = err.__cause__ or err.__context__
    return " — ".join(p.replace("\n", " ") for p in parts)


def load_config(command: str, overrides: Sequence[str] = ()) -> DictConfig:
    """Compose a command's config with Hydra ``key=value`` overrides.

    Raises:
        ValueError: unknown command, group option or key, or a value of the wrong type;
            the message names the override.
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    _register()
    if command not in command_names():
        raise ValueError(f"no config for command {command!r}; expected one of {command_names()}")
    overrides = _with_search_path([_scenario_file_override(o) for o in overrides])
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="mdrc_rl.configs", version_base="1.3"):
        try:
            cfg = compose(config_name=command, overrides=overrides)
            OmegaConf.resolve(cfg)  # interpolations such as ${sumo_rl:...} fail here, not midway through a run
        except (HydraException, OmegaConfBaseException) as err:
            bad = _culprit(err, overrides)
            where = f"override {bad!r}" if bad else f"overrides {overrides}"
            raise ValueError(f"bad {where} of `mdrc {command.replace('_', '-')}`: {_reason(err)}") from err
    OmegaConf.set_readonly(cfg, False)
    return cfg


def _scenario_file_override(override: str) -> str:
    """``scenario=city.sumocfg`` means the city's files, not an option of the scenario group.

    Examples:
        >>> _scenario_file_override("scenario=nets/grid.sumocfg"), _scenario_file_override("scenario=jinan_1")
        ('scenario.name=nets/grid.sumocfg', 'scenario=jinan_1')
    """
    from mdrc_rl.scenarios.files import is_scenario_file

    key, eq, value = override.partition("=")
    if eq and key == "scenario" and is_scenario_file(value.strip("'\"")):
        return f"scenario.name={value}"
    return override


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
    text = _reason(err)
    for o in overrides:
        key = o.lstrip("+~").split("=", 1)[0]
        if o in text or f"'{key}'" in text or f"{key}=" in text or f"key: {key}" in text:
            return o
    return None


def option_from_spec(group: str, spec: str) -> dict:
    """A config of the ``attack`` or ``defense`` group from ``name:key=value,key=value``.

    Every field of the option is filled in (its defaults), values are checked against the
    field types, and an unknown key is an error.

    Raises:
        ValueError: unknown option or key, or a value of the wrong type.
    """
    import yaml
    from omegaconf.errors import OmegaConfBaseException

    if group not in _GROUPS:
        raise ValueError(f"no option specs for group {group!r}; expected one of {sorted(_GROUPS)}")
    options = _GROUPS[group]
    name, _, changes = str(spec).partition(":")
    if name not in options:
        raise ValueError(f"unknown {group} {name!r}; expected one of {sorted(options)}")
    node = OmegaConf.structured(options[name]())
    for change in filter(None, changes.split(",")):
        key, eq, value = change.partition("=")
        if not eq or key not in node:
            raise ValueError(f"bad change {change!r} of {group} {name!r}; expected key=value with key in {sorted(node)}")
        try:
            node[key] = yaml.safe_load(value)
        except OmegaConfBaseException as err:
            raise ValueError(f"bad value in {change!r} of {group} {name!r}: {_reason(err)}") from err
    return OmegaConf.to_container(node, resolve=True)


def resolve_option(group: str, cfg) -> dict:
    """A full config of the ``attack`` or ``defense`` group from a partial one.

    ``cfg`` is a mapping (or OmegaConf node, or None for ``none``) with the option's
    ``name`` (``sensor_failure``, not ``mask_25``) and any of its fields; the missing fields
    get their defaults, so two configs that mean the same run resolve to the same dict.

    Examples:
        >>> resolve_option("attack", {"name": "sensor_failure", "directions": ["W", "E"]})["detector"] is None
        True
        >>> resolve_option("defense", {"name": "mdrc", "steps": 8})["eta"]
        0.0

    Raises:
        ValueError: unknown name or field, or a value of the wrong type.
    """
    from omegaconf.errors import OmegaConfBaseException

    if cfg is None:
        cfg = {"name": "none"}
    if not isinstance(cfg, dict):
        cfg = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    if "name" not in cfg:
        raise ValueError(f"a{'n' if group == 'attack' else ''} {group} config needs a 'name', got {cfg}")
    bases = {make().name: make for make in reversed(list(_GROUPS[group].values()))}
    if cfg["name"] not in bases:
        raise ValueError(f"unknown {group} {cfg['name']!r}; expected one of {sorted(bases)}")
    node = OmegaConf.structured(bases[cfg["name"]]())
    unknown = sorted(set(cfg) - set(node))
    if unknown:
        raise ValueError(f"{group} {cfg['name']!r} takes {sorted(node)}, got unknown {unknown}")
    try:
        merged = OmegaConf.merge(node, cfg)
    except OmegaConfBaseException as err:
        raise ValueError(f"bad {group} config {cfg}: {_reason(err)}") from err
    return OmegaConf.to_container(merged, resolve=True)


def env_kwargs(cfg: DictConfig) -> dict:
    """Keyword arguments of :class:`~mdrc_rl.envs.TrafficSignalEnv` from a command config."""
    kwargs = OmegaConf.to_container(cfg.env, resolve=True)
    kwargs["features"] = tuple(kwargs["features"])
    scenario = cfg.get("scenario")
    if scenario is not None and scenario.get("emergency_share") is not None:
        kwargs["emergency_share"] = float(scenario.emergency_share)
    return kwargs
