"""Hydra configs of the commands, composed from ``configs/`` with overrides."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def load_config(name: str, overrides: Sequence[str] = ()) -> DictConfig:
    """Compose ``configs/<name>.yaml`` with Hydra-style ``key=value`` overrides.

    Examples:
        >>> cfg = load_config("simulate", ["controller=fixed_time", "seed=3"])
        >>> cfg.controller.name, cfg.seed, cfg.scenario.name
        ('fixed_time', 3, 'jinan_1')
    """
    from hydra import compose, initialize_config_dir

    if not (CONFIG_DIR / f"{name}.yaml").is_file():
        raise ValueError(f"no config {name!r} in {CONFIG_DIR}")
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        try:
            return compose(config_name=name, overrides=list(overrides))
        except (HydraException, OmegaConfBaseException) as err:
            # An unknown group option or key: say which, in the CLI's error convention.
            raise ValueError(f"bad override in {list(overrides)}: {err}".split("\nConfig search path")[0]) from err


def env_kwargs(cfg: DictConfig) -> dict:
    """Keyword arguments of :class:`~mdrc_rl.envs.TrafficSignalEnv` from a config."""
    kwargs = OmegaConf.to_container(cfg.env, resolve=True)
    kwargs["features"] = tuple(kwargs["features"])
    if cfg.scenario.get("emergency_share") is not None:
        kwargs["emergency_share"] = float(cfg.scenario.emergency_share)
    return kwargs


def parse_attack_spec(spec: str) -> dict:
    """An attack config from ``configs/attack/<name>.yaml`` with ``name:key=value,...`` changes.

    Examples:
        >>> parse_attack_spec("mad:scale=4.0,queries=64")["queries"]
        64
        >>> parse_attack_spec("mask_50")["directions"]
        ['W', 'E']
    """
    import yaml

    name, _, changes = spec.partition(":")
    path = CONFIG_DIR / "attack" / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in (CONFIG_DIR / "attack").glob("*.yaml"))
        raise ValueError(f"unknown attack config {name!r}; expected one of {known}")
    cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    for change in filter(None, changes.split(",")):
        key, eq, value = change.partition("=")
        if not eq or key not in cfg:
            raise ValueError(f"bad change {change!r} of attack {name!r}; expected key=value with key in {sorted(cfg)}")
        cfg[key] = yaml.safe_load(value)
    return cfg
