"""Experiment loggers: TorchRL's W&B logger, offline by default, or CSV, or none.

A training run logs its settings as hyperparameters when it starts (:func:`log_settings`),
its losses as it goes, and ends with :func:`finish_run`: under W&B the trained model is stored
as an artifact of type ``model`` and the run is finished (offline: ``wandb sync`` uploads run
and artifact later).

Examples:
    >>> import tempfile, dataclasses
    >>> from mdrc_rl.configs.training import FewShotConfig
    >>> logger = make_logger("csv", "demo", tempfile.mkdtemp())
    >>> log_settings(logger, FewShotConfig(samples=20))
    >>> finish_run(logger)
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from pathlib import Path

from mdrc_rl.io import safe_name

LOGGERS = ("wandb", "csv", "none")


def make_logger(kind: str, exp_name: str, log_dir: str | Path, run_id: str | None = None, project: str = "mdrc_rl"):
    """A TorchRL logger, or None for ``"none"``.

    ``"wandb"`` runs offline unless ``WANDB_MODE=online`` is set (there is no network here,
    and nothing should leave a machine by default); ``run_id`` continues the same run on
    resume. Sync later with ``wandb sync <log_dir>/wandb/offline-run-*``.

    Examples:
        >>> make_logger("none", "x", ".") is None
        True
        >>> make_logger("tensorboardx", "x", ".")
        Traceback (most recent call last):
        ...
        ValueError: unknown logger 'tensorboardx'; expected one of ('wandb', 'csv', 'none')
    """
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; expected one of {LOGGERS}")
    if kind == "none":
        return None
    safe_name(exp_name, "the run's log name")  # a CSV logger writes log_dir/<exp_name>/
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name, log_dir=str(log_dir))
    from torchrl.record.loggers.wandb import WandbLogger

    offline = os.environ.get("WANDB_MODE", "offline") != "online"
    os.environ.setdefault("WANDB_SILENT", "true")
    return WandbLogger(
        exp_name,
        offline=offline,
        save_dir=str(log_dir),
        id=run_id,
        project=project,
        resume="allow",
        log_env_packages=False,
    )


def log_settings(logger, settings) -> None:
    """Log a run's settings (a dataclass or mapping) as its hyperparameters; nothing without a logger."""
    if logger is None:
        return
    values = dataclasses.asdict(settings) if dataclasses.is_dataclass(settings) else dict(settings)
    logger.log_hparams({k: v if isinstance(v, (bool, int, float, str, type(None))) else str(v) for k, v in values.items()})


def finish_run(logger, model: str | Path | None = None, name: str = "model", metadata: Mapping | None = None) -> None:
    """End a run: under W&B, store ``model`` (a file) as an artifact of type ``model``, then finish the run."""
    experiment = getattr(logger, "experiment", None)
    if logger is None or type(logger).__name__ != "WandbLogger" or experiment is None:
        return
    if model is not None:
        import wandb

        artifact = wandb.Artifact(re.sub(r"[^A-Za-z0-9_.-]+", "_", name), type="model", metadata=dict(metadata or {}))
        artifact.add_file(str(model))
        experiment.log_artifact(artifact)
    experiment.finish()
