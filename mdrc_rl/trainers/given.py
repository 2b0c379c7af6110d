"""Settings given on a training command's line that its trainer would not use: refused before anything runs.

A composed config cannot tell a setting at its default from one given at the default; the
command line can, so :func:`mdrc_rl.cli.parse` runs :func:`check_given` on the overrides it
parsed (the flags' included), after the config's own checks:

- ``mdrc train-controller``: ``env.features`` and ``env.reward`` are the controller's; given,
  they must be its own, even at the env's defaults (``env.reward=queue`` for a controller
  trained on ``pressure``).
- ``mdrc train-recovery`` and ``mdrc finetune`` with ``data=``, and ``mdrc finetune`` with the
  city's buffer, build no env: an ``env.*`` or ``scenario.*`` setting given that changes the
  config (a default given changes nothing) and is not what the data were recorded with has no
  effect, and is refused. ``scenario=<city>`` is still the city the data must hold.
- ``mdrc meta-train``: each source and ``held_out`` given as a city is a scenario spec
  (``my_city:unmappable=skip``), checked here so ``--show-config`` refuses it too; a city read
  from its buffer must have been collected with the settings its spec gives.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf


def check_given(command: str, cfg: DictConfig, overrides: Sequence[str]) -> None:
    """Refuse what the trainer of ``command`` would not use of the ``overrides`` given (``key=value``).

    Raises:
        ValueError: naming the setting, what the trainer uses instead, and what to do.
    """
    if command == "meta_train":
        from mdrc_rl.trainers.meta_run import source_city

        for spec in [*cfg.sources, *([] if cfg.held_out is None else [cfg.held_out])]:
            source_city(str(spec), cfg.buffers)
    elif command == "train_controller":
        from mdrc_rl.trainers.controller_run import controller_env

        controller_env(cfg.controller.name, _plain(cfg.env), cfg.episode_seconds, given=_keys(overrides))
    elif command in ("train_recovery", "finetune"):
        _unused_with_data(command, cfg, overrides)


def _keys(overrides: Sequence[str]) -> set[str]:
    return {o.split("=", 1)[0].lstrip("+~") for o in overrides}


def _plain(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


def _about_the_city(override: str) -> bool:
    """An ``env.*`` or ``scenario.*`` setting (``scenario=<city>`` and ``scenario.name`` pick the city the data must hold)."""
    key = override.split("=", 1)[0].lstrip("+~")
    return key == "env" or key.startswith("env.") or (key.startswith("scenario.") and key != "scenario.name")


def _unused_with_data(command: str, cfg: DictConfig, overrides: Sequence[str]) -> None:
    from mdrc_rl.runs.config import load_config
    from mdrc_rl.scenarios.load import scenario_setting
    from mdrc_rl.trainers.meta_run import city_buffer

    if cfg.data is not None:
        where, data = f"data={cfg.data}", Path(str(cfg.data))
    elif command == "finetune" and (data := city_buffer(cfg.buffers, scenario_setting(_plain(cfg.scenario)))) is not None:
        where = f"the city's buffer {data}"
    else:
        return  # a recording is made, with these settings
    without = load_config(command, [o for o in overrides if not _about_the_city(o)])
    recorded = _recorded(data)
    changed = {f"{group}.{key}": value for group in ("env", "scenario") for key, value in _plain(cfg[group]).items()
               if key != "name" and value != _plain(without[group])[key]}  # fmt: skip
    unused = [k for k, v in changed.items() if k not in recorded or recorded[k] != v]
    if unused:
        had = ", ".join(f"{k}={recorded[k]!r}" for k in unused if k in recorded) or "their own settings"
        raise ValueError(f"{', '.join(unused)} {'has' if len(unused) == 1 else 'have'} no effect with {where}: the data "
                         f"were recorded with {had} (no env is built); leave {'it' if len(unused) == 1 else 'them'} out, "
                         f"or give no data to record the city with {'it' if len(unused) == 1 else 'them'}")  # fmt: skip


def _recorded(data: Path) -> dict:
    """The settings a buffer's states were recorded with, as ``env.*`` and ``scenario.*`` keys ({} when unknown)."""
    from mdrc_rl.collectors.buffers import CityBuffer
    from mdrc_rl.configs.groups import ScenarioConfig

    if not (data / "buffer.json").is_file():
        return {}  # a trajectory file, or no data there (refused when it is read)
    try:
        settings = CityBuffer.open(data).settings
    except ValueError:
        return {}
    scenario = {**dataclasses.asdict(ScenarioConfig()), **settings["scenario"]}  # defaults are left out of its identity
    return {**{f"env.{k}": v for k, v in settings["env"].items()}, "env.features": settings["features"],
            **{f"scenario.{k}": v for k, v in scenario.items() if k != "files_sha256"}}  # fmt: skip
