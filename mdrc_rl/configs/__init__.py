"""The configs: Hydra structured configs shipped in the package, the one source of every default.

Every default is a dataclass field (:mod:`mdrc_rl.configs.groups` for the scenario, env,
controller, attack and defense groups; :mod:`mdrc_rl.configs.training` for the trainers;
:mod:`mdrc_rl.configs.commands` for the commands); the report grids are experiment YAML
files of this package (``experiment/``). This package is the bottom layer: it imports
nothing of mdrc_rl but the layout constants, so every other layer can read a default.
Composing a command's config with Hydra is :func:`mdrc_rl.runs.config.load_config`.

Examples:
    >>> option_from_spec("attack", "mad:scale=4.0,queries=64")["queries"]
    64
    >>> resolve_option("attack", {"name": "gaussian"})
    {'name': 'gaussian', 'scale': 3.5}
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from mdrc_rl.configs.checks import check_option
from mdrc_rl.configs.groups import (
    ATTACK_OPTIONS,
    CONTROLLER_OPTIONS,
    DEFENSE_OPTIONS,
    option_class,
)

__all__ = ["ATTACK_OPTIONS", "DEFENSE_OPTIONS", "attack_config", "env_kwargs", "option_from_spec", "reason", "resolve_option"]

_GROUPS = {"attack": ATTACK_OPTIONS, "defense": DEFENSE_OPTIONS, "controller": CONTROLLER_OPTIONS}


def reason(err: BaseException) -> str:
    """The innermost useful message of a Hydra / OmegaConf error chain."""
    parts = []
    while err is not None:
        text = str(err).split("\nConfig search path")[0].strip()
        if text and text != "None" and "$VALUE" not in text and text not in parts:
            parts.append(text)
        err = err.__cause__ or err.__context__
    return " — ".join(p.replace("\n", " ") for p in parts)


def option_from_spec(group: str, spec: str) -> dict:
    """A config of the ``attack``, ``defense`` or ``controller`` group from ``name:key=value,key=value``.

    Every field of the option is filled in (its defaults; for an attack, but those of
    :data:`ATTACK_IDENTITY_OPTIONAL` at theirs), values are checked against the
    field types and their ranges (:func:`~mdrc_rl.configs.checks.check_option`), and an
    unknown key is an error.

    Examples:
        >>> option_from_spec("controller", "advanced_mplight:transfer_from=jinan_1")
        {'name': 'advanced_mplight', 'checkpoint': None, 'transfer_from': 'jinan_1'}

    Raises:
        ValueError: unknown option or key, or a value of the wrong type or out of its range.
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
            raise ValueError(f"bad value in {change!r} of {group} {name!r}: {reason(err)}") from err
    return _identity(group, check_option(group, OmegaConf.to_container(node, resolve=True)))


#: Attack fields added after records were made with that attack: a resolved config leaves them out at these
#: defaults (the older records ran as these defaults, and keep their keys), and holds them otherwise.
ATTACK_IDENTITY_OPTIONAL: dict[str, dict[str, object]] = {"pgd": {"sparse": 0}}


def resolve_option(group: str, cfg) -> dict:
    """A full config of the ``attack`` or ``defense`` group from a partial one.

    ``cfg`` is a mapping (or OmegaConf node, or None for ``none``) with the option's
    ``name`` (``sensor_failure``, not ``mask_25``) and any of its fields; the missing fields
    get the defaults of the config dataclass of that name, so two configs that mean the same
    run resolve to the same dict (an attack's fields of :data:`ATTACK_IDENTITY_OPTIONAL` at their
    defaults are left out). That is the form of a stored record's config: a mapping named
    ``mdrc`` is filled with the paper's MDRC settings (the dataclass's), whatever the ``mdrc``
    option sets. A string is an option spec (:func:`option_from_spec`): ``"mdrc"`` is the
    deployable defense, ``"mdrc_paper"`` the paper's.

    Examples:
        >>> resolve_option("attack", {"name": "sensor_failure", "directions": ["W", "E"]})["detector"] is None
        True
        >>> resolve_option("defense", {"name": "mdrc", "steps": 8})["eta"]
        0.0
        >>> resolve_option("defense", {"name": "mdrc"})["noise_std"], resolve_option("defense", "mdrc")["noise_std"]
        ('from_attack', 'estimate')
        >>> "sparse" in resolve_option("attack", {"name": "pgd"}), resolve_option("attack", {"name": "pgd", "sparse": 8})["sparse"]
        (False, 8)

    Raises:
        ValueError: unknown name or field, or a value of the wrong type or out of its range
            (:func:`~mdrc_rl.configs.checks.check_option`).
    """
    from omegaconf.errors import OmegaConfBaseException

    if cfg is None:
        cfg = {"name": "none"}
    if isinstance(cfg, str):
        return option_from_spec(group, cfg)
    if not isinstance(cfg, dict):
        cfg = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    if "name" not in cfg:
        raise ValueError(f"a{'n' if group == 'attack' else ''} {group} config needs a 'name', got {cfg}")
    bases = {}  # config name -> its dataclass (an option that is a preset, as mdrc or uniform, stands for its class)
    for made in (make() for make in _GROUPS[group].values()):
        bases.setdefault(made.name, type(made))
    if cfg["name"] not in bases:
        raise ValueError(f"unknown {group} {cfg['name']!r}; expected one of {sorted(bases)}")
    node = OmegaConf.structured(bases[cfg["name"]]())
    unknown = sorted(set(cfg) - set(node))
    if unknown:
        raise ValueError(f"{group} {cfg['name']!r} takes {sorted(node)}, got unknown {unknown}")
    try:
        merged = OmegaConf.merge(node, cfg)
    except OmegaConfBaseException as err:
        raise ValueError(f"bad {group} config {cfg}: {reason(err)}") from err
    return _identity(group, check_option(group, OmegaConf.to_container(merged, resolve=True)))


def _identity(group: str, resolved: dict) -> dict:
    """``resolved`` less the attack fields of :data:`ATTACK_IDENTITY_OPTIONAL` at their defaults."""
    optional = ATTACK_IDENTITY_OPTIONAL.get(resolved["name"], {}) if group == "attack" else {}
    return {k: v for k, v in resolved.items() if not (k in optional and v == optional[k])}


def attack_config(cfg):
    """An attack config (mapping, OmegaConf node or None) as its dataclass, defaults filled in.

    The dataclass knows what the attack implies, e.g. the std of the noise it adds:

    Examples:
        >>> attack_config({"name": "gaussian", "scale": 4.0}).noise_std(), attack_config(None).noise_std()
        (4.0, 0.0)
    """
    full = resolve_option("attack", cfg)
    return option_class("attack", full["name"])(**full)


def env_kwargs(cfg: DictConfig) -> dict:
    """Keyword arguments of :class:`~mdrc_rl.envs.TrafficSignalEnv` from a command config."""
    kwargs = OmegaConf.to_container(cfg.env, resolve=True)
    kwargs["features"] = tuple(kwargs["features"])
    scenario = cfg.get("scenario")
    if scenario is not None and scenario.get("emergency_share") is not None:
        kwargs["emergency_share"] = float(scenario.emergency_share)
    return kwargs
