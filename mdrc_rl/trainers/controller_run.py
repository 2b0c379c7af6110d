"""``mdrc train-controller``: config -> trained, checkpointed (and optionally shipped) controller."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from omegaconf import OmegaConf

from mdrc_rl.config import load_config
from mdrc_rl.controllers.learned import shipped_checkpoint
from mdrc_rl.trainers.checkpointing import torch_save_atomic
from mdrc_rl.trainers.controller_dqn import ControllerTrainConfig, ControllerTrainer


def config_from_overrides(overrides: Sequence[str]) -> tuple[ControllerTrainConfig, bool]:
    """The training config (and the ``ship`` flag) from Hydra overrides.

    Examples:
        >>> cfg, ship = config_from_overrides(["scenario=hangzhou_1", "rounds=3"])
        >>> cfg.scenario, cfg.rounds, cfg.controller, ship
        ('hangzhou_1', 3, 'advanced_mplight', False)
    """
    raw = OmegaConf.to_container(load_config("train_controller", overrides), resolve=True)
    ship = bool(raw.pop("ship"))
    raw["scenario"] = raw["scenario"]["name"]
    raw["controller"] = raw["controller"]["name"]
    known = {f.name for f in dataclasses.fields(ControllerTrainConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"unknown training settings {unknown}; expected some of {sorted(known)}")
    return ControllerTrainConfig(**raw), ship


def train_controller(overrides: Sequence[str], resume: bool = False, ship: bool | None = None) -> dict:
    """Train (or resume) a controller; write its checkpoint; return a summary.

    Args:
        overrides: Hydra overrides of ``configs/train_controller.yaml``.
        resume: Continue the run in ``out_dir`` where it stopped.
        ship: Copy the result into the package's checkpoints (default: the config's).
    """
    config, ship_cfg = config_from_overrides(overrides)
    ship = ship_cfg if ship is None else ship
    torch.set_num_threads(1)  # small networks: one thread each lets two runs share 2 cores
    trainer = ControllerTrainer(config)
    try:
        history = trainer.train(resume=resume)
        checkpoint = trainer.controller_checkpoint()
    finally:
        trainer.close()
    out = torch_save_atomic(checkpoint, config.run_dir / f"{config.controller}__{config.scenario}.pt")
    shipped = None
    if ship:
        shipped = torch_save_atomic(checkpoint, shipped_checkpoint(config.controller, config.scenario))
    return {
        "checkpoint": str(out),
        "shipped": str(shipped) if shipped else None,
        "rounds": trainer.round,
        "train_seconds": trainer.train_seconds,
        "last_round": history[-1] if history else None,
    }
