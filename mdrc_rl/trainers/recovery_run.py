"""``mdrc train-recovery``: collect (if needed), train, checkpoint (and optionally ship) a recovery model."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import OmegaConf

from mdrc_rl.config import load_config
from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig, RecoveryTrainer


def train_recovery(overrides: Sequence[str], resume: bool = False) -> dict:
    """Train (or resume) a single-city recovery model; return a summary."""
    from mdrc_rl.collectors import collect_trajectories, save_trajectories
    from mdrc_rl.transforms.recovery_checkpoint import save_recovery, shipped_recovery

    raw = OmegaConf.to_container(load_config("train_recovery", overrides), resolve=True)
    scenario, ship = raw.pop("scenario")["name"], bool(raw.pop("ship"))
    controller, seeds = raw.pop("collect_controller"), raw.pop("collect_seeds")
    data = raw.pop("data") or f"runs/trajectories/{scenario}.pt"
    known = {f.name for f in dataclasses.fields(RecoveryTrainConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"unknown recovery training settings {unknown}; expected some of {sorted(known)}")
    if not Path(data).exists():
        save_trajectories(collect_trajectories(scenario, controller, seeds, progress=bool(raw["progress"])), data)
    config = RecoveryTrainConfig(data=str(data), name=scenario, **raw)
    torch.set_num_threads(1)
    trainer = RecoveryTrainer(config)
    history = trainer.train(resume=resume)
    model, extra = trainer.trained_model(), trainer.provenance()
    out = save_recovery(model, config.run_dir / f"mdrc__{scenario}.pt", extra)
    shipped = save_recovery(model, shipped_recovery(scenario), extra) if ship else None
    return {
        "checkpoint": str(out),
        "shipped": str(shipped) if shipped else None,
        "epochs": trainer.epoch,
        "train_seconds": trainer.train_seconds,
        "last_epoch": history[-1] if history else None,
    }
