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
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


def env_kwargs(cfg: DictConfig) -> dict:
    """Keyword arguments of :class:`~mdrc_rl.envs.TrafficSignalEnv` from a config."""
    kwargs = OmegaConf.to_container(cfg.env, resolve=True)
    kwargs["features"] = tuple(kwargs["features"])
    if cfg.scenario.get("emergency_share") is not None:
        kwargs["emergency_share"] = float(cfg.scenario.emergency_share)
    return kwargs
