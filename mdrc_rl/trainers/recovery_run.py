"""``mdrc train-recovery``: record (or reuse), train, checkpoint (and optionally ship) a recovery model."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mdrc_rl.runs.config import load_config
from mdrc_rl.scenarios.load import given_by_files, scenario_label, scenario_setting
from mdrc_rl.trainers.loggers import finish_run
from mdrc_rl.trainers.recovery_trainer import RecoveryTrainConfig, RecoveryTrainer

#: What ``--method`` trains. Every method trains the same denoiser with the same non-Markovian loss,
#: schedule and settings on one city's data; the baselines differ from MDRC in where the data
#: comes from (the target city only) and in how they sample (``defense`` group), so one model
#: per city serves them all. The method names the checkpoint and is kept in its provenance.
METHODS = ("mdrc", "ddim_target", "robustlight", "dmbp")


def training_data(raw: dict, scenario) -> Path:
    """The data to train on (a buffer folder, or a legacy trajectory file): ``data`` if given (it must be of ``scenario``), else a recording.

    The recording comes from the store (``raw["store"]``) when one with the same scenario,
    controller (and checkpoint), seeds and features exists, and is collected otherwise.
    """
    from mdrc_rl.collectors.buffers import load_training_data
    from mdrc_rl.collectors.recordings import recording, recording_config
    from mdrc_rl.runs.store import ResultStore

    if raw["data"] is not None:
        path, label = Path(raw["data"]), scenario_label(scenario)
        recorded = load_training_data(path)["scenario"]
        if recorded != label:
            raise ValueError(f"data={path} holds trajectories of {recorded!r}, not of scenario {label!r}; "
                             f"pass scenario={recorded} or a file recorded on {label}")  # fmt: skip
        return path
    config = recording_config(scenario, raw["collect_controller"], raw["collect_seeds"], env=raw.get("env"))
    return recording(ResultStore(raw["store"]), config, progress=bool(raw["progress"]))


def train_recovery(cfg: DictConfig | Sequence[str], resume: bool | None = None) -> dict:
    """Train (or resume) a single-city recovery model; a summary.

    Args:
        cfg: The composed ``train_recovery`` config, or overrides of it.
        resume: Overrides the config's ``resume``.

    Raises:
        ValueError: a bad override or setting, or ``data`` recorded on another city.
    """
    from mdrc_rl.diffusion.checkpoint import save_recovery, shipped_recovery

    if not isinstance(cfg, DictConfig):
        cfg = load_config("train_recovery", cfg)
    raw = OmegaConf.to_container(cfg, resolve=True)
    spec = raw.pop("scenario")
    scenario = scenario_setting(spec)
    label = scenario_label(scenario)
    ship, resume = bool(raw.pop("ship")), bool(raw.pop("resume")) if resume is None else resume
    method = str(raw.pop("method", "mdrc"))
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {list(METHODS)}")
    if ship and given_by_files(scenario):
        raise ValueError("--ship replaces a bundled scenario's shipped model; a city given by files keeps its model in out_dir")
    if ship and method != "mdrc":
        raise ValueError(f"--ship replaces the shipped MDRC model; a {method} model is kept in out_dir")
    prefix = "mdrc" if method == "mdrc" else method
    name = raw.pop("name") or (label if method == "mdrc" else f"{method}__{label}")
    fields = {f.name for f in dataclasses.fields(RecoveryTrainConfig)}
    settings = {k: v for k, v in raw.items() if k in fields and k != "data"}
    config = RecoveryTrainConfig(data="", name=name, **settings)  # checks the settings before any work
    config = dataclasses.replace(config, data=str(training_data(raw, scenario)))
    torch.set_num_threads(1)
    trainer = RecoveryTrainer(config)
    history = trainer.train(resume=resume)
    model, extra = trainer.trained_model(), {**trainer.provenance(), "method": method}
    out = save_recovery(model, config.run_dir / f"{prefix}__{label}.pt", extra)
    print(f"{method} on {label}: {trainer.epoch} epochs, {trainer.train_seconds:.0f} s of training -> {out}", file=sys.stderr)
    shipped = save_recovery(model, shipped_recovery(label), extra) if ship else None
    finish_run(trainer.logger, out, f"{prefix}__{label}", {"epochs": trainer.epoch, "method": method})
    return {
        "method": method,
        "checkpoint": str(out),
        "shipped": str(shipped) if shipped else None,
        "data": config.data,
        "epochs": trainer.epoch,
        "train_seconds": trainer.train_seconds,
        "best_epoch": extra["convergence"]["best_round"],
        "stopped": extra["convergence"]["stopped"],
        "last_epoch": history[-1] if history else None,
    }
