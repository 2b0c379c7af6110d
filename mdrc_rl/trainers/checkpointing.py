"""Weights-only training checkpoints (written with :func:`mdrc_rl.io.torch_save_atomic`).

Examples:
    >>> import tempfile, pathlib, torch
    >>> from mdrc_rl.io import torch_save_atomic
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "state.pt"
    >>> _ = torch_save_atomic({"round": 3, "w": torch.ones(2)}, path)
    >>> load_training_state(path)["round"]
    3
"""

from __future__ import annotations

from pathlib import Path

import torch

# Re-exported for older imports (tests); the atomic write itself lives in mdrc_rl.io.
from mdrc_rl.io import torch_save_atomic

__all__ = ["begin_run", "load_training_state", "torch_save_atomic"]


def load_training_state(path: str | Path) -> dict:
    """Load a training checkpoint with ``weights_only=True``.

    Raises:
        ValueError: the file is corrupt or holds anything but plain data.
    """
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path} is not a loadable training checkpoint: {err}") from err
    if not isinstance(state, dict) or "round" not in state:
        raise ValueError(f"{path} is not an mdrc_rl training checkpoint")
    return state


def begin_run(trainer, resume: bool, exp_name: str):
    """Resume ``trainer`` from its checkpoint, or refuse to overwrite one; the run's logger (or None).

    ``trainer`` has ``config`` (with ``logger`` and ``run_dir``), ``state_path``,
    ``load_state_dict`` and ``logger_id`` (kept so a resumed run logs into the same W&B run).
    """
    from mdrc_rl.trainers.loggers import make_logger

    if resume and trainer.state_path.exists():
        trainer.load_state_dict(load_training_state(trainer.state_path))
    elif trainer.state_path.exists():
        raise ValueError(f"{trainer.state_path} exists: pass resume=True (--resume) or choose another out_dir/name")
    cfg = trainer.config
    logger = make_logger(cfg.logger, exp_name, cfg.run_dir / "logs", run_id=trainer.logger_id)
    if logger is not None and getattr(logger, "experiment", None) is not None:
        trainer.logger_id = getattr(logger.experiment, "id", None)
    return logger
