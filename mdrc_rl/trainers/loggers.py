"""Experiment loggers: TorchRL's W&B logger, offline by default, or CSV, or none."""

from __future__ import annotations

import os
from pathlib import Path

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
